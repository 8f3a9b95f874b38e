"""Beyond the paper, between the communication graphs and the readers of messages: a V2V channel (packet
loss, delay) and what communication costs (bytes on the air, a price on links).

The paper assumes that every scheduled message arrives at once and names communication delay and
packet loss as future work (§V). This module puts one channel model between the communication
graph (the scheduler's, or the comm-range graph of CommNet/IC3Net) and what reads the messages
(the GATs of IntNet and MAGIC, the mean of CommNet and IC3Net), the same for every method. A model
meets it through one object per step, its `link` (Channel.begin): the Relay below, or INSTANT, the
paper's instant delivery, when the channel is off.

    delivered[i, j] = graph[i, j] * up[i, j] * sent_before[j]        (Relay.deliver)
    content on j -> i at step t = what j put on the air at step t - d  (Relay.value / Relay.attend)

  up (B, N, N)       the channel lets link j -> i through at this step: 1 - drop. Drops are drawn
                     per directed link and step, independently ("independent") or from a
                     Gilbert-Elliott two-state chain per link ("gilbert", bursty losses);
  sent_before (B, N) sender j had sent something d steps ago: the episode had started (t - d >= 0)
                     and j was active then. Before that a link delivers nothing;
  d = delay          a delivered message is d steps old: at step t the receiver reads the sender's
                     content of step t - d, for every round of the step (IntNet's two rounds and
                     the rounds of its imagined steps, MAGIC's two, each CommNet/IC3Net pass).

Modelling choices (docs/extensions.md, "The V2V channel", lists them too):
  1. The graph of step t decides which links are read at t (scheduled, in range, both agents
     active at t); the channel decides which of them arrive and how old their content is. So the
     range and activity masks of step t always apply, a drop never adds a link, and a stale
     message never comes from an agent that has left. The scheduler itself (its GAT encoder reads
     every in-range agent's message) sits before the channel, as the issue places it: it is not
     dropped, delayed or counted, as in the paper's Table III, which counts the graph's links.
  2. One drop draw per directed link and step applies to every round of that step (the rounds of
     one 1 s decision happen within milliseconds: one channel state per step).
  3. "d steps old" for the recurrent models: the receiver's own features (its LSTM state, its
     self-loop in the GAT, Eq. 5's i in N(i) u {i}) are current; only what crosses a link is old.
     The sender's content of step t - d is kept in the model's state (a ring of d steps per
     payload part, reset at each episode start like the LSTM state), so training differentiates
     through exactly the delayed messages the agents acted on.
  4. IntNet's imagined steps (Eqs. 2-4) exchange imagined messages over the same graphs (the
     implementation computes them jointly, intnet.py choice 7): a decentralised IntNet has to send
     them, so they go through the same channel (same drops, same age) and are counted in bytes.
  5. Gilbert-Elliott (Gilbert's special case): in state Good every packet arrives, in Bad every
     packet is lost. Bad -> Good with probability r = 1 / burst_length (mean burst length in
     steps), Good -> Bad with q = p r / (1 - p), so the stationary loss rate is q / (q + r) = p;
     each link starts an episode in Bad with probability p, so the loss rate is p at every step.
     q <= 1 needs p <= L / (L + 1) (0.75 for the default L = 3); p = 1 is always Bad.
  6. Random numbers: one uniform u per link and step from the channel's own torch.Generator,
     seeded at each episode start (initial_state) from torch.initial_seed(), i.e. from the
     episode's torch seed (evaluate.run_episode seeds torch first). So the channel never shifts the
     policy's random stream: the same test episode samples the same actions whatever p is, and at
     p < p' the links dropped at p are a subset of those dropped at p' (u < p): a common random
     numbers design for the robustness sweep. The u are returned as draws["channel_u"], so a
     recorded step replays exactly (draws=...). p = 0 or p = 1 draws nothing.
  7. Bytes: every payload part is float32 (4 bytes per float), counted once per step and per
     round it is sent in (payload_table); the fleet's bytes per step count one packet per
     directed link of the learned graph (the links of Table III), dropped ones included (they
     were sent). IC3Net's gate costs nothing on air: a closed gate is silence.
  8. The channel is off by default (loss 0, delay 0): then it holds no state, draws nothing and
     every method runs its original code path, bit for bit.
  9. A price on bandwidth (intnet.py choice 18; off by default: train.py --comm-cost LAMBDA,
     communication_price): LAMBDA x (links used / links possible) per step, averaged over the rollout,
     added to the loss and passed to the schedulers' logits by the same straight-through estimator the
     policy loss uses (link_usage). It is the graph density Table III reports, so LAMBDA is the price of
     the whole graph in units of the loss, and 0 is the paper, whose loss has no such term (nor has
     MAGIC's). --comm-target RHO makes LAMBDA the Lagrange multiplier of "density <= RHO" instead.

Shapes: B episodes, N agents, F payload floats, d delay (steps).
"""

