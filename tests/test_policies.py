"""rules.py: the reference rows of the tables (floors and ceilings)."""

import pytest

import rules
import train
from env import make_env


def play(scenario, policy, i, **overrides):
    env = make_env(scenario, **overrides)
    env.reset(seed=train.EVAL_SEED_OFFSET + i)
    policy.reset(env, i)
    actions = []
    while env.agents:
        step = policy.act(env)
        assert set(step) == set(env.agents)
        actions += list(step.values())
        env.step(step)
    return env.episode_metrics, actions


@pytest.mark.parametrize("scenario", ["highway", "intersection", "merge", "highway-far"])
def test_rule_policy_drives_fixed_test_seeds_home(scenario):
    """On the first test seeds the privileged rule arrives with every CAV and never crashes."""
    for i in range(2):
        metrics, _ = play(scenario, rules.make_policy("rule", scenario), i)
        assert metrics["arrived_all"] and not metrics["collided"], (scenario, i, metrics)


def test_constant_and_random_policies():
    metrics, actions = play("highway", rules.make_policy("constant:SLOWER", "highway"), 0)
    assert set(actions) == {4} and metrics["steps"] >= 1
    _, a = play("intersection", rules.make_policy("random", "intersection"), 3)
    _, b = play("intersection", rules.make_policy("random", "intersection"), 3)
    assert a == b and len(set(a)) > 1  # seeded by the episode, and not constant


def test_always_slower_never_arrives_on_the_highway_variant():
    """highway-far needs an average above the minimum speed: the 800 m highway's best constant fails."""
    metrics, _ = play("highway-far", rules.make_policy("constant:SLOWER", "highway-far"), 0)
    assert not metrics["arrived_all"]


def test_bad_policy_names_raise():
    with pytest.raises(ValueError, match="valid"):
        rules.make_policy("constant:BRAKE", "highway")
    with pytest.raises(ValueError, match="valid"):
        rules.make_policy("greedy", "highway")
