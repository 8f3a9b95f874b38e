"""IntNet's own mechanisms (§III-B, Eqs. 1-4), with f_obs's last layer randomised.

An untrained f_obs predicts "no change" (its last layer starts at zero), under which the Eq. (4)
chaining and any leak through f_obs's inputs are invisible. Every test here gives f_obs a random
last layer first, and pins the two learned graphs with saturated Gumbel draws, so each property
is checked on graphs chosen by the test:
  - Eq. (4): step h + 1 of the recursion starts from o_hat^{t+h}, the output of step h;
  - Eq. (2) + round 2: agent j's intentions reach agent i's policy exactly when j is in i's round-2 graph;
  - Eq. (1) + round 1: agent j's fingerprint reaches agent i's policy exactly when j is in i's round-1 graph;
  - nothing of an out-of-range, inactive or unscheduled agent reaches any f_obs input of another agent.
"""

import pytest
import torch

from intnet import IntNet, IntNetConfig, comm_range_graph, masked_mean_messages
from conftest import full_range

O, A = 20, 5  # a small observation size keeps f_obs's effect large relative to its input


def randomised_f_obs(model, seed=0):
    """Give f_obs a random last layer, so that o_hat^{t+1} != o^t and its inputs matter."""
    g = torch.Generator().manual_seed(seed)
    last = model.obs_predictor.net[-1]
    with torch.no_grad():
        last.weight.copy_(0.5 * torch.randn(last.weight.shape, generator=g))
        last.bias.copy_(0.5 * torch.randn(last.bias.shape, generator=g))
    return model


def pinned_draws(graph1, graph2, action):
    """Draws whose saturated Gumbel noise makes the schedulers open exactly the links of graph1 / graph2.

    graph (B, N, N) 0/1; the noise dominates any logit, so the hard decision is the graph itself and the
    straight-through term is exactly 0 in value.
    """
    def noise(graph):
        n = torch.zeros(*graph.shape, 2)
        n[..., 1] = 1e4 * graph
        n[..., 0] = 1e4 * (1 - graph)
        return n
    return {"gumbel_1": noise(graph1), "gumbel_2": noise(graph2), "action": action}


class Recorder:
    """Forward hook that keeps every call's inputs and output (detached copies)."""

    def __init__(self, module):
        self.inputs, self.outputs = [], []
        module.register_forward_hook(self)

    def __call__(self, module, inputs, output):
        self.inputs.append([x.detach().clone() for x in inputs])
        first = output[0] if isinstance(output, tuple) else output
        self.outputs.append(first.detach().clone())


def random_graph(B, N, p, seed):
    g = torch.Generator().manual_seed(seed)
    return ((torch.rand(B, N, N, generator=g) < p) & ~torch.eye(N, dtype=torch.bool)).float()


def influence(policy, N):
    """changed[i, j] = whether agent i's policy moves when agent j is altered; policy(j) -> probs (N, A),
    policy(None) the unaltered one."""
    base = policy(None)
    changed = torch.zeros(N, N, dtype=torch.bool)
    for j in range(N):
        probs = policy(j)
        changed[:, j] = (probs - base).abs().amax(-1) > 1e-6
        # where agent i is not influenced, its policy is not just close but unchanged
        assert torch.allclose(probs[~changed[:, j]], base[~changed[:, j]], atol=1e-7, rtol=0)
    return changed


# ----------------------------------------------------------------------------------------------
# Eq. (4): the recursion chains f_obs
# ----------------------------------------------------------------------------------------------
def test_recursion_feeds_each_prediction_into_the_next_step():
    """Eq. (4): o_hat^{t+1} = f_obs(o^t, fp^{t-1}, fp_{-i}^{t-1}), o_hat^{t+h+1} = f_obs(o_hat^{t+h}, ...);
    each o_hat^{t+h} is also what the imagined encoder step h reads (Eq. 3: pi(. | o_hat^{t+h}, m))."""
    torch.manual_seed(0)
    B, N, H = 2, 3, 3
    model = randomised_f_obs(IntNet(O, A, IntNetConfig(horizon=H, use_scheduler=False)))
    f_obs, encoder = Recorder(model.obs_predictor), Recorder(model.encoder)
    state = model.initial_state(B, N)
    state["fingerprint"] = torch.softmax(torch.randn(B, N, A), -1)
    obs, comm_mask, active = torch.randn(B, N, O), full_range(B, N), torch.ones(B, N, dtype=torch.bool)
    model(obs, state, comm_mask, active)

    def f_obs_by_hand(o, own, others):
        return o + model.obs_predictor.net(torch.cat([o, own, others], dim=-1))

    with torch.no_grad():
        graph = comm_range_graph(comm_mask, active)
        predicted = f_obs_by_hand(obs, state["fingerprint"], masked_mean_messages(state["fingerprint"], graph))
        assert torch.equal(f_obs.inputs[0][0], obs)              # h = 1 starts from the real o^t
        for h in range(1, H + 1):                                 # o_hat^{t+h} for h = 1..H
            assert not torch.allclose(predicted, obs, atol=1e-2)  # the random f_obs does predict a change
            assert torch.allclose(encoder.inputs[h][0], predicted, atol=1e-5)  # imagined step h reads o_hat^{t+h}
            if h < H:
                assert torch.allclose(f_obs.inputs[h][0], predicted, atol=1e-5)  # and step h + 1 starts from it
                _, own, others = f_obs.inputs[h]                  # fingerprints of the recursion (tested elsewhere)
                predicted = f_obs_by_hand(predicted, own, others)
    assert len(f_obs.inputs) == H + 1                             # H recursion steps + Eq. (6)


