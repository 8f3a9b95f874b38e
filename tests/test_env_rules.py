"""env.py's end rules, destinations and team reward on hand-placed scenes, with exact values.

The v2 reward formulas themselves are tested on hand-made states in tests/test_rewards.py; here the
scenes are stepped through the real env (PettingZoo API) and the flags, infos and rewards it returns
are compared with what the rules say:
  - the step limit truncates (every agent truncated, none terminated);
  - a crash of a CAV (here with an HDV) terminates every agent; a crash between two HDVs ends nothing;
  - a CAV that arrives terminates alone; when every CAV has arrived the episode ends, reporting the
    skipped steps; a crash on the arrival step counts as a crash, not an arrival;
  - the highway destination is 800 m ahead (1000 m in "highway-far"), the merge arrival line is x = 370 m;
  - the team reward is the mean over all N CAVs, arrived (inactive) ones included.
Table IV is written out below from the paper's text and compared with the envs make_env builds.
"""

import numpy as np
import pytest

import env as E
from conftest import place
from env import make_env

# Table IV of the paper ("Simulation Parameters for the different scenarios"), copied from its text.
TABLE_IV = {
    "highway": dict(lanes=4, agents=4, hdvs=4, max_steps=40, speed_range=(20, 30), frequency=8,
                    weights=(0.4, -5.0, 0.0, 0.0)),
    "intersection": dict(lanes=4, agents=4, hdvs=2, max_steps=15, speed_range=(0, 9), frequency=10,
                         weights=(1.0, -5.0, 1.0, 0.0)),
    "merge": dict(lanes=3, agents=3, hdvs=2, max_steps=15, speed_range=(20, 30), frequency=15,
                  weights=(0.4, -1.0, 1.0, -0.5)),
}
W_SPEED, W_COL = TABLE_IV["highway"]["weights"][:2]


def count_lanes(core, scenario):
    """Table IV's "Lanes Count": highway lanes, the intersection's approach roads, lanes of the merge zone."""
    graph = core.road.network.graph
    if scenario == "intersection":
        return len({origin for origin in graph if origin.startswith("o")})
    return len(graph["0"]["1"]) if scenario.startswith("highway") else len(graph["b"]["c"])


@pytest.mark.parametrize("scenario", ["highway", "intersection", "merge", "highway-far"])
def test_scenarios_follow_table_iv_of_the_paper(scenario):
    paper = TABLE_IV["highway" if scenario == "highway-far" else scenario]
    env = make_env(scenario)
    env.reset(seed=0)
    core = env.core
    hdvs = [v for v in core.road.vehicles if v not in core.controlled_vehicles]
    assert count_lanes(core, scenario) == paper["lanes"]
    assert len(env.possible_agents) == len(core.controlled_vehicles) == paper["agents"]
    assert len(hdvs) == paper["hdvs"]
    assert core.config["max_steps"] == core.config["duration"] == paper["max_steps"]
    lo, hi = paper["speed_range"]
    assert tuple(core.config["speed_range"]) == (lo, hi)
    assert all(np.allclose(v.target_speeds, [lo, (lo + hi) / 2, hi]) for v in core.controlled_vehicles)
    assert core.config["simulation_frequency"] == paper["frequency"] and core.config["policy_frequency"] == 1
    assert tuple(core.config["reward_weights"]) == paper["weights"]


# ----------------------------------------------------------------------------------------------
# Hand-placed highway scenes
# ----------------------------------------------------------------------------------------------
def highway_scene(n_hdvs=0, **overrides):
    """2 CAVs side by side on lanes 0 and 1 at x = 100 m, 25 m/s, destinations 800 m ahead; the HDVs
    far ahead on lane 3 (tests move them where they need them)."""
    env = make_env("highway", n_cavs=2, n_hdvs=n_hdvs, **overrides)
    env.reset(seed=0)
    core = env.core
    for k, cav in enumerate(core.controlled_vehicles):
        place(core, cav, ("0", "1", k), 100.0, 25.0)
        core.destination_x[k] = cav.position[0] + 800.0
    for k, hdv in enumerate(hdvs(core)):
        place(core, hdv, ("0", "1", 3), 500.0 + 50.0 * k, 25.0)
    return env, core


def hdvs(core):
    return [v for v in core.road.vehicles if v not in core.controlled_vehicles]


def idle(env):
    return env.step({a: 1 for a in env.agents})


def highway_reward(vehicle):
    """v2 highway reward of a driving CAV, from Table IV's weights (highway-env's HighwayEnv formula)."""
    forward = np.clip((vehicle.speed * np.cos(vehicle.heading) - 20.0) / 10.0, 0.0, 1.0)
    raw = W_SPEED * forward + W_COL * vehicle.crashed
    return (raw - W_COL) / (W_SPEED - W_COL) * vehicle.on_road


