"""learner.compute_losses on a hand-built two-episode rollout, against a hand calculation (§III-C).

Two episodes of N = 2 CAVs, gamma = 0.5, v2 rules (env.py): the return R_i^t runs to the end of
the episode (an arrived CAV keeps earning 1 per step), and an all-arrived end adds the discounted
value of the skipped steps. The two episodes follow each other in one stream, as the trainer's
lockstep rollout records them. The model's own outputs (log-probs, values, f_obs predictions) come
from rolling each episode out on its own; everything else (rewards, returns, masks, targets) is
written out here by hand.

  episode A, 3 steps, ends at the step limit (truncated):
      cav_0 drives (0.5), arrives at t = 1 (1.0), earns 1.0 at t = 2 while inactive
      cav_1 drives all 3 steps (0.5 each)
  episode B, 2 steps, ends because both CAVs arrive at t = 1; 3 steps skipped, each worth 1.0
"""

import pytest
import torch

import learner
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


def hand_built_rollout(model, seed=0):
    """The two episodes back to back in one stream (B = 1), as collect_rollout records them, with
    random observations and comm masks; the model's outputs come from rolling each episode out with
    `model` from a fresh state. Returns (rollout, per-episode list of (obs, active, next_alive, outs))."""
    g = torch.Generator().manual_seed(seed)
    parts, pieces = [], []
    for spec in EPISODES.values():
        T = len(spec["active"])
        active = torch.tensor(spec["active"], dtype=torch.bool)
        next_alive = torch.tensor(spec["next_alive"], dtype=torch.bool)
        obs = torch.randn(T + 1, N, O, generator=g)
        obs[1:][~next_alive] = 0.0  # no observation once gone
        comm_mask = ~torch.eye(N, dtype=torch.bool).expand(T, N, N)
        outs = run_steps(model, obs[None, :T], comm_mask[None], active[None])
        cav = torch.tensor(spec["cav_rewards"], dtype=torch.float32)
        parts.append(dict(
            active=active, next_alive=next_alive, obs_next=obs[1:], comm_mask=comm_mask,
            actions=torch.stack([o.action[0] for o in outs]),
            rewards=torch.tensor(spec["rewards"], dtype=torch.float32), cav_rewards=cav, team_reward=cav.mean(-1),
            tail_steps=torch.tensor(spec["tail_steps"]), tail_reward=torch.tensor(spec["tail_reward"], dtype=torch.float32),
            running=torch.ones(T, dtype=torch.bool), ends=torch.arange(T) == T - 1,
            log_prob=torch.stack([o.log_prob[0] for o in outs]), entropy=torch.stack([o.entropy[0] for o in outs]),
            value=torch.stack([o.value[0] for o in outs]),
            predicted=(torch.stack([o.predicted_next_obs[0] for o in outs]) if outs[0].predicted_next_obs is not None else None),
        ))
        pieces.append((obs, active, next_alive, outs))
    rollout = {k: (None if parts[0][k] is None else torch.cat([p[k] for p in parts])[None]) for k in parts[0]}
    return rollout, pieces


@pytest.mark.parametrize("method, reward_type", [("intnet", "team"), ("magic", "individual")])
def test_compute_losses_equals_the_hand_calculation(method, reward_type):
    """Eq. (7) with the method's reward (IntNet: team, MAGIC: individual) and v2 returns, summed over
    active agent-steps / 5 env steps; plus, for IntNet, Eq. (6): f_obs(o^t, a^t) against o^{t+1}, averaged
    over the 6 agent-steps that have a real next observation (next_alive: 4 in A, 2 in B); no entropy term
    by default. The two episodes share one stream: a return that ran on from A into B would be wrong."""
    torch.manual_seed(0)
    args = train.Args(method=method, gamma=GAMMA, **train.TABLE_V_SETTINGS)  # Eq. (7) as written
    cfg = train.model_config(args)
    model = train.build_model(method, O, A, cfg)
    assert model.reward_type == reward_type
    if method == "intnet":  # a random last layer, so f_obs's prediction differs from o^t
        with torch.no_grad():
            model.obs_predictor.net[-1].weight.normal_(0.0, 0.3)
    rollout, pieces = hand_built_rollout(model)
    losses = learner.compute_losses(rollout, model.reward_type, args)

    # The hand calculation, episode by episode, on the model's outputs of each episode.
    policy, value_sq, obs_sq, obs_count = 0.0, 0.0, 0.0, 0
    for name, (obs, active, next_alive, outs) in zip(EPISODES, pieces):
        for t, out in enumerate(outs):
            for i in range(N):
                R = RETURNS[reward_type][name][t][i]
                V, log_pi = out.value[0, i].item(), out.log_prob[0, i].item()
                if active[t, i]:
                    policy += -(R - V) * log_pi
                    value_sq += (R - V) ** 2
                if next_alive[t, i] and method == "intnet":
                    target = obs[t + 1, i]  # Eq. (6): the NEXT observation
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