from __future__ import annotations

from typing import Optional, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

CHANNEL_MODELS = ("independent", "gilbert")
"""How drops are drawn: independent per link and step, or bursty from a Gilbert-Elliott chain per link."""
BYTES_PER_FLOAT = 4  # float32, every payload part of every method
_SEED_WORD = 0xC4A77E1  # mixes the episode's torch seed into the channel generator's seed


def check_channel(loss: float, delay: int, model: str = "independent", burst_length: float = 3.0) -> None:
    """Raise ValueError naming the bad channel setting and what is valid."""
    if not isinstance(loss, (int, float)) or not 0.0 <= float(loss) <= 1.0:
        raise ValueError(f"channel loss (packet drop probability p) must be in [0, 1], got {loss!r}")
    if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) or delay < 0:
        raise ValueError(f"channel delay must be a whole number of steps >= 0, got {delay!r}")
    if model not in CHANNEL_MODELS:
        raise ValueError(f"channel model must be one of {', '.join(CHANNEL_MODELS)}, got {model!r}")
    if model == "gilbert":
        if not burst_length >= 1.0:
            raise ValueError(f"channel burst length (mean steps in the Bad state) must be >= 1, got {burst_length!r}")
        if 0.0 < loss < 1.0 and loss > burst_length / (burst_length + 1.0):
            raise ValueError(f"gilbert channel with burst length {burst_length:g} reaches loss rates up to "
                             f"{burst_length / (burst_length + 1.0):g} (q = p r / (1 - p) <= 1), got p = {loss:g}; "
                             f"raise the burst length or use 1.0")


def channel_label(loss: float, delay: int, model: str = "independent", burst_length: float = 3.0) -> str:
    """Short name of a channel setting for run names and file names: 'none' when off, else e.g.
    'p0.2', 'p0.1-d2', 'p0.3-ge3'."""
    if loss == 0 and delay == 0:
        return "none"
    label = f"p{loss:g}" + (f"-d{delay}" if delay else "")
    if model == "gilbert" and 0 < loss < 1:
        label += f"-ge{burst_length:g}"
    return label


# ----------------------------------------------------------------------------------------------
# A model's link at one step: the paper's instant delivery, or the channel's Relay
# ----------------------------------------------------------------------------------------------
def node_features(parts: dict) -> Tensor:
    """A GAT round's node features (B, N, F): its payload parts side by side (one part is itself)."""
    values = list(parts.values())
    return values[0] if len(values) == 1 else torch.cat(values, dim=-1)


class Instant:
    """The paper's channel: every scheduled message arrives at once (what Channel.begin gives when off).

    The same methods as Relay, each the identity, so a model runs its paper code path unchanged:
      deliver(graph) -> graph; value(key, x) -> x; attend(layer, parts, graph) -> layer(features, graph)
      (Eq. 5 as written); finish(state, draws) -> (state, draws); delivered(graphs) -> None.
    """

    def deliver(self, graph: Tensor) -> Tensor:
        return graph

    def value(self, key: str, x: Tensor) -> Tensor:
        return x

    def attend(self, layer, parts: dict, graph: Tensor):
        return layer(node_features(parts), graph)

    def finish(self, state: dict, draws: dict) -> tuple[dict, dict]:
        return state, draws

    def delivered(self, graphs: list) -> None:
        return None


INSTANT = Instant()


