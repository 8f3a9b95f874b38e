"""The baselines of the paper's Table I / Figs. 4-6: No-Comm, CommNet [22], IC3Net [21] and MAGIC [16].

Every class has IntNet's interface (intnet.py): `Cls(obs_dim, n_actions, cfg)`, `reward_type`,
`initial_state(B, N)`, `forward(obs, state, comm_mask, active, draws=None, greedy=False) ->
(StepOutput, state)`, so train.py switches methods with no method-specific code. For comparability
they all use intnet.py's ObservationEncoder (Linear O -> D=enc_hid_size, LSTMCell) and linear heads,
the same env observations/actions, and the same physical limit: a message only travels between two
active agents within comm range (intnet.comm_range_graph). Each reports, in out.adjacency, the links
it actually used in each communication round (one (B, N, N) 0/1 matrix per round, [i, j] = 1 when i
received from j), so graph density is comparable across methods.

Choices (one line each; docs/baselines.md lists them):
  - CommNet/IC3Net/No-Comm heads read h only (IC3Net's CommNetMLP): their message enters the LSTM input.
  - The received message is the mean over the senders actually heard (in range, active, gate open); IC3Net's
    code divides by (alive agents - 1), which is the same without range limits or closed gates.
  - CommNet's message map C has no bias, so "no message" adds exactly 0 (IC3Net with all gates closed = No-Comm).
  - MAGIC follows its shipped setting closest to Table V (train_pp_hard.sh): one learned graph used by both
    rounds, GAT encoder for the scheduler, normalised attention, message decoder. Self loops are always on
    (Eq. 5; pp_hard learns them instead), and its lrate 3e-4 / detach_gap 10 are not used (Table V, full BPTT).
  - A V2V channel (channel.py, cfg.channel_*, off by default) sits between each method's graph and what reads
    the messages (CommNet/IC3Net's mean, MAGIC's GATs): the same drops and ages for every method, through the
    step's `link` as in IntNet; No-Comm sends nothing (0 bytes) and has no channel. out.adjacency stays the
    graph that was sent, out.delivered the links that arrived. Random draws come from a learner.Draws (replay).
  - Rewards follow the reference defaults: CommNet team (IC3Net code mean_ratio 1), IC3Net individual
    (--ic3net sets mean_ratio 0), MAGIC individual (its main.py default mean_ratio 0), No-Comm team (as IntNet,
    so that only communication differs).
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

import channel
import learner
from intnet import (  # the shared pieces: one encoder, one GAT, one scheduler, one set of helpers
    CommScheduler,
    GATLayer,
    IntNetConfig,
    ObservationEncoder,
    PolicyValueHeads,
    StepOutput,
    comm_range_graph,
    gat_attention,  # noqa: F401  (re-exported: MAGIC's GATLayers run this very function)
    masked_mean_messages,
    sample_categorical,
)

__all__ = ["NoComm", "CommNet", "IC3Net", "MAGIC", "gat_attention"]


def _lstm_state(batch_size: int, n_agents: int, hid_size: int) -> dict:
    zeros = torch.zeros(batch_size, n_agents, hid_size)
    return {"h": zeros, "c": zeros.clone()}


class NoComm(nn.Module):
    """No-Comm: IntNet's encoder and linear heads with no messages at all.

    The "no communication" baseline of IC3Net's code (the same network with every message zeroed):
    shares intnet.ObservationEncoder and intnet.PolicyValueHeads (on h alone: a Linear on cat(h, 0)
    is a Linear on h). Each agent's outputs depend on its own observations only.
    reward_type "team", as IntNet, so that the comparison isolates communication.
    State {"h", "c"}; draws {"action"}; adjacency [] (no round). Sends nothing, so no V2V channel applies.
    """

    reward_type = "team"

    def payload_layout(self) -> list:
        """No-Comm sends nothing: 0 bytes (channel.py)."""
        return []

    def __init__(self, obs_dim: int, n_actions: int, cfg: Optional[IntNetConfig] = None):
        super().__init__()
        self.cfg = cfg if cfg is not None else IntNetConfig()
        self.n_actions = n_actions
        self.encoder = ObservationEncoder(obs_dim, self.cfg.enc_hid_size)
        self.heads = PolicyValueHeads(self.cfg.enc_hid_size, n_actions)

    def initial_state(self, batch_size: int, n_agents: int) -> dict:
        return _lstm_state(batch_size, n_agents, self.cfg.enc_hid_size)

    def forward(self, obs: Tensor, state: dict, comm_mask: Tensor, active: Tensor,
                draws: Optional[dict] = None, greedy: bool = False):
        rng = learner.Draws(draws, greedy)                      # fresh or replayed draws
        h, c = self.encoder(obs, state["h"], state["c"])
        logits, value = self.heads(h)
        action, log_prob, entropy, probs = sample_categorical(logits, rng)
        out = StepOutput(action=action, log_prob=log_prob, entropy=entropy, probs=probs, value=value,
                         adjacency=[], draws=rng.taken)
        return out, {"h": h, "c": c}


class CommNet(nn.Module):
    """CommNet (Sukhbaatar et al., NeurIPS 2016), recurrent form of IC3Net's CommNetMLP.

    Each pass k = 1..K (cfg.comm_passes): agent i receives c_i = mean of h_j over the other in-range,
    active agents j (no self-message), and steps the shared LSTM on enc(o_i) + C_k c_i. The first
    pass broadcasts h^{t-1}, each further pass the hidden state of the previous one (IC3Net's code).
    Shares intnet.ObservationEncoder (its Linear is CommNet's encoder r, its LSTMCell the module f),
    intnet.PolicyValueHeads on h, intnet.comm_range_graph and intnet.masked_mean_messages.
    reward_type "team": CommNet averages rewards over agents (IC3Net code, mean_ratio 1).
    State {"h", "c"} (+ "channel_*"); draws {"action"} (+ "channel_u"); adjacency: one graph per pass.
    """

    reward_type = "team"

    def __init__(self, obs_dim: int, n_actions: int, cfg: Optional[IntNetConfig] = None):
        super().__init__()
        self.cfg = cfg if cfg is not None else IntNetConfig()
        D = self.cfg.enc_hid_size
        self.n_actions = n_actions
        self.encoder = ObservationEncoder(obs_dim, D)
        self.heads = PolicyValueHeads(D, n_actions)
        # C_k of CommNet; no bias, so an agent that hears nobody gets exactly enc(o_i) as input
        self.comm_maps = nn.ModuleList(nn.Linear(D, D, bias=False) for _ in range(self.cfg.comm_passes))
        self.channel = channel.make_channel(self.cfg, self.payload_layout())

    def payload_layout(self) -> list:
        """What one agent sends per step: its hidden state in each pass (channel.py)."""
        return [(f"pass {k}", k - 1, {f"pass{k}_message": self.cfg.enc_hid_size}) for k in range(1, len(self.comm_maps) + 1)]

    def initial_state(self, batch_size: int, n_agents: int) -> dict:
        return {**_lstm_state(batch_size, n_agents, self.cfg.enc_hid_size), **self.channel.initial_state(batch_size, n_agents)}

    def _communicate(self, obs: Tensor, h: Tensor, c: Tensor, graph: Tensor, link: channel.Link = channel.INSTANT):
        """K passes of CommNet over `graph` (B, N, N), the delivered graph with a channel: the new (h, c)."""
        x = self.encoder.embed(obs)
        for k, comm_map in enumerate(self.comm_maps, start=1):  # loop over passes, not agents
            sent = link.value(f"pass{k}_message", h)            # h_j as the links deliver it (d steps old)
            received = masked_mean_messages(sent, graph)       # (B, N, D): mean of the others' h_j
            h, c = self.encoder.recur(x + comm_map(received), h, c)
        return h, c

    def forward(self, obs: Tensor, state: dict, comm_mask: Tensor, active: Tensor,
                draws: Optional[dict] = None, greedy: bool = False):
        graph = comm_range_graph(comm_mask, active)
        rng = learner.Draws(draws, greedy)                      # fresh or replayed draws
        link = self.channel.begin(state, active, rng.recorded)  # V2V channel (channel.INSTANT when off)
        delivered = link.deliver(graph)
        h, c = self._communicate(obs, state["h"], state["c"], delivered, link)
        logits, value = self.heads(h)
        action, log_prob, entropy, probs = sample_categorical(logits, rng)
        new_state, new_draws = link.finish({"h": h, "c": c}, rng.taken)
        out = StepOutput(action=action, log_prob=log_prob, entropy=entropy, probs=probs, value=value,
                         adjacency=[graph] * len(self.comm_maps), draws=new_draws,
                         delivered=link.delivered([delivered] * len(self.comm_maps)))
        return out, new_state


class IC3Net(CommNet):
    """IC3Net (Singh et al., ICLR 2019): CommNet plus a learned binary communication gate per agent.

    A gate head Linear(h_i) -> 2 logits is an extra action, sampled at step t and trained by the same
    policy-gradient advantage (its log-prob is added to the action's, entropies are added too). The
    gate chosen at t governs communication at t+1 (all closed at t = 0, kept in the state); a closed
    gate stops the agent both sending and receiving, so the link i <- j needs both gates open.
    Shares everything of CommNet above. reward_type "individual" (IC3Net's --ic3net sets mean_ratio 0).
    State {"h", "c", "gate": (B, N) long} (+ "channel_*"); draws {"action", "gate"} (+ "channel_u");
    adjacency: one graph per pass. The gate costs no bytes: a closed gate is silence (channel.py choice 7).
    """

    reward_type = "individual"

    def __init__(self, obs_dim: int, n_actions: int, cfg: Optional[IntNetConfig] = None):
        super().__init__(obs_dim, n_actions, cfg)
        self.gate_head = nn.Linear(self.cfg.enc_hid_size, 2)

    def initial_state(self, batch_size: int, n_agents: int) -> dict:
        state = super().initial_state(batch_size, n_agents)
        state["gate"] = torch.zeros(batch_size, n_agents, dtype=torch.long)  # all gates closed at t = 0
        return state

    def forward(self, obs: Tensor, state: dict, comm_mask: Tensor, active: Tensor,
                draws: Optional[dict] = None, greedy: bool = False):
        open_gate = state["gate"].to(torch.float32)            # chosen at t-1, used now
        graph = comm_range_graph(comm_mask, active) * open_gate[..., :, None] * open_gate[..., None, :]
        rng = learner.Draws(draws, greedy)                      # fresh or replayed draws
        link = self.channel.begin(state, active, rng.recorded)  # V2V channel (channel.INSTANT when off)
        delivered = link.deliver(graph)
        h, c = self._communicate(obs, state["h"], state["c"], delivered, link)
        logits, value = self.heads(h)
        action, log_prob, entropy, probs = sample_categorical(logits, rng)
        gate, gate_log_prob, gate_entropy, _ = sample_categorical(self.gate_head(h), rng, key="gate")
        new_state, new_draws = link.finish({"h": h, "c": c, "gate": gate}, rng.taken)
        out = StepOutput(action=action, log_prob=log_prob + gate_log_prob, entropy=entropy + gate_entropy,
                         probs=probs, value=value, adjacency=[graph] * len(self.comm_maps), draws=new_draws,
                         delivered=link.delivered([delivered] * len(self.comm_maps)))
        return out, new_state


class MAGIC(nn.Module):
    """MAGIC (Niu et al., AAMAS 2021): scheduler + GAT message processor, two communication rounds.

    The learned graph comes from intnet.CommScheduler (GAT encoder over the complete graph within range,
    pairwise MLP, hard Gumbel-softmax straight-through) and the messages are processed by two
    intnet.GATLayer rounds built on intnet.gat_attention: round 1 gat_num_heads x gat_hid_size
    concatenated + ELU, round 2 gat_num_heads_out head(s) averaged to D, then a message decoder
    Linear(D, D); heads on cat(h, comm). As MAGIC's train_pp_hard.sh (its shipped setting closest to
    Table V), the one learned graph is used by both rounds. These are the same classes and function
    IntNet uses (not copies); IntNet adds the fingerprints, the intentions and a second sub-scheduler.
    Shares intnet.ObservationEncoder, intnet.PolicyValueHeads, the masks and the sampling helpers.
    reward_type "individual": MAGIC's main.py default mean_ratio = 0 (no shipped script changes it).
    State {"h", "c"} (+ "channel_*"); draws {"action", "gumbel_1"} (no "gumbel_1" without scheduler;
    + "channel_u"); adjacency [G, G].
    """

    reward_type = "individual"

    def __init__(self, obs_dim: int, n_actions: int, cfg: Optional[IntNetConfig] = None):
        super().__init__()
        self.cfg = cfg = cfg if cfg is not None else IntNetConfig()
        D = cfg.enc_hid_size
        self.n_actions = n_actions
        self.encoder = ObservationEncoder(obs_dim, D)
        self.scheduler = (CommScheduler(D, cfg.gat_encoder_out_size, cfg.gat_encoder_num_heads, n_graphs=1,
                                        temperature=cfg.gumbel_temperature) if cfg.use_scheduler else None)
        self.round1 = GATLayer(D, cfg.gat_hid_size, cfg.gat_num_heads, average=False)
        self.round2 = GATLayer(cfg.gat_num_heads * cfg.gat_hid_size, D, cfg.gat_num_heads_out, average=True)
        self.message_decoder = nn.Linear(D, D)
        self.heads = PolicyValueHeads(2 * D, n_actions)
        self.channel = channel.make_channel(cfg, self.payload_layout())

    def payload_layout(self) -> list:
        """What one agent sends per step: its message (round 1) and its round-1 output (round 2) (channel.py)."""
        return [("round 1", 0, {"message": self.cfg.enc_hid_size}),
                ("round 2", 1, {"round1_out": self.cfg.gat_num_heads * self.cfg.gat_hid_size})]

    def initial_state(self, batch_size: int, n_agents: int) -> dict:
        return {**_lstm_state(batch_size, n_agents, self.cfg.enc_hid_size), **self.channel.initial_state(batch_size, n_agents)}

    def forward(self, obs: Tensor, state: dict, comm_mask: Tensor, active: Tensor,
                draws: Optional[dict] = None, greedy: bool = False):
        active = torch.as_tensor(active, dtype=torch.bool)
        allowed = comm_range_graph(comm_mask, active)
        rng = learner.Draws(draws, greedy)                      # fresh or replayed draws
        h, c = self.encoder(obs, state["h"], state["c"])
        if self.scheduler is not None:
            (graph,), _ = self.scheduler(h, allowed, rng)
            usage = channel.link_usage([graph], allowed)       # for a price on links (channel.py)
        else:  # MAGIC's first_graph_complete, restricted to what is in range
            graph, usage = allowed, None
        link = self.channel.begin(state, active, rng.recorded)  # V2V channel (channel.INSTANT when off)
        delivered = link.deliver(graph)
        comm = F.elu(link.attend(self.round1, {"message": h}, delivered)[0])
        comm = link.attend(self.round2, {"round1_out": comm}, delivered)[0]
        comm = self.message_decoder(comm) * active[..., None].to(comm.dtype)  # nothing reaches inactive agents
        logits, value = self.heads(torch.cat([h, comm], dim=-1))
        action, log_prob, entropy, probs = sample_categorical(logits, rng)
        new_state, new_draws = link.finish({"h": h, "c": c}, rng.taken)
        out = StepOutput(action=action, log_prob=log_prob, entropy=entropy, probs=probs, value=value,
                         adjacency=[graph.detach(), graph.detach()], draws=new_draws, link_usage=usage,
                         delivered=link.delivered([delivered, delivered]))
        return out, new_state
