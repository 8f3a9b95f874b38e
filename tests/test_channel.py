"""Tests of channel.py, the V2V channel between the graphs and the readers of messages:
off it changes nothing, p = 1 delivers nothing, a delay d delivers exactly the message of d steps
before, the Gilbert-Elliott chain has the loss rate and burst length it is given, bytes are counted
as documented, bad settings are clear errors, and old runs load as "no channel"."""

import dataclasses

import pytest
import torch
import torch.nn.functional as F

import channel
import train
from baselines import MAGIC, IC3Net, CommNet, NoComm
from intnet import IntNet, IntNetConfig, comm_range_graph, masked_mean_messages, sample_categorical
from learner import replayed
from conftest import full_range, run_steps

A, O = 5, 13
COMMUNICATING = {"intnet": IntNet, "magic": MAGIC, "ic3net": IC3Net, "commnet": CommNet}


def episode(B=2, T=5, N=4, seed=1):
    """Random observations, a random comm range, one agent leaving half way."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(B, T, N, O, generator=g)
    comm_mask = (torch.rand(B, T, N, N, generator=g) < 0.8) & ~torch.eye(N, dtype=torch.bool)
    active = torch.ones(B, T, N, dtype=torch.bool)
    active[0, T // 2:, 1] = False
    return obs, comm_mask, active


def build(cls, seed=0, **channel_fields):
    torch.manual_seed(seed)
    return cls(O, A, IntNetConfig(**channel_fields))


def with_weights_of(model, cls, **channel_fields):
    """The same weights under another channel setting."""
    other = cls(O, A, IntNetConfig(**channel_fields))
    other.load_state_dict(model.state_dict())
    return other


# ----------------------------------------------------------------------------------------------
# Off (p = 0, d = 0): the model without the channel, bit for bit
# ----------------------------------------------------------------------------------------------
def reference_step(model, obs, state, comm_mask, active, draws):
    """One step of each method written from its modules with no channel at all (the pre-channel
    forward passes), replaying `draws`. -> (probs, value, h)."""
    active = torch.as_tensor(active, dtype=torch.bool)
    allowed = comm_range_graph(comm_mask, active)
    if isinstance(model, IntNet):
        h, c = model.encoder(obs, state["h"], state["c"])
        (g1, g2), _ = model.scheduler(h, allowed, draws)
        round1 = F.elu(model.round1(torch.cat([h, state["fingerprint"]], -1), g1)[0])
        # the recursion of Eqs. (2)-(4) without a relay: what IntNet computed before channel.py existed
        intentions = model.predict_intentions(obs, h, c, state["fingerprint"], g1, g2, active)
        comm = model.round2(torch.cat([round1, intentions.flatten(-2)], -1), g2)[0] * active[..., None]
        logits, value = model.heads(torch.cat([h, comm], -1))
    elif isinstance(model, MAGIC):
        h, c = model.encoder(obs, state["h"], state["c"])
        (graph,), _ = model.scheduler(h, allowed, draws)
        comm = model.round2(F.elu(model.round1(h, graph)[0]), graph)[0]
        comm = model.message_decoder(comm) * active[..., None]
        logits, value = model.heads(torch.cat([h, comm], -1))
    else:  # CommNet, IC3Net (gate chosen at t-1)
        graph = allowed
        if isinstance(model, IC3Net):
            gate = state["gate"].float()
            graph = allowed * gate[..., :, None] * gate[..., None, :]
        x, h, c = model.encoder.embed(obs), state["h"], state["c"]
        for comm_map in model.comm_maps:
            h, c = model.encoder.recur(x + comm_map(masked_mean_messages(h, graph)), h, c)
        logits, value = model.heads(h)
    _, _, _, probs = sample_categorical(logits, replayed(draws, "action"))
    return probs, value, h


@pytest.mark.parametrize("method", list(COMMUNICATING))
def test_channel_off_is_bit_identical_to_the_model_without_a_channel(method):
    """p = 0, d = 0 (given explicitly, for both drop models) = the forward pass without any channel."""
    obs, comm_mask, active = episode()
    for model_name in channel.CHANNEL_MODELS:
        model = build(COMMUNICATING[method], channel_loss=0.0, channel_delay=0, channel_model=model_name)
        state = model.initial_state(2, 4)
        assert not any(k.startswith("channel_") for k in state)   # off: no channel state at all
        for t in range(obs.shape[1]):
            out, new_state = model(obs[:, t], state, comm_mask[:, t], active[:, t])
            probs, value, h = reference_step(model, obs[:, t], state, comm_mask[:, t], active[:, t], out.draws)
            assert torch.equal(out.probs, probs) and torch.equal(out.value, value) and torch.equal(new_state["h"], h)
            assert out.delivered is None and "channel_u" not in out.draws
            state = new_state


@pytest.mark.parametrize("model_name", channel.CHANNEL_MODELS)
@pytest.mark.parametrize("method", list(COMMUNICATING))
def test_a_vanishing_loss_changes_nothing_not_even_the_policys_random_stream(method, model_name):
    """p = 1e-12 runs the whole drop machinery (draws, Gilbert-Elliott chain, masks) and must equal
    p = 0 bit for bit, actions included: the channel draws from its own generator."""
    obs, comm_mask, active = episode()
    lossless = build(COMMUNICATING[method])
    tiny = with_weights_of(lossless, COMMUNICATING[method], channel_loss=1e-12, channel_model=model_name)
    torch.manual_seed(5)
    outs_a = run_steps(lossless, obs, comm_mask, active)
    rng_a = torch.get_rng_state()
    torch.manual_seed(5)
    outs_b = run_steps(tiny, obs, comm_mask, active)
    assert torch.equal(rng_a, torch.get_rng_state())
    for a, b in zip(outs_a, outs_b):
        assert "channel_u" in b.draws
        assert torch.equal(a.action, b.action) and torch.equal(a.probs, b.probs) and torch.equal(a.value, b.value)
        assert all(torch.equal(x, y) for x, y in zip(a.adjacency, b.delivered))


# ----------------------------------------------------------------------------------------------
# p = 1: nothing is received
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("delay", [0, 1])
@pytest.mark.parametrize("method", list(COMMUNICATING))
def test_total_loss_delivers_nothing_as_if_nobody_were_in_range(method, delay):
    """p = 1: every message is lost, so each agent acts exactly as with nobody in comm range (the
    No-Comm behaviour of the same network); the graph is still sent (bytes), nothing arrives."""
    obs, comm_mask, active = episode()
    lost = build(COMMUNICATING[method], channel_loss=1.0, channel_delay=delay)
    alone = with_weights_of(lost, COMMUNICATING[method])
    torch.manual_seed(3)
    outs_lost = run_steps(lost, obs, comm_mask, active)
    torch.manual_seed(3)
    outs_alone = run_steps(alone, obs, torch.zeros_like(comm_mask), active)
    assert sum(float(g.sum()) for o in outs_lost for g in o.adjacency) > 0      # links were scheduled and sent
    for a, b in zip(outs_lost, outs_alone):
        assert all(float(g.sum()) == 0 for g in a.delivered)                  # ... none arrived
        assert torch.equal(a.action, b.action) and torch.equal(a.probs, b.probs) and torch.equal(a.value, b.value)


# ----------------------------------------------------------------------------------------------
# Delay d: the message of exactly d steps before, nothing before the episode start
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("delay", [1, 2, 3])
def test_a_delayed_link_returns_exactly_the_message_sent_d_steps_before(delay):
    B, N, T, Fs = 2, 3, 7, 4
    ch = channel.Channel(delay=delay, parts={"message": Fs})
    sent = torch.randn(T, B, N, Fs)
    active = torch.ones(T, B, N, dtype=torch.bool)
    active[2:, 0, 2] = False                                   # agent 2 of episode 0 leaves at step 2
    state = ch.initial_state(B, N)
    graph = full_range(B, N).float()
    for t in range(T):
        relay = ch.begin(state, active[t])
        received = relay.value("message", sent[t])
        delivered = relay.deliver(graph)
        if t < delay:                                          # nothing was sent before the episode start
            assert float(delivered.sum()) == 0
        else:
            assert torch.equal(received, sent[t - delay])
            sent_then = active[t - delay]                      # a sender delivers iff it was active at t - d
            assert torch.equal(delivered, graph * sent_then[:, None, :].float())
        state = relay.state()


def test_gat_reads_old_sender_features_on_links_and_its_own_current_ones_on_the_self_loop():
    """Eq. (5) with a delayed channel, by hand: e_ij = LeakyReLU(a^T [W h_i || W s_j]) for a link
    j -> i carrying the old s_j, e_ii = LeakyReLU(a^T [W h_i || W h_i]); h'_i = sum_j alpha_ij W s_j +
    alpha_ii W h_i. With s = h it is the undelayed Eq. (5)."""
    from channel import delayed_gat_attention
    from intnet import gat_attention

    g = torch.Generator().manual_seed(0)
    N, Fi, Fo = 4, 6, 3
    h, s = torch.randn(N, Fi, generator=g), torch.randn(N, Fi, generator=g)
    W, a = torch.randn(Fi, Fo, generator=g), torch.randn(2 * Fo, generator=g)
    adj = torch.tensor([[0, 1, 1, 0], [1, 0, 0, 0], [0, 0, 0, 0], [1, 1, 1, 0]], dtype=torch.float32)
    out, alpha = delayed_gat_attention(h, W, a, adj, senders=s)
    for i in range(N):
        hood = [j for j in range(N) if j == i or adj[i, j] > 0]
        feats = {j: (h[i] if j == i else s[j]) @ W for j in hood}
        e = torch.stack([F.leaky_relu(a[:Fo] @ (h[i] @ W) + a[Fo:] @ feats[j], 0.2) for j in hood])
        weights = torch.softmax(e, 0)
        assert torch.allclose(alpha[i, hood], weights, atol=1e-6) and float(alpha[i].sum()) == pytest.approx(1.0)
        assert torch.allclose(out[i], sum(w * feats[j] for w, j in zip(weights, hood)), atol=1e-5)
    undelayed, _ = gat_attention(h, W, a, adj)
    assert torch.allclose(delayed_gat_attention(h, W, a, adj, senders=h)[0], undelayed, atol=1e-6)


@pytest.mark.parametrize("method,lag", [("intnet", 0), ("magic", 0), ("commnet", 1)])
def test_a_change_reaches_the_others_exactly_d_steps_later(method, lag):
    """A delayed model end to end (no scheduler: the graph is the comm range): perturbing agent 1's
    observation at step t0 leaves agent 0's decisions untouched until step t0 + d (+1 for CommNet,
    whose message at t is h^{t-1}), imagined IntNet steps included, and changes them then."""
    delay, t0, T, N = 2, 1, 6, 3
    obs, _, _ = episode(B=1, T=T, N=N)
    active = torch.ones(1, T, N, dtype=torch.bool)
    cls = {"intnet": IntNet, "magic": MAGIC, "commnet": CommNet}[method]
    torch.manual_seed(0)
    model = cls(O, A, IntNetConfig(use_scheduler=False, channel_delay=delay))
    comm_mask = full_range(1, N)[:, None].expand(1, T, N, N)
    perturbed = obs.clone()
    perturbed[0, t0, 1] += 3.0
    outs = run_steps(model, obs, comm_mask, active, greedy=True)
    outs_p = run_steps(model, perturbed, comm_mask, active, greedy=True)
    for t in range(T):
        same = torch.equal(outs[t].probs[0, 0], outs_p[t].probs[0, 0])
        assert same == (t < t0 + delay + lag), t


def test_a_lossy_delayed_rollout_replays_exactly():
    """The learner's replay (train.replay: recorded draws, state reset per episode) recomputes the
    rollout's log-probs under a Gilbert-Elliott, delayed channel."""
    obs, comm_mask, active = episode(B=2, T=6, N=4)
    model = build(IntNet, channel_loss=0.4, channel_delay=1, channel_model="gilbert")
    torch.manual_seed(1)                                       # a rollout worker's episode seed ...
    outs = run_steps(model, obs, comm_mask, active)
    draws = [o.draws for o in outs]
    torch.manual_seed(2)                                       # ... and the learner's, another one
    replay = run_steps(model, obs, comm_mask, active, draws=draws)
    for a, b in zip(outs, replay):
        assert torch.equal(a.log_prob, b.log_prob) and all(torch.equal(x, y) for x, y in zip(a.delivered, b.delivered))