# ----------------------------------------------------------------------------------------------
# Round 2 carries the intentions (Eq. 2), round 1 the fingerprints (Eq. 1)
# ----------------------------------------------------------------------------------------------
def test_intentions_reach_exactly_the_agents_whose_round_2_graph_holds_the_sender():
    """Replace agent j's intention set I_j: agent i's policy changes iff j -> i is a round-2 link (or i = j).

    The intention set is fixed by the test (predict_intentions replaced), round 1 is fully connected and
    round 2 is a random graph, so a model that sent the intentions over the round-1 graph, or dropped them,
    fails."""
    torch.manual_seed(0)
    N, H = 5, 2
    model = randomised_f_obs(IntNet(O, A, IntNetConfig(horizon=H)))
    graph1, graph2 = full_range(1, N).float(), random_graph(1, N, 0.4, seed=3)
    assert 0 < graph2.sum() < graph1.sum()
    draws = pinned_draws(graph1, graph2, torch.zeros(1, N, dtype=torch.long))
    intentions = torch.softmax(torch.randn(1, N, H, A), -1)
    obs, state = torch.randn(1, N, O), model.initial_state(1, N)

    comm_mask, active = full_range(1, N), torch.ones(1, N, dtype=torch.bool)

    def policy(j):
        given = intentions.clone()
        if j is not None:
            given[0, j] = torch.softmax(3 * torch.randn(H, A), -1)
        model.predict_intentions = lambda *args, **kwargs: given   # the intention set, chosen by the test
        return model(obs, state, comm_mask, active, draws=draws)[0].probs[0]

    changed = influence(policy, N)
    expected = (graph2[0] + torch.eye(N)) > 0                     # round 2 sums over N(i) u {i} (Eq. 5)
    assert torch.equal(changed, expected)


def test_fingerprints_reach_exactly_the_agents_whose_round_1_graph_holds_the_sender():
    """Replace agent j's previous fingerprint fp_j^{t-1}: agent i's policy changes iff j -> i is a round-1
    link (or i = j).

    The intentions are held fixed (their own dependence on the fingerprints goes through f_obs, tested
    below) and the round-2 graph is empty, so round 1 is the only path from j to i."""
    torch.manual_seed(1)
    N, H = 5, 2
    model = randomised_f_obs(IntNet(O, A, IntNetConfig(horizon=H)))
    graph1, graph2 = random_graph(1, N, 0.4, seed=4), torch.zeros(1, N, N)
    assert 0 < graph1.sum() < N * (N - 1)
    draws = pinned_draws(graph1, graph2, torch.zeros(1, N, dtype=torch.long))
    obs, state = torch.randn(1, N, O), model.initial_state(1, N)
    state["fingerprint"] = torch.softmax(torch.randn(1, N, A), -1)
    intentions = torch.softmax(torch.randn(1, N, H, A), -1)
    model.predict_intentions = lambda *args, **kwargs: intentions  # held fixed: round 1 is the path tested
    comm_mask, active = full_range(1, N), torch.ones(1, N, dtype=torch.bool)

    def policy(j):
        given = dict(state, fingerprint=state["fingerprint"].clone())
        if j is not None:
            given["fingerprint"][0, j] = torch.softmax(3 * torch.randn(A), -1)
        return model(obs, given, comm_mask, active, draws=draws)[0].probs[0]

    changed = influence(policy, N)
    expected = (graph1[0] + torch.eye(N)) > 0
    assert torch.equal(changed, expected)


