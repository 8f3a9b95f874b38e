"""Update rules beside the paper's A2C (Eq. 7): GAE(lambda), PPO's clipped update, a centralised critic.

None of this is in the paper. The paper trains with Eq. (7), whole-episode Monte-Carlo returns and
one gradient step per batch (train.py's `--algo a2c`, the default, and `--table-v`); this file holds
the stronger learners that train.py can use instead, each one flag away, so the two can be compared
on the same env steps:
  - `gae_advantages`   GAE(lambda) advantages and value targets (Schulman et al. 2016); lambda = 1 is
                       exactly Eq. (7)'s A = R - V with Monte-Carlo R (`--gae-lambda`);
  - `ppo_policy_loss`  PPO's clipped surrogate (Schulman et al. 2017), several epochs over each rollout
                       (`--algo ppo`, CleanRL's ppo.py is the usual reference);
  - `replay_rollout`   re-runs the recurrent model over a recorded rollout with its recorded random draws
                       (actions, Gumbel noise of the schedulers, channel drops), so each PPO epoch sees
                       the log-probabilities of exactly the actions and graphs that were played;
  - `CentralCritic`    MAPPO's centralised value (Yu et al. 2022): at training time only, V_i reads agent
                       i's observation and the other CAVs' (`--critic central`); the policy still acts on
                       its own observation and messages, so execution stays decentralised.

Shapes: B streams, T steps, N agents, O observation size (train.collect_rollout's tensors).
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor, nn

ALGOS = ("a2c", "ppo")
CRITICS = ("shared", "central")


# ----------------------------------------------------------------------------------------------
# GAE(lambda)
# ----------------------------------------------------------------------------------------------
def gae_advantages(rewards: Tensor, values: Tensor, mc_returns: Tensor, active: Tensor, ends: Tensor,
                   gamma: float, lam: float) -> tuple[Tensor, Tensor]:
    """GAE(lambda) advantages and value targets over streams of episodes played back to back.

    rewards (B, T, N): what each agent is credited at each step, the tail of an all-arrived episode
    already folded into its last step (train.credited_returns' rewards); values (B, T, N): V(o_i^t);
    mc_returns (B, T, N): the Monte-Carlo returns of the same rewards (train.credited_returns);
    active (B, T, N): agent acted at t; ends (B, T): step t is the last of an episode.

    An agent that has arrived no longer acts, but the return credited to its earlier actions runs on to
    the episode's end (env.py v2): after its last action the bootstrap is that Monte-Carlo tail, which no
    action of its own can change, in place of V (choice: V_eff = V where the agent acts, R where it
    does not). Then
        delta_t = r_t + gamma * (1 - end_t) * V_eff(t+1) - V_eff(t)
        A_t     = delta_t + gamma * lambda * (1 - end_t) * A_{t+1}
    vanishes on steps where the agent does not act, lambda = 1 gives A_t = R_t - V_t (Eq. 7's
    advantage) and lambda = 0 the one-step TD error. Returns (advantages, targets = A + V), detached.
    """
    values = values.detach()
    v_eff = torch.where(active.bool(), values, mc_returns)
    cont = (1.0 - ends.to(rewards.dtype))[:, :, None]                       # (B, T, 1)
    next_v = torch.cat([v_eff[:, 1:], torch.zeros_like(v_eff[:, :1])], dim=1)
    delta = rewards + gamma * cont * next_v - v_eff
    advantages = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[:, 0])
    for t in range(rewards.shape[1] - 1, -1, -1):                          # backwards in time
        running = delta[:, t] + gamma * lam * cont[:, t] * running
        advantages[:, t] = running
    advantages = advantages * active.to(rewards.dtype)
    return advantages, advantages + v_eff


# ----------------------------------------------------------------------------------------------
# PPO
# ----------------------------------------------------------------------------------------------
def ppo_policy_loss(log_prob: Tensor, old_log_prob: Tensor, advantages: Tensor, mask: Tensor,
                    clip: float) -> tuple[Tensor, Tensor]:
    """PPO's clipped surrogate: -E[min(rho A, clip(rho, 1 - eps, 1 + eps) A)], rho = pi / pi_old.

    All (B, T, N); the mean runs over the masked (acting) agent-steps. Returns (loss, fraction of
    agent-steps whose ratio was clipped), the second a diagnostic of how far the policy moved.
    """
    mask = mask.to(log_prob.dtype)
    ratio = (log_prob - old_log_prob.detach()).exp()
    surrogate = torch.min(ratio * advantages, ratio.clamp(1.0 - clip, 1.0 + clip) * advantages)
    count = mask.sum().clamp(min=1)
    clipped = (((ratio - 1.0).abs() > clip).to(mask.dtype) * mask).sum() / count
    return -(surrogate * mask).sum() / count, clipped.detach()


def restart_rows(state: dict, initial: dict, rows: Tensor) -> dict:
    """The recurrent state with the rows where a new episode starts set back to initial_state (the one restart
    rule of train.collect_rollout and of replay_rollout)."""
    return {k: torch.where(rows.view(-1, *[1] * (v.dim() - 1)), initial[k], v) for k, v in state.items()}


class StepOutputs:
    """What a rollout keeps of each step's StepOutput, with gradients: log_prob, entropy, value, the f_obs
    prediction (IntNet) and the learned graphs' link counts (masked to the streams still running), stacked
    on a time axis at the end. One gatherer for train.collect_rollout and replay_rollout."""

    def __init__(self):
        self.steps = {"log_prob": [], "entropy": [], "value": [], "predicted": [], "link_usage": []}

    def add(self, out, running: Tensor) -> None:
        """One step's outputs; running (B,) bool: the streams that played the step (a tensor of its own)."""
        for key in ("log_prob", "entropy", "value"):
            self.steps[key].append(getattr(out, key))
        if out.predicted_next_obs is not None:
            self.steps["predicted"].append(out.predicted_next_obs)
        if out.link_usage is not None:  # links of the learned graphs, with their straight-through gradient
            self.steps["link_usage"].append(out.link_usage * running[:, None])

    def stacked(self) -> dict:
        """{key: (B, T, ...)}; predicted and link_usage are None for a model without them."""
        return {k: torch.stack(v, dim=1) if v else None for k, v in self.steps.items()}


def replay_rollout(model, rollout: dict, rows: Tensor) -> dict:
    """Re-run `model` over the recorded steps of streams `rows` with the recorded draws.

    The same inputs (observations, comm masks, active masks) and the same random draws give the same
    actions and graphs as the collection (up to float rounding when the batch is a subset of streams),
    with the current weights: so log_prob is log pi_theta of the action that was played. The
    recurrent state restarts where an episode ended, as in train.collect_rollout.
    -> {"log_prob", "entropy", "value": (b, T, N), "predicted": (b, T, N, O) or None, "link_usage": (b, T, 2) or None}
    """
    obs, comm, active, ends = (rollout[k][rows] for k in ("obs", "comm_mask", "active", "ends"))
    draws = {k: v[rows] for k, v in rollout["draws"].items()}
    b, T, N = active.shape
    initial = model.initial_state(b, N)
    state = initial
    running = rollout["running"][rows]
    outputs = StepOutputs()
    for t in range(T):
        out, state = model(obs[:, t], state, comm[:, t], active[:, t], draws={k: v[:, t] for k, v in draws.items()})
        outputs.add(out, running[:, t])
        if ends[:, t].any():
            state = restart_rows(state, initial, ends[:, t])
    return outputs.stacked()


# ----------------------------------------------------------------------------------------------
# Centralised critic (training time only)
# ----------------------------------------------------------------------------------------------
def episode_step(ends: Tensor) -> Tensor:
    """(B, T) bool ends -> (B, T) float: the step index of each step within its episode."""
    step = torch.zeros(ends.shape, dtype=torch.float32)
    count = torch.zeros(ends.shape[0])
    for t in range(ends.shape[1]):
        step[:, t] = count
        count = torch.where(ends[:, t], torch.zeros_like(count), count + 1)
    return step


class CentralCritic(nn.Module):
    """MAPPO's centralised value V_i(s): agent i's observation, the mean of the other acting CAVs'
    observations, the fraction of CAVs still acting and the time left, through an MLP of its own.

        obs (..., N, O), active (..., N) bool, time_left (...) in [0, 1] -> value (..., N)

    Choices: the others enter as a mean (permutation-invariant, any CAV count, so a curriculum over N
    keeps the weights); the acting fraction tells the team return's arrived share, and the time left
    the horizon (the actor's LSTM can count steps, this MLP cannot); a separate trunk, so the value loss
    never pulls on the policy's features (the shared head's value_coeff trade-off does not arise).
    """

    def __init__(self, obs_dim: int, hid_size: int = 128):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(2 * obs_dim + 2, hid_size), nn.Tanh(),
                                 nn.Linear(hid_size, hid_size), nn.Tanh(), nn.Linear(hid_size, 1))

    def forward(self, obs: Tensor, active: Tensor, time_left: Tensor) -> Tensor:
        a = active.to(obs.dtype)[..., None]                                 # (..., N, 1)
        n = a.sum(-2, keepdim=True)                                         # acting CAVs
        others = ((obs * a).sum(-2, keepdim=True) - obs * a) / (n - a).clamp(min=1)
        extra = torch.stack([(n / a.shape[-2]).expand_as(a)[..., 0],
                             time_left[..., None].expand(a.shape[:-1])], dim=-1)
        return self.net(torch.cat([obs, others, extra], dim=-1)).squeeze(-1)


def critic_values(critic: Optional[CentralCritic], rollout: dict, max_steps: int) -> Optional[Tensor]:
    """The centralised critic's V on a rollout's (B, T, N) agent-steps (None without one)."""
    if critic is None:
        return None
    time_left = 1.0 - episode_step(rollout["ends"]) / max_steps
    return critic(rollout["obs"], rollout["active"], time_left)
