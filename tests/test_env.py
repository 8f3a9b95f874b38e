"""env.py: the paper's scenarios (Sec. III-D, Table IV) and their multi-agent semantics."""

import numpy as np
import pytest
from highway_env.envs.common.observation import LidarObservation
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import MDPVehicle
from pettingzoo.test import parallel_api_test, parallel_seed_test

import env as E
from conftest import place
from env import COMM_RANGE, LIDAR_RANGE, LIDAR_RAYS, SCENARIOS, lidar_scan, make_env, observation_layout

SCENARIO_NAMES = list(SCENARIOS)


def rollout(env, seed, policy=None, rng=None):
    """Run one episode; returns the list of (obs, rewards, terms, truncs, infos) and the reset obs."""
    rng = rng or np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    steps = []
    while env.agents:
        actions = policy(env) if policy else {a: int(rng.integers(5)) for a in env.agents}
        steps.append(env.step(actions))
    return obs, steps


@pytest.mark.parametrize("scenario", SCENARIO_NAMES)
def test_pettingzoo_api_and_seed(scenario):
    parallel_api_test(make_env(scenario), num_cycles=200)
    parallel_seed_test(lambda: make_env(scenario), num_cycles=100)


@pytest.mark.parametrize("scenario", SCENARIO_NAMES)
def test_table_iv_counts_and_spaces(scenario):
    table = SCENARIOS[scenario]
    env = make_env(scenario)
    env.reset(seed=3)
    core = env.core
    assert env.possible_agents == [f"cav_{i}" for i in range(table["n_cavs"])]
    hdvs = [v for v in core.road.vehicles if v not in core.controlled_vehicles]
    assert len(hdvs) == table["n_hdvs"] and all(isinstance(v, IDMVehicle) for v in hdvs)
    assert all(isinstance(v, MDPVehicle) for v in core.controlled_vehicles)
    assert core.config["simulation_frequency"] == table["simulation_frequency"]
    assert core.config["policy_frequency"] == 1
    assert tuple(core.config["reward_weights"]) == table["reward_weights"]
    lo, hi = table["speed_range"]
    assert np.allclose(core.controlled_vehicles[0].target_speeds, [lo, (lo + hi) / 2, hi])
    assert env.comm_range == COMM_RANGE == 60.0
    obs_space = env.observation_space("cav_0")
    assert obs_space.shape == (len(observation_layout(scenario)),) == (2 * LIDAR_RAYS + 4 + len(E.SCENARIO_FEATURES[scenario]),)
    assert env.action_space("cav_0").n == 5
    _, steps = rollout(env, seed=3, policy=lambda env: {a: 1 for a in env.agents})
    assert len(steps) <= table["max_steps"]


@pytest.mark.parametrize("scenario", SCENARIO_NAMES)
def test_same_seed_same_trajectory(scenario):
    a_obs, a_steps = rollout(make_env(scenario), seed=11)
    b_obs, b_steps = rollout(make_env(scenario), seed=11)
    assert len(a_steps) == len(b_steps)
    for (oa, ra, *_), (ob, rb, *_) in zip(a_steps, b_steps):
        assert oa.keys() == ob.keys() and ra == rb
        assert all(np.array_equal(oa[k], ob[k]) for k in oa)
    c_obs, _ = rollout(make_env(scenario), seed=12)
    assert not np.array_equal(a_obs["cav_0"], c_obs["cav_0"])


@pytest.mark.parametrize("scenario", SCENARIO_NAMES)
def test_lidar_world_frame_equals_highway_env(scenario):
    """On every state of several random episodes, every CAV's LiDAR equals LidarObservation's."""
    env = make_env(scenario, lidar_frame="world")
    compared = 0
    for seed in range(6):
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        while env.agents:
            for i, agent in enumerate(env.possible_agents):
                if agent not in obs:
                    continue
                reference = LidarObservation(env.core, cells=LIDAR_RAYS, maximum_range=LIDAR_RANGE)
                reference.observer_vehicle = env.core.controlled_vehicles[i]
                mine = np.stack([obs[agent][:LIDAR_RAYS], obs[agent][LIDAR_RAYS : 2 * LIDAR_RAYS]], -1)
                np.testing.assert_allclose(mine, reference.observe(), atol=1e-5)
                compared += 1
            obs, *_ = env.step({a: int(rng.integers(5)) for a in env.agents})
            obs = {a: o for a, o in obs.items() if a in env.agents}
    assert compared > 50


