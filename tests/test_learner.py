"""learner.py: GAE(lambda), PPO's clipped update, the rollout replay and the centralised critic.

Properties from their definitions: GAE with lambda = 1 is Eq. (7)'s Monte-Carlo advantage and with
lambda = 0 the one-step TD error; a replay with the recorded draws gives back the collection's
log-probabilities (the ratio pi / pi_old starts at exactly 1); the clip stops the gradient of an
action whose ratio has left [1 - eps, 1 + eps] in the advantage's direction; the centralised critic
is permutation-equivariant and blind to agents that no longer act.
"""

import json

import numpy as np
import pytest
import torch

import learner
import runfolder
import train
from test_train import TINY, make_rollout, params, read_rows, run_train, same_params


def rollout_returns(rollout, gamma):
    returns, rewards = learner.episode_returns(rollout, "team", "v2", gamma, with_rewards=True)
    return returns, rewards


def test_gae_with_lambda_one_is_the_monte_carlo_advantage():
    """lambda = 1: A_t = R_t - V_t on every acting agent-step (Eq. 7), 0 elsewhere, and the target is R."""
    args, model, envs, rollout = make_rollout("nocomm", streams=4, quota=12, scenario="intersection")
    returns, rewards = rollout_returns(rollout, args.gamma)
    value = rollout["value"].detach()
    adv, target = learner.gae_advantages(rewards, value, returns, rollout["active"], rollout["ends"], args.gamma, 1.0)
    act = rollout["active"]
    assert torch.allclose(adv[act], (returns - value)[act], atol=1e-5)
    assert torch.allclose(target[act], returns[act], atol=1e-5)
    assert (adv[~act] == 0).all()


def test_gae_with_lambda_zero_is_the_td_error():
    """lambda = 0: A_t = r_t + gamma V_{t+1} - V_t where the agent acts at t and t+1 of one episode; where
    it has arrived at t+1, the bootstrap is the Monte-Carlo tail its own actions can no longer change."""
    args, model, envs, rollout = make_rollout("nocomm", streams=4, quota=12, scenario="intersection")
    returns, rewards = rollout_returns(rollout, args.gamma)
    value = torch.randn_like(returns)  # any critic: the identity holds for every V
    adv, _ = learner.gae_advantages(rewards, value, returns, rollout["active"], rollout["ends"], args.gamma, 0.0)
    act, ends = rollout["active"], rollout["ends"]
    checked = {"both": 0, "arrived": 0}
    for b, t, i in zip(*np.nonzero(act[:, :-1].numpy())):
        if ends[b, t]:
            assert torch.isclose(adv[b, t, i], rewards[b, t, i] - value[b, t, i], atol=1e-5)
        elif act[b, t + 1, i]:
            checked["both"] += 1
            assert torch.isclose(adv[b, t, i], rewards[b, t, i] + args.gamma * value[b, t + 1, i] - value[b, t, i], atol=1e-5)
        else:
            checked["arrived"] += 1
            assert torch.isclose(adv[b, t, i], returns[b, t, i] - value[b, t, i], atol=1e-5)
    assert checked["both"] > 0


@pytest.mark.parametrize("method", ["nocomm", "intnet", "ic3net"])
def test_replay_with_the_recorded_draws_gives_the_collections_log_probs(method):
    """Replaying streams [2, 0] (a subset, out of order) reproduces their log-probs, values and f_obs
    predictions: the same actions, Gumbel graphs and gates, the state restarted at every episode's end."""
    args, model, envs, rollout = make_rollout(method, streams=3, quota=12, scenario="intersection")
    rows = torch.tensor([2, 0])
    with torch.no_grad():
        replay = learner.replay_rollout(model, rollout, rows)
    act = rollout["active"][rows]
    for key in ("log_prob", "value"):
        assert torch.allclose(replay[key][act], rollout[key][rows].detach()[act], atol=1e-5), key
    if method == "intnet":
        alive = rollout["next_alive"][rows]
        assert torch.allclose(replay["predicted"][alive], rollout["predicted"][rows].detach()[alive], atol=1e-5)
    assert rollout["ends"][rows][:, :-1].any()  # the restart was exercised