# ----------------------------------------------------------------------------------------------
# Drop statistics
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("model_name,p", [("independent", 0.3), ("gilbert", 0.2), ("gilbert", 0.5)])
def test_loss_rate_is_p_at_every_step_and_gilbert_bursts_last_burst_length(model_name, p):
    B, N, T, L = 64, 8, 60, 3.0
    ch = channel.Channel(loss=p, model=model_name, burst_length=L)
    torch.manual_seed(0)
    state = ch.initial_state(B, N)
    lost = []
    for _ in range(T):
        relay = ch.begin(state, torch.ones(B, N, dtype=torch.bool))
        lost.append(1.0 - relay.up)
        state = relay.state()
    lost = torch.stack(lost)                                   # (T, B, N, N)
    assert abs(float(lost[0].mean()) - p) < 0.03              # stationary from the first step
    assert abs(float(lost[-1].mean()) - p) < 0.03
    assert abs(float(lost.mean()) - p) < 0.01
    stays = float((lost[1:] * lost[:-1]).sum() / lost[:-1].sum())   # P(lost at t+1 | lost at t)
    expected = 1.0 - 1.0 / L if model_name == "gilbert" else p
    assert abs(stays - expected) < 0.02


# ----------------------------------------------------------------------------------------------
# Bytes
# ----------------------------------------------------------------------------------------------
def test_bytes_per_agent_and_step_of_every_method():
    """float32 payloads (Table V sizes: D = 128, round-1 output 4 x 32, A = 5, H = 2): IntNet sends
    [m, fp] (133), [round-1 output, I] (128 + 10), and per imagined step its message (+ fp from the
    second on) and round-1 output; MAGIC m and its round-1 output; CommNet/IC3Net h; No-Comm nothing."""
    sizes = {cls.__name__: channel.bytes_per_agent_step(cls(O, A).payload_layout())
             for cls in (IntNet, MAGIC, IC3Net, CommNet, NoComm)}
    imagined = (128 + 128) + (128 + 5 + 128)
    assert sizes == {"IntNet": 4 * (133 + 138 + imagined), "MAGIC": 4 * 256, "IC3Net": 512, "CommNet": 512, "NoComm": 0}
    assert list(channel.round_bytes(IntNet(O, A, IntNetConfig(horizon=1)).payload_layout(), 2)) == [4 * (133 + 128), 4 * (133 + 128)]
    # every payload part has a ring of its own in a delayed model's state
    state = IntNet(O, A, IntNetConfig(channel_delay=1)).initial_state(1, 2)
    assert {k[len("channel_sent_"):] for k in state if k.startswith("channel_sent_")} == set(
        channel.payload_parts(IntNet(O, A).payload_layout()))