def random_scene(rng, n_obstacles=8):
    origin = rng.uniform(-20, 20, size=(1, 2))
    position = origin[:, None, :] + rng.uniform(-70, 70, size=(1, n_obstacles, 2))
    return dict(
        origin=origin,
        origin_velocity=rng.uniform(-10, 10, size=(1, 2)),
        obstacle_position=position,
        obstacle_velocity=rng.uniform(-10, 10, size=(1, n_obstacles, 2)),
        obstacle_heading=rng.uniform(-np.pi, np.pi, size=(1, n_obstacles)),
        obstacle_length=np.full((1, n_obstacles), 5.0),
        obstacle_width=np.full((1, n_obstacles), 2.0),
        obstacle_valid=np.ones((1, n_obstacles), bool),
    )


def test_ego_frame_is_a_rotation_of_world_frame():
    """Ego frame = world frame with the scene turned so the agent faces ray 0.

    For a heading of k ray-widths, the ego scan is the world scan shifted by k rays."""
    rng = np.random.default_rng(0)
    width = 2 * np.pi / LIDAR_RAYS
    for trial in range(40):
        scene = random_scene(rng)
        k = int(rng.integers(LIDAR_RAYS))
        heading = np.array([k * width])
        world = lidar_scan(**scene, highway_env_sector=False)
        origin, origin_velocity, position, velocity, obstacle_heading = E._ego_frame(
            scene["origin"], scene["origin_velocity"], heading, scene["obstacle_position"],
            scene["obstacle_velocity"], scene["obstacle_heading"],
        )
        ego = lidar_scan(origin, origin_velocity, position, velocity, obstacle_heading,
                         scene["obstacle_length"], scene["obstacle_width"], scene["obstacle_valid"],
                         highway_env_sector=False)
        np.testing.assert_allclose(ego[0], np.roll(world[0], -k, axis=0), atol=1e-6)
        # Where no obstacle straddles the -x direction, highway-env's sector rule agrees.
        assert np.allclose(lidar_scan(**scene), world) or _straddles_west(scene)


def _straddles_west(scene):
    offset = scene["obstacle_position"][0] - scene["origin"][0]
    angle = np.abs(np.arctan2(offset[:, 1], offset[:, 0]))
    return bool((angle > np.pi - 0.6).any())


def test_highway_env_sector_quirk_misses_rays_behind_west():
    """LidarObservation skips rays of a close car straddling angle pi; the full sector sees it."""
    scene = dict(
        origin=np.zeros((1, 2)), origin_velocity=np.zeros((1, 2)),
        obstacle_position=np.array([[[-6.0, 0.0]]]), obstacle_velocity=np.zeros((1, 1, 2)),
        obstacle_heading=np.array([[np.pi / 2]]), obstacle_length=np.array([[5.0]]),
        obstacle_width=np.array([[2.0]]), obstacle_valid=np.ones((1, 1), bool),
    )
    quirk, full = lidar_scan(**scene), lidar_scan(**scene, highway_env_sector=False)
    hits_quirk, hits_full = (quirk[0, :, 0] < LIDAR_RANGE).sum(), (full[0, :, 0] < LIDAR_RANGE).sum()
    assert hits_full > hits_quirk
    # every ray the full sector sees points at the car: it crosses x = -5 within |y| <= 2.5
    angle = np.arange(LIDAR_RAYS) * 2 * np.pi / LIDAR_RAYS
    seen = full[0, :, 0] < LIDAR_RANGE
    assert np.all(np.abs(np.tan(angle[seen]) * 5.0) <= 2.5 + 1e-9) and np.all(np.cos(angle[seen]) < 0)


def test_ego_frame_ray_zero_points_along_heading():
    """A car straight ahead of an agent is on ray 0 in ego frame, whatever the agent's heading."""
    env = make_env("highway", n_cavs=2, n_hdvs=0)
    env.reset(seed=0)
    core = env.core
    cav, other = core.controlled_vehicles[0], core.controlled_vehicles[1]
    cav.heading = 1.0
    other.position = cav.position + 20.0 * np.array([np.cos(1.0), np.sin(1.0)])
    other.heading = 1.0
    lidar = core.observation_type.lidar(np.array([0]))[0]
    assert np.argmin(lidar[:, 0]) == 0 and lidar[0, 0] == pytest.approx(20.0 - 2.5, abs=1e-6)


def test_vectorised_lane_lookup_equals_highway_env():
    for scenario in SCENARIO_NAMES:
        env = make_env(scenario)
        env.reset(seed=0)
        network = env.core.road.network
        assert isinstance(network.get_closest_lane_index, E.VectorisedClosestLane)
        rng = np.random.default_rng(1)
        for _ in range(300):
            position = rng.uniform([-50, -100], [500, 100]) if scenario != "intersection" else rng.uniform(-110, 110, 2)
            heading = float(rng.uniform(-np.pi, np.pi))
            for h in (heading, None):
                assert network.get_closest_lane_index(position, h) == RoadNetwork.get_closest_lane_index(network, position, h)


