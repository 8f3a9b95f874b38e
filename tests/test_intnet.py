"""Tests of intnet.py: each asserts a property the paper (Eqs. 1-7, §III-B, Table V) states."""

import math

import pytest
import torch
import torch.nn.functional as F

from intnet import (
    CommScheduler,
    GATLayer,
    IntNet,
    IntNetConfig,
    actor_critic_loss,
    comm_range_graph,
    discounted_returns,
    gat_attention,
    masked_mean_messages,
    obs_prediction_loss,
)
from conftest import full_range, run_steps

O, A = 132, 5  # any observation size works; 5 meta-actions as the env


# ----------------------------------------------------------------------------------------------
# Eq. (5): gat_attention
# ----------------------------------------------------------------------------------------------
def random_graph(N, p=0.5, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(N, N, generator=g) < p).float()


def test_gat_rows_sum_to_one_over_neighbourhood_and_zero_elsewhere():
    torch.manual_seed(0)
    N, F_in, F_out = 6, 7, 3
    h, W, a = torch.randn(N, F_in), torch.randn(F_in, F_out), torch.randn(2 * F_out)
    adj = random_graph(N) * (1 - torch.eye(N))
    _, alpha = gat_attention(h, W, a, adj)
    neighbourhood = (adj + torch.eye(N)) > 0                    # N(i) u {i}
    assert torch.allclose(alpha.sum(-1), torch.ones(N), atol=1e-6)
    assert torch.all(alpha[~neighbourhood] == 0)
    assert torch.all(alpha[neighbourhood] > 0)


def test_gat_hand_computed_three_nodes():
    """Three nodes; W = I; a = [a_recv, a_send] = [0, 0, 1, 0], so e_ij = LeakyReLU(h_j[0]).

    h_0 = (1, 0), h_1 = (-1, 1), h_2 = (1, 1)  ->  e_i0 = 1, e_i1 = LeakyReLU(-1) = -0.2, e_i2 = 1.
    Node 0 hears node 1; node 1 hears nobody; node 2 hears nodes 0 and 1.
      alpha_0 = [e^1, e^-0.2, 0] / (e^1 + e^-0.2)
      alpha_1 = [0, 1, 0]
      alpha_2 = [e^1, e^-0.2, e^1] / (2 e^1 + e^-0.2)
    """
    h = torch.tensor([[1.0, 0.0], [-1.0, 1.0], [1.0, 1.0]])
    W = torch.eye(2)
    a = torch.tensor([0.0, 0.0, 1.0, 0.0])
    adj = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    e1, em = math.exp(1.0), math.exp(-0.2)
    expected_alpha = torch.tensor([
        [e1 / (e1 + em), em / (e1 + em), 0.0],
        [0.0, 1.0, 0.0],
        [e1 / (2 * e1 + em), em / (2 * e1 + em), e1 / (2 * e1 + em)],
    ])
    h_prime, alpha = gat_attention(h, W, a, adj)
    assert torch.allclose(alpha, expected_alpha, atol=1e-6)
    # h'_i = sum_j alpha_ij W h_j, e.g. h'_1 = h_1 (only itself), no activation (negative entries survive)
    assert torch.allclose(h_prime, expected_alpha @ h, atol=1e-6)
    assert torch.allclose(h_prime[1], torch.tensor([-1.0, 1.0]))


def test_gat_output_is_alpha_times_hW():
    torch.manual_seed(1)
    N, F_in, F_out = 5, 4, 6
    h, W, a = torch.randn(N, F_in), torch.randn(F_in, F_out), torch.randn(2 * F_out)
    adj = random_graph(N, seed=1)
    h_prime, alpha = gat_attention(h, W, a, adj)
    assert torch.allclose(h_prime, alpha @ (h @ W), atol=1e-6)


