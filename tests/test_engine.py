"""engine.py against env.py (the reference): same reset, same steps, same everything.

The full check (200+ episodes per scenario and policy) is `python -m tools.bench parity`; these tests are
its fast subset. Each one plays env.py and the engine side by side with the same actions
(engine.compare_episode) and asserts that not a single step differs: observations within 1e-5,
rewards within 1e-9, the same acting agents, terminations, truncations, crashes, comm masks and
episode metrics. Coverage checks make sure the compared episodes do contain what is hard to get
right (collisions, MOBIL lane changes, intersection yields, arrivals), so a test cannot pass by
never reaching the code it is meant to check.
"""

import numpy as np
import pytest

import engine as E
import env as reference
import rules

SCENARIOS = ["highway", "intersection", "merge"]


def play(scenario, seeds, policy_name, **overrides):
    """compare_episode over seeds; returns (steps, divergences, what the engine went through)."""
    engine = E.BatchedScenario(scenario, 1, **overrides)
    policy = rules.make_policy(policy_name, scenario)
    seen = dict(lane_change=False, yielding=False, collided=False, arrived=False)

    def on_step(eng):
        present = eng.I[0, :, E.PRESENT] == 1
        hdv = present & (eng.I[0, :, E.KIND] == E.HDV)
        seen["lane_change"] |= bool((eng.I[0, hdv, E.LANE] != eng.I[0, hdv, E.TARGET_LANE]).any())
        seen["yielding"] |= bool(eng.I[0, hdv, E.YIELDING].any())

    steps, divergences = 0, []
    for seed in seeds:
        n, divergence, metrics = E.compare_episode(scenario, seed, policy, engine=engine, on_step=on_step, **overrides)
        steps += n
        if divergence is not None:
            divergences.append(divergence)
        else:
            seen["collided"] |= metrics["collided"]
            seen["arrived"] |= metrics["arrived_all"]
    return steps, divergences, seen


@pytest.mark.parametrize("scenario", SCENARIOS + ["highway-far"])
def test_reset_is_env_reset(scenario):
    """For a seed, the engine's own reset (env.py's _place_vehicles re-done draw by draw) gives
    exactly the state env.py's reset gives: every vehicle, lane, target, DELTA and timer."""
    engine = E.BatchedScenario(scenario, 1)
    copy = E.BatchedScenario(scenario, 1)
    for seed in range(10):
        env = reference.make_env(scenario)
        obs, _ = env.reset(seed=seed)
        engine._start_episode(0, seed)
        copy.load_state(0, env)
        np.testing.assert_array_equal(engine.S[0], copy.S[0])
        np.testing.assert_array_equal(engine.I[0], copy.I[0])
        np.testing.assert_allclose(engine.obs[0], np.stack([obs[a] for a in env.possible_agents]), atol=1e-6)
        np.testing.assert_array_equal(engine.comm[0], env.comm_mask)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_random_actions_match_env(scenario):
    """Uniform random actions (short episodes, many crashes): every step identical."""
    steps, divergences, seen = play(scenario, range(100, 108), "random")
    assert divergences == [], divergences
    assert steps >= 30 and seen["collided"], "the episodes must contain collisions"


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_long_episodes_match_env(scenario):
    """The privileged rule (episodes run to arrival) and always-SLOWER (to the step limit): the
    long episodes where HDVs change lane (MOBIL) and yield at the intersection."""
    steps, divergences, seen = play(scenario, range(200, 202), "rule")
    more, divergences_slow, seen_slow = play(scenario, [300], "constant:SLOWER")
    assert divergences + divergences_slow == [], divergences + divergences_slow
    if scenario == "highway":
        assert seen["lane_change"] or seen_slow["lane_change"], "no HDV lane change was compared"
    if scenario == "intersection":  # seeds where an HDV yields to a CAV (found by searching 400..600)
        _, divergences_idle, seen_idle = play(scenario, [431, 441], "constant:IDLE")
        assert divergences_idle == [] and seen_idle["yielding"], divergences_idle or "no HDV yield was compared"
    assert steps + more >= 20 and seen["arrived"], "the rule's episodes must reach arrival"


@pytest.mark.parametrize("scenario, overrides", [
    ("intersection", dict(version="v1")), ("merge", dict(version="v1")),
    ("highway", dict(lidar_frame="world")), ("intersection", dict(n_cavs=8)), ("intersection", dict(n_hdvs=0)),
])
def test_variants_match_env(scenario, overrides):
    """make_env's overrides mean the same in the engine: v1 rewards and geometry, the world-frame
    LiDAR, more CAVs, no human drivers (train.py --n-hdvs 0)."""
    _, divergences, _ = play(scenario, range(3), "random", **overrides)
    assert divergences == [], divergences


def test_a_broken_engine_is_caught():
    """The comparison can fail: an engine whose HDVs keep a different time headway diverges."""
    engine = E.BatchedScenario("highway", 1)
    engine.P[E.P_TIME_WANTED] += 0.5
    policy = rules.make_policy("constant:SLOWER", "highway")
    found = [E.compare_episode("highway", seed, policy, engine=engine)[1] for seed in range(3)]
    assert any(d is not None and d.what in ("obs", "reward") for d in found)