@pytest.mark.parametrize("scenario", SCENARIO_NAMES)
def test_comm_mask_matches_positions_and_range(scenario):
    env = make_env(scenario, comm_range=30.0)
    env.reset(seed=5)
    rng = np.random.default_rng(5)
    while env.agents:
        positions = env.cav_positions()
        active = env.active_mask
        distance = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
        expected = (distance <= 30.0) & active[:, None] & active[None, :] & ~np.eye(len(active), dtype=bool)
        assert env.comm_mask.dtype == bool and np.array_equal(env.comm_mask, expected)
        env.step({a: int(rng.integers(5)) for a in env.agents})


def test_collision_ends_episode_for_everyone():
    env = make_env("highway", n_hdvs=0)
    env.reset(seed=0)
    core = env.core
    rear, front = core.controlled_vehicles[0], core.controlled_vehicles[1]
    # Put cav_1 8 m ahead of cav_0 in its lane, much slower: cav_0 runs into it.
    front.position = rear.position + np.array([8.0, 0.0])
    front.heading = rear.heading = 0.0
    front.speed, front.target_speed, rear.speed = 0.0, 0.0, 30.0
    for v in core.controlled_vehicles[2:]:
        v.position = v.position + np.array([300.0, 0.0])
    _, rewards, terms, truncs, infos = env.step({a: 1 for a in env.agents})
    assert all(terms.values()) and not any(truncs.values()) and env.agents == []
    metrics = infos["cav_0"]["episode"]
    assert metrics["collided"] and not metrics["arrived_all"] and metrics["steps"] == 1
    w_speed, w_col = SCENARIOS["highway"]["reward_weights"][:2]
    # the collision term is paid: normalised (v2), a crash at full speed maps to w_speed / (w_speed - w_col)
    assert rewards["cav_0"] <= w_speed / (w_speed - w_col) + 1e-9
    assert infos["cav_0"]["team_reward"] == pytest.approx(np.mean(list(rewards.values())))


def test_arrived_cav_leaves_and_its_actions_are_rejected():
    env = make_env("highway", n_cavs=2, n_hdvs=0)
    env.reset(seed=0)
    core = env.core
    core.destination_x[0] = core.controlled_vehicles[0].position[0] + 5.0  # reached in one step
    _, rewards, terms, truncs, infos = env.step({"cav_0": 1, "cav_1": 1})
    assert terms["cav_0"] and not terms["cav_1"] and infos["cav_0"]["arrived"]
    assert env.agents == ["cav_1"] and not env.active_mask[0]
    assert core.controlled_vehicles[0] not in core.road.vehicles  # off the road
    assert not env.comm_mask[0].any() and not env.comm_mask[:, 0].any()
    with pytest.raises(ValueError, match="not active"):
        env.step({"cav_0": 1, "cav_1": 1})
    obs, rewards, *_ = env.step({"cav_1": 1})
    assert set(obs) == {"cav_1"} and set(rewards) == {"cav_1"}


def test_intersection_wrong_exit_is_not_arrival():
    env = make_env("intersection", n_cavs=1, n_hdvs=0)
    env.reset(seed=0)
    core = env.core
    cav = core.controlled_vehicles[0]
    wrong = next(e for e in range(4) if e not in (core.exit[0], core.entry[0]))
    cav.plan_route_to(f"o{wrong}")
    stock_says_arrived = False
    while env.agents:
        env.step({"cav_0": 3})
        stock_says_arrived |= core.has_arrived(cav)
    assert stock_says_arrived  # highway-env's own check accepts any exit ...
    assert not env.episode_metrics["arrived_all"]  # ... this env does not
    assert env.episode_metrics["steps"] == SCENARIOS["intersection"]["max_steps"]


def test_intersection_right_exit_arrives_once_with_reward():
    env = make_env("intersection", n_cavs=1, n_hdvs=0)
    env.reset(seed=0)
    arrivals = []
    while env.agents:
        _, rewards, terms, _, infos = env.step({"cav_0": 3})
        arrivals.append(infos["cav_0"]["arrived"])
    assert arrivals[-1] and sum(arrivals) == 1 and terms["cav_0"]
    assert env.episode_metrics["arrived_all"] and not env.episode_metrics["collided"]
    w_speed, _, w_arr, _ = SCENARIOS["intersection"]["reward_weights"]
    assert rewards["cav_0"] >= w_arr  # r_arr paid on the arrival step