def standard_gat_reference(h, W, a, adj, slope=0.2):
    """An independent, textbook GAT head (Velickovic et al. 2018), node by node, in float64."""
    h, W, a = h.double(), W.double(), a.double()
    N = h.shape[0]
    Wh = [W.T @ h[i] for i in range(N)]
    out = torch.zeros(N, W.shape[1], dtype=torch.float64)
    alpha = torch.zeros(N, N, dtype=torch.float64)
    for i in range(N):
        neighbours = [j for j in range(N) if j == i or adj[i, j] > 0]
        scores = {}
        for j in neighbours:
            s = torch.dot(a, torch.cat([Wh[i], Wh[j]])).item()
            scores[j] = s if s > 0 else slope * s
        z = sum(math.exp(s) for s in scores.values())
        for j in neighbours:
            alpha[i, j] = math.exp(scores[j]) / z
            out[i] += alpha[i, j] * Wh[j]
    return out, alpha


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gat_matches_independent_standard_gat(seed):
    torch.manual_seed(seed)
    N, F_in, F_out = 7, 5, 4
    h, W, a = torch.randn(N, F_in), torch.randn(F_in, F_out), torch.randn(2 * F_out)
    adj = random_graph(N, p=0.4, seed=seed)
    h_prime, alpha = gat_attention(h, W, a, adj)
    ref_out, ref_alpha = standard_gat_reference(h, W, a, adj)
    assert torch.allclose(alpha.double(), ref_alpha, atol=1e-5)
    assert torch.allclose(h_prime.double(), ref_out, atol=1e-5)


def test_gat_gradient_to_a_closed_link_is_bounded():
    """A closed link whose sender scores far above every open one gets a bounded straight-through gradient."""
    torch.manual_seed(0)
    h = torch.randn(3, 4)
    W = torch.randn(4, 2)
    a = torch.tensor([0.0, 0.0, 50.0, 50.0])                 # node scores dominated by the sender's W h_j
    h[2] = 10.0 * torch.sign(W.sum(1))                       # node 2 scores highest by far
    adj = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]], requires_grad=True)
    _, alpha = gat_attention(h, W, a, adj)
    alpha[0, 2].backward()
    assert alpha[0, 2].item() == 0.0                         # closed: exactly no weight (Eq. 5)
    assert 0.0 < adj.grad[0, 2].item() <= 1.0                # but a finite, bounded push to open it


def test_gat_leading_batch_axes_and_self_always_included():
    torch.manual_seed(3)
    B, N, F_in, F_out = 3, 4, 5, 2
    h, W, a = torch.randn(B, N, F_in), torch.randn(F_in, F_out), torch.randn(2 * F_out)
    adj = (torch.rand(B, N, N) < 0.5).float()
    batched, alpha = gat_attention(h, W, a, adj)
    for b in range(B):
        single, single_alpha = gat_attention(h[b], W, a, adj[b])
        assert torch.allclose(batched[b], single, atol=1e-6)
        assert torch.allclose(alpha[b], single_alpha, atol=1e-6)
    # the diagonal of adj is ignored: i is always in its own neighbourhood
    no_diag, _ = gat_attention(h, W, a, adj * (1 - torch.eye(N)))
    with_diag, _ = gat_attention(h, W, a, torch.maximum(adj, torch.eye(N)))
    assert torch.allclose(no_diag, with_diag)
    # an isolated node keeps only itself: h'_i = W h_i
    isolated, _ = gat_attention(h, W, a, torch.zeros(B, N, N))
    assert torch.allclose(isolated, h @ W, atol=1e-6)


def test_gat_layer_heads_are_concatenated_or_averaged_calls_of_gat_attention():
    torch.manual_seed(4)
    B, N, F_in, F_out, K = 2, 4, 6, 3, 4
    x, adj = torch.randn(B, N, F_in), (torch.rand(B, N, N) < 0.5).float()
    for average in (False, True):
        layer = GATLayer(F_in, F_out, K, average=average)
        with torch.no_grad():
            layer.bias.normal_()
        out, _ = layer(x, adj)
        per_head = [gat_attention(x, layer.W[k], layer.a[k], adj)[0] for k in range(K)]
        expected = torch.stack(per_head).mean(0) if average else torch.cat(per_head, dim=-1)
        assert torch.allclose(out, expected + layer.bias, atol=1e-6)