class Relay:
    """The channel at one step: which links arrive, and the d-steps-old content of each payload part.

    Made by Channel.begin for one forward call; the model asks it for
      deliver(graph)             graph * up * sent_before, (B, N, N) (the graph itself when nothing can drop)
      value(key, x)              x (B, N, F) as the senders put it on the air d steps ago (x itself at d = 0)
      attend(layer, parts, graph) a GAT round whose links carry the senders' old payload parts
    and then for finish(state, draws): the model's state and draws with the channel's own added.
    A part named None in `parts` is not on the air (it carries no information, e.g. IntNet's empty
    intention slot at imagined steps): it is read as it is.
    """

    def __init__(self, channel: "Channel", state: dict, active: Tensor, draws: Optional[dict]):
        self.delay = channel.delay
        self.aged = channel.delay > 0
        self._state, self._new_state, self.draws = state, {}, {}
        self._values: dict = {}
        up = None
        if 0.0 < channel.loss < 1.0:
            u = draws["channel_u"] if draws is not None else None
            up, self.draws, self._new_state = channel.links_up(state, active, u)
        elif channel.loss == 1.0:
            n = active.shape[-1]
            up = torch.zeros(*active.shape[:-1], n, n)
        if self.aged:  # a sender that had not sent d steps ago (episode start, inactive) delivers nothing
            sent_before = state["channel_active"][:, 0]        # (B, N): active at t - d
            self._new_state["channel_active"] = torch.cat([state["channel_active"][:, 1:],
                                                           active.to(sent_before.dtype)[:, None]], dim=1)
            sender_ok = sent_before[..., None, :].expand(*active.shape, active.shape[-1])
            up = sender_ok if up is None else up * sender_ok
        self.up = up

    def deliver(self, graph: Tensor) -> Tensor:
        """The links that arrive this step: graph (B, N, N) times the channel's mask (choice 1)."""
        return graph if self.up is None else graph * self.up.to(graph.dtype)

    def value(self, key: str, x: Tensor) -> Tensor:
        """x (B, N, F) as sent d steps ago; records x as sent now. Asking twice for a key in a step
        returns the same (it is one transmission, e.g. IntNet's fingerprint read by round 1 and Eq. 4)."""
        if not self.aged:
            return x
        if key not in self._values:
            ring = self._state[f"channel_sent_{key}"]           # (B, d, N, F): steps t-d .. t-1
            self._values[key] = ring[:, 0]
            self._new_state[f"channel_sent_{key}"] = torch.cat([ring[:, 1:], x[:, None]], dim=1)
        return self._values[key]

    def senders(self, parts: dict) -> Optional[Tensor]:
        """Old node features of a GAT round: cat of value(key, x) over `parts` (a part named None as it
        is); None at d = 0, so the GAT runs its original code (senders = receivers' current features)."""
        if not self.aged:
            return None
        return torch.cat([x if key is None else self.value(key, x) for key, x in parts.items()], dim=-1)

    def attend(self, layer, parts: dict, graph: Tensor):
        """One GAT round of `layer` (an intnet.GATLayer: W, a, combine_heads) on node features cat(parts)
        over the delivered `graph`: Eq. (5) as written at d = 0, else each link j -> i carries j's
        parts of d steps ago and i's self loop its current ones (choice 3, delayed_gat_attention).
        -> (out (B, N, F_out), alpha (B, K, N, N)), as layer(features, graph)."""
        old = self.senders(parts)
        x = node_features(parts)
        if old is None:
            return layer(x, graph)
        old = old.unsqueeze(-3)                                # a head axis, as GATLayer.forward inserts
        heads, alpha = delayed_gat_attention(x.unsqueeze(-3), layer.W, layer.a, graph.unsqueeze(-3), old)
        return layer.combine_heads(heads), alpha

    def state(self) -> dict:
        """The channel's entries of the model's new state (rings, Gilbert-Elliott states)."""
        missing = [k for k in self._state if k.startswith("channel_sent_") and k not in self._new_state]
        if missing:  # a ring that was not advanced would silently serve wrong ages
            raise RuntimeError(f"channel payload parts not sent this step: {missing}")
        return {**{k: v for k, v in self._state.items() if k.startswith("channel_")}, **self._new_state}

    def finish(self, state: dict, draws: dict) -> tuple[dict, dict]:
        """The model's new state and draws with the channel's entries (state(), draws["channel_u"]) added."""
        return {**state, **self.state()}, {**draws, **self.draws}

    def delivered(self, graphs: list) -> list:
        """The links that arrived in each round, detached (StepOutput.delivered)."""
        return [g.detach() for g in graphs]


Link = Union[Instant, Relay]
"""What a model's forward call sends its messages through (Channel.begin)."""