# ----------------------------------------------------------------------------------------------
# Bad settings; configs of runs from before the channel
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fields,words", [
    (dict(channel_loss=1.5), "must be in [0, 1]"), (dict(channel_loss=-0.1), "must be in [0, 1]"),
    (dict(channel_delay=-1), "delay must be a whole number of steps >= 0"),
    (dict(channel_delay=1.5), "delay must be a whole number of steps >= 0"),
    (dict(channel_model="bursty"), "must be one of independent, gilbert"),
    (dict(channel_model="gilbert", channel_loss=0.9), "reaches loss rates up to 0.75"),
    (dict(channel_model="gilbert", channel_burst_length=0.5, channel_loss=0.1), "burst length"),
])
def test_bad_channel_settings_are_clear_errors(fields, words):
    with pytest.raises(ValueError, match=words.replace("[", r"\[").replace("]", r"\]")):
        IntNetConfig(**fields)


@pytest.mark.parametrize("flags,words", [(["--channel-loss", "1.5"], "--channel-loss: channel loss"),
                                         (["--channel-delay", "-2"], "--channel-delay: channel delay")])
def test_bad_channel_flags_stop_train_and_evaluate_with_one_line(flags, words, capsys):
    import evaluate

    for parse in (train.parse_args, evaluate.parse_args):
        with pytest.raises(SystemExit) as stop:
            parse(flags + (["--runs", "."] if parse is evaluate.parse_args else []))
        assert stop.value.code == 2 and words in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.parse_args(["--runs", ".", "--sweep-losses", "0,1.2"])
    assert "--sweep-losses" in capsys.readouterr().err


