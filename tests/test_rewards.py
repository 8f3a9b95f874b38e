"""The v2 scenario rules (env.py): highway-env's reward on hand-made states, arrival that pays in the
env and in the trainer's returns (learner.credited_returns), and v1 kept one flag away."""

import numpy as np
import pytest
import torch

import learner
from env import SCENARIOS, make_env


def lmap(x, lo, hi):
    return (x - lo) / (hi - lo)


def set_state(vehicle, speed, crashed=False, heading=None):
    vehicle.speed, vehicle.crashed = speed, crashed
    if heading is not None:
        vehicle.heading = heading


def rewards_now(env):
    """The per-CAV rewards the env computes for the current (hand-made) state."""
    env.core._reward(None)
    return env.core.agent_rewards.copy()


def test_highway_reward_is_highway_envs_normalised_sum():
    w_speed, w_col, _, _ = SCENARIOS["highway"]["reward_weights"]
    env = make_env("highway", n_cavs=3, n_hdvs=0)
    env.reset(seed=0)
    a, b, c = env.core.controlled_vehicles
    set_state(a, 25.0, heading=0.0)                   # half way through [20, 30]
    set_state(b, 30.0, crashed=True, heading=0.0)     # a crash at full speed
    set_state(c, 30.0, heading=np.pi / 3)             # forward speed 15 m/s: below the range, clipped to 0
    r = rewards_now(env)
    assert r[0] == pytest.approx(lmap(w_speed * 0.5, w_col, w_speed))
    assert r[1] == pytest.approx(lmap(w_speed + w_col, w_col, w_speed))
    assert r[2] == pytest.approx(lmap(0.0, w_col, w_speed))
    assert 0 <= r.min() and r.max() <= 1  # highway-env's normalize_reward: [0, 1]
    env.core.arrived[:] = [True, False, False]        # an arrived CAV earns the top reward, 1
    assert rewards_now(env)[0] == pytest.approx(1.0)


def test_intersection_reward_pays_speed_only_from_7_ms_and_arrival_every_step():
    w_speed, w_col, w_arr, _ = SCENARIOS["intersection"]["reward_weights"]
    env = make_env("intersection", n_cavs=4, n_hdvs=0)
    env.reset(seed=0)
    vs = env.core.controlled_vehicles
    for v, speed in zip(vs, (4.5, 7.0, 8.0, 9.0)):
        set_state(v, speed)
    r = rewards_now(env)
    np.testing.assert_allclose(r, w_speed * np.array([0.0, 0.0, 0.5, 1.0]))
    set_state(vs[3], 9.0, crashed=True)
    assert rewards_now(env)[3] == pytest.approx(w_col + w_speed)
    env.core.arrived[:] = [True, False, False, False]
    assert rewards_now(env)[0] == pytest.approx(w_arr)


def test_merge_reward_includes_the_merging_cost_and_is_normalised():
    w_speed, w_col, w_arr, w_merge = SCENARIOS["merge"]["reward_weights"]
    env = make_env("merge", n_cavs=2, n_hdvs=0)
    env.reset(seed=0)
    ramp, main = env.core.controlled_vehicles
    ramp.lane_index, ramp.target_speed = ("b", "c", 2), 25.0  # on the merge lane, 5 m/s too slow
    set_state(ramp, 20.0)
    main.lane_index = ("b", "c", 1)
    set_state(main, 30.0)
    cost = (25.0 - 20.0) / 25.0
    r = rewards_now(env)
    lo, hi = w_col + w_merge, max(w_speed, w_arr)
    assert r[0] == pytest.approx(lmap(w_speed * 0.0 + w_merge * cost, lo, hi))
    assert r[1] == pytest.approx(lmap(w_speed * 1.0 + w_merge * cost, lo, hi))  # altruistic: everyone pays
    set_state(main, 30.0, crashed=True)
    assert rewards_now(env)[1] == pytest.approx(lmap(w_speed + w_col + w_merge * cost, lo, hi))
    env.core.arrived[:] = [False, True]
    assert rewards_now(env)[1] == pytest.approx(1.0)


def test_v1_keeps_the_raw_weighted_sum():
    w_speed, w_col, _, _ = SCENARIOS["highway"]["reward_weights"]
    env = make_env("highway", n_cavs=2, n_hdvs=0, version="v1")
    env.reset(seed=0)
    a, b = env.core.controlled_vehicles
    set_state(a, 25.0)
    set_state(b, 30.0, crashed=True)
    env.core.crashed_now[:] = [False, True]
    np.testing.assert_allclose(rewards_now(env), [w_speed * 0.5, w_speed + w_col])


