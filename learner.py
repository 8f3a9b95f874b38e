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
  - `Draws`            where a model's random draws come from, fresh or replayed (the models' one hook for
                       them, intnet.py choice 17), and `row_generators`, one generator per batch row for
                       evaluate.py's batched episodes;
  - `CentralCritic`    MAPPO's centralised value (Yu et al. 2022): at training time only, V_i reads agent
                       i's observation and the other CAVs' (`--critic central`); the policy still acts on
                       its own observation and messages, so execution stays decentralised.

Shapes: B streams, T steps, N agents, O observation size (train.collect_rollout's tensors).
"""

from __future__ import annotations

import contextlib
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
    already folded into its last step (learner.credited_returns' rewards); values (B, T, N): V(o_i^t);
    mc_returns (B, T, N): the Monte-Carlo returns of the same rewards (learner.credited_returns);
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
# Random draws: fresh, one generator per batch row, or replayed (intnet.py choice 17)
# ----------------------------------------------------------------------------------------------
# A model's forward call takes every random number it needs (IntNet's and MAGIC's Gumbel noise, the
# actions, IC3Net's gate) from one Draws, and returns what it took as out.draws. Passing those back as
# `draws=` replays the step: replay_rollout above recomputes, with gradients, the log-probabilities of
# exactly the actions and graphs that were played. (A V2V channel's drops come from the channel's own
# generator and are replayed the same way, channel.py choice 6.)
_ROW_GENERATORS: Optional[list] = None  # set by row_generators(): one torch.Generator per batch row


@contextlib.contextmanager
def row_generators(generators: list):
    """Inside this block every random draw of the models (actions, IC3Net's gate, the schedulers'
    Gumbel noise) takes batch row b's numbers from generators[b] instead of torch's global RNG.

    Row b then draws exactly what a B = 1 rollout seeded like generators[b] draws (the same calls
    on the same shapes, in the same order), so B episodes played as one batch are the B episodes
    played one by one (evaluate.py's batched evaluation). Not for training: the trainer's
    streams share the global RNG."""
    global _ROW_GENERATORS
    previous, _ROW_GENERATORS = _ROW_GENERATORS, list(generators)
    try:
        yield
    finally:
        _ROW_GENERATORS = previous


def _per_row(shape_rows: int) -> Optional[list]:
    """The active row generators (checked against the batch size), or None for the global RNG."""
    if _ROW_GENERATORS is None:
        return None
    if len(_ROW_GENERATORS) != shape_rows:
        raise ValueError(f"row_generators holds {len(_ROW_GENERATORS)} generators for a batch of {shape_rows} rows")
    return _ROW_GENERATORS


def exponential_noise(like: Tensor) -> Tensor:
    """Exp(1) noise shaped like `like` (B, ...), from torch's global RNG or row_generators()."""
    rows = _per_row(like.shape[0])
    if rows is None:
        return torch.empty_like(like).exponential_()
    return torch.stack([torch.empty_like(like[b]).exponential_(generator=g) for b, g in enumerate(rows)])


def multinomial_choice(probs: Tensor) -> Tensor:
    """One option sampled per row of probs (B, ..., K) -> (B, ...) long (torch.multinomial), from torch's
    global RNG or row_generators() (row b's draws on the shape a B = 1 call would have)."""
    rows = _per_row(probs.shape[0])
    if rows is None:
        flat = probs.detach().reshape(-1, probs.shape[-1])
        return torch.multinomial(flat, 1).view(probs.shape[:-1])
    return torch.stack([torch.multinomial(probs[b].detach().reshape(-1, probs.shape[-1]), 1, generator=g)
                        .view(probs.shape[1:-1]) for b, g in enumerate(rows)])


def replayed(draws: Optional[dict], key: str):
    """The recorded draw `key` when replaying a step (draws given), else None (draw afresh)."""
    return None if draws is None else draws[key]


class Draws:
    """Every random number of one forward call (one env step), by key, and where it comes from.

    recorded: None draws afresh (torch's global RNG, or row_generators()); an earlier step's out.draws
    replays it, each draw returning its recorded value. greedy: no randomness, argmax choices and zero
    Gumbel noise (a recorded draw still wins). `taken` holds this step's draws in the order they were
    taken: the model returns it as out.draws.
    """

    def __init__(self, recorded: Optional[dict] = None, greedy: bool = False):
        self.recorded, self.greedy, self.taken = recorded, greedy, {}

    @classmethod
    def of(cls, draws, greedy: bool = False, key: Optional[str] = None) -> "Draws":
        """`draws` itself if it is a Draws (one per step, shared by the model's parts), else a Draws that replays
        `draws`: a recorded out.draws, or (with `key`) one recorded draw; None draws afresh."""
        if isinstance(draws, Draws):
            return draws
        return cls(draws if draws is None or key is None else {key: draws}, greedy)

    def gumbel(self, key: str, like: Tensor) -> Tensor:
        """Gumbel(0, 1) noise shaped like `like` (B, ...): recorded, zero (greedy) or fresh."""
        recorded = replayed(self.recorded, key)
        if recorded is not None:
            noise = torch.as_tensor(recorded, dtype=like.dtype, device=like.device)
        elif self.greedy:
            noise = torch.zeros_like(like)
        else:  # Gumbel(0, 1) = -log(Exp(1)), from torch's global RNG like F.gumbel_softmax;
            # the clamp turns a (rare) exact 0 of the exponential into a finite, huge noise instead of inf
            noise = -exponential_noise(like).clamp_(min=torch.finfo(like.dtype).tiny).log()
        self.taken[key] = noise
        return noise

    def choice(self, key: str, probs: Tensor) -> Tensor:
        """One of K options per row of probs (B, ..., K) -> (B, ...) long: recorded, argmax (greedy) or sampled."""
        recorded = replayed(self.recorded, key)
        if recorded is not None:
            choice = torch.as_tensor(recorded, dtype=torch.long, device=probs.device)
        elif self.greedy:
            choice = probs.argmax(dim=-1)
        else:
            choice = multinomial_choice(probs)
        self.taken[key] = choice
        return choice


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


# ==============================================================================================
# The learner: train.py's update rules (Eq. 7 + Eq. 6, A2C's step and PPO's epochs)
# ==============================================================================================
# train.py collects a rollout (collect_rollout: B streams in lockstep, whole episodes) and hands it
# here; this section turns it into returns, losses and one optimiser step (or PPO's several), and
# says which learning rate and entropy weight each update uses. train.py re-exports these names
# (learner.compute_losses, learner.credited_returns, ...), which evaluate.py, tools/ and exercises/ call.
# `args` is train.Args, read by field name: learner.py never imports train.py (no arrow runs back up).
class NonFiniteLoss(RuntimeError):
    """A loss or a gradient norm that is NaN or infinite: the update stops before the weights change."""


# ----------------------------------------------------------------------------------------------
# Returns: what each action is credited (Eq. 7's R_i^t)
# ----------------------------------------------------------------------------------------------
def tail_value(tail_steps, tail_reward, gamma: float):
    """Discounted value, seen from the step after an episode's last one, of the `tail_steps` steps
    that an all-arrived episode skips (env.py v2): each would pay `tail_reward` to every CAV.
    sum_{j=0}^{L-1} gamma^j * r = r * (1 - gamma^L) / (1 - gamma) (r * L when gamma = 1)."""
    tail_steps = torch.as_tensor(tail_steps, dtype=torch.float32)
    tail_reward = torch.as_tensor(tail_reward, dtype=torch.float32)
    if gamma == 1.0:
        return tail_reward * tail_steps
    return tail_reward * (1 - gamma**tail_steps) / (1 - gamma)


def credited_returns(rewards, active, running, tail_steps, tail_reward, gamma: float, credit: str = "episode",
                     ends=None):
    """R_i^t of Eq. (7): the discounted return credited to agent i's action at step t.

    rewards (B, T, N): what agent i is paid at each step (the team reward broadcast, or its own);
    active (B, T, N): agent acted; running (B, T): a step of an episode (False in gaps);
    tail_steps, tail_reward (B, T): nonzero at an episode's last step when it ended early because
    every CAV arrived; ends (B, T), optional: the last step of each episode, where a row holds
    episodes back to back (a stream of train.collect_rollout). -> (B, T, N)

    credit="episode" (v2): the return runs to the end of the *episode*, not to the agent's own
    arrival, so it includes what the agent (or the team) earns after the agent has arrived, plus
    the discounted value of the skipped steps; arriving sooner is then never worse than later.
    credit="own" (v1's trainer): the return stops at the agent's own last step.
    """
    import intnet

    rewards, mask = credited_rewards(rewards, active, running, tail_steps, tail_reward, gamma, credit)
    return intnet.discounted_returns(rewards, mask, gamma, ends)


def credited_rewards(rewards, active, running, tail_steps, tail_reward, gamma: float, credit: str = "episode"):
    """The per-step rewards whose discounted sum credited_returns takes, and its mask: -> (B, T, N) x 2.
    credit="episode": every step of the episode, the skipped tail folded into the last step's reward;
    credit="own": the agent's own acting steps."""
    if credit == "own":
        mask = active.float()
        return rewards * mask, mask
    mask = running.float()[:, :, None].expand_as(rewards)
    # The skipped steps enter as a terminal value folded into the last step's reward:
    # R_{T-1} = r_{T-1} + gamma * V_tail, exactly as if the episode had run on to the step limit.
    rewards = rewards + gamma * tail_value(tail_steps, tail_reward, gamma)[:, :, None]
    return rewards * mask, mask


def episode_returns(batch: dict, reward_type: str, env_version: str, gamma: float, with_rewards: bool = False):
    """The returns R_i^t the trainer credits to each action (Eq. 7), for a rollout (streams of
    episodes back to back, train.collect_rollout) or one recorded episode with a leading row axis.

    Which reward: "team" = infos["team_reward"] broadcast to every agent; "individual" = each
    agent's own, i.e. the PettingZoo rewards under v1 and every CAV's reward, arrived ones
    included, under v2. Which credit rule: v1 stops at the agent's own end, v2 runs to the
    episode's end (credited_returns). -> (B, T, N); with_rewards: (returns, the per-step rewards they
    sum, credited_rewards), for GAE.
    """
    active = batch["active"]
    if reward_type == "team":  # cooperative team reward, broadcast to every agent
        rewards = batch["team_reward"][:, :, None].expand(active.shape)
    elif env_version == "v1":  # per-agent rewards, as the PettingZoo rewards dict gives them
        rewards = batch["rewards"]
    else:  # per-agent rewards of every CAV, arrived ones included (they keep earning)
        rewards = batch["cav_rewards"]
    credit = "own" if env_version == "v1" else "episode"
    returns = credited_returns(rewards, active, batch["running"], batch["tail_steps"], batch["tail_reward"], gamma,
                               credit, batch.get("ends"))
    if with_rewards:
        return returns, credited_rewards(rewards, active, batch["running"], batch["tail_steps"], batch["tail_reward"],
                                         gamma, credit)[0]
    return returns


def discounted_team_return(episode: dict, gamma: float) -> float:
    """R^0 of the team reward of one recorded episode, skipped all-arrived steps included: the
    quantity the team-reward learners maximise (credited_returns at t = 0)."""
    team = torch.as_tensor(episode["team_reward"], dtype=torch.float32)[None, :, None]
    ones = torch.ones(team.shape[:2], dtype=torch.bool)
    tail_steps = torch.as_tensor(episode["tail_steps"])[None]
    tail_reward = torch.as_tensor(episode["tail_reward"])[None]
    return float(credited_returns(team, ones[..., None], ones, tail_steps, tail_reward, gamma)[0, 0, 0])


def explained_variance(value, returns, mask) -> float:
    """1 - Var(R - V) / Var(R) over the masked entries (1 = the critic predicts the returns; 0 =
    no better than their mean; NaN when the returns do not vary)."""
    keep = mask.bool()
    v, r = value.detach()[keep], returns.detach()[keep]
    if r.numel() < 2 or float(r.var()) == 0.0:
        return float("nan")
    return float(1.0 - (r - v).var() / r.var())


# ----------------------------------------------------------------------------------------------
# Losses: Eq. (7) + Eq. (6), and the price on links
# ----------------------------------------------------------------------------------------------
def compute_losses(rollout: dict, reward_type: str, args, critic=None, max_steps: int = 0) -> dict:
    """Eq. (7) actor-critic loss (+ Eq. (6) observation-prediction loss when the model predicts),
    on a rollout of train.collect_rollout (or any dict with its keys).

    With --gae-lambda < 1 the R of Eq. (7) is the lambda-return A_gae + V (gae_advantages), so
    R - V is the GAE advantage; with --critic central, V is the centralised critic's (CentralCritic)."""
    import intnet

    mask = rollout["active"].float()
    returns, rewards = episode_returns(rollout, reward_type, args.env_version, args.gamma, with_rewards=True)
    value = rollout["value"] if critic is None else critic_values(critic, rollout, max_steps)
    if args.gae_lambda < 1.0:
        _, returns = gae_advantages(rewards, value, returns, rollout["active"], rollout["ends"], args.gamma,
                                    args.gae_lambda)
    ac_loss = intnet.actor_critic_loss(rollout["log_prob"], value, returns, mask, args.value_coeff,
                                       normalize_advantage=args.advantage_norm, per=args.loss_scale)
    losses = {"ac_loss": ac_loss, "entropy": (rollout["entropy"] * mask).sum() / mask.sum().clamp(min=1),
              "explained_variance": explained_variance(value, returns, mask)}
    loss = ac_loss - args.entropy_coeff * losses["entropy"]
    if rollout.get("predicted") is not None:  # f_obs against the real next observation, where one exists
        losses["obs_loss"] = intnet.obs_prediction_loss(rollout["predicted"], rollout["obs_next"], rollout["next_alive"])
        loss = loss + args.obs_loss_coeff * losses["obs_loss"]
    loss = loss + price_links(losses, rollout.get("link_usage"), args)
    losses["loss"] = loss
    return losses


def price_links(losses: dict, link_usage, args):
    """--comm-cost: LAMBDA x channel.communication_price (the rollout's graph density, straight-through), logged
    as losses["comm_price"]; 0 without a price or a learned scheduler. With --comm-target the density is
    measured even while the price is 0 (adapt_price needs it)."""
    import channel

    if not (args.comm_cost or args.comm_target is not None) or link_usage is None:
        return 0.0
    losses["comm_price"] = channel.communication_price(link_usage)
    return args.comm_cost * losses["comm_price"]


def adapt_price(price: float, density: float, args) -> float:
    """--comm-target: one step of dual ascent on the price of "density <= RHO" (not in the paper):
        lambda <- max(0, lambda + step * (density - RHO))
    where density is the last update's graph density (losses["comm_price"]). A graph denser than the
    target raises the price, a sparser one lowers it; at a fixed point the density is RHO or the price 0."""
    return max(0.0, price + args.comm_target_step * (density - args.comm_target))


# ----------------------------------------------------------------------------------------------
# One update: the optimiser, A2C's single step, PPO's epochs
# ----------------------------------------------------------------------------------------------
def trained_parameters(model, critic) -> list:
    """What the optimiser trains: the model's parameters, then the centralised critic's (if any)."""
    return list(model.parameters()) + ([] if critic is None else list(critic.parameters()))


def make_optimizer(model, args, critic=None):
    """RMSprop(alpha=0.97, eps=1e-6) as MAGIC (Table V's optimiser), or Adam; over trained_parameters."""
    params = trained_parameters(model, critic)
    if args.optimizer == "rmsprop":
        return torch.optim.RMSprop(params, lr=args.lr, alpha=0.97, eps=1e-6)
    return torch.optim.Adam(params, lr=args.lr)


def gradient_step(loss, params: list, optimizer, args, update: int):
    """Backward, measure (and with --max-grad-norm clip) the gradient norm, one optimiser step.
    Raises NonFiniteLoss before touching the weights when the loss or the gradient is not finite."""
    if not torch.isfinite(loss):
        raise NonFiniteLoss(f"loss is {loss.item()} at update {update}")
    optimizer.zero_grad()
    loss.backward()
    max_norm = args.max_grad_norm if args.max_grad_norm > 0 else float("inf")  # inf: measure, do not clip
    grad_norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
    if not torch.isfinite(grad_norm):
        raise NonFiniteLoss(f"gradient norm is {grad_norm.item()} at update {update}")
    optimizer.step()
    return grad_norm


def a2c_update(model, critic, optimizer, rollout: dict, reward_type: str, args, update: int, max_steps: int):
    """--algo a2c: one gradient step on the whole rollout (Eq. 7 + Eq. 6). -> (losses, grad_norm)"""
    losses = compute_losses(rollout, reward_type, args, critic, max_steps)
    loss = losses["loss"]
    if args.debug_nan_at_update == update:
        loss = loss * float("nan")
    grad_norm = gradient_step(loss, trained_parameters(model, critic), optimizer, args, update)
    return losses, grad_norm


def critic_warmup_update(model, critic, optimizer, rollout: dict, reward_type: str, args, update: int, max_steps: int):
    """--critic-warmup: one step on the value loss alone, through the critic's own parameters (the value head of
    the shared critic, or --critic central's network): the actor's weights do not move. For --init-from, whose
    trained actor would otherwise take its first steps on a new critic's errors (advantage normalisation turns
    them into full-size policy steps). Not in the paper. -> (losses, grad_norm)"""
    mask = rollout["active"].float()
    returns = episode_returns(rollout, reward_type, args.env_version, args.gamma)
    if critic is not None:
        value = critic_values(critic, rollout, max_steps)
        params = list(critic.parameters())
    else:  # the shared head: PPO's rollout was collected without gradients, replay it to get them
        value = rollout["value"] if rollout["value"].requires_grad else \
            replay_rollout(model, rollout, torch.arange(mask.shape[0]))["value"]
        params = list(model.heads.value.parameters())
    value_loss = ((value - returns).pow(2) * mask).sum() / mask.sum().clamp(min=1)
    if not torch.isfinite(value_loss):
        raise NonFiniteLoss(f"critic warm-up loss is {value_loss.item()} at update {update}")
    optimizer.zero_grad(set_to_none=True)
    value_loss.backward()
    kept = {id(p) for p in params}
    for group in optimizer.param_groups:  # the actor's gradients are dropped: the optimiser skips a None grad
        for p in group["params"]:
            if id(p) not in kept:
                p.grad = None
    grad_norm = torch.nn.utils.clip_grad_norm_(params, args.max_grad_norm if args.max_grad_norm > 0 else float("inf"))
    optimizer.step()
    return {"loss": value_loss, "ac_loss": args.value_coeff * value_loss,
            "explained_variance": explained_variance(value, returns, mask)}, grad_norm


def ppo_update(model, critic, optimizer, rollout: dict, reward_type: str, args, update: int, max_steps: int):
    """--algo ppo: --ppo-epochs passes over a rollout collected without gradients, each split into
    --ppo-minibatches slices of streams; every slice is replayed with its recorded draws
    (replay_rollout) and takes one step on PPO's clipped surrogate with GAE advantages, the
    value loss against the lambda-returns, the entropy bonus and Eq. (6). -> (losses of the last
    slice, with the mean clip fraction and the explained variance of the collection's values; grad_norm)"""
    import numpy as np

    import intnet

    active = rollout["active"]
    mask = active.float()
    returns, rewards = episode_returns(rollout, reward_type, args.env_version, args.gamma, with_rewards=True)
    with torch.no_grad():
        old_value = rollout["value"] if critic is None else critic_values(critic, rollout, max_steps)
    advantages, targets = gae_advantages(rewards, old_value, returns, active, rollout["ends"], args.gamma,
                                         args.gae_lambda)
    if args.advantage_norm:
        advantages = intnet.standardized_advantage(advantages, mask)
    params, clipped = trained_parameters(model, critic), []
    for epoch in range(args.ppo_epochs):
        for rows in torch.randperm(active.shape[0]).chunk(args.ppo_minibatches):
            replay = replay_rollout(model, rollout, rows)
            m = mask[rows]
            policy_loss, clip_fraction = ppo_policy_loss(replay["log_prob"], rollout["log_prob"][rows],
                                                         advantages[rows], m, args.ppo_clip)
            part = {k: rollout[k][rows] for k in ("obs", "active", "ends")}
            value = replay["value"] if critic is None else critic_values(critic, part, max_steps)
            count = m.sum().clamp(min=1)
            value_loss = ((value - targets[rows]).pow(2) * m).sum() / count
            entropy = (replay["entropy"] * m).sum() / count
            loss = policy_loss + args.value_coeff * value_loss - args.entropy_coeff * entropy
            losses = {"ac_loss": policy_loss + args.value_coeff * value_loss, "entropy": entropy}
            if replay["predicted"] is not None:
                losses["obs_loss"] = intnet.obs_prediction_loss(replay["predicted"], rollout["obs_next"][rows],
                                                                rollout["next_alive"][rows])
                loss = loss + args.obs_loss_coeff * losses["obs_loss"]
            loss = loss + price_links(losses, replay["link_usage"], args)
            if args.debug_nan_at_update == update:
                loss = loss * float("nan")
            grad_norm = gradient_step(loss, params, optimizer, args, update)
            clipped.append(float(clip_fraction))
    losses.update(loss=loss, clip_fraction=float(np.mean(clipped)),
                  explained_variance=explained_variance(old_value, targets, mask))
    return losses, grad_norm


# ----------------------------------------------------------------------------------------------
# Schedules: each update's learning rate and entropy weight
# ----------------------------------------------------------------------------------------------
def scheduled_lr(args, episodes_done: int, anchor: Optional[list] = None) -> float:
    """The learning rate of the update that starts after `episodes_done` training episodes (--lr-schedule).

    linear: from lr0 at episode e0 to 0 at --episodes, with (e0, lr0) = `anchor`, (0, --lr) for a run
    trained at one budget; a resume that changes the budget anchors the line where the run stands
    (train.restore: progress["lr_anchor"]), so the lr goes on falling from its current value, never jumps."""
    if args.lr_schedule == "linear":
        e0, lr0 = anchor if anchor is not None else (0, args.lr)
        return lr0 * max(0.0, 1.0 - (episodes_done - e0) / (args.episodes - e0)) if args.episodes > e0 else 0.0
    return args.lr


def scheduled_entropy_coeff(args, episodes_done: int) -> float:
    """The entropy bonus weight of the update that starts after `episodes_done` training episodes
    (--entropy-schedule): --entropy-coeff, or with linear --entropy-coeff x (1 - episodes_done / --episodes),
    never below 0."""
    if args.entropy_schedule == "linear":
        return args.entropy_coeff * max(0.0, 1.0 - episodes_done / args.episodes)
    return args.entropy_coeff
