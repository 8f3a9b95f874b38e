"""train.compute_losses on a hand-built two-episode batch, against a hand calculation (§III-C).

Two episodes of N = 2 CAVs, gamma = 0.5, v2 rules (env.py): the return R_i^t runs to the end of
the episode (an arrived CAV keeps earning 1 per step), and an all-arrived end adds the discounted
value of the skipped steps. The model's own outputs (log-probs, values, f_obs predictions) come from
rolling each episode out on its own; everything else (rewards, returns, masks, targets) is written
out here by hand.

  episode A, 3 steps, ends at the step limit (truncated):
      cav_0 drives (0.5), arrives at t = 1 (1.0), earns 1.0 at t = 2 while inactive
      cav_1 drives all 3 steps (0.5 each)
  episode B, 2 steps, ends because both CAVs arrive at t = 1; 3 steps skipped, each worth 1.0
"""

import numpy as np
import pytest
import torch

import train
from conftest import run_steps

N, O, A = 2, 6, 5
GAMMA = 0.5

# (T, N) per episode; rewards = the PettingZoo rewards dict (acting agents only), cav_rewards = every CAV's
EPISODES = {
    "A": dict(
        active=[[1, 1], [1, 1], [0, 1]],
        next_alive=[[1, 1], [0, 1], [0, 1]],          # cav_0 terminates (arrives) at t = 1; t = 2 is truncated
        cav_rewards=[[0.5, 0.5], [1.0, 0.5], [1.0, 0.5]],
        rewards=[[0.5, 0.5], [1.0, 0.5], [0.0, 0.5]],
        tail_steps=[0, 0, 0], tail_reward=[0.0, 0.0, 0.0],
    ),
    "B": dict(
        active=[[1, 1], [1, 1]],
        next_alive=[[1, 1], [0, 0]],
        cav_rewards=[[0.2, 0.4], [1.0, 1.0]],
        rewards=[[0.2, 0.4], [1.0, 1.0]],
        tail_steps=[0, 3], tail_reward=[0.0, 1.0],
    ),
}
# The tail of B seen from the step after its last: 1 + 0.5 + 0.25 = 1.75, so R_1 = 1.0 + 0.5 * 1.75 = 1.875.
RETURNS = {
    "team": {  # team reward = mean of cav_rewards: A [0.5, 0.75, 0.75], B [0.3, 1.0]
        "A": [[1.0625, 1.0625], [1.125, 1.125], [0.75, 0.75]],
        "B": [[1.2375, 1.2375], [1.875, 1.875]],
    },
    "individual": {  # each CAV's own cav_rewards, arrived ones included
        "A": [[1.25, 0.875], [1.5, 0.75], [1.0, 0.5]],
        "B": [[1.1375, 1.3375], [1.875, 1.875]],
    },
}


def hand_built_episodes(model, seed=0):
    """The two episodes as run_episode records them, with random observations and comm masks; the
    draws (actions, Gumbel noise) come from rolling each one out with `model`."""
    g = torch.Generator().manual_seed(seed)
    episodes = []
    for spec in EPISODES.values():
        T = len(spec["active"])
        active = np.array(spec["active"], bool)
        obs = torch.randn(T + 1, N, O, generator=g)
        obs[1:][~torch.as_tensor(spec["next_alive"], dtype=torch.bool)] = 0.0  # no observation once gone
        comm_mask = np.tile(~np.eye(N, dtype=bool), (T, 1, 1))
        with torch.no_grad():
            outs = run_steps(model, obs[None, :T], torch.as_tensor(comm_mask)[None], torch.as_tensor(active)[None])
        team = np.array(spec["cav_rewards"], np.float32).mean(-1)
        episodes.append(dict(
            obs=obs.numpy(), active=active, next_alive=np.array(spec["next_alive"], bool), comm_mask=comm_mask,
            actions=np.stack([o.action[0].numpy() for o in outs]),
            log_prob=np.stack([o.log_prob[0].numpy() for o in outs]),
            rewards=np.array(spec["rewards"], np.float32), cav_rewards=np.array(spec["cav_rewards"], np.float32),
            team_reward=team, tail_steps=np.array(spec["tail_steps"], np.int64),
            tail_reward=np.array(spec["tail_reward"], np.float32),
            draws={k: np.stack([o.draws[k][0].numpy() for o in outs]) for k in outs[0].draws},
        ))
    return episodes


@pytest.mark.parametrize("method, reward_type", [("intnet", "team"), ("magic", "individual")])
def test_compute_losses_equals_the_hand_calculation(method, reward_type):
    """Eq. (7) with the method's reward (IntNet: team, MAGIC: individual) and v2 returns, summed over
    active agent-steps / 5 env steps; plus, for IntNet, Eq. (6): f_obs(o^t, a^t) against o^{t+1}, averaged
    over the 6 agent-steps that have a real next observation (next_alive: 4 in A, 2 in B); no entropy term by default."""
    torch.manual_seed(0)
    args = train.Args(method=method, gamma=GAMMA)
    cfg = train.model_config(args)
    model = train.build_model(method, O, A, cfg)
    assert model.reward_type == reward_type
    if method == "intnet":  # a random last layer, so f_obs's prediction differs from o^t
        with torch.no_grad():
            model.obs_predictor.net[-1].weight.normal_(0.0, 0.3)
    episodes = hand_built_episodes(model)
    losses = train.compute_losses(model, train.pack_episodes(episodes), args)

    # The hand calculation, episode by episode, on the model's outputs of each episode rolled out alone.
    policy, value_sq, obs_sq, obs_count = 0.0, 0.0, 0.0, 0
    for name, e in zip(EPISODES, episodes):
        T = len(e["actions"])
        outs = run_steps(model, torch.from_numpy(e["obs"])[None, :T], torch.from_numpy(e["comm_mask"])[None],
                         torch.from_numpy(e["active"])[None],
                         draws=[{k: torch.from_numpy(v[t])[None] for k, v in e["draws"].items()} for t in range(T)])
        for t, out in enumerate(outs):
            for i in range(N):
                R = RETURNS[reward_type][name][t][i]
                V, log_pi = out.value[0, i].item(), out.log_prob[0, i].item()
                if e["active"][t, i]:
                    policy += -(R - V) * log_pi
                    value_sq += (R - V) ** 2
                if e["next_alive"][t, i] and method == "intnet":
                    target = torch.from_numpy(e["obs"][t + 1, i])  # Eq. (6): the NEXT observation
                    obs_sq += (out.predicted_next_obs[0, i] - target).pow(2).mean().item()
                    obs_count += 1
    env_steps = 3 + 2
    expected_ac = (policy + cfg.value_coeff * value_sq) / env_steps
    assert losses["ac_loss"].item() == pytest.approx(expected_ac, rel=1e-5, abs=1e-6)
    expected = expected_ac
    if method == "intnet":
        assert obs_count == 6
        assert losses["obs_loss"].item() == pytest.approx(obs_sq / obs_count, rel=1e-5)
        expected += obs_sq / obs_count
    else:
        assert "obs_loss" not in losses
    assert args.entropy_coeff == 0.0 and args.obs_loss_coeff == 1.0
    assert losses["loss"].item() == pytest.approx(expected, rel=1e-5, abs=1e-6)  # L_AC (+ L_obs), nothing else
    assert losses["replay_logprob_err"].item() < 1e-5