# ----------------------------------------------------------------------------------------------
# Config (Table V)
# ----------------------------------------------------------------------------------------------
def test_config_holds_table_v_defaults():
    cfg = IntNetConfig()
    assert (cfg.batch_size, cfg.enc_hid_size, cfg.gat_num_heads, cfg.gat_num_heads_out, cfg.gat_hid_size,
            cfg.gat_encoder_out_size, cfg.gamma, cfg.learning_rate, cfg.value_coeff) == \
        (200, 128, 4, 1, 32, 32, 0.9, 1e-4, 0.01)
    assert cfg.horizon == 2 and cfg.use_scheduler


@pytest.mark.parametrize("horizon", [0, 7, -1])
def test_config_rejects_horizon_outside_1_to_6(horizon):
    with pytest.raises(ValueError, match="horizon"):
        IntNetConfig(horizon=horizon)


# ----------------------------------------------------------------------------------------------
# Eq. (1): fingerprints; Eqs. (2)-(4): intentions
# ----------------------------------------------------------------------------------------------
def test_fingerprints_are_probability_distributions():
    torch.manual_seed(0)
    B, N = 3, 4
    model = IntNet(O, A)
    state = model.initial_state(B, N)
    assert torch.allclose(state["fingerprint"], torch.full((B, N, A), 1 / A))  # fp^{-1}: uniform
    obs, active = torch.randn(B, N, O), torch.ones(B, N, dtype=torch.bool)
    for _ in range(3):
        out, state = model(obs, state, full_range(B, N), active)
        for dist in (out.probs, out.intentions):
            assert torch.all(dist >= 0)
            assert torch.allclose(dist.sum(-1), torch.ones(dist.shape[:-1]), atol=1e-5)
        assert torch.equal(state["fingerprint"], out.probs)   # fp^t becomes next step's fp^{t-1}


def test_round_one_broadcasts_the_previous_fingerprint():
    """Agent 0 hears agent 1's fp^{t-1} when in range, and only then."""
    torch.manual_seed(0)
    B, N = 1, 3
    model = IntNet(O, A, IntNetConfig(use_scheduler=False))
    obs, active = torch.randn(B, N, O), torch.ones(B, N, dtype=torch.bool)
    state = model.initial_state(B, N)
    changed = {k: v.clone() for k, v in state.items()}
    changed["fingerprint"][0, 1] = torch.tensor([1.0, 0, 0, 0, 0])
    cut = full_range(B, N)
    cut[0, :, 1] = cut[0, 1, :] = False                      # agent 1 out of everybody's range
    for mask, should_change in ((full_range(B, N), True), (cut, False)):
        p0 = model(obs, state, mask, active, greedy=True)[0].probs[0, 0]
        p1 = model(obs, changed, mask, active, greedy=True)[0].probs[0, 0]
        assert (not torch.allclose(p0, p1, atol=1e-7)) == should_change


class CallCounter:
    def __init__(self, module):
        self.calls, self.inputs = 0, []
        module.register_forward_hook(self)

    def __call__(self, module, inputs, output):
        self.calls += 1
        self.inputs.append([x.detach().clone() for x in inputs])


@pytest.mark.parametrize("horizon", [1, 2, 3, 4, 5, 6])
def test_intention_set_shape_and_f_obs_called_h_times(horizon):
    torch.manual_seed(0)
    B, N = 2, 4
    model = IntNet(O, A, IntNetConfig(horizon=horizon))
    counter = CallCounter(model.obs_predictor)
    state = model.initial_state(B, N)
    obs, active = torch.randn(B, N, O), torch.ones(B, N, dtype=torch.bool)
    h, c = model.encoder(obs, state["h"], state["c"])
    graph = comm_range_graph(full_range(B, N), active)
    intentions = model.predict_intentions(obs, h, c, state["fingerprint"], graph, graph, active)
    assert intentions.shape == (B, N, horizon, A)
    assert counter.calls == horizon                          # the recursion of Eq. (4): exactly H calls
    out, _ = model(obs, state, full_range(B, N), active)
    assert out.intentions.shape == (B, N, horizon, A)
    assert counter.calls == horizon + horizon + 1            # forward: H recursion calls + 1 for Eq. (6)