def test_arrived_cav_keeps_earning_and_skipped_steps_count():
    """Real episodes: after its arrival a CAV earns r_arrived = 1 on every step; an all-arrived
    episode's team_return counts the skipped steps."""
    env = make_env("intersection", n_cavs=2, n_hdvs=0)
    found = False
    for seed in range(20):
        env.reset(seed=seed)
        team, arrived_before = [], np.zeros(2, bool)
        while env.agents:
            _, _, _, _, infos = env.step({a: 3 for a in env.agents})
            info = next(iter(infos.values()))
            team.append(info["team_reward"])
            assert np.all(info["cav_rewards"][arrived_before] == 1.0)
            assert info["team_reward"] == pytest.approx(info["cav_rewards"].mean())
            arrived_before |= env.core.arrived
        m = env.episode_metrics
        if m["arrived_all"] and m["steps"] < SCENARIOS["intersection"]["max_steps"]:
            found = True
            assert m["tail_steps"] == SCENARIOS["intersection"]["max_steps"] - m["steps"]
            assert m["team_return"] == pytest.approx(sum(team) + m["tail_steps"] * 1.0)
        else:
            assert m["tail_steps"] == 0 and m["team_return"] == pytest.approx(sum(team))
    assert found


# ---- the trainer's returns ------------------------------------------------------------------
T_MAX, GAMMA = 15, 0.9


def two_cav_episode(arrival_step, driving_reward, crash=False, arrived_reward=1.0, crash_reward=-5.0):
    """Hand-made v2 episode of 2 CAVs: cav_0 drives (earning driving_reward) and arrives at
    `arrival_step` (or crashes there, which ends the episode); cav_1 drives on to the step limit.
    Returns the per-agent rewards as env.py pays them and the episode's active/tail arrays."""
    end = arrival_step + 1 if crash else T_MAX
    rewards = np.zeros((end, 2), np.float32)
    active = np.zeros((end, 2), bool)
    for t in range(end):
        active[t, 1] = True
        rewards[t, 1] = driving_reward
        if t < arrival_step:
            active[t, 0], rewards[t, 0] = True, driving_reward
        elif t == arrival_step:
            active[t, 0] = True
            rewards[t, 0] = crash_reward if crash else arrived_reward
        else:
            rewards[t, 0] = arrived_reward  # arrived: keeps earning
    return rewards, active, np.zeros(end, np.int64), np.zeros(end, np.float32)


def return_at_start(rewards, active, tail_steps, tail_reward, credit, team):
    r = torch.as_tensor(rewards)
    if team:
        r = r.mean(-1, keepdim=True).expand_as(r)
    running = torch.ones(r.shape[0], dtype=torch.bool)
    R = learner.credited_returns(r[None], torch.as_tensor(active)[None], running[None],
                               torch.as_tensor(tail_steps)[None], torch.as_tensor(tail_reward)[None], GAMMA, credit)
    return float(R[0, 0, 0])


@pytest.mark.parametrize("team", [True, False])
@pytest.mark.parametrize("driving_reward", [0.0, 0.5, 0.99, 1.0])
def test_arriving_sooner_never_lowers_the_return(team, driving_reward):
    returns = [return_at_start(*two_cav_episode(k, driving_reward), "episode", team) for k in range(1, T_MAX)]
    assert all(earlier >= later - 1e-6 for earlier, later in zip(returns, returns[1:]))
    crashes = [return_at_start(*two_cav_episode(k, driving_reward, crash=True), "episode", team) for k in range(1, T_MAX)]
    assert max(crashes) < min(returns)


def test_own_credit_made_arriving_late_pay():
    """The bug this fixes: with returns stopping at the agent's own arrival (v1's trainer), an
    agent that arrives later collects more."""
    returns = [return_at_start(*two_cav_episode(k, 0.9), "own", False) for k in range(1, T_MAX)]
    assert returns[0] < returns[-1]


def test_all_arrived_tail_equals_running_on_to_the_limit():
    """An all-arrived episode that ends at step k with L skipped steps has the same return as the
    same episode played on to the limit with every CAV earning the arrival reward."""
    k, L = 6, T_MAX - 7
    short = np.full((k + 1, 2), 0.7, np.float32)
    short[k] = 1.0
    tail_steps, tail_reward = np.zeros(k + 1, np.int64), np.zeros(k + 1, np.float32)
    tail_steps[-1], tail_reward[-1] = L, 1.0
    long = np.concatenate([short, np.ones((L, 2), np.float32)])
    active_short, active_long = np.ones_like(short, bool), np.ones_like(long, bool)
    a = return_at_start(short, active_short, tail_steps, tail_reward, "episode", True)
    b = return_at_start(long, active_long, np.zeros(len(long), np.int64), np.zeros(len(long), np.float32), "episode", True)
    assert a == pytest.approx(b, rel=1e-6)
