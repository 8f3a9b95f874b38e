"""IntNet ("A Communication-Driven Multi-Agent RL Framework for Cooperative Autonomous Driving", RA-L 2025,
§III-B/§III-C, Fig. 2, Table V) in PyTorch, built on MAGIC (Niu et al., AAMAS 2021).

One forward call is one environment step for B episodes x N agents at once; every agent runs the
same network. Equation -> code:

    §III-B1 f_enc ......... ObservationEncoder (Linear + LSTMCell, as MAGIC); message m_i^t = h_i^t
    Eq. (1) fingerprint ... IntNet.initial_state (fp^{-1}) / StepOutput.probs (fp^t) / IntNet._round1 (broadcast)
    Eqs. (2)-(4) .......... IntNet.predict_intentions (recursion of f_obs = ObservationPredictor, intention set)
    §III-B3 scheduler ..... CommScheduler (+ straight_through_link, comm_range_graph)
    Eq. (5) GAT ........... gat_attention (one head, pure function; neighbourhood_softmax); GATLayer (multi-head)
    Fig. 2 heads .......... PolicyValueHeads
    Eq. (6) ............... ObservationPredictor (teacher-forced in IntNet.forward) + obs_prediction_loss
    Eq. (7) ............... discounted_returns + actor_critic_loss
    Table V ............... IntNetConfig

Shapes use named axes: B episodes/envs, T time, N agents, H horizon, A actions, O observation size,
D = enc_hid_size. Adjacency convention everywhere: adj[b, i, j] = 1 when agent i RECEIVES from agent j.

Choices where the paper is ambiguous: docs/differences.md, and a comment at each line ("choice N").

Not in the paper, each in a module of its own and entering here through one hook:
    channel.py  a V2V channel (packet loss, delay) between the graphs and the GATs: each forward call's
                `link` (Channel.begin; off by default, the paper's instant delivery, channel.INSTANT), and
                what communication costs: bytes (IntNet.payload_layout), a price on links (channel.link_usage)
    learner.py  where the random draws come from (learner.Draws): fresh, or an earlier step's replayed (PPO)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

import channel
import learner

__all__ = [
    "IntNetConfig", "StepOutput", "ObservationEncoder", "gat_attention", "neighbourhood_softmax", "GATLayer",
    "CommScheduler", "ObservationPredictor", "PolicyValueHeads", "IntNet", "comm_range_graph", "masked_mean_messages",
    "sample_categorical", "straight_through_link", "discounted_returns", "standardized_advantage",
    "actor_critic_loss", "obs_prediction_loss",
]


# ----------------------------------------------------------------------------------------------
# Configuration (Table V)
# ----------------------------------------------------------------------------------------------
@dataclass
class IntNetConfig:
    """Hyper-parameters of IntNet (Table V defaults) and of the baselines that share its modules."""

    batch_size: int = 200
    """environment steps gathered (in whole episodes) before each update (Table V)"""
    enc_hid_size: int = 128
    """D: size of the encoder's LSTM state, i.e. of the message m_i, for every method (Table V)"""
    gat_num_heads: int = 4
    """attention heads of the round-1 GAT, concatenated (Table V)"""
    gat_num_heads_out: int = 1
    """attention heads of the round-2 GAT, averaged back to enc_hid_size (Table V)"""
    gat_hid_size: int = 32
    """output size of each round-1 attention head (Table V)"""
    gat_encoder_out_size: int = 32
    """size of the GAT encoding z_i that the schedulers read (Table V; MAGIC's gat_encoder_out_size)"""
    gamma: float = 0.9
    """discount factor of the Monte-Carlo returns in Eq. (7) (Table V)"""
    learning_rate: float = 1e-4
    """optimiser learning rate (Table V)"""
    value_coeff: float = 0.01
    """lambda of Eq. (7), the weight of the value loss (Table V)"""
    horizon: int = 2
    """H, the prediction horizon of Eqs. (2)-(4); 1..6 (Fig. 8), the paper uses 2"""
    use_scheduler: bool = True
    """False: no learned graph, every agent hears every active agent within range (Table III 'No Scheduler')"""
    gat_encoder_num_heads: int = 4
    """heads of the scheduler's GAT encoder, averaged (MAGIC's ge_num_heads default)"""
    obs_predictor_hid_size: int = 128
    """width of the two hidden layers of f_obs (not given in the paper)"""
    gumbel_temperature: float = 1.0
    """tau of the schedulers' Gumbel-softmax (MAGIC uses PyTorch's default, 1)"""
    comm_passes: int = 1
    """K: communication passes per step of CommNet / IC3Net (IC3Net's default 1); unused by IntNet"""
    # beyond the paper: the V2V channel of channel.py, off by default (loss 0, delay 0)
    channel_loss: float = 0.0
    """V2V channel (channel.py, not in the paper): probability p that a link's packet is lost at a step, in [0, 1]"""
    channel_delay: int = 0
    """V2V channel: age d (steps) of every delivered message; 0 = the paper's instant delivery"""
    channel_model: str = "independent"
    """V2V channel: drops independent per link and step, or bursty from a Gilbert-Elliott chain ('gilbert')"""
    channel_burst_length: float = 3.0
    """V2V channel, gilbert: mean length of a loss burst in steps (Bad -> Good with probability 1 / L)"""

    def __post_init__(self):
        if not 1 <= self.horizon <= 6:
            raise ValueError(f"horizon must be in 1..6 (Fig. 8), got {self.horizon}")
        for name in ("enc_hid_size", "gat_num_heads", "gat_num_heads_out", "gat_hid_size",
                     "gat_encoder_out_size", "gat_encoder_num_heads", "obs_predictor_hid_size", "comm_passes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.gumbel_temperature <= 0:
            raise ValueError(f"gumbel_temperature must be > 0, got {self.gumbel_temperature}")
        channel.check_channel(self.channel_loss, self.channel_delay, self.channel_model, self.channel_burst_length)


@dataclass
class StepOutput:
    """What one forward call (one env step, all B x N agents) returns; shared by every method."""

    action: Tensor
    """(B, N) long: the env action of each agent (meaningless for inactive agents)"""
    log_prob: Tensor
    """(B, N): log-probability of every sampled decision of the agent (action, + gate for IC3Net)"""
    entropy: Tensor
    """(B, N): entropy of those decisions' distributions"""
    probs: Tensor
    """(B, N, A): the action distribution, i.e. the policy fingerprint fp_i^t of Eq. (1)"""
    value: Tensor
    """(B, N): V(o_i^t) of Eq. (7)"""
    adjacency: list
    """one (B, N, N) 0/1 float per communication round: [i, j] = 1 when i received from j (detached)"""
    draws: dict
    """every random quantity of this step (leading B axis, learner.Draws); pass back as `draws` to replay the step"""
    predicted_next_obs: Optional[Tensor] = None
    """(B, N, O): f_obs(o^t, a^t) for Eq. (6) (IntNet only)"""
    intentions: Optional[Tensor] = None
    """(B, N, H, A): the intention set I_i^{t+H} of Eq. (2), fp^{t+H} first (IntNet only)"""
    delivered: Optional[list] = None
    """with a V2V channel (channel.py): per round, the links whose packet arrived (detached); None without"""
    link_usage: Optional[Tensor] = None
    """(B, 2): links used and links possible of the learned graphs, the first with the schedulers' gradient
    (channel.link_usage, for a price on links); None without a learned scheduler"""


# ----------------------------------------------------------------------------------------------
# Small shared helpers (masks, messages, sampling)
# ----------------------------------------------------------------------------------------------
def comm_range_graph(comm_mask: Tensor, active: Tensor) -> Tensor:
    """The links physics allows: within comm range, both agents active, no self link.

    comm_mask (B, N, N) bool (env.comm_mask), active (B, N) bool -> (B, N, N) float 0/1.
    Every graph used by any method is this graph times something, so no message can cross more
    than the comm range or come from (or go to) an inactive agent.
    """
    comm_mask = torch.as_tensor(comm_mask, dtype=torch.bool)
    active = torch.as_tensor(active, dtype=torch.bool)
    n = active.shape[-1]
    not_self = ~torch.eye(n, dtype=torch.bool, device=active.device)
    allowed = comm_mask & active[..., :, None] & active[..., None, :] & not_self
    return allowed.float()


def masked_mean_messages(messages: Tensor, adj: Tensor) -> Tensor:
    """Mean of the messages each agent received: sum_j adj_ij x_j / sum_j adj_ij (zero if none).

    messages (B, N, F), adj (B, N, N) with zero diagonal -> (B, N, F). Used for the fingerprints
    fp_{-i} of Eq. (4) and for CommNet's averaged message.
    """
    counts = adj.sum(-1, keepdim=True).clamp(min=1.0)
    return (adj @ messages) / counts


def sample_categorical(logits: Tensor, drawn=None, greedy: bool = False, key: str = "action"):
    """a ~ pi: one of K options per row of `logits` (..., K), with its log-probability and the entropy.

    Returns (choice (...) long, log_prob (...), entropy (...), probs (..., K)). `drawn` is where the choice
    comes from: the step's learner.Draws (its draw `key`, sampled from torch's global RNG, or the recorded
    one when the step is replayed; choice 17), a recorded choice, or None (a sample; the argmax if greedy).
    """
    log_probs = torch.log_softmax(logits, dim=-1)
    probs = log_probs.exp()
    choice = learner.Draws.of(drawn, greedy, key).choice(key, probs)
    log_prob = log_probs.gather(-1, choice.unsqueeze(-1)).squeeze(-1)
    entropy = -(probs * log_probs).sum(-1)
    return choice, log_prob, entropy, probs


def straight_through_link(logits: Tensor, noise: Tensor, temperature: float = 1.0) -> Tensor:
    """Hard Gumbel-softmax over 2 channels (no link / link), straight-through, as MAGIC.

    logits, noise (..., 2) -> (...) whose VALUE is exactly 0 or 1 (channel 1 wins) and whose gradient
    is that of the soft sample softmax((logits + noise) / tau)[..., 1].
    """
    perturbed = logits + noise
    soft = torch.softmax(perturbed / temperature, dim=-1)[..., 1]
    hard = (perturbed[..., 1] > perturbed[..., 0]).to(soft.dtype)
    # `soft - soft.detach()` is exactly 0 in value, so the link stays exactly binary (unlike hard - soft + soft)
    return hard + (soft - soft.detach())


# ----------------------------------------------------------------------------------------------
# f_enc: observation -> message (§III-B1), shared by all methods
# ----------------------------------------------------------------------------------------------
class ObservationEncoder(nn.Module):
    """f_enc of §III-B1: m_i^t = h_i^t with (h_i^t, c_i^t) = LSTMCell(W o_i^t + b, (h_i^{t-1}, c_i^{t-1})).

    MAGIC's encoder (Linear without activation, then an LSTMCell; choice 1). `embed` and `recur` are exposed
    separately so CommNet/IC3Net can add their message to the LSTM input between the two.
        obs (B, N, O), h, c (B, N, D) -> h, c (B, N, D)
    """

    def __init__(self, obs_dim: int, hid_size: int):
        super().__init__()
        self.embed = nn.Linear(obs_dim, hid_size)
        self.cell = nn.LSTMCell(hid_size, hid_size)

    def recur(self, x: Tensor, h: Tensor, c: Tensor):
        """One LSTM step on embedded inputs x (B, N, D); the cell wants a flat (B*N, D) batch."""
        lead = x.shape[:-1]
        h, c = self.cell(x.reshape(-1, x.shape[-1]), (h.reshape(-1, h.shape[-1]), c.reshape(-1, c.shape[-1])))
        return h.view(*lead, -1), c.view(*lead, -1)

    def forward(self, obs: Tensor, h: Tensor, c: Tensor):
        return self.recur(self.embed(obs), h, c)


# ----------------------------------------------------------------------------------------------
# Eq. (5): graph attention
# ----------------------------------------------------------------------------------------------
def project(h: Tensor, W: Tensor) -> Tensor:
    """W h of Eq. (5) for every node and head: h (..., [1,] N, F_in) @ W (..., F_in, F_out).

    GATLayer's K heads share their input (a head axis of size 1 on h, K on W): their K projections
    are then one (rows, F_in) @ (F_in, K * F_out) matrix product instead of B * K products of N rows
    each (the same sums, rounded differently; batched products of a few rows cost far more than their
    arithmetic on a CPU)."""
    if h.dim() >= 3 and h.shape[-3] == 1 and W.dim() == 3:
        k, f_in, f_out = W.shape
        flat = h.squeeze(-3) @ W.transpose(0, 1).reshape(f_in, k * f_out)      # (..., N, K * F_out)
        return flat.unflatten(-1, (k, f_out)).transpose(-3, -2)               # (..., K, N, F_out)
    return h @ W


def gat_attention(h: Tensor, W: Tensor, a: Tensor, adj: Tensor):
    """Eq. (5): one graph-attention head.

        e_ij     = LeakyReLU_0.2( a^T [W h_i || W h_j] )
        alpha_ij = exp(e_ij) / sum_{k in N(i) u {i}} exp(e_ik)      for j in N(i) u {i}, else 0
        h'_i     = sum_{j in N(i) u {i}} alpha_ij W h_j              (no activation here)

    h   (..., N, F_in)    node features
    W   (..., F_in, F_out)
    a   (..., 2 * F_out)  first half multiplies W h_i (receiver), second half W h_j (sender)
    adj (..., N, N)       adj[i, j] = 1 when i receives from j; the diagonal is ignored (i always included)
    ->  h_prime (..., N, F_out), alpha (..., N, N)
    Leading axes broadcast (GATLayer uses one for the heads).
    """
    Wh = project(h, W)                                        # (..., N, F_out)
    f_out = W.shape[-1]
    # a^T [W h_i || W h_j] = a_recv . W h_i + a_send . W h_j, computed once per node instead of per pair
    # (as products summed over the features: a matrix product of one column would be a tiny GEMM per head)
    a_recv, a_send = a[..., None, :f_out], a[..., None, f_out:]
    score_recv = (Wh * a_recv).sum(-1, keepdim=True)          # (..., N, 1)
    score_send = (Wh * a_send).sum(-1, keepdim=True)          # (..., N, 1)
    e = F.leaky_relu(score_recv + score_send.transpose(-1, -2), negative_slope=0.2)   # (..., N, N): e_ij
    alpha = neighbourhood_softmax(e, adj)                     # alpha_ij (choices 12, 13)
    return alpha @ Wh, alpha


def neighbourhood_softmax(e: Tensor, adj: Tensor) -> Tensor:
    """alpha_ij of Eq. (5): softmax of the scores e_ij over j in N(i) u {i}. e, adj (..., N, N) -> (..., N, N).

    Written as adj_ij * exp(min(e_ij - max_{k in N(i) u {i}} e_ik, 0)) / sum_k (same): for a 0/1 graph exactly
    Eq. (5), and differentiable in adj, so a straight-through graph's gradient reaches the scheduler (choice 13).
    """
    eye = torch.eye(e.shape[-1], dtype=torch.bool, device=e.device)
    weight = torch.where(eye, 1.0, adj.to(e.dtype))           # N(i) u {i}: self always included (choice 12)
    # The shift is the neighbours' maximum (finite: i is always there), so e - shift <= 0 on every neighbour and
    # the clamp only touches non-neighbours (weight 0): their values stay 0, and the gradient a closed link
    # sends to the scheduler stays bounded (|d alpha / d adj| <= 1) however high its score.
    shift = e.masked_fill(weight <= 0, float("-inf")).amax(dim=-1, keepdim=True).detach()
    numer = weight * torch.exp((e - shift).clamp(max=0.0))
    return numer / numer.sum(dim=-1, keepdim=True)


class GATLayer(nn.Module):
    """Multi-head GAT built on gat_attention (Eq. 5), MAGIC's GraphAttention without dropout.

    Heads are concatenated (round 1: gat_num_heads x gat_hid_size) or averaged (round 2 and the
    scheduler's encoder); a bias is added after aggregation (MAGIC).
        x (B, N, F_in), adj (B, N, N) -> out (B, N, K*F_out or F_out), alpha (B, K, N, N)
    """

    def __init__(self, in_size: int, out_size: int, num_heads: int, average: bool):
        super().__init__()
        self.average = average
        self.W = nn.Parameter(torch.empty(num_heads, in_size, out_size))
        self.a = nn.Parameter(torch.empty(num_heads, 2 * out_size))
        self.bias = nn.Parameter(torch.zeros(out_size if average else num_heads * out_size))
        # MAGIC's init: xavier_normal (relu gain) of its (F_in, K*F_out) W and (K, F_out, 1) a tensors
        gain = nn.init.calculate_gain("relu")
        nn.init.normal_(self.W, std=gain * math.sqrt(2.0 / (in_size + num_heads * out_size)))
        nn.init.normal_(self.a, std=gain * math.sqrt(2.0 / (out_size + num_heads)))

    def forward(self, x: Tensor, adj: Tensor):
        # one gat_attention call for all K heads: a head axis K is inserted before the agent axis
        heads, alpha = gat_attention(x.unsqueeze(-3), self.W, self.a, adj.unsqueeze(-3))  # (B, K, N, F_out)
        return self.combine_heads(heads), alpha

    def combine_heads(self, heads: Tensor) -> Tensor:
        """(B, K, N, F_out) -> (B, N, K*F_out) concatenated, head-major per agent, or (B, N, F_out) averaged; + bias."""
        if self.average:
            out = heads.mean(dim=-3)
        else:
            out = heads.transpose(-3, -2).flatten(-2)
        return out + self.bias


# ----------------------------------------------------------------------------------------------
# §III-B3: communication scheduler (MAGIC's sub-scheduler)
# ----------------------------------------------------------------------------------------------
class CommScheduler(nn.Module):
    """§III-B3: one learned directed graph G^t per communication step (MAGIC's sub-schedulers).

    z = GAT encoder of the messages over the complete graph within range (4 heads averaged, size 32);
    for every ordered pair (i, j) an MLP reads [z_i, z_j] and gives 2 logits; a hard Gumbel-softmax
    (straight-through) picks G_ij = channel 1; G is multiplied by the allowed graph (range x active).
        messages (B, N, D), allowed (B, N, N) -> list of n_graphs (B, N, N) 0/1 graphs, draws
    Draw keys (learner.Draws): "gumbel_1", "gumbel_2", ... each (B, N, N, 2) Gumbel(0, 1) noise (zeros when greedy).
    """

    def __init__(self, hid_size: int, encoder_out_size: int, encoder_num_heads: int, n_graphs: int,
                 temperature: float = 1.0):
        super().__init__()
        self.temperature = temperature
        self.encoder = GATLayer(hid_size, encoder_out_size, encoder_num_heads, average=True)
        z, hidden = encoder_out_size, max(encoder_out_size // 2, 1)
        # MAGIC's sub-scheduler MLP with a GAT encoder: 2z -> z/2 -> z/2 -> 2
        self.pair_mlps = nn.ModuleList(
            nn.Sequential(nn.Linear(2 * z, hidden), nn.ReLU(),
                          nn.Linear(hidden, hidden), nn.ReLU(),
                          nn.Linear(hidden, 2))
            for _ in range(n_graphs)
        )

    @staticmethod
    def pair_logits(mlp: nn.Sequential, z: Tensor) -> Tensor:
        """mlp([z_i, z_j]) for every ordered pair (i, j): (B, N, F) -> (B, N, N, 2).

        The first Linear on a concatenation splits into W_recv z_i + W_send z_j + b, so it is applied
        per agent and broadcast over pairs instead of building the (B, N, N, 2F) input.
        """
        first = mlp[0]
        f = z.shape[-1]
        recv = z @ first.weight[:, :f].T                       # (B, N, hidden)
        send = z @ first.weight[:, f:].T + first.bias          # (B, N, hidden)
        pre = recv[..., :, None, :] + send[..., None, :, :]    # (B, N, N, hidden): [i, j] = W [z_i || z_j] + b
        return mlp[1:](pre)

    def forward(self, messages: Tensor, allowed: Tensor, draws=None, greedy: bool = False):
        """draws: the step's learner.Draws, or a recorded out.draws to replay, or None (fresh noise)."""
        rng = learner.Draws.of(draws, greedy)                  # where the Gumbel noise comes from (choice 17)
        z, _ = self.encoder(messages, allowed)                 # MAGIC's gat_encoder, all links in range (choice 11)
        graphs = []
        for k, mlp in enumerate(self.pair_mlps, start=1):      # one sub-scheduler per communication step
            logits = self.pair_logits(mlp, z)
            noise = rng.gumbel(f"gumbel_{k}", logits)          # (B, N, N, 2) Gumbel(0, 1)
            # never a link outside range or to/from an inactive agent; the diagonal is 0 here (choice 12)
            graphs.append(straight_through_link(logits, noise, self.temperature) * allowed)
        return graphs, rng.taken


# ----------------------------------------------------------------------------------------------
# f_obs: observation predictor (Eq. 4, trained by Eq. 6)
# ----------------------------------------------------------------------------------------------
class ObservationPredictor(nn.Module):
    """f_obs of Eq. (4): o_hat_i^{next} = o_i + MLP([o_i, own action distribution, others' mean distribution]).

    In the recursion the distributions are fingerprints (Eq. 4); for Eq. (6) they are the one-hot
    actions actually taken (teacher forcing). Works in the env's normalised observation space.
        obs (B, N, O), own (B, N, A), others (B, N, A) -> (B, N, O)
    """

    def __init__(self, obs_dim: int, n_actions: int, hid_size: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim + 2 * n_actions, hid_size), nn.ReLU(),
            nn.Linear(hid_size, hid_size), nn.ReLU(),
            nn.Linear(hid_size, obs_dim),
        )
        # residual form starts as "the next observation equals this one", a strong baseline for 1-step LiDAR (choice 4)
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, obs: Tensor, own: Tensor, others: Tensor) -> Tensor:
        return obs + self.net(torch.cat([obs, own, others], dim=-1))  # [o_i, own, others] -> o_i + delta (choice 4)