def delayed_gat_attention(h: Tensor, W: Tensor, a: Tensor, adj: Tensor, senders: Tensor):
    """Eq. (5) (intnet.gat_attention) when every link j -> i carries j's node features of d steps ago (choice 3):

        e_ij = LeakyReLU_0.2(a^T [W h_i || W s_j]) on a link,  e_ii = LeakyReLU_0.2(a^T [W h_i || W h_i])
        h'_i = sum_{j in N(i)} alpha_ij W s_j + alpha_ii W h_i

    with alpha the softmax over N(i) u {i} of intnet.neighbourhood_softmax (intnet.py choices 12, 13).
    h (..., N, F_in) the receivers' current features, senders s (..., N, F_in) what the links carry (h of d
    steps ago); W, a, adj as gat_attention -> h_prime (..., N, F_out), alpha (..., N, N). With s = h it is
    gat_attention up to float rounding.
    """
    from intnet import neighbourhood_softmax, project  # Eq. (5)'s pieces (here: intnet.py imports this module)

    Wh = project(h, W)                                        # (..., N, F_out)
    f_out = W.shape[-1]
    a_recv, a_send = a[..., None, :f_out], a[..., None, f_out:]
    score_recv = (Wh * a_recv).sum(-1, keepdim=True)          # (..., N, 1)
    score_send = (Wh * a_send).sum(-1, keepdim=True)          # (..., N, 1): the self loop's sender, i itself
    eye = torch.eye(h.shape[-2], dtype=torch.bool, device=h.device)
    Ws = project(senders, W)                                  # what the links carry: W s_j
    e_links = F.leaky_relu(score_recv + (Ws * a_send).sum(-1, keepdim=True).transpose(-1, -2), negative_slope=0.2)
    e = torch.where(eye, F.leaky_relu(score_recv + score_send, negative_slope=0.2), e_links)
    alpha = neighbourhood_softmax(e, adj)
    self_weight = alpha.diagonal(dim1=-2, dim2=-1)[..., None]   # (..., N, 1): alpha_ii
    return alpha.masked_fill(eye, 0.0) @ Ws + self_weight * Wh, alpha


# ----------------------------------------------------------------------------------------------
# The channel of one model
# ----------------------------------------------------------------------------------------------
class Channel:
    """Packet loss p and delay d on every link, for one model (choices 1-8 above).

    loss p in [0, 1]: probability that a link's packet is lost at a step; delay d >= 0 steps;
    model "independent" | "gilbert"; burst_length L (gilbert): mean length of a loss burst in steps.
    `parts` {key: floats}: the payload parts the model sends (its payload_layout), for the rings.
    """

    def __init__(self, loss: float = 0.0, delay: int = 0, model: str = "independent", burst_length: float = 3.0,
                 parts: Optional[dict] = None):
        check_channel(loss, delay, model, burst_length)
        self.loss, self.delay, self.model, self.burst_length = float(loss), int(delay), model, float(burst_length)
        self.parts = dict(parts or {})
        self.generator = torch.Generator()
        # Gilbert-Elliott transition probabilities (choice 5): Bad -> Good r, Good -> Bad q
        self.recover = 1.0 / self.burst_length
        self.fall = self.loss * self.recover / (1.0 - self.loss) if self.loss < 1.0 else 1.0

    @property
    def on(self) -> bool:
        return self.loss > 0.0 or self.delay > 0

    def initial_state(self, batch_size: int, n_agents: int) -> dict:
        """The channel's state entries at an episode start ({} when the channel is off); reseeds
        the channel's generator from the episode's torch seed (choice 6)."""
        seed = np.random.SeedSequence([torch.initial_seed() % 2**63, _SEED_WORD]).generate_state(1, dtype=np.uint64)[0]
        self.generator.manual_seed(int(seed % 2**63))
        state = {}
        if self.model == "gilbert" and 0.0 < self.loss < 1.0:
            state["channel_bad"] = torch.zeros(batch_size, n_agents, n_agents)   # chain state per link
            state["channel_fresh"] = torch.ones(batch_size, dtype=torch.bool)     # first step: stationary draw
        if self.delay > 0:
            # nothing was sent before the episode started: rings of zeros, senders marked inactive
            state["channel_active"] = torch.zeros(batch_size, self.delay, n_agents)
            for key, floats in self.parts.items():
                state[f"channel_sent_{key}"] = torch.zeros(batch_size, self.delay, n_agents, floats)
        return state

    def links_up(self, state: dict, active: Tensor, u: Optional[Tensor]):
        """Which links the channel lets through this step, 0 < p < 1. -> (up (B, N, N) float, draws, state)."""
        B, N = active.shape
        if u is None:
            u = torch.rand(B, N, N, generator=self.generator)
        u = torch.as_tensor(u, dtype=torch.float32)
        draws, new_state = {"channel_u": u}, {}
        if self.model == "independent":
            lost = u < self.loss
        else:  # Gilbert-Elliott: stationary start, then Bad stays Bad w.p. 1 - r, Good falls w.p. q
            was_bad = state["channel_bad"] > 0.5
            fresh = state["channel_fresh"].view(B, 1, 1)
            lost = torch.where(fresh, u < self.loss, torch.where(was_bad, u < 1.0 - self.recover, u < self.fall))
            new_state["channel_bad"] = lost.float()
            new_state["channel_fresh"] = torch.zeros_like(state["channel_fresh"])
        return (~lost).float(), draws, new_state

    def begin(self, state: dict, active: Tensor, draws: Optional[dict] = None) -> Link:
        """The model's link of this step: INSTANT when the channel is off (the model then runs its paper
        code path unchanged), else this step's Relay. draws: a recorded step's draws, to replay its drops."""
        if not self.on:
            return INSTANT
        return Relay(self, state, torch.as_tensor(active, dtype=torch.bool), draws)


