"""tools/information.py: the intersection rule with its information cut down (who a CAV yields to, what it predicts)."""

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import env as env_module  # noqa: E402
from tools import information  # noqa: E402


def started(policy_class, n_cavs=4, seed=1_000_000_000):
    env = env_module.make_env("intersection", n_cavs=n_cavs, n_hdvs=0)
    env.reset(seed=seed)
    policy = policy_class()
    policy.reset(env, 0)
    return env, policy


def record_plans(policy, monkeypatch) -> dict:
    """Wrap the rule's planner: CAV index -> the reserved footprints it planned against (at the last act)."""
    seen = {}
    plan = policy._plan

    def spy(i, s0, steps_left, reserved):
        seen[i] = list(reserved)
        return plan(i, s0, steps_left, reserved)

    monkeypatch.setattr(policy, "_plan", spy)
    return seen


def test_each_cav_yields_only_to_the_cavs_nearer_the_box(monkeypatch):
    """Without human drivers, the CAV nearest the box plans against nobody, the next against the footprints of one
    CAV (one per mode: holding its speed, braking), and so on: those of every CAV ahead of it in the order (its
    route known), none of the CAVs behind it."""
    env, policy = started(information.DecentralisedRule)
    seen = record_plans(policy, monkeypatch)
    policy.act(env)
    cavs = env.core.controlled_vehicles
    to_box = {i: policy.box_s[i] - policy.routes[id(cavs[i])].project(cavs[i].position) for i in range(4)}
    order = sorted(range(4), key=lambda i: (to_box[i], i))
    assert policy.MODES == ("constant", "brake")
    assert [len(seen[i]) for i in order] == [0, 2, 4, 6]


def test_a_cav_whose_route_is_unknown_is_predicted_on_every_turn_its_position_allows():
    """On its approach a CAV may still take any of three exits; with its route known it has one route, which is
    one of the three; on each route it is predicted holding its present speed (distance covered per frame) and
    braking (SLOWER at every step: it covers less ground, and ends at rest)."""
    env, policy = started(information.LocalRule)
    steps_left = int(env.core.config["max_steps"])
    unknown = policy.predicted(0, steps_left, route_known=False)
    known = policy.predicted(0, steps_left, route_known=True)
    assert len(unknown) == 3 * 2 and len(known) == 2  # (routes) x (constant, brake)
    constant, brake = known
    assert any(np.allclose(u["xy"], constant["xy"]) for u in unknown[0::2])
    assert len({tuple(np.round(u["xy"][-1], 1)) for u in unknown[0::2]}) == 3  # different exits end apart
    speed = env.core.controlled_vehicles[0].speed
    step = np.linalg.norm(np.diff(constant["xy"][:5], axis=0), axis=1)
    assert np.allclose(step, speed / policy.frequency, atol=policy.routes[id(env.core.controlled_vehicles[0])].STEP)
    route = policy.routes[id(env.core.controlled_vehicles[0])]
    travelled = lambda f: route.project(f["xy"][-1]) - route.project(f["xy"][0])  # noqa: E731
    assert speed > 0 and 0 <= travelled(brake) < travelled(constant)
    assert np.allclose(brake["xy"][-1], brake["xy"][-policy.frequency - 1])  # at rest over its last step


def test_the_rules_in_range_ignore_a_cav_beyond_the_lidar_range(monkeypatch):
    """CAV 3 moved 200 m beyond the end of its route: nearest the box of all (every other CAV yields to it) and
    out of everyone's 80 m. rule-routes, which sees every CAV, reserves its footprint for each of the others;
    rule-routes-60 and rule-local reserve only the CAVs in range (3 footprints each on the approach for
    rule-local, whose routes are unknown)."""
    for policy_class in (information.DecentralisedRule, information.DecentralisedRuleInRange, information.LocalRule):
        env, policy = started(policy_class)
        seen = record_plans(policy, monkeypatch)
        cavs = env.core.controlled_vehicles
        route = policy.routes[id(cavs[3])]
        cavs[3].position = route.xy[-1] + 200.0 * np.array([np.cos(route.heading[-1]), np.sin(route.heading[-1])])
        steps = int(env.core.config["max_steps"])
        to_box = {i: policy.box_s[i] - policy.routes[id(cavs[i])].project(cavs[i].position) for i in range(4)}
        assert min(to_box, key=to_box.get) == 3
        policy.act(env)
        for i in range(3):
            ahead = [j for j in range(3) if (to_box[j], j) < (to_box[i], i)]
            if policy_class is information.DecentralisedRule:
                assert len(seen[i]) == 2 * (len(ahead) + 1)  # two modes per CAV ahead, CAV 3 included
            else:
                expected = sum(len(policy.predicted(j, steps, policy_class is information.DecentralisedRuleInRange
                                                    and np.linalg.norm(cavs[j].position - cavs[i].position) <= 60))
                               for j in ahead)
                assert len(seen[i]) == expected
        if policy_class is information.LocalRule:
            assert all(len(policy.predicted(j, steps, False)) == 3 * 2 for j in range(3))


@pytest.mark.parametrize("name, arrived", [("rule-routes", 3), ("rule-local", 2)])
def test_the_decentralised_rules_get_four_cavs_through(name, arrived):
    """On the first three test seeds rule-routes brings every CAV through without a crash, as the privileged rule
    does, and rule-local, which knows no route, in at least two (always FASTER: 22% of the test seeds); a planner
    that ignored the footprints, or read them on the wrong route, crashes."""
    args = information.parse_args(["--n-agents", "4", "--episodes", "3", "--policies", name])
    row = information.play(name, 4, args)
    assert row["arrival_rate"] >= arrived / 3 * 100 - 1e-9


def test_bad_arguments_are_refused_with_what_is_valid(capsys):
    for argv, expected in ((["--policies", "rule,oracle"], "valid: rule, rule-routes"),
                           (["--n-agents", "4,x"], "comma-separated integers"),
                           (["--n-agents", "12"], "1..10"),
                           (["--modes", "constant,accelerate"], "constant, brake")):
        with pytest.raises(SystemExit):
            information.parse_args(argv)
        assert expected in capsys.readouterr().err