class PolicyValueHeads(nn.Module):
    """Fig. 2: policy and value as independent linear layers on the agent's features.

        features (B, N, F) -> logits (B, N, A), value (B, N)
    IntNet/MAGIC use features = cat(h, comm); CommNet/IC3Net/No-Comm use h (their messages enter the LSTM).
    """

    def __init__(self, in_size: int, n_actions: int):
        super().__init__()
        self.policy = nn.Linear(in_size, n_actions)
        self.value = nn.Linear(in_size, 1)

    def forward(self, features: Tensor):
        return self.policy(features), self.value(features).squeeze(-1)


# ----------------------------------------------------------------------------------------------
# IntNet
# ----------------------------------------------------------------------------------------------
class IntNet(nn.Module):
    """IntNet (§III-B, Fig. 2): MAGIC plus policy fingerprints (Eq. 1) and shared intentions (Eqs. 2-4).

    One step, all B x N agents at once:
      1. f_enc: m_i^t = h_i^t                                           (ObservationEncoder)
      2. schedulers: G1, G2 within range and among active agents         (CommScheduler, §III-B3)
      3. round 1 on G1: node feature [m_i, fp_i^{t-1}], 4 heads x 32, ELU (GATLayer, Eq. 5)
      4. intentions I_i^{t+H}: H recursive f_obs predictions             (predict_intentions, Eqs. 2-4)
      5. round 2 on G2: node feature [round-1 output, flatten(I_i)], 1 head -> D
      6. heads on cat(h_i, comm_i): action distribution (= fp_i^t, Eq. 1) and value
      7. f_obs(o^t, a^t) for Eq. (6)

    State: {"h", "c": (B, N, D) LSTM, "fingerprint": (B, N, A) fp^{t-1}} (+ "channel_*" with a V2V channel).
    Draws: {"action": (B, N), "gumbel_1", "gumbel_2": (B, N, N, 2)} (no Gumbel keys without scheduler;
    + "channel_u" (B, N, N) with a lossy channel).
    Every message crosses the step's `link` (channel.py): the paper's instant delivery, or a V2V channel
    (cfg.channel_*, off by default) whose rounds, the imagined ones included, read the delivered links and
    the senders' old content.
    """

    reward_type = "team"  # cooperative game (§III-D): every agent is trained on the team reward

    def __init__(self, obs_dim: int, n_actions: int, cfg: Optional[IntNetConfig] = None):
        super().__init__()
        cfg = cfg if cfg is not None else IntNetConfig()
        self.cfg, self.obs_dim, self.n_actions = cfg, obs_dim, n_actions
        D, A, H = cfg.enc_hid_size, n_actions, cfg.horizon
        self.encoder = ObservationEncoder(obs_dim, D)
        self.scheduler = (CommScheduler(D, cfg.gat_encoder_out_size, cfg.gat_encoder_num_heads, n_graphs=2,
                                        temperature=cfg.gumbel_temperature) if cfg.use_scheduler else None)
        self.round1 = GATLayer(D + A, cfg.gat_hid_size, cfg.gat_num_heads, average=False)
        self.round2 = GATLayer(cfg.gat_num_heads * cfg.gat_hid_size + H * A, D, cfg.gat_num_heads_out, average=True)
        self.obs_predictor = ObservationPredictor(obs_dim, A, cfg.obs_predictor_hid_size)
        self.heads = PolicyValueHeads(2 * D, A)
        self.channel = channel.make_channel(cfg, self.payload_layout())

    def initial_state(self, batch_size: int, n_agents: int) -> dict:
        D, A = self.cfg.enc_hid_size, self.n_actions
        zeros = torch.zeros(batch_size, n_agents, D)
        return {"h": zeros, "c": zeros.clone(),
                # Eq. (1) at t = 0: no previous decision, so the uniform distribution (choice 2)
                "fingerprint": torch.full((batch_size, n_agents, A), 1.0 / A),
                **self.channel.initial_state(batch_size, n_agents)}    # {} without a channel

    # -- the two communication rounds, used by the real step and by every imagined step ---------
    # `link` is the step's channel (channel.INSTANT: the paper's), `names` the payload names of what is sent
    def _round1(self, messages: Tensor, fingerprint: Tensor, graph: Tensor, link: channel.Link = channel.INSTANT,
                names: tuple = ("message", "fingerprint")) -> Tensor:
        """First communication step: [m_i, fp_i^{t-1}] over G1 (Eq. 1 + Eq. 5). -> (B, N, K*gat_hid)"""
        # the fingerprint rides with m_i (choice 3)
        out, _ = link.attend(self.round1, {names[0]: messages, names[1]: fingerprint}, graph)
        return F.elu(out)                                      # ELU after round 1, as MAGIC (choice 14)

    def _round2(self, round1_out: Tensor, intentions: Tensor, graph: Tensor, active: Tensor,
                link: channel.Link = channel.INSTANT, names: tuple = ("round1_out", "intentions")) -> Tensor:
        """Second communication step: [round-1 output, flatten(I_i)] over G2 (Eq. 2 + Eq. 5). -> (B, N, D)"""
        out, _ = link.attend(self.round2, {names[0]: round1_out, names[1]: intentions.flatten(-2)}, graph)
        return out * active[..., None].to(out.dtype)  # an inactive agent receives nothing (MAGIC)

    def predict_intentions(self, obs: Tensor, h: Tensor, c: Tensor, fingerprint: Tensor, graph1: Tensor,
                           graph2: Tensor, active: Tensor, horizon: Optional[int] = None,
                           link: channel.Link = channel.INSTANT) -> Tensor:
        """Eqs. (2)-(4): the intention set I_i^{t+H}, for all agents jointly.

            o_hat^{t+1}   = f_obs(o^t,         fp^{t-1})                         Eq. (4), h = 1
            o_hat^{t+h}   = f_obs(o_hat^{t+h-1}, fp^{t+h-1})                     Eq. (4), h > 1
            fp^{t+h}      = pi(. | o_hat^{t+h}, m_{-i}^{t+h})                    Eq. (3)
            I_i^{t+H}     = [fp^{t+H}; ...; fp^{t+1}]                            Eq. (2)

        Every agent's fp^{t+h} is computed before any fp^{t+h+1}, so each recursion step sees the others'
        latest predicted fingerprints (through graph1, the round-1 graph that carries fingerprints).
        obs (B, N, O); h, c (B, N, D) = this step's LSTM state; fingerprint (B, N, A) = fp^{t-1};
        graph1, graph2 (B, N, N); active (B, N) -> (B, N, H, A). `horizon` defaults to cfg.horizon.
        link: the step's channel (the paper's instant one by default); the imagined messages cross it too
        (channel.py choice 4), under the payload names of payload_layout.
        """
        H = self.cfg.horizon if horizon is None else horizon
        # at imagined steps the round-2 intention slot is empty: they are what is being computed (choice 7)
        no_intentions = obs.new_zeros(*obs.shape[:-1], self.cfg.horizon, self.n_actions)
        predicted_obs, fp = obs, fingerprint                  # h = 1 starts from o^t and fp^{t-1} (choice 6)
        future = []
        for k in range(1, H + 1):  # the recursion of Eq. (4); each pass handles every agent of every episode
            fp_name = "fingerprint" if k == 1 else f"imagined{k}_fingerprint"  # fp^{t-1} is round 1's
            # fp_{-i}: only the fingerprints i received (choice 5)
            others_fp = masked_mean_messages(link.value(fp_name, fp), graph1)
            # Eq. (4); detached so L_AC does not train f_obs, which Eq. (6) alone trains (choice 9)
            predicted_obs = self.obs_predictor(predicted_obs, fp, others_fp).detach()
            h, c = self.encoder(predicted_obs, h, c)           # imagined message m_hat^{t+h}, never stored
            round1_out = self._round1(h, fp, graph1, link, (f"imagined{k}_message", fp_name))
            # (the empty intention slot, named None, is not sent)
            comm = self._round2(round1_out, no_intentions, graph2, active, link, (f"imagined{k}_round1_out", None))
            fp = torch.softmax(self.heads.policy(torch.cat([h, comm], dim=-1)), dim=-1)  # Eq. (3)
            future.append(fp)
        return torch.stack(future[::-1], dim=-2)               # Eq. (2) order: fp^{t+H} first (choice 8)

    def forward(self, obs: Tensor, state: dict, comm_mask: Tensor, active: Tensor,
                draws: Optional[dict] = None, greedy: bool = False):
        """One env step of IntNet for B episodes x N agents.

        obs (B, N, O) float; state from initial_state / the previous call; comm_mask (B, N, N) bool;
        active (B, N) bool; draws: replay an earlier out.draws; greedy: argmax actions, no Gumbel noise.
        -> (StepOutput, new_state)
        """
        active = torch.as_tensor(active, dtype=torch.bool)
        allowed = comm_range_graph(comm_mask, active)           # (B, N, N): range x active, no self
        rng = learner.Draws(draws, greedy)                      # the step's random draws, fresh or replayed (choice 17)

        # 1. f_enc (§III-B1): the message is the new hidden state
        h, c = self.encoder(obs, state["h"], state["c"])
        fp_prev = state["fingerprint"]                         # fp^{t-1}, Eq. (1)

        # 2. one learned graph per communication step (§III-B3), or all links in range (Table III)
        if self.scheduler is not None:
            (graph1, graph2), _ = self.scheduler(h, allowed, rng)
            usage = channel.link_usage([graph1, graph2], allowed)   # for a price on links (choice 18)
        else:
            graph1 = graph2 = allowed
            usage = None

        scheduled = [graph1.detach(), graph2.detach()]      # what is sent (graph density, bytes)
        link = self.channel.begin(state, active, rng.recorded)  # the step's channel: channel.INSTANT when off
        graph1, graph2 = link.deliver(graph1), link.deliver(graph2)

        # 3-5. round 1 (messages + fingerprints), intentions, round 2 (intentions)
        round1_out = self._round1(h, fp_prev, graph1, link)
        intentions = self.predict_intentions(obs, h, c, fp_prev, graph1, graph2, active, link=link)
        comm = self._round2(round1_out, intentions, graph2, active, link)

        # 6. policy and value heads (Fig. 2); the action distribution is the next fingerprint (Eq. 1)
        logits, value = self.heads(torch.cat([h, comm], dim=-1))   # choice 15
        action, log_prob, entropy, probs = sample_categorical(logits, rng)

        # 7. Eq. (6) input: f_obs(o^t, a^t) with the real actions in place of the fingerprints (choice 10)
        taken = F.one_hot(action, self.n_actions).to(obs.dtype)
        # (graph1 is the delivered graph: f_obs learns from the senders it will hear; the actions are this step's,
        # a teacher-forced target of what happened, not a message, so a delayed channel does not age them)
        predicted_next_obs = self.obs_predictor(obs, taken, masked_mean_messages(taken, graph1.detach()))

        new_state, new_draws = link.finish({"h": h, "c": c, "fingerprint": probs}, rng.taken)
        out = StepOutput(action=action, log_prob=log_prob, entropy=entropy, probs=probs, value=value,
                         adjacency=scheduled, draws=new_draws, predicted_next_obs=predicted_next_obs,
                         intentions=intentions, link_usage=usage, delivered=link.delivered([graph1, graph2]))
        return out, new_state

    # -- beyond the paper: what one agent puts on the air (channel.py counts it, and ages it) ----
    def payload_layout(self) -> list:
        """What one agent sends per step: [(round, adjacency index, {part: float32 count})] (channel.py).

        Rounds 1-2 of Eqs. (1)-(2) and, per imagined step t+k of Eqs. (2)-(4), the imagined message
        (+ fingerprint fp^{t+k-1}; at k = 1 it is fp^{t-1}, already sent in round 1) and the imagined
        round-1 output, over the same two graphs (channel.py choice 4). The names are those the rounds send."""
        D, A, H = self.cfg.enc_hid_size, self.n_actions, self.cfg.horizon
        round1_out = self.cfg.gat_num_heads * self.cfg.gat_hid_size
        layout = [("round 1", 0, {"message": D, "fingerprint": A}),
                  ("round 2", 1, {"round1_out": round1_out, "intentions": H * A})]
        for k in range(1, H + 1):
            layout.append((f"imagined t+{k}, round 1", 0, {f"imagined{k}_message": D,
                                                           **({f"imagined{k}_fingerprint": A} if k > 1 else {})}))
            layout.append((f"imagined t+{k}, round 2", 1, {f"imagined{k}_round1_out": round1_out}))
        return layout