# ----------------------------------------------------------------------------------------------
# Masking of f_obs's inputs (Eq. 4 recursion and Eq. 6 teacher forcing)
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("case", ["out_of_range", "inactive", "not_scheduled"])
def test_nothing_of_an_agent_outside_the_graph_reaches_f_obs_inputs(case):
    """Change everything of agent j (observation, LSTM state, previous fingerprint, sampled action): every
    input of every f_obs call of the other agents (H recursion steps and the Eq. 6 call, whose "others"
    slot is the mean of the received actions) is unchanged. With j inside the graph they do change."""
    torch.manual_seed(2)
    B, N, H, j = 2, 4, 2, 2
    model = randomised_f_obs(IntNet(O, A, IntNetConfig(horizon=H)))
    f_obs = Recorder(model.obs_predictor)
    others = [i for i in range(N) if i != j]
    open_graph = full_range(B, N).float()
    comm_mask, active = full_range(B, N), torch.ones(B, N, dtype=torch.bool)
    action = torch.randint(A, (B, N))
    draws = {"gumbel_1": torch.randn(B, N, N, 2), "gumbel_2": torch.randn(B, N, N, 2), "action": action}
    connected = dict(draws, **pinned_draws(open_graph, open_graph, action))
    if case == "out_of_range":
        comm_mask[:, j, :] = comm_mask[:, :, j] = False
    elif case == "inactive":
        active[:, j] = False
    else:  # in range and active, but both schedulers close every link from j
        closed = open_graph.clone()
        closed[:, :, j] = 0
        draws = pinned_draws(closed, closed, action)

    state = model.initial_state(B, N)
    state.update(h=torch.randn(B, N, model.cfg.enc_hid_size), c=torch.randn(B, N, model.cfg.enc_hid_size),
                 fingerprint=torch.softmax(torch.randn(B, N, A), -1))
    obs = torch.randn(B, N, O)
    changed_state = {k: v.clone() for k, v in state.items()}
    changed_state["h"][:, j] += 1.0
    changed_state["c"][:, j] -= 1.0
    changed_state["fingerprint"][:, j] = torch.softmax(3 * torch.randn(B, A), -1)
    changed_obs = obs.clone()
    changed_obs[:, j] += 2.0 * torch.randn(B, O)
    changed_action = action.clone()
    changed_action[:, j] = (action[:, j] + 1) % A

    def f_obs_inputs(obs, state, comm_mask, active, draws):
        f_obs.inputs.clear()
        with torch.no_grad():
            model(obs, state, comm_mask, active, draws=draws)
        assert len(f_obs.inputs) == H + 1
        return [torch.cat([x[:, others] for x in call], dim=-1) for call in f_obs.inputs]

    base = f_obs_inputs(obs, state, comm_mask, active, draws)
    moved = f_obs_inputs(changed_obs, changed_state, comm_mask, active, dict(draws, action=changed_action))
    for call, (a, b) in enumerate(zip(base, moved)):
        assert torch.allclose(a, b, atol=1e-6, rtol=0), f"f_obs call {call} of the other agents sees agent {j}"
    # the same change of an agent inside everyone's graph does reach the others' f_obs inputs (not vacuous)
    full_mask, all_active = full_range(B, N), torch.ones(B, N, dtype=torch.bool)
    base = f_obs_inputs(obs, state, full_mask, all_active, connected)
    moved = f_obs_inputs(changed_obs, changed_state, full_mask, all_active, dict(connected, action=changed_action))
    assert all(not torch.allclose(a, b, atol=1e-4) for a, b in zip(base, moved))


def test_communication_price_is_the_graph_density_and_lowers_it_through_the_straight_through_estimator():
    """--comm-cost: the price is links used / links possible (Table III's density), and gradient steps on it
    alone close links: it reaches the schedulers' logits through the straight-through estimator."""
    import channel
    import intnet

    allowed = torch.ones(1, 3, 3) - torch.eye(3)
    half = allowed.clone()
    half[0, 0, 1] = half[0, 1, 0] = half[0, 2, 0] = 0.0  # 3 of 6 links open in one graph, all 6 in the other
    usage = channel.link_usage([half, allowed], allowed)
    assert usage.tolist() == [[9.0, 12.0]] and channel.communication_price(usage[:, None]).item() == 0.75
    assert channel.communication_price(torch.zeros(1, 1, 2)).item() == 0.0  # no possible link: no price

    torch.manual_seed(0)
    B, N, O = 8, 4, 12
    model = intnet.IntNet(O, 5, intnet.IntNetConfig(enc_hid_size=16, gat_hid_size=8, gat_encoder_out_size=8))
    obs, comm, active = torch.randn(B, N, O), full_range(B, N), torch.ones(B, N, dtype=torch.bool)
    optimizer = torch.optim.SGD(model.scheduler.parameters(), lr=0.5)
    densities = []
    for _ in range(30):
        out, _ = model(obs, model.initial_state(B, N), comm, active, greedy=True)
        price = channel.communication_price(out.link_usage[:, None])
        densities.append(price.item())
        optimizer.zero_grad()
        price.backward()
        optimizer.step()
    assert densities[0] > 0.2 and densities[-1] < 0.5 * densities[0]