def test_ppo_surrogate_starts_at_the_mean_advantage_and_clips_in_the_advantages_direction():
    A = torch.tensor([[[1.0, -1.0, 2.0]]])
    mask = torch.ones_like(A)
    old = torch.log(torch.tensor([[[0.5, 0.5, 0.5]]]))
    loss, clipped = learner.ppo_policy_loss(old.clone(), old, A, mask, 0.2)
    assert torch.isclose(loss, -A.mean()) and clipped == 0
    # ratio 1.5 for every action: A > 0 is clipped (no gradient), A < 0 is not (min picks the unclipped term)
    new = (old + np.log(1.5)).requires_grad_(True)
    loss, clipped = learner.ppo_policy_loss(new, old, A, mask, 0.2)
    loss.backward()
    assert new.grad[0, 0, 0] == 0 and new.grad[0, 0, 2] == 0 and new.grad[0, 0, 1] != 0
    assert abs(loss.item() + (1.2 * 1.0 + 1.5 * -1.0 + 1.2 * 2.0) / 3) < 1e-6 and clipped.item() == 1.0


def test_central_critic_is_permutation_equivariant_and_ignores_agents_that_do_not_act():
    torch.manual_seed(0)
    critic = learner.CentralCritic(obs_dim=7, hid_size=16)
    obs, active, time_left = torch.randn(2, 4, 7), torch.tensor([[1, 1, 1, 0], [1, 1, 1, 1]], dtype=torch.bool), torch.rand(2)
    value = critic(obs, active, time_left)
    perm = torch.tensor([2, 0, 3, 1])
    assert torch.allclose(critic(obs[:, perm], active[:, perm], time_left), value[:, perm], atol=1e-6)
    changed = obs.clone()
    changed[0, 3] += 10.0  # agent 3 of episode 0 does not act: the others' values do not see it
    assert torch.allclose(critic(changed, active, time_left)[0, :3], value[0, :3], atol=1e-6)
    changed[0, 1] += 1.0  # an acting agent: every other agent's value sees it
    assert not torch.allclose(critic(changed, active, time_left)[0, 0], value[0, 0])


def test_episode_step_counts_within_each_episode():
    ends = torch.tensor([[False, False, True, False, True, False]])
    assert learner.episode_step(ends).tolist() == [[0, 1, 2, 0, 1, 0]]


@pytest.mark.parametrize("flags", [["--algo", "ppo", "--ppo-minibatches", "2", "--gae-lambda", "0.9", "--critic", "central"],
                                   ["--gae-lambda", "0.9", "--critic", "central"]])
def test_ppo_and_central_critic_runs_resume_exactly(tmp_path, flags):
    """A run with the new learner flags is named by them, records them, trains its critic and resumes
    bit-for-bit (critic weights and optimiser state in the checkpoint)."""
    tiny = [*TINY, "--method", "nocomm", *flags]
    name = "intersection__nocomm" + ("-ppo" if "ppo" in flags else "") + "-gae0.9-central__0"
    part = run_train(*tiny, "--episodes", "4", "--checkpoint-every", "2", "--out", str(tmp_path / "part"))
    assert part.returncode == 0, part.stderr
    resumed = run_train("--resume", str(tmp_path / "part" / name), "--episodes", "8")
    assert resumed.returncode == 0, resumed.stderr
    whole = run_train(*tiny, "--episodes", "8", "--out", str(tmp_path / "whole"))
    assert whole.returncode == 0, whole.stderr
    a, b = tmp_path / "part" / name, tmp_path / "whole" / name
    assert read_rows(a) == read_rows(b) and len(read_rows(a)) >= 2
    assert same_params(params(a), params(b))
    critic_a, critic_b = (runfolder.load_checkpoint(str(run))["critic"] for run in (a, b))
    assert same_params(critic_a, critic_b) and not same_params(critic_a, learner.CentralCritic(
        json.loads((a / "config.json").read_text())["obs_dim"]).state_dict())
    config = json.loads((a / "config.json").read_text())["args"]
    assert config["critic"] == "central" and config["gae_lambda"] == 0.9