# ----------------------------------------------------------------------------------------------
# Losses of §III-C (used by train.py for every method)
# ----------------------------------------------------------------------------------------------
def discounted_returns(rewards: Tensor, mask: Tensor, gamma: float, ends: Optional[Tensor] = None) -> Tensor:
    """Monte-Carlo returns R_t = r_t + gamma * R_{t+1}, computed backwards in time.

    rewards, mask (B, T, N); mask = 1 while the agent's episode runs. R_t is 0 where mask is 0, so a
    return never reaches past the end of an episode (or past an agent's own end, if the mask says so).
    ends (B, T) bool, optional: step t is the last of an episode, and R_t = r_t there (a row may
    then hold episodes back to back, as the trainer's streams do); without it each row b must be
    one episode, or episodes separated by at least one masked step.
    -> (B, T, N)
    """
    mask = mask.to(rewards.dtype)
    cont = torch.ones_like(rewards[:, :, 0]) if ends is None else 1.0 - ends.to(rewards.dtype)  # (B, T)
    returns = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[:, 0])
    for t in range(rewards.shape[1] - 1, -1, -1):              # a loop over time, as MAGIC's trainer
        running = mask[:, t] * (rewards[:, t] + gamma * cont[:, t, None] * running)
        returns[:, t] = running
    return returns