def test_runs_from_before_the_channel_load_as_no_channel_and_channel_runs_are_named():
    old_args = {k: v for k, v in dataclasses.asdict(train.Args(scenario="merge")).items() if not k.startswith("channel_")}
    assert train.trained_channel(old_args) == "none"
    old_cfg = {k: v for k, v in dataclasses.asdict(IntNetConfig()).items() if not k.startswith("channel_")}
    assert not build(IntNet).channel.on and not IntNet(O, A, IntNetConfig(**old_cfg)).channel.on
    args, _ = train.parse_args(["--scenario", "merge", "--channel-loss", "0.2"])
    assert train.default_run_name(args, 3) == "merge__intnet-p0.2__0"
    assert train.model_config(args).channel_loss == 0.2
    args, _ = train.parse_args(["--channel-loss", "0.3", "--channel-delay", "2", "--channel-model", "gilbert"])
    assert train.default_run_name(args, 4) == "highway__intnet-p0.3-d2-ge3__0"


# ----------------------------------------------------------------------------------------------
# The scripts: a run trained under a channel records it; the sweep writes its figure and table
# ----------------------------------------------------------------------------------------------
def test_train_records_its_channel_and_the_sweep_writes_figure_and_table(tmp_path):
    import csv
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    run = lambda *flags: subprocess.run([sys.executable, *flags], cwd=root, capture_output=True, text=True,  # noqa: E731
                                        timeout=300, env={**__import__("os").environ, "OMP_NUM_THREADS": "1"})
    result = run("train.py", "--scenario", "merge", "--method", "magic", "--batch-size", "20", "--episodes", "3",
                 "--no-tensorboard", "--channel-loss", "0.2", "--channel-delay", "1", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    run_dir = tmp_path / "merge__magic-p0.2-d1__0"
    config = json.loads((run_dir / "config.json").read_text())
    assert config["args"]["channel_loss"] == 0.2 and config["model_config"]["channel_delay"] == 1
    result = run("evaluate.py", "--runs", str(tmp_path), "--results", str(tmp_path / "out"), "--episodes", "2",
                 "--workers", "1", "--channel-sweep", "--sweep-losses", "1", "--sweep-delays", "0,2", "--no-references")
    assert result.returncode == 0, result.stderr
    rows = list(csv.DictReader(open(tmp_path / "out" / "fig_channel_robustness.csv")))
    assert [(r["channel_loss"], r["channel_delay"]) for r in rows] == [("1.0", "0"), ("1.0", "2")]
    assert all(r["train_channel"] == "p0.2-d1" and r["payload_bytes"] == "1024" for r in rows)
    assert all(float(r["delivered_fraction"] or 0) == 0 and float(r["fleet_bytes_per_step"]) > 0 for r in rows)
    assert (tmp_path / "out" / "fig_channel_robustness.png").stat().st_size > 1000
    assert "| merge__magic-p0.2-d1__0 | p0.2-d1 | 2 |" in (tmp_path / "out" / "fig_channel_robustness.md").read_text()