def test_intention_set_is_ordered_as_eq2_latest_first():
    """I[..., 0, :] = fp^{t+H}, I[..., H-1, :] = fp^{t+1}: a shorter recursion gives the tail."""
    torch.manual_seed(0)
    B, N, H = 2, 3, 3
    model = IntNet(O, A, IntNetConfig(horizon=H))
    state = model.initial_state(B, N)
    obs, active = torch.randn(B, N, O), torch.ones(B, N, dtype=torch.bool)
    h, c = model.encoder(obs, state["h"], state["c"])
    graph = comm_range_graph(full_range(B, N), active)
    args = (obs, h, c, state["fingerprint"], graph, graph, active)
    full = model.predict_intentions(*args)
    for k in range(1, H + 1):
        first_k = model.predict_intentions(*args, horizon=k)  # [fp^{t+k}, ..., fp^{t+1}]
        assert torch.allclose(full[:, :, H - k:], first_k, atol=1e-6)


def test_recursion_feeds_each_agent_the_others_predicted_fingerprints():
    """Eq. (4): step h = 1 gets fp_{-i}^{t-1}; step h = 2 gets the others' fp^{t+1} of the same call."""
    torch.manual_seed(0)
    B, N = 1, 4
    model = IntNet(O, A, IntNetConfig(horizon=2, use_scheduler=False))
    counter = CallCounter(model.obs_predictor)
    comm_mask = full_range(B, N)
    comm_mask[0, 0, 3] = comm_mask[0, 3, 0] = False          # agents 0 and 3 out of range of each other
    active = torch.ones(B, N, dtype=torch.bool)
    state = model.initial_state(B, N)
    state["fingerprint"] = torch.softmax(torch.randn(B, N, A), -1)
    out, _ = model(torch.randn(B, N, O), state, comm_mask, active)
    graph = comm_range_graph(comm_mask, active)
    (obs1, own1, others1), (obs2, own2, others2) = counter.inputs[0], counter.inputs[1]
    assert torch.allclose(own1, state["fingerprint"])
    assert torch.allclose(others1, masked_mean_messages(state["fingerprint"], graph), atol=1e-6)
    fp_next = out.intentions[:, :, -1]                        # fp^{t+1}
    assert torch.allclose(own2, fp_next, atol=1e-6)
    assert torch.allclose(others2[0, 0], fp_next[0, 1:3].mean(0), atol=1e-6)  # agent 0 hears 1 and 2, not 3
    assert torch.allclose(obs2, obs1 + 0)                     # untrained f_obs starts as "no change"


def test_predicted_next_obs_is_f_obs_of_the_real_actions():
    """Eq. (6) is trained with (o^t, a^t): the last f_obs call of forward uses the sampled one-hot actions."""
    torch.manual_seed(0)
    B, N = 2, 4
    model = IntNet(O, A)
    counter = CallCounter(model.obs_predictor)
    obs, active = torch.randn(B, N, O), torch.ones(B, N, dtype=torch.bool)
    out, _ = model(obs, model.initial_state(B, N), full_range(B, N), active)
    taken_obs, own, _ = counter.inputs[-1]
    assert torch.equal(taken_obs, obs)
    assert torch.equal(own, F.one_hot(out.action, A).float())
    assert out.predicted_next_obs.shape == (B, N, O)