def test_step_limit_truncates_every_agent():
    env, core = highway_scene(max_steps=2)
    _, _, terms, truncs, _ = idle(env)
    assert not any(terms.values()) and not any(truncs.values()) and env.agents == ["cav_0", "cav_1"]
    _, _, terms, truncs, infos = idle(env)
    assert terms == {"cav_0": False, "cav_1": False} and truncs == {"cav_0": True, "cav_1": True}
    assert env.agents == []
    metrics = infos["cav_0"]["episode"]
    assert metrics["steps"] == 2 and metrics["tail_steps"] == 0
    assert not metrics["arrived_all"] and not metrics["collided"]


def test_arrival_at_the_step_limit_is_a_termination_not_a_truncation():
    env, core = highway_scene(max_steps=1)
    core.destination_x[0] = core.controlled_vehicles[0].position[0]  # cav_0 arrives on this step
    _, _, terms, truncs, infos = idle(env)
    assert terms == {"cav_0": True, "cav_1": False} and truncs == {"cav_0": False, "cav_1": True}
    assert infos["cav_0"]["arrived"] and not infos["cav_1"]["arrived"]
    assert infos["cav_0"]["tail_steps"] == 0  # not every CAV arrived


def test_cav_hdv_crash_terminates_every_agent():
    env, core = highway_scene(n_hdvs=1)
    cav = core.controlled_vehicles[0]
    place(core, hdvs(core)[0], ("0", "1", 0), 103.0, 25.0)  # overlapping cav_0 (cars are 5 m long)
    _, rewards, terms, truncs, infos = idle(env)
    assert terms == {"cav_0": True, "cav_1": True} and not any(truncs.values()) and env.agents == []
    assert infos["cav_0"]["crashed"] and not infos["cav_1"]["crashed"]  # cav_1 was not involved, yet it stops
    assert infos["cav_0"]["episode"]["collided"] and infos["cav_0"]["episode"]["steps"] == 1
    assert rewards["cav_0"] == pytest.approx(highway_reward(cav)) and cav.crashed
    assert rewards["cav_0"] < W_SPEED / (W_SPEED - W_COL) + 1e-9  # the collision term was paid


def test_hdv_hdv_crash_ends_nothing():
    env, core = highway_scene(n_hdvs=2)
    first, second = hdvs(core)
    place(core, first, ("0", "1", 3), 400.0, 25.0)
    place(core, second, ("0", "1", 3), 403.0, 25.0)  # the two HDVs overlap, 300 m from the CAVs
    _, rewards, terms, truncs, infos = idle(env)
    assert first.crashed and second.crashed
    assert not any(terms.values()) and not any(truncs.values()) and env.agents == ["cav_0", "cav_1"]
    for i, agent in enumerate(env.possible_agents):
        assert not infos[agent]["crashed"]
        assert rewards[agent] == pytest.approx(highway_reward(core.controlled_vehicles[i]))  # no crash term
    assert rewards["cav_0"] > 0.9  # 25 m/s on the straight: lmap(0.4 * ~0.5 - 0, [-5, 0.4])


def test_arrival_and_crash_on_the_same_step_count_as_a_crash():
    env, core = highway_scene(n_hdvs=1)
    cav = core.controlled_vehicles[0]
    core.destination_x[0] = cav.position[0] - 10.0                  # it would arrive on this step ...
    place(core, hdvs(core)[0], ("0", "1", 0), 103.0, 25.0)           # ... but it also crashes
    _, rewards, terms, truncs, infos = idle(env)
    assert not infos["cav_0"]["arrived"] and infos["cav_0"]["crashed"]
    assert terms == {"cav_0": True, "cav_1": True} and not any(truncs.values())
    metrics = infos["cav_0"]["episode"]
    assert metrics["collided"] and not metrics["arrived_all"] and metrics["tail_steps"] == 0
    assert rewards["cav_0"] == pytest.approx(highway_reward(cav))    # the crash reward, not the arrival's 1
    assert rewards["cav_0"] < 0.1


