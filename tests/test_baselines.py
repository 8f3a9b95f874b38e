"""Tests of baselines.py: every method shares IntNet's interface and respects range and activity."""

import pytest
import torch

import baselines
import intnet
from baselines import MAGIC, IC3Net, CommNet, NoComm
from intnet import IntNet, IntNetConfig, actor_critic_loss, discounted_returns, obs_prediction_loss
from conftest import full_range, run_steps

A = 5
METHODS = {"intnet": IntNet, "magic": MAGIC, "ic3net": IC3Net, "commnet": CommNet, "nocomm": NoComm}
# observation sizes of the three scenarios are not fixed yet: use three different ones with their CAV counts
SCENARIO_SHAPES = {"highway": (131, 4), "intersection": (135, 4), "merge": (130, 3)}




def episode_batch(B, T, N, O, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(B, T, N, O, generator=g)
    comm_mask = (torch.rand(B, T, N, N, generator=g) < 0.7) & ~torch.eye(N, dtype=torch.bool)
    active = torch.ones(B, T, N, dtype=torch.bool)
    active[0, T // 2:, 0] = False                              # one agent finishes half way
    return obs, comm_mask, active


# ----------------------------------------------------------------------------------------------
# The shared interface
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("scenario", list(SCENARIO_SHAPES))
@pytest.mark.parametrize("method", list(METHODS))
def test_every_method_runs_forward_and_backward_on_each_scenario_shape(method, scenario):
    torch.manual_seed(0)
    O, N = SCENARIO_SHAPES[scenario]
    B, T = 3, 4
    model = METHODS[method](O, A, IntNetConfig())
    assert model.reward_type in ("team", "individual")
    obs, comm_mask, active = episode_batch(B, T, N, O)
    outs = run_steps(model, obs, comm_mask, active)
    for out in outs:
        assert out.action.shape == out.log_prob.shape == out.entropy.shape == out.value.shape == (B, N)
        assert out.action.dtype == torch.long and out.probs.shape == (B, N, A)
        assert all(g.shape == (B, N, N) for g in out.adjacency)
        assert all(v.shape[0] == B for v in out.draws.values())
    stack = lambda xs: torch.stack(xs, dim=1)  # noqa: E731
    mask = active.float()
    returns = discounted_returns(torch.randn(B, T, N) * mask, mask, 0.9)
    loss = actor_critic_loss(stack([o.log_prob for o in outs]), stack([o.value for o in outs]), returns, mask, 0.01)
    if outs[0].predicted_next_obs is not None:
        predicted = stack([o.predicted_next_obs for o in outs])[:, :-1]
        loss = loss + obs_prediction_loss(predicted, obs[:, 1:], active[:, 1:])
    loss.backward()
    # f_obs's last layer starts at zero ("no change"), so its inner layers get gradients from the 2nd update on
    waiting = ("obs_predictor.net.0.", "obs_predictor.net.2.")
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert name.startswith(waiting) or p.grad.abs().sum() > 0, name   # every part of every method is trained


@pytest.mark.parametrize("method", list(METHODS))
def test_reported_adjacency_is_binary_and_inside_range_and_active_masks(method):
    torch.manual_seed(0)
    B, T, N, O = 6, 3, 5, 131
    model = METHODS[method](O, A)
    obs, comm_mask, active = episode_batch(B, T, N, O)
    for t, out in enumerate(run_steps(model, obs, comm_mask, active)):
        allowed = comm_mask[:, t] & active[:, t, :, None] & active[:, t, None, :]
        for graph in out.adjacency:
            assert torch.all((graph == 0) | (graph == 1)) and not graph.requires_grad
            assert torch.all(graph[~allowed] == 0)
    assert (len(out.adjacency) == 0) == (method == "nocomm")


@pytest.mark.parametrize("method", list(METHODS))
def test_draws_replay_and_greedy_determinism(method):
    torch.manual_seed(0)
    B, T, N, O = 2, 3, 4, 135
    model = METHODS[method](O, A)
    obs, comm_mask, active = episode_batch(B, T, N, O)
    with torch.no_grad():
        first = run_steps(model, obs, comm_mask, active)
    torch.manual_seed(999)
    again = run_steps(model, obs, comm_mask, active, draws=[o.draws for o in first])
    for a, b in zip(first, again):
        assert torch.equal(a.action, b.action) and torch.equal(a.log_prob, b.log_prob.detach())
        assert all(torch.equal(x, y) for x, y in zip(a.adjacency, b.adjacency))
    greedy = [run_steps(model, obs, comm_mask, active, greedy=True) for seed in (1, 2) if torch.manual_seed(seed)]
    for a, b in zip(*greedy):
        assert torch.equal(a.action, b.action) and torch.equal(a.action, a.probs.argmax(-1))
        assert all(torch.equal(x, y) for x, y in zip(a.adjacency, b.adjacency))


@pytest.mark.parametrize("case", ["out_of_range", "inactive"])
@pytest.mark.parametrize("method", ["magic", "ic3net", "commnet", "nocomm"])
def test_agent_outside_the_graph_has_no_effect(method, case):
    """Perturb agent j's observations over a whole episode: nobody else's outputs move, zero gradient."""
    torch.manual_seed(0)
    B, T, N, O, j = 2, 3, 4, 130, 1
    model = METHODS[method](O, A)
    comm_mask = full_range(B, N)[:, None].expand(B, T, N, N).clone()
    active = torch.ones(B, T, N, dtype=torch.bool)
    if case == "out_of_range":
        comm_mask[..., j, :] = comm_mask[..., :, j] = False
    else:
        active[..., j] = False
    # IC3Net: gates open from t = 0 (state) and kept open (draws), so communication does happen
    state = model.initial_state(B, N)
    if method == "ic3net":
        state["gate"] = torch.ones(B, N, dtype=torch.long)
    with torch.no_grad():
        draws = [o.draws for o in run_steps(model, torch.randn(B, T, N, O), comm_mask, active, state=dict(state))]
    if method == "ic3net":
        for d in draws:
            d["gate"] = torch.ones(B, N, dtype=torch.long)
    others = [i for i in range(N) if i != j]

    def outputs(obs):
        outs = run_steps(model, obs, comm_mask, active, draws=draws, state=dict(state))
        return torch.cat([torch.cat([o.probs[:, others].flatten(1), o.value[:, others], o.log_prob[:, others]], 1)
                          for o in outs], 1)

    obs = torch.randn(B, T, N, O, requires_grad=True)
    base = outputs(obs)
    perturbed = obs.detach().clone()
    perturbed[:, :, j] += 5.0 * torch.randn(B, T, O)
    assert torch.allclose(outputs(perturbed), base, atol=1e-6)
    base.sum().backward()
    assert torch.all(obs.grad[:, :, j] == 0)
    # and, where communication exists, another agent in range does influence i (the test is not vacuous)
    if method != "nocomm":
        k = others[-1]
        moved = obs.detach().clone()
        moved[:, :, k] += 5.0 * torch.randn(B, T, O)
        influenced = outputs(moved).view(B, T, -1)[:, -1]
        assert not torch.allclose(influenced, base.view(B, T, -1)[:, -1], atol=1e-6)


# ----------------------------------------------------------------------------------------------
# No-Comm
# ----------------------------------------------------------------------------------------------
def test_nocomm_outputs_depend_on_own_observation_only():
    torch.manual_seed(0)
    B, T, N, O = 2, 3, 4, 131
    model = NoComm(O, A)
    obs = torch.randn(B, T, N, O, requires_grad=True)
    outs = run_steps(model, obs, full_range(B, N)[:, None].expand(B, T, N, N), torch.ones(B, T, N, dtype=torch.bool))
    for i in range(N):
        own_outputs = sum(o.probs[:, i].sum() + o.value[:, i].sum() for o in outs)
        grad, = torch.autograd.grad(own_outputs, obs, retain_graph=True)
        assert torch.all(grad[:, :, [k for k in range(N) if k != i]] == 0)
        assert grad[:, :, i].abs().sum() > 0
    assert all(o.adjacency == [] for o in outs)


# ----------------------------------------------------------------------------------------------
# CommNet
# ----------------------------------------------------------------------------------------------
def test_commnet_receives_the_mean_of_the_others_in_range_hidden_states():
    """Hand-built: h_j = j + 1 everywhere; agent 3 is out of everyone's range; agent 2 is inactive."""
    model = CommNet(131, A)
    received = []
    model.comm_maps[0].register_forward_hook(lambda mod, inp, out: received.append(inp[0].detach()))
    B, N, D = 1, 5, model.cfg.enc_hid_size
    state = model.initial_state(B, N)
    state["h"] = torch.arange(1.0, N + 1)[None, :, None].expand(B, N, D).clone()   # h_0 = 1, ..., h_4 = 5
    comm_mask = full_range(B, N)
    comm_mask[0, 3, :] = comm_mask[0, :, 3] = False
    active = torch.ones(B, N, dtype=torch.bool)
    active[0, 2] = False
    model(torch.randn(B, N, 131), state, comm_mask, active)
    heard = received[0][0, :, 0]
    # 0 hears {1, 4}: (2 + 5) / 2; 1 hears {0, 4}: 3; 4 hears {0, 1}: 1.5; 2 (inactive) and 3 (out of range) hear nobody
    assert torch.allclose(heard, torch.tensor([3.5, 3.0, 0.0, 0.0, 1.5]))
    assert torch.allclose(received[0], heard[None, :, None].expand(B, N, D))


def test_commnet_number_of_passes_is_a_parameter():
    model = CommNet(131, A, IntNetConfig(comm_passes=3))
    calls = []
    model.encoder.cell.register_forward_hook(lambda *args: calls.append(1))
    active = torch.ones(2, 4, dtype=torch.bool)
    out, _ = model(torch.randn(2, 4, 131), model.initial_state(2, 4), full_range(2, 4), active)
    assert len(model.comm_maps) == 3 and len(calls) == 3 and len(out.adjacency) == 3


# ----------------------------------------------------------------------------------------------
# IC3Net
# ----------------------------------------------------------------------------------------------
def test_ic3net_with_all_gates_closed_behaves_exactly_like_nocomm():
    torch.manual_seed(0)
    B, T, N, O = 2, 4, 4, 131
    nocomm, ic3net = NoComm(O, A), IC3Net(O, A)
    missing, unexpected = ic3net.load_state_dict(nocomm.state_dict(), strict=False)
    assert not unexpected and all(k.startswith(("comm_maps.", "gate_head.")) for k in missing)
    obs = torch.randn(B, T, N, O)
    comm_mask = full_range(B, N)[:, None].expand(B, T, N, N)
    active = torch.ones(B, T, N, dtype=torch.bool)
    closed = [{"action": torch.randint(A, (B, N)), "gate": torch.zeros(B, N, dtype=torch.long)} for _ in range(T)]
    for a, b in zip(run_steps(nocomm, obs, comm_mask, active, draws=closed),
                    run_steps(ic3net, obs, comm_mask, active, draws=closed)):
        assert torch.equal(a.probs, b.probs) and torch.equal(a.value, b.value)
        assert all(torch.all(g == 0) for g in b.adjacency)


def test_ic3net_gate_at_t_governs_communication_at_t_plus_1():
    torch.manual_seed(0)
    B, N, O = 1, 4, 131
    model = IC3Net(O, A)
    active = torch.ones(B, N, dtype=torch.bool)
    state = model.initial_state(B, N)
    assert torch.all(state["gate"] == 0)                       # all closed at t = 0
    gate = torch.tensor([[1, 1, 0, 1]])                        # agent 2 closes its gate at t = 0
    out0, state = model(torch.randn(B, N, O), state, full_range(B, N), active,
                        draws={"action": torch.zeros(B, N, dtype=torch.long), "gate": gate})
    assert all(torch.all(g == 0) for g in out0.adjacency)      # nobody talks at t = 0
    out1, _ = model(torch.randn(B, N, O), state, full_range(B, N), active)
    expected = full_range(B, N).float()
    expected[0, 2, :] = expected[0, :, 2] = 0                  # closed gate: neither sends nor receives
    assert all(torch.equal(g, expected) for g in out1.adjacency)


def test_ic3net_gate_log_prob_enters_the_loss():
    torch.manual_seed(0)
    B, N, O = 3, 4, 131
    model = IC3Net(O, A)
    state = model.initial_state(B, N)
    state["gate"] = torch.ones(B, N, dtype=torch.long)
    out, new_state = model(torch.randn(B, N, O), state, full_range(B, N), torch.ones(B, N, dtype=torch.bool))
    h = new_state["h"]
    action_lp = torch.log_softmax(model.heads.policy(h), -1).gather(-1, out.action[..., None])[..., 0]
    gate_lp = torch.log_softmax(model.gate_head(h), -1).gather(-1, out.draws["gate"][..., None])[..., 0]
    assert torch.allclose(out.log_prob, action_lp + gate_lp, atol=1e-6)
    mask = torch.ones(B, 1, N)
    actor_critic_loss(out.log_prob[:, None], out.value[:, None], torch.randn(B, 1, N), mask, 0.01).backward()
    assert model.gate_head.weight.grad.abs().sum() > 0


# ----------------------------------------------------------------------------------------------
# MAGIC
# ----------------------------------------------------------------------------------------------
def test_magic_uses_intnets_scheduler_and_gat_not_copies(monkeypatch):
    model = MAGIC(131, A)
    assert baselines.gat_attention is intnet.gat_attention
    assert type(model.scheduler) is intnet.CommScheduler
    assert type(model.round1) is intnet.GATLayer and type(model.round2) is intnet.GATLayer
    assert type(model.encoder) is intnet.ObservationEncoder
    calls = []
    original = intnet.gat_attention

    def counting(*args):
        calls.append(1)
        return original(*args)

    monkeypatch.setattr(intnet, "gat_attention", counting)
    active = torch.ones(2, 4, dtype=torch.bool)
    out, _ = model(torch.randn(2, 4, 131), model.initial_state(2, 4), full_range(2, 4), active)
    assert len(calls) == 3                                     # scheduler's GAT encoder + round 1 + round 2
    assert len(out.adjacency) == 2 and torch.equal(out.adjacency[0], out.adjacency[1])


def test_magic_without_scheduler_uses_every_link_in_range():
    model = MAGIC(131, A, IntNetConfig(use_scheduler=False))
    comm_mask = full_range(2, 4)
    comm_mask[0, 0, 1] = False
    out, _ = model(torch.randn(2, 4, 131), model.initial_state(2, 4), comm_mask, torch.ones(2, 4, dtype=torch.bool))
    assert all(torch.equal(g, comm_mask.float()) for g in out.adjacency) and set(out.draws) == {"action"}


def test_reward_types_follow_the_reference_code():
    assert (IntNet.reward_type, MAGIC.reward_type, IC3Net.reward_type, CommNet.reward_type, NoComm.reward_type) == \
        ("team", "individual", "individual", "team", "team")