def make_channel(cfg, layout: list) -> Channel:
    """The channel a model's config (intnet.IntNetConfig channel_* fields) asks for, for its payload_layout."""
    return Channel(cfg.channel_loss, cfg.channel_delay, cfg.channel_model, cfg.channel_burst_length,
                   payload_parts(layout))


# ----------------------------------------------------------------------------------------------
# What communication costs: bytes (choice 7) and a price on links (choice 9)
# ----------------------------------------------------------------------------------------------
def payload_parts(layout: list) -> dict:
    """{part key: floats} of a model's payload_layout [(round name, adjacency index, {part: floats})]."""
    return {key: floats for _, _, parts in layout for key, floats in parts.items()}


def bytes_per_agent_step(layout: list) -> int:
    """Bytes one agent puts on the air per step when it sends in every round (float32)."""
    return int(BYTES_PER_FLOAT * sum(floats for _, _, parts in layout for floats in parts.values()))


def round_bytes(layout: list, n_rounds: int) -> np.ndarray:
    """(R,) bytes of one packet on one link, per adjacency round (out.adjacency index); the rounds of
    IntNet's imagined steps ride on the graphs of its two real rounds and add to them."""
    out = np.zeros(n_rounds)
    for _, index, parts in layout:
        out[index] += BYTES_PER_FLOAT * sum(parts.values())
    return out


def payload_table(layouts: dict) -> str:
    """Markdown: per method, what one agent sends per step, part by part, in floats and bytes."""
    lines = ["| method | round | parts (float32 count) | bytes |", "|---|---|---|---|"]
    for method, layout in layouts.items():
        if not layout:
            lines.append(f"| {method} | - | nothing | 0 |")
        for name, _, parts in layout:
            text = ", ".join(f"{k} {v}" for k, v in parts.items())
            lines.append(f"| {method} | {name} | {text} | {BYTES_PER_FLOAT * sum(parts.values())} |")
        lines.append(f"| {method} | **per agent per step** | | **{bytes_per_agent_step(layout)}** |")
    return "\n".join(lines)


def link_usage(graphs: list, allowed: Tensor) -> Tensor:
    """Links used and links possible of one step's learned graphs: (B, 2) = [sum_g sum_ij G_ij, n_graphs x
    sum_ij allowed_ij]. The used count keeps the straight-through gradient of every G_ij (its value is the
    hard count), so a price on it (train.py --comm-cost) reaches the schedulers' logits (choice 9)."""
    used = sum(g.sum(dim=(-1, -2)) for g in graphs)
    possible = allowed.sum(dim=(-1, -2)) * len(graphs)
    return torch.stack([used, possible.to(used.dtype)], dim=-1)


def communication_price(link_usage: Tensor) -> Tensor:
    """A price on bandwidth (choice 9; train.py --comm-cost LAMBDA adds LAMBDA x this to the loss): the mean
    over a rollout's steps that have a possible link of links used / links possible, through the
    straight-through estimator. link_usage (..., 2) from StepOutput.link_usage -> scalar in [0, 1]."""
    used, possible = link_usage[..., 0], link_usage[..., 1]
    keep = possible > 0
    if not keep.any():
        return used.sum() * 0.0
    return (used[keep] / possible[keep]).mean()