def test_finished_envs_reset_automatically():
    """An env whose episode ends reports env.py's metrics and starts the next seed's episode at
    once; the others go on untouched."""
    engine = E.BatchedScenario("intersection", 3, seed=5)
    engine.reset()
    fresh = E.BatchedScenario("intersection", 1, seed=5)
    ended = []
    for _ in range(20):
        res = engine.step(np.full((3, engine.n_agents), E.FASTER))
        ended += res.episodes
        if res.episodes:
            b, metrics = res.episodes[0]
            assert set(metrics) == {"arrived_all", "collided", "team_return", "agent_returns", "steps", "tail_steps"}
            assert res.done[b] and res.active[b].all() and engine.step_count[b] == 0
            k = engine._episodes_started - len(res.episodes)  # the seed index of the first new episode
            fresh._start_episode(0, engine.episode_seed(k))
            np.testing.assert_array_equal(res.obs[b], fresh.obs[0])
            break
    assert ended, "no episode ended in 20 steps of always-FASTER"


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown scenario"):
        E.BatchedScenario("roundabout", 2)
    with pytest.raises(ValueError, match="unknown override"):
        E.BatchedScenario("highway", 2, lanes=3)
    with pytest.raises(ValueError, match="n_envs"):
        E.BatchedScenario("highway", 0)
    with pytest.raises(ValueError, match="n_cavs"):
        E.BatchedScenario("merge", 2, n_cavs=9)
    engine = E.BatchedScenario("merge", 2)
    engine.reset()
    with pytest.raises(ValueError, match="shape"):
        engine.step(np.ones((2, 5), dtype=int))
    with pytest.raises(ValueError, match="integers"):
        engine.step(np.ones((2, 3)))
    with pytest.raises(ValueError, match="0..4"):
        engine.step(np.full((2, 3), 7))


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_rule_policies_run_on_the_engine(scenario):
    """EngineParallelEnv (env.py's interface over the engine) with the privileged rule, which reads
    highway-env objects through mirror(): the same actions and episode metrics as on env.py."""
    on_env, on_engine = reference.make_env(scenario), E.EngineParallelEnv(scenario)
    for seed in (7, 8):
        played = []
        for env in (on_env, on_engine):
            policy = rules.make_policy("rule", scenario)
            env.reset(seed=seed)
            policy.reset(env, seed)
            actions = []
            while env.agents:
                chosen = policy.act(env)
                actions.append(chosen)
                env.step(chosen)
            played.append((actions, env.episode_metrics))
        assert played[0] == played[1]


@pytest.mark.parametrize("scenario", ["intersection", "highway"])
def test_observation_deviations_are_the_paper_observation_rescaled_plus_the_target_speed(scenario):
    """OBSERVATIONS (engine only): with the same seeds and actions, "target-speed+speed-scaled" is the paper's
    vector with the relative-speed channel x 80 / max speed where a ray hits (0 where none does) and one more
    entry, the CAV's target speed / max speed, which SLOWER lowers before the speed follows."""
    hi = reference.SCENARIOS[scenario]["speed_range"][1]
    paper, variant = E.BatchedScenario(scenario, 4), E.BatchedScenario(scenario, 4, observation_variant="target-speed+speed-scaled")
    assert variant.obs_dim == paper.obs_dim + 1 and E.observation_layout(scenario, "target-speed")[-1] == "target_speed"
    a, b = paper.reset(seeds=range(4)), variant.reset(seeds=range(4))
    rng, rays, braking = np.random.default_rng(0), reference.LIDAR_RAYS, False
    for _ in range(6):
        active = paper.active
        distance, speed = a[..., :rays], a[..., rays:2 * rays]
        np.testing.assert_array_equal(b[..., :rays], distance)
        np.testing.assert_array_equal(b[..., 2 * rays:-1], a[..., 2 * rays:])
        hit = (distance < 1.0) & active[..., None]
        assert hit.any() and (~hit & active[..., None]).any()
        np.testing.assert_allclose(b[..., rays:2 * rays][hit], np.clip(speed[hit] * reference.LIDAR_RANGE / hi, -2, 2), atol=1e-5)
        assert (b[..., rays:2 * rays][~hit & active[..., None]] == 0).all()
        slots = np.take_along_axis(variant.S[:, :, E.TARGET_SPEED], variant.cav_slot, axis=1)
        np.testing.assert_allclose(b[..., -1][active], slots[active] / hi, atol=1e-6)
        braking |= bool((b[..., -1][active] < a[..., 2 * rays][active] - 0.05).any())
        actions = np.where(rng.random((4, paper.n_agents)) < 0.5, E.SLOWER, E.IDLE)
        a, b = paper.step(actions).obs, variant.step(actions).obs
    assert braking, "no CAV's target speed fell below its speed: the new entry was never tested where it matters"
    with pytest.raises(ValueError, match="engine only"):
        E.make_batch("highway-env", scenario, 1, observation_variant="speed-scaled")