def test_destinations_drawn_from_seed_and_never_the_entry():
    exits = set()
    for seed in range(30):
        env = make_env("intersection", n_cavs=8)
        env.reset(seed=seed)
        core = env.core
        assert all(x != e for x, e in zip(core.exit, core.entry))
        exits.update((e, x) for x, e in zip(core.exit, core.entry))
    assert len(exits) == 12  # every (entry, exit) pair with exit != entry occurs


def test_v1_reward_components_and_team_reward():
    """v1 (the first definition's raw weighted sum) on a real merge step with a slow CAV on the merge lane (merge
    term paid by everyone) and one below the speed range (speed term clipped to 0); v2: tests/test_rewards.py."""
    env = make_env("merge", version="v1")
    env.reset(seed=2)
    core = env.core
    place(core, core.controlled_vehicles[0], ("b", "c", 2), 30.0, 12.0)   # on the merge lane, below its target
    place(core, core.controlled_vehicles[1], ("a", "b", 1), 150.0, 10.0)  # far below the 20 m/s minimum
    _, rewards, terms, _, infos = env.step({a: 1 for a in env.agents})
    assert not any(terms.values())
    w_speed, _, _, w_merge = SCENARIOS["merge"]["reward_weights"]
    lo, hi = SCENARIOS["merge"]["speed_range"]
    merge_cost = core._merge_cost()
    assert merge_cost > 0 and core.controlled_vehicles[1].speed < lo
    for i, agent in enumerate(env.possible_agents):
        speed = core.controlled_vehicles[i].speed
        expected = w_speed * np.clip((speed - lo) / (hi - lo), 0, 1) + w_merge * merge_cost
        assert rewards[agent] == pytest.approx(expected)
    assert rewards["cav_1"] == pytest.approx(w_merge * merge_cost)
    assert infos["cav_0"]["team_reward"] == pytest.approx(sum(rewards.values()) / len(env.possible_agents))


@pytest.mark.parametrize("n_cavs", [2, 4, 6, 8, 10])
def test_intersection_scales_to_table_ii_counts(n_cavs):
    env = make_env("intersection", n_cavs=n_cavs)
    obs, _ = env.reset(seed=0)
    assert len(obs) == n_cavs and env.comm_mask.shape == (n_cavs, n_cavs)
    core = env.core
    positions = env.cav_positions()
    distance = np.linalg.norm(positions[:, None] - positions[None], axis=-1) + 100 * np.eye(n_cavs)
    assert distance.min() > 5.0 and not any(v.crashed for v in core.controlled_vehicles)


def test_intersection_does_not_leak_idm_parameters():
    names = ["DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "TIME_WANTED"]
    before = {n: getattr(IDMVehicle, n) for n in names}
    highway = make_env("highway")
    highway.reset(seed=0)
    intersection = make_env("intersection")
    intersection.reset(seed=0)
    intersection.step({a: 1 for a in intersection.agents})
    assert {n: getattr(IDMVehicle, n) for n in names} == before
    highway.reset(seed=1)
    hdvs = [v for v in highway.core.road.vehicles if v not in highway.core.controlled_vehicles]
    assert all(type(v) is IDMVehicle and v.DISTANCE_WANTED == before["DISTANCE_WANTED"] for v in hdvs)
    hdvs = [v for v in intersection.core.road.vehicles if v not in intersection.core.controlled_vehicles]
    assert all(isinstance(v, E.IntersectionHDV) and v.DISTANCE_WANTED == 7 for v in hdvs)


def test_render_rgb_array_without_display():
    env = make_env("intersection", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8 and frame.std() > 0
    pixels = env.pixel_positions()
    assert pixels.shape == (4, 2)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(scenario="roundabout"), "unknown scenario"),
        (dict(scenario="highway", n_agents=3), "unknown override"),
        (dict(scenario="highway", n_cavs=0), "supports n_cavs"),
        (dict(scenario="merge", n_cavs=9), "supports n_cavs"),
        (dict(scenario="intersection", n_cavs=2.5), "supports n_cavs"),
        (dict(scenario="highway", lidar_frame="polar"), "lidar_frame"),
        (dict(scenario="highway", render_mode="human"), "render_mode"),
        (dict(scenario="highway", max_steps=0), "max_steps"),
    ],
)
def test_bad_configuration_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_env(**kwargs)


@pytest.mark.parametrize("action", [5, -1, 1.5, "FASTER", None])
def test_bad_action_raises(action):
    env = make_env("highway")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="out of range"):
        env.step({**{a: 1 for a in env.agents}, "cav_0": action})


def test_step_with_missing_or_unknown_agent_raises():
    env = make_env("merge")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="missing"):
        env.step({"cav_0": 1})
    with pytest.raises(ValueError, match="not active"):
        env.step({"cav_0": 1, "cav_1": 1, "cav_2": 1, "cav_7": 1})