def test_one_arrival_terminates_that_agent_and_all_arrivals_end_with_the_skipped_steps():
    env, core = highway_scene()
    core.destination_x[0] = core.controlled_vehicles[0].position[0]
    _, _, terms, truncs, infos = idle(env)
    assert terms == {"cav_0": True, "cav_1": False} and not any(truncs.values()) and env.agents == ["cav_1"]
    assert infos["cav_1"]["tail_steps"] == 0
    core.destination_x[1] = core.controlled_vehicles[1].position[0]
    _, _, terms, truncs, infos = idle(env)
    assert terms == {"cav_1": True} and truncs == {"cav_1": False} and env.agents == []
    max_steps = TABLE_IV["highway"]["max_steps"]
    assert infos["cav_1"]["tail_steps"] == max_steps - 2 and infos["cav_1"]["tail_reward"] == 1.0
    metrics = infos["cav_1"]["episode"]
    assert metrics["arrived_all"] and not metrics["collided"] and metrics["steps"] == 2
    assert metrics["tail_steps"] == max_steps - 2


@pytest.mark.parametrize("version", ["v2", "v1"])
def test_team_reward_is_the_mean_over_all_cavs_arrived_ones_included(version):
    """After cav_0 has arrived, the team reward is (r_0 + r_1) / 2, with r_0 = 1 in v2 (an arrived CAV
    keeps earning the arrival reward) and r_0 = 0 in v1; the divisor stays N = 2."""
    env, core = highway_scene(version=version)
    core.destination_x[0] = core.controlled_vehicles[0].position[0]
    idle(env)
    _, rewards, _, _, infos = idle(env)
    cav_1 = core.controlled_vehicles[1]
    if version == "v2":
        r_1, r_0 = highway_reward(cav_1), 1.0
    else:  # v1: w_speed * clip((v - 20) / 10, 0, 1) over Table IV's speed range, nothing after arrival
        r_1, r_0 = W_SPEED * np.clip((cav_1.speed - 20.0) / 10.0, 0.0, 1.0), 0.0
    assert set(rewards) == {"cav_1"} and rewards["cav_1"] == pytest.approx(r_1)
    np.testing.assert_allclose(infos["cav_1"]["cav_rewards"], [r_0, r_1], rtol=1e-6)
    assert infos["cav_1"]["team_reward"] == pytest.approx((r_0 + r_1) / 2)


# ----------------------------------------------------------------------------------------------
# Where a CAV arrives
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("scenario, distance", [("highway", 800.0), ("highway-far", 1000.0)])
def test_highway_destination_is_800_m_ahead_or_1000_m_in_highway_far(scenario, distance):
    env = make_env(scenario)
    remaining = E.observation_layout(scenario).index("remaining_distance")
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        core = env.core
        start = np.array([v.position[0] for v in core.controlled_vehicles])
        np.testing.assert_allclose(np.array(core.destination_x) - start, distance)
        assert all(o[remaining] == pytest.approx(1.0) for o in obs.values())
    cav = core.controlled_vehicles[0]
    for travelled, arrived, fraction in ((distance / 2, False, 0.5), (distance - 0.01, False, 0.01 / distance),
                                         (distance, True, 0.0)):
        cav.position = np.array([start[0] + travelled, cav.position[1]])
        assert core._arrived(0) == arrived
        assert core.ego_features(np.array([0]))[0, 3] == pytest.approx(fraction, abs=1e-6)  # [131] of the obs
    cav.position = np.array([start[0] + distance - 1.0, cav.position[1]])  # 1 m short: arrives on the next step
    _, _, terms, _, infos = env.step({a: 1 for a in env.agents})
    assert terms["cav_0"] and infos["cav_0"]["arrived"]


def test_merge_arrival_line_is_x_370_on_the_road_after_the_merge():
    env = make_env("merge", n_cavs=1, n_hdvs=0)
    env.reset(seed=0)
    core = env.core
    cav = core.controlled_vehicles[0]
    c_d_start = core.road.network.get_lane(("c", "d", 0)).start[0]  # highway-env: x = 310 m
    assert c_d_start == 310.0 and E.MERGE_ARRIVAL_X == 370.0
    for lane_id in (0, 1):
        for x, arrived in ((369.9, False), (370.0, True), (400.0, True)):
            place(core, cav, ("c", "d", lane_id), x - c_d_start, 25.0)
            assert core._arrived(0) == arrived
            assert core._remaining(0) == pytest.approx(max(370.0 - x, 0.0))
    place(core, cav, ("b", "c", 1), 79.9, 25.0)                      # end of the merge zone, x = 309.9 m
    assert not core._arrived(0)
    place(core, cav, ("c", "d", 0), 360.0 - c_d_start, 25.0)         # 10 m before the line at 25 m/s
    _, _, terms, truncs, infos = env.step({"cav_0": 1})
    assert terms == {"cav_0": True} and infos["cav_0"]["arrived"] and not truncs["cav_0"]
    assert infos["cav_0"]["tail_steps"] == TABLE_IV["merge"]["max_steps"] - 1  # the only CAV: all arrived