def test_comm_cost_is_named_logged_and_refused_without_a_learned_scheduler(tmp_path):
    bad = run_train(*TINY, "--method", "nocomm", "--comm-cost", "0.5", "--out", str(tmp_path))
    assert bad.returncode == 2 and "--comm-cost" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    result = run_train(*TINY, "--comm-cost", "0.5", "--episodes", "4", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    rows = read_rows(tmp_path / "intersection__intnet-cc0.5__0")
    assert all(0.0 <= float(r["comm_price"]) <= 1.0 for r in rows)
    assert all(abs(float(r["comm_price"]) - float(r["graph_density_step_mean"])) < 1e-5 for r in rows)


def test_a_density_target_adapts_the_price_by_dual_ascent_and_resumes_with_it(tmp_path):
    """--comm-target RHO: each update pays the price the last one left, lambda <- max(0, lambda + step x
    (density - RHO)) from --comm-cost on (train.adapt_price), logged as comm_lambda; the price is part of the
    checkpoint, so a resumed run goes on with it exactly."""
    bad = run_train(*TINY, "--comm-target", "1.2", "--out", str(tmp_path))
    assert bad.returncode == 2 and "--comm-target must be a graph density in (0, 1)" in bad.stderr
    flags = (*TINY, "--comm-target", "0.2", "--comm-target-step", "0.05", "--comm-cost", "0.01")
    result = run_train(*flags, "--episodes", "16", "--out", str(tmp_path / "a"))
    assert result.returncode == 0, result.stderr
    run = tmp_path / "a" / "intersection__intnet-cc0.01-ct0.2s0.05__0"
    rows = read_rows(run)
    prices, densities = [float(r["comm_lambda"]) for r in rows], [float(r["comm_price"]) for r in rows]
    assert len(rows) >= 3 and prices[0] == 0.01
    # progress.csv keeps 4 significant digits
    assert prices[1:] == pytest.approx([max(0.0, p + 0.05 * (d - 0.2)) for p, d in zip(prices, densities)][:-1], rel=1e-3)
    assert prices[-1] != prices[0]  # the densities are not all at the target: the price moved
    assert runfolder.load_checkpoint(str(run))["progress"]["comm_lambda"] == pytest.approx(
        max(0.0, prices[-1] + 0.05 * (densities[-1] - 0.2)), rel=1e-3)
    # resumed in two halves: the same rows as the uninterrupted run
    half = run_train(*flags, "--episodes", "6", "--out", str(tmp_path / "b"))
    assert half.returncode == 0, half.stderr
    run_b = tmp_path / "b" / run.name
    rest = run_train("--resume", str(run_b), "--episodes", "16")
    assert rest.returncode == 0, rest.stderr
    assert read_rows(run_b) == rows and same_params(params(run_b), params(run))
    fixed = run_train(*TINY, "--comm-cost", "0.5", "--episodes", "4", "--out", str(tmp_path / "c"))
    assert all(float(r["comm_lambda"]) == 0.5 for r in read_rows(tmp_path / "c" / "intersection__intnet-cc0.5__0"))
    assert fixed.returncode == 0


def test_evaluation_reads_a_central_runs_values_from_its_critic(tmp_path):
    """The policy head's value is untrained in a --critic central run: evaluate.py's explained variance must
    come from the checkpoint's critic on the recorded observations."""
    import evaluate

    result = run_train(*TINY, "--method", "nocomm", "--critic", "central", "--episodes", "4", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    run = evaluate.find_runs(str(tmp_path))[0]
    method, spec, cfg, state, _ = evaluate.load_run(run)
    env, model = evaluate.build_env_and_model(method, {**spec, "backend": "engine"}, cfg, state)
    episode = evaluate.run_episode(env, model, *train.eval_seeds(0))
    head = episode["value"].copy()
    evaluate.critic_values_of(run, [episode])
    ckpt = runfolder.load_checkpoint(run["checkpoint"])
    critic = learner.CentralCritic(run["config"]["obs_dim"])
    critic.load_state_dict(ckpt["critic"])
    T = episode["active"].shape[0]
    with torch.no_grad():
        want = critic(torch.as_tensor(episode["obs"][:T]), torch.as_tensor(episode["active"]),
                      1.0 - torch.arange(T, dtype=torch.float32) / 15)
    assert np.allclose(episode["value"], want.numpy(), atol=1e-6) and not np.allclose(episode["value"], head)


def test_the_rollouts_link_counts_carry_the_schedulers_gradient():
    """--comm-cost trains the schedulers through the rollout's link_usage: its gradient must reach them (a mask
    that aliased the rollout's in-place `running` flags once zeroed it by the end of every rollout)."""
    args, model, envs, rollout = make_rollout("intnet", streams=2, quota=10, scenario="intersection")
    used = rollout["link_usage"][..., 0]
    assert used.sum() > 0
    grads = torch.autograd.grad(used.sum(), list(model.scheduler.parameters()), allow_unused=True)
    assert sum(float(g.abs().sum()) for g in grads if g is not None) > 0


def entropy_weight(args, n_agents):
    """The entropy bonus's weight per acting agent-step, relative to the policy gradient's: on a real rollout
    at n_agents CAVs with A = 1 everywhere (V = R - 1), d loss / d entropy over d loss / d log pi."""
    args = train.Args(**{**vars(args), "n_agents": n_agents, "advantage_norm": False, "streams": 2})
    torch.manual_seed(0)
    envs = train.make_envs(args)
    envs.reset()
    model = train.build_model(args.method, envs.obs_dim, 5, train.model_config(args))
    rollout = train.collect_rollout(envs, model, 8)
    returns = learner.episode_returns(rollout, "team", args.env_version, args.gamma)
    rollout["value"] = (returns - 1.0).detach()
    rollout["log_prob"] = rollout["log_prob"].detach().requires_grad_()
    rollout["entropy"] = rollout["entropy"].detach().requires_grad_()
    loss = learner.compute_losses(rollout, "team", args)["loss"]
    d_log_prob, d_entropy = torch.autograd.grad(loss, [rollout["log_prob"], rollout["entropy"]])
    act = rollout["active"]
    assert act.sum() > act.shape[0] * act.shape[1]  # several CAVs act at once
    return float(d_entropy[act].mean() / d_log_prob[act].mean())


def test_the_entropy_bonus_weighs_the_same_per_cav_at_4_and_10_cavs():
    """One scale for every term (--loss-scale agent-steps): the entropy bonus's weight against the policy
    gradient is --entropy-coeff at 4 CAVs and at 10 alike; under Eq. (7)'s per-env-step scale (--loss-scale
    env-steps, MAGIC's and the default) it is --entropy-coeff / (acting CAVs per step), smaller at 10 CAVs."""
    args = train.Args(scenario="intersection", method="nocomm", n_hdvs=0, loss_scale="agent-steps")
    assert args.entropy_coeff == train.ENTROPY_COEFF["agent-steps"]
    at4, at10 = entropy_weight(args, 4), entropy_weight(args, 10)
    assert at4 == pytest.approx(args.entropy_coeff, rel=1e-4) and at10 == pytest.approx(args.entropy_coeff, rel=1e-4)
    old = train.Args(scenario="intersection", method="nocomm", n_hdvs=0, loss_scale="env-steps")
    assert old.entropy_coeff == 0.05
    old4, old10 = entropy_weight(old, 4), entropy_weight(old, 10)
    assert old10 < old4 / 1.5 < old.entropy_coeff


def test_runs_saved_before_the_loss_scale_keep_eq7_per_env_step():
    """A config.json without loss_scale (every run trained before it) reads back as --loss-scale env-steps, the
    scale it was trained with; --table-v is Eq. (7) as written, per env step too."""
    config = {k: v for k, v in vars(train.Args(scenario="merge")).items() if k != "loss_scale"}
    assert train.saved_args(config).loss_scale == "env-steps"
    assert train.TABLE_V_SETTINGS["loss_scale"] == "env-steps"
    assert train.default_run_name(train.Args(loss_scale="agent-steps"), 4) == "highway__intnet-lsagent__0"
    assert train.default_run_name(train.Args(), 4) == "highway__intnet__0"


@pytest.mark.parametrize("critic", ["shared", "central"])
def test_a_critic_warmup_step_moves_the_critic_only(critic):
    """--critic-warmup: the step trains the critic (the shared value head, or the central critic) on the value
    loss; every other weight of the model, the actor's, is unchanged bit for bit."""
    args, model, envs, rollout = make_rollout("intnet", streams=2, quota=8, scenario="intersection")
    args = train.Args(**{**vars(args), "critic": critic})
    critic_net = learner.CentralCritic(envs.obs_dim) if critic == "central" else None
    optimizer = learner.make_optimizer(model, args, critic_net)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    critic_before = None if critic_net is None else [p.clone() for p in critic_net.parameters()]
    losses, _ = learner.critic_warmup_update(model, critic_net, optimizer, rollout, "team", args, 1, 50)
    after = model.state_dict()
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    if critic == "shared":
        assert moved == {"heads.value.weight", "heads.value.bias"}
    else:
        assert not moved and any(not torch.equal(a, b) for a, b in zip(critic_before, critic_net.parameters()))
    assert torch.isfinite(losses["loss"])