def standardized_advantage(advantage: Tensor, mask: Tensor) -> Tensor:
    """(A - mean) / (std + 1e-8) over the masked (acting) agent-steps (train.py --advantage-norm; not in the paper):
    the normalisation of actor_critic_loss and of train.ppo_update."""
    keep = mask.bool()
    mean = advantage[keep].mean() if keep.any() else advantage.new_zeros(())
    std = advantage[keep].std() if keep.sum() > 1 else advantage.new_ones(())
    return (advantage - mean) / (std + 1e-8)


def actor_critic_loss(log_prob: Tensor, value: Tensor, returns: Tensor, mask: Tensor, value_coeff: float,
                      normalize_advantage: bool = False, per: str = "env-steps") -> Tensor:
    """Eq. (7): L_AC = -sum A log pi(a|o, m) + lambda * sum (R - V)^2, with A = R - V (V detached).

    All inputs (B, T, N) (any matching shape whose last axis is agents); sums over active agent-steps,
    divided by (per):
      "env-steps"    the number of env steps (a (b, t) with any active agent), as MAGIC/IC3Net normalise
                     their gradients (choice 16; train.py --loss-scale env-steps, --table-v);
      "agent-steps"  the number of active agent-steps: a mean per acting CAV, the scale of the entropy
                     bonus and of PPO's losses, so that no term's weight changes with the CAV count
                     (train.py's default; not in the paper). -> scalar.

    normalize_advantage (not in the paper, nor in IC3Net/MAGIC; train.py --advantage-norm): A is
    standardised over the batch's active agent-steps, (A - mean) / (std + 1e-8), as PPO/A2C
    implementations do. Without it, while the critic lags behind returns that are all positive
    (every reward here is in [0, 1]), A > 0 for almost every action taken, and each update makes
    the actions already most frequent more frequent still: the policy collapses onto one action.
    """
    mask = mask.to(value.dtype)
    advantage = (returns - value).detach()                     # A = R - V, V detached (choice 16)
    if normalize_advantage:
        advantage = standardized_advantage(advantage, mask)
    policy_loss = -(advantage * log_prob * mask).sum()
    value_loss = ((value - returns).pow(2) * mask).sum()
    if per == "env-steps":
        count = (mask.sum(-1) > 0).sum().clamp(min=1)         # per env step, as MAGIC/IC3Net (choice 16)
    elif per == "agent-steps":
        count = mask.sum().clamp(min=1)                        # per acting agent-step
    else:
        raise ValueError(f"per must be 'env-steps' or 'agent-steps', got {per!r}")
    return (policy_loss + value_coeff * value_loss) / count


def obs_prediction_loss(predicted: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Eq. (6): L_obs = 1/M sum_i (o_i^{t+1} - o_hat_i^{t+1})^2 over the M valid samples.

    predicted, target (..., O); mask (...) bool/float, 1 where a real next observation exists.
    Mean over valid samples and observation features. -> scalar.
    """
    mask = mask.to(predicted.dtype)
    squared = (predicted - target).pow(2).mean(-1)             # per sample, mean over the O features
    return (squared * mask).sum() / mask.sum().clamp(min=1)