def test_f_obs_is_trained_by_eq6_only():
    torch.manual_seed(0)
    B, N = 2, 4
    model = IntNet(O, A)
    obs, active = torch.randn(B, N, O), torch.ones(B, N, dtype=torch.bool)
    out, _ = model(obs, model.initial_state(B, N), full_range(B, N), active)
    mask = torch.ones(B, 1, N)
    ac = actor_critic_loss(out.log_prob[:, None], out.value[:, None], torch.ones(B, 1, N), mask, 0.01)
    ac.backward(retain_graph=True)
    assert all(p.grad is None or torch.all(p.grad == 0) for p in model.obs_predictor.parameters())
    assert model.encoder.embed.weight.grad.abs().sum() > 0
    model.zero_grad(set_to_none=True)
    obs_prediction_loss(out.predicted_next_obs, torch.randn(B, N, O), active).backward()
    trained = {n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert trained and all(n.startswith("obs_predictor.") for n in trained)


# ----------------------------------------------------------------------------------------------
# §III-B3: scheduler
# ----------------------------------------------------------------------------------------------
def test_pair_logits_equal_the_mlp_on_the_concatenation():
    torch.manual_seed(0)
    sched = CommScheduler(16, 8, 2, n_graphs=1)
    z = torch.randn(3, 5, 8)
    pairs = torch.cat([z[:, :, None].expand(-1, -1, 5, -1), z[:, None].expand(-1, 5, -1, -1)], dim=-1)
    assert torch.allclose(sched.pair_logits(sched.pair_mlps[0], z), sched.pair_mlps[0](pairs), atol=1e-5)


def test_scheduler_adjacency_is_binary_and_respects_range_and_active_masks():
    torch.manual_seed(0)
    B, N = 16, 5
    model = IntNet(O, A)
    comm_mask = (torch.rand(B, N, N) < 0.6) & ~torch.eye(N, dtype=torch.bool)
    active = torch.rand(B, N) < 0.8
    out, _ = model(torch.randn(B, N, O), model.initial_state(B, N), comm_mask, active)
    allowed = comm_mask & active[:, :, None] & active[:, None, :]
    assert len(out.adjacency) == 2                            # one learned graph per communication step
    for graph in out.adjacency:
        assert torch.all((graph == 0) | (graph == 1))
        assert torch.all(graph[~allowed] == 0)
        assert torch.all(torch.diagonal(graph, dim1=-2, dim2=-1) == 0)
        assert 0 < graph.sum() < allowed.sum()                 # it does choose (random init, 16 episodes)


def test_scheduler_parameters_receive_gradients():
    torch.manual_seed(0)
    B, N = 4, 4
    model = IntNet(O, A)
    out, _ = model(torch.randn(B, N, O), model.initial_state(B, N), full_range(B, N),
                   torch.ones(B, N, dtype=torch.bool))
    (out.log_prob.sum() + out.value.sum()).backward()
    for name, p in model.scheduler.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_no_scheduler_means_every_link_in_range():
    torch.manual_seed(0)
    B, N = 4, 5
    model = IntNet(O, A, IntNetConfig(use_scheduler=False))
    assert model.scheduler is None
    comm_mask = (torch.rand(B, N, N) < 0.6) & ~torch.eye(N, dtype=torch.bool)
    active = torch.rand(B, N) < 0.8
    out, _ = model(torch.randn(B, N, O), model.initial_state(B, N), comm_mask, active)
    allowed = (comm_mask & active[:, :, None] & active[:, None, :]).float()
    assert all(torch.equal(g, allowed) for g in out.adjacency)
    assert set(out.draws) == {"action"}


# ----------------------------------------------------------------------------------------------
# Masking: an agent outside another's graph has no influence on it
# ----------------------------------------------------------------------------------------------
def pinned_draws(T, B, N, closed_sender):
    """Gumbel draws so large that every link is open except those from `closed_sender` (both rounds)."""
    noise = torch.zeros(B, N, N, 2)
    noise[..., 1] = 1e4
    noise[:, :, closed_sender] = torch.tensor([1e4, 0.0])
    action = torch.zeros(B, N, dtype=torch.long)
    return [{"gumbel_1": noise, "gumbel_2": noise, "action": action} for _ in range(T)]


@pytest.mark.parametrize("case", ["out_of_range", "inactive", "not_scheduled"])
def test_agent_outside_the_graph_has_no_effect(case):
    """Perturbing an out-of-graph agent's observations changes nobody else's outputs, and its gradient is 0.

    "not_scheduled" pins the schedulers' decisions with saturated Gumbel noise (the scheduler reads h_j to
    decide, so the decision itself depends on j). With ordinary noise the straight-through estimator sends a
    small nonzero gradient from an unscheduled in-range sender through the decision (docs/baselines.md); its
    message still never arrives. Out-of-range and inactive agents have no influence with any noise.
    """
    torch.manual_seed(0)
    B, T, N, j = 2, 3, 4, 2
    model = IntNet(O, A)
    comm_mask = full_range(B, N)[:, None].expand(B, T, N, N).clone()
    active = torch.ones(B, T, N, dtype=torch.bool)
    draws = [{"gumbel_1": torch.randn(B, N, N, 2), "gumbel_2": torch.randn(B, N, N, 2),
              "action": torch.randint(A, (B, N))} for _ in range(T)]
    if case == "out_of_range":
        comm_mask[..., j, :] = comm_mask[..., :, j] = False
    elif case == "inactive":
        active[..., j] = False
    else:  # in range and active, but the schedulers close every link from j
        draws = pinned_draws(T, B, N, j)
    others = [i for i in range(N) if i != j]

    def outputs(obs):
        outs = run_steps(model, obs, comm_mask, active, draws)
        return torch.cat([torch.cat([o.probs[:, others].flatten(1), o.value[:, others], o.log_prob[:, others],
                                     o.intentions[:, others].flatten(1), o.predicted_next_obs[:, others].flatten(1)],
                                    dim=1) for o in outs], dim=1)

    obs = torch.randn(B, T, N, O, requires_grad=True)
    base = outputs(obs)
    perturbed = obs.detach().clone()
    perturbed[:, :, j] += 5.0 * torch.randn(B, T, O)
    assert torch.allclose(outputs(perturbed), base, atol=1e-6)
    base.sum().backward()
    assert torch.all(obs.grad[:, :, j] == 0)
    assert obs.grad[:, :, others].abs().sum() > 0
    if case == "not_scheduled":
        outs = run_steps(model, obs.detach(), comm_mask, active, draws)
        assert all(torch.all(g[:, :, j] == 0) and g[:, :, others].sum() > 0 for o in outs for g in o.adjacency)


# ----------------------------------------------------------------------------------------------
# Draws: replay and greedy
# ----------------------------------------------------------------------------------------------
def random_episode(B, T, N, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(B, T, N, O, generator=g)
    comm_mask = (torch.rand(B, T, N, N, generator=g) < 0.7) & ~torch.eye(N, dtype=torch.bool)
    active = torch.ones(B, T, N, dtype=torch.bool)
    active[0, -1, 1] = False
    return obs, comm_mask, active


def test_draws_replay_gives_identical_actions_graphs_and_log_probs():
    torch.manual_seed(0)
    model = IntNet(O, A)
    obs, comm_mask, active = random_episode(3, 4, 4)
    with torch.no_grad():
        first = run_steps(model, obs, comm_mask, active)
    torch.manual_seed(12345)                                  # a different RNG state must not matter
    again = run_steps(model, obs, comm_mask, active, draws=[o.draws for o in first])
    for a, b in zip(first, again):
        assert torch.equal(a.action, b.action)
        assert torch.equal(a.log_prob, b.log_prob.detach())
        assert all(torch.equal(x, y) for x, y in zip(a.adjacency, b.adjacency))
    assert again[-1].log_prob.requires_grad


def test_batched_replay_matches_single_episode_rollouts():
    """What train.py does: roll out at B = 1, then recompute B episodes together from their draws."""
    torch.manual_seed(0)
    model = IntNet(O, A)
    obs, comm_mask, active = random_episode(2, 4, 4, seed=1)
    singles = []
    with torch.no_grad():
        for b in range(2):
            singles.append(run_steps(model, obs[b:b + 1], comm_mask[b:b + 1], active[b:b + 1]))
    draws = [{k: torch.cat([singles[0][t].draws[k], singles[1][t].draws[k]]) for k in singles[0][t].draws}
             for t in range(4)]
    batched = run_steps(model, obs, comm_mask, active, draws=draws)
    for t in range(4):
        for b in range(2):
            assert torch.allclose(batched[t].log_prob[b], singles[b][t].log_prob[0], atol=1e-5)
            assert all(torch.equal(x[b], y[0]) for x, y in zip(batched[t].adjacency, singles[b][t].adjacency))


def test_greedy_is_deterministic_and_noise_free():
    model = IntNet(O, A)
    obs, comm_mask, active = random_episode(2, 3, 4)
    torch.manual_seed(1)
    first = run_steps(model, obs, comm_mask, active, greedy=True)
    torch.manual_seed(2)
    second = run_steps(model, obs, comm_mask, active, greedy=True)
    for a, b in zip(first, second):
        assert torch.equal(a.action, b.action) and torch.equal(a.log_prob, b.log_prob)
        assert torch.equal(a.action, a.probs.argmax(-1))
        assert all(torch.equal(x, y) for x, y in zip(a.adjacency, b.adjacency))
        assert torch.all(a.draws["gumbel_1"] == 0) and torch.all(a.draws["gumbel_2"] == 0)


# ----------------------------------------------------------------------------------------------
# §III-C losses
# ----------------------------------------------------------------------------------------------
def test_discounted_returns_hand_example():
    rewards = torch.tensor([[[1.0, 1.0], [2.0, 1.0], [3.0, 5.0]]])   # (B=1, T=3, N=2)
    mask = torch.tensor([[[1.0, 1.0], [1.0, 1.0], [1.0, 0.0]]])      # agent 1 has finished at t = 2
    R = discounted_returns(rewards, mask, gamma=0.5)
    # agent 0: R_2 = 3, R_1 = 2 + 0.5 * 3 = 3.5, R_0 = 1 + 0.5 * 3.5 = 2.75
    # agent 1: R_2 = 0 (masked; its reward 5 is not counted), R_1 = 1, R_0 = 1 + 0.5 * 1 = 1.5
    assert torch.allclose(R, torch.tensor([[[2.75, 1.5], [3.5, 1.0], [3.0, 0.0]]]))


def test_discounted_returns_reset_between_episodes_of_a_row():
    rewards = torch.tensor([[[1.0], [1.0], [9.0], [1.0]]])
    mask = torch.tensor([[[1.0], [1.0], [0.0], [1.0]]])              # a masked step separates two episodes
    R = discounted_returns(rewards, mask, gamma=0.9)
    assert torch.allclose(R[0, :, 0], torch.tensor([1.9, 1.0, 0.0, 1.0]))


def test_actor_critic_loss_hand_example():
    log_prob = torch.tensor([[[-1.0, -2.0], [-0.5, -3.0]]], requires_grad=True)   # (B=1, T=2, N=2)
    value = torch.tensor([[[1.0, 0.0], [2.0, 1.0]]], requires_grad=True)
    returns = torch.tensor([[[2.0, 1.0], [1.0, 1.0]]])
    mask = torch.tensor([[[1.0, 1.0], [1.0, 0.0]]])
    loss = actor_critic_loss(log_prob, value, returns, mask, value_coeff=0.1)
    # A = R - V = [[1, 1], [-1, (masked)]]
    # policy: -(1 * -1 + 1 * -2 + -1 * -0.5) = 2.5 ; value: (1-2)^2 + (0-1)^2 + (2-1)^2 = 3
    # (2.5 + 0.1 * 3) / 2 env steps = 1.4
    assert torch.isclose(loss, torch.tensor(1.4))
    loss.backward()
    # the advantage is detached: V gets gradient from the value term only, 0.1 * 2 (V - R) / 2
    assert torch.allclose(value.grad, torch.tensor([[[-0.1, -0.1], [0.1, 0.0]]]))
    assert torch.allclose(log_prob.grad, torch.tensor([[[-0.5, -0.5], [0.5, 0.0]]]))


def test_actor_critic_loss_normalised_advantage_hand_example():
    """--advantage-norm: A standardised over the active agent-steps only (the masked one stays out)."""
    log_prob = torch.tensor([[[-1.0, -2.0], [-0.5, -3.0]]], requires_grad=True)
    value = torch.tensor([[[1.0, 0.0], [2.0, 1.0]]])
    returns = torch.tensor([[[2.0, 1.0], [1.0, 1.0]]])
    mask = torch.tensor([[[1.0, 1.0], [1.0, 0.0]]])
    loss = actor_critic_loss(log_prob, value, returns, mask, value_coeff=0.0, normalize_advantage=True)
    # active A = [1, 1, -1] (the masked step excluded), standardised with the sample std
    a = torch.tensor([1.0, 1.0, -1.0])
    a = (a - a.mean()) / (a.std() + 1e-8)
    expected = -(a[0] * -1.0 + a[1] * -2.0 + a[2] * -0.5) / 2
    assert torch.isclose(loss, expected)
    loss.backward()
    assert torch.allclose(log_prob.grad[0, :, :].flatten()[:3], -a / 2)
    assert log_prob.grad[0, 1, 1] == 0.0                           # the masked agent-step gets nothing
    # the masked entry's value (its A would be 0) does not enter the statistics
    value2 = value.clone()
    value2[0, 1, 1] = -100.0
    assert torch.isclose(actor_critic_loss(log_prob, value2, returns, mask, 0.0, normalize_advantage=True), expected)


def test_obs_prediction_loss_is_a_masked_mse():
    predicted = torch.zeros(2, 3)
    target = torch.tensor([[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]])
    assert torch.isclose(obs_prediction_loss(predicted, target, torch.tensor([True, False])), torch.tensor(1.0))
    assert torch.isclose(obs_prediction_loss(predicted, target, torch.tensor([1.0, 1.0])), torch.tensor(2.5))


def test_obs_prediction_loss_falls_when_fitting_fixed_transitions():
    """Eq. (6) from scratch (no pre-training): f_obs learns o^{t+1} = o^t + shift(a^t) from fixed transitions."""
    torch.manual_seed(0)
    B, N, obs_dim = 8, 4, 20
    model = IntNet(obs_dim, A, IntNetConfig(use_scheduler=False))
    obs, actions = torch.randn(B, N, obs_dim), torch.randint(A, (B, N))
    target = obs + 0.5 * torch.randn(A, obs_dim)[actions]
    active = torch.ones(B, N, dtype=torch.bool)
    out, _ = model(obs, model.initial_state(B, N), full_range(B, N), active, draws={"action": actions})
    # forward's Eq. (6) prediction is f_obs on the teacher-forced inputs rebuilt here
    taken = F.one_hot(actions, A).float()
    inputs = (obs, taken, masked_mean_messages(taken, comm_range_graph(full_range(B, N), active)))
    assert torch.allclose(out.predicted_next_obs, model.obs_predictor(*inputs))
    losses = []
    for _ in range(100):  # plain gradient descent (torch.optim would import torch._dynamo: ~1 s)
        loss = obs_prediction_loss(model.obs_predictor(*inputs), target, active)
        model.zero_grad()
        loss.backward()
        with torch.no_grad():
            for p in model.obs_predictor.parameters():
                p -= 1.0 * p.grad
        losses.append(loss.item())
    assert losses[-1] < 0.1 * losses[0]
