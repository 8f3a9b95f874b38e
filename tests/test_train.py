"""train.py: the real script on tiny budgets (subprocess), plus the properties the trainer relies on.

Tiny runs use the intersection (episodes of at most 15 steps) with --batch-size 20, so an update
is about two episodes and a whole run takes seconds.
"""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import train  # noqa: E402

TINY = ["--scenario", "intersection", "--batch-size", "20", "--no-tensorboard"]
TIMING_COLUMNS = {"wall_s", "collect_s", "learn_s", "episodes_per_s", "env_steps_per_s"}


def run_train(*flags, timeout=240):
    return subprocess.run([sys.executable, "train.py", *flags], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def read_rows(run_dir):
    with open(Path(run_dir) / "progress.csv") as fh:
        return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in csv.DictReader(fh)]


def params(run_dir):
    return train.load_checkpoint(str(run_dir))["model"]


def same_params(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# ---------------------------------------------------------------------------------------------
# Bad flags: one line, naming the valid values, exit code 2, before any work.
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("flags, expected", [
    (["--method", "foo"], "choose from 'intnet', 'magic', 'ic3net', 'commnet', 'nocomm'"),
    (["--scenario", "city"], "choose from 'highway', 'intersection', 'merge', 'highway-far'"),
    (["--episodes", "0"], "--episodes must be a positive integer"),
    (["--horizon", "7"], "choose from 1, 2, 3, 4, 5, 6"),
])
def test_bad_flags_exit_2_with_one_line(tmp_path, flags, expected):
    result = run_train(*flags, "--out", str(tmp_path))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], result.stderr
    assert list(tmp_path.iterdir()) == []  # nothing was started


def test_unsupported_cav_count_exit_2(tmp_path):
    result = run_train("--scenario", "merge", "--n-agents", "9", "--out", str(tmp_path))
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1 and "n_cavs in 1..4" in result.stderr
    assert list(tmp_path.iterdir()) == []


def test_help_documents_every_flag():
    result = run_train("--help")
    assert result.returncode == 0
    for flag in ("--scenario", "--method", "--seed", "--episodes", "--workers", "--horizon", "--no-scheduler",
                 "--n-agents", "--out", "--resume", "--batch-size", "--lr", "--debug-nan-at-update"):
        assert flag in result.stdout
    assert "10**9" in result.stdout  # the training / evaluation seed split is stated


# ---------------------------------------------------------------------------------------------
# A tiny run, resumed; the same seed gives the same run.
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """4-episode IntNet run with 2 workers, checkpoint every 2 episodes, TensorBoard on."""
    out = tmp_path_factory.mktemp("short")
    flags = [f for f in TINY if f != "--no-tensorboard"]
    result = run_train(*flags, "--episodes", "4", "--workers", "2", "--checkpoint-every", "2", "--out", str(out))
    assert result.returncode == 0, result.stderr
    return out / "intersection__intnet__0"


def test_run_folder_contents(short_run):
    assert {"config.json", "progress.csv", "checkpoint.pt"} <= set(os.listdir(short_run))
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(short_run))
    config = json.loads((short_run / "config.json").read_text())
    assert config["args"]["batch_size"] == 20 and config["model_config"]["horizon"] == 2 and config["workers"] == 2
    ckpt = train.load_checkpoint(str(short_run))
    assert {"model", "optimizer", "config", "episodes", "rng", "progress"} <= set(ckpt)
    assert ckpt["episodes"] >= 4 and ckpt["config"]["method"] == "intnet"
    rows = read_rows(short_run)
    assert int(rows[-1]["episodes"]) == ckpt["episodes"]
    assert all(int(r["env_steps"]) >= 20 * int(r["update"]) for r in rows)  # whole episodes, >= batch_size steps each
    assert all(float(r["replay_logprob_err"]) < 1e-4 for r in rows)  # the learner replayed the rollout exactly
    assert all(int(r["links_outside_range"]) == 0 for r in rows)  # no message crossed the 60 m range
    assert all(np.isfinite(float(r["obs_loss"])) for r in rows)  # IntNet's predictor is trained (Eq. 6)
    # what shows a collapsed policy: entropy, the critic's explained variance, the action shares
    assert all(0 < float(r["entropy"]) <= np.log(5) + 1e-6 and float(r["explained_variance"]) <= 1 for r in rows)
    shares = np.array([[float(r[f]) for f in train.ACTION_SHARE_FIELDS] for r in rows])
    assert np.allclose(shares.sum(1), 1.0) and (shares >= 0).all()
    assert config["args"]["env_version"] == "v2"
    assert not [f for f in os.listdir(short_run) if ".tmp" in f]


def test_resume_continues_exactly_and_same_seed_same_run(short_run, tmp_path):
    # Resume the 4-episode run to 8 episodes ...
    resumed = run_train("--resume", str(short_run), "--episodes", "8")
    assert resumed.returncode == 0, resumed.stderr
    # ... and train 8 episodes from scratch with the same seed and worker count.
    fresh = run_train(*TINY, "--episodes", "8", "--workers", "2", "--out", str(tmp_path))
    assert fresh.returncode == 0, fresh.stderr
    fresh_dir = tmp_path / "intersection__intnet__0"
    assert read_rows(short_run) == read_rows(fresh_dir)  # same updates, same losses, same metrics
    assert same_params(params(short_run), params(fresh_dir))
    assert train.load_checkpoint(str(short_run))["episodes"] == train.load_checkpoint(str(fresh_dir))["episodes"] >= 8


def test_rerun_refuses_to_overwrite(short_run):
    result = run_train(*TINY, "--episodes", "4", "--workers", "2", "--out", str(short_run.parent))
    assert result.returncode == 2 and "--resume" in result.stderr


def test_resume_needs_a_checkpoint(tmp_path):
    result = run_train("--resume", str(tmp_path))
    assert result.returncode == 2 and "no checkpoint.pt" in result.stderr


def test_resume_rejects_a_changed_setting(short_run):
    result = run_train("--resume", str(short_run), "--method", "magic")
    assert result.returncode == 2 and "conflicts" in result.stderr


# ---------------------------------------------------------------------------------------------
# Failure paths: NaN loss, Ctrl-C, a kill during a checkpoint write.
# ---------------------------------------------------------------------------------------------
def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path):
    result = run_train(*TINY, "--method", "commnet", "--episodes", "50", "--workers", "1", "--checkpoint-every", "1",
                       "--debug-nan-at-update", "3", "--out", str(tmp_path))
    assert result.returncode == train.EXIT_NONFINITE
    assert "loss is nan at update 3" in result.stderr and "last good checkpoint" in result.stderr
    run_dir = tmp_path / "intersection__commnet__0"
    ckpt = train.load_checkpoint(str(run_dir))
    rows = read_rows(run_dir)
    assert len(rows) == 2 and ckpt["progress"]["updates"] == 2 and ckpt["episodes"] == int(rows[-1]["episodes"])
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values() if v.is_floating_point())


def wait_for(condition, proc, timeout, poll=0.2):
    """Poll `condition()` until it holds (True), `proc` exits or `timeout` seconds pass (False)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if condition():
            return True
        time.sleep(poll)
    return condition()


def logged_updates(csv_path) -> int:
    """Rows of progress.csv written so far (one per completed update)."""
    return max(len(csv_path.read_text().splitlines()) - 1, 0) if csv_path.exists() else 0


def test_ctrl_c_saves_a_resumable_checkpoint(tmp_path):
    """SIGINT once two updates are logged: exit code 130, a message naming --resume, and a checkpoint that
    records every logged update. Waits for the progress rows (not a fixed time), and never leaves the run
    (or its worker processes) behind."""
    run_dir = tmp_path / "intersection__nocomm__0"
    csv_path = run_dir / "progress.csv"
    stderr_path = tmp_path / "stderr.txt"
    with open(stderr_path, "w") as stderr_file:  # a file, not a pipe: the progress bar cannot fill it and block
        proc = subprocess.Popen([sys.executable, "train.py", *TINY, "--method", "nocomm", "--episodes", "100000",
                                 "--workers", "1", "--checkpoint-every", "100000", "--out", str(tmp_path)],
                                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=stderr_file, text=True,
                                start_new_session=True)  # its own process group, so the finally reaches the workers
        try:
            started = wait_for(lambda: logged_updates(csv_path) >= 2, proc, timeout=300)
            assert started, f"no 2 progress rows (exit code {proc.poll()}): {stderr_path.read_text()[-2000:]}"
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=120)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    stderr = stderr_path.read_text()
    assert proc.returncode == train.EXIT_INTERRUPTED, stderr
    assert "interrupted" in stderr and "--resume" in stderr
    ckpt = train.load_checkpoint(str(run_dir))
    rows = read_rows(run_dir)
    assert ckpt["progress"]["updates"] == len(rows) >= 2 and ckpt["episodes"] == int(rows[-1]["episodes"])


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    path = str(tmp_path / "checkpoint.pt")
    train.save_checkpoint(path, {"episodes": 1})

    def dies_mid_write(obj, f):
        with open(f, "wb") as fh:
            fh.write(b"half a checkpoint")
        raise KeyboardInterrupt  # killed while writing

    monkeypatch.setattr(torch, "save", dies_mid_write)
    with pytest.raises(KeyboardInterrupt):
        train.save_checkpoint(path, {"episodes": 2})
    monkeypatch.undo()
    assert train.load_checkpoint(path)["episodes"] == 1  # the previous checkpoint is intact


# ---------------------------------------------------------------------------------------------
# In-process properties of the loop (real env, real models).
# ---------------------------------------------------------------------------------------------
def test_training_and_evaluation_seeds_are_disjoint():
    env_seeds = [train.episode_seeds(seed, k)[0] for seed in range(3) for k in range(2000)]
    assert max(env_seeds) < train.EVAL_SEED_OFFSET <= min(train.eval_seeds(i)[0] for i in range(100))
    assert len(set(env_seeds)) == len(env_seeds)


@pytest.mark.parametrize("method", list(train.METHODS))
def test_replayed_forward_pass_reproduces_the_rollout(method):
    """The learner's batched forward pass with the recorded draws gives the rollout's actions'
    log-probs (same graphs, same gates), and one update is finite and changes the weights."""
    torch.manual_seed(0)
    args = train.Args(scenario="highway", method=method)  # untrained: short highway episodes of varied length
    cfg = train.model_config(args)
    env = train.make_env("highway")
    agent = env.possible_agents[0]
    model = train.build_model(method, env.observation_space(agent).shape[0], env.action_space(agent).n, cfg)
    model.eval()
    episodes = [train.run_episode(env, model, *train.episode_seeds(0, k)) for k in range(12)]
    batch = train.pack_episodes(episodes)
    assert batch["starts"][:, 1:].any()  # some row holds two episodes: the state reset is exercised
    before = {k: v.clone() for k, v in model.state_dict().items()}
    losses = train.compute_losses(model, batch, args)
    assert losses["replay_logprob_err"].item() < 1e-5
    assert ("obs_loss" in losses) == (method == "intnet")
    assert torch.isfinite(losses["loss"])
    optimizer = train.make_optimizer(model, args)
    optimizer.zero_grad()
    losses["loss"].backward()
    optimizer.step()
    assert any(not torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_packing_keeps_each_episode_whole_and_separated():
    env = train.make_env("highway")
    agent = env.possible_agents[0]
    model = train.build_model("nocomm", env.observation_space(agent).shape[0], 5, train.model_config(train.Args()))
    episodes = [train.run_episode(env, model, *train.episode_seeds(1, k)) for k in range(8)]
    batch = train.pack_episodes(episodes)
    lengths = [len(e["actions"]) for e in episodes]
    B, C, _ = batch["active"].shape
    assert C == max(lengths) + 1 and B < len(episodes)
    assert batch["env_steps"] == sum(lengths) == int(batch["active"].any(-1).sum())
    for (row, first), e, n in zip(batch["layout"], episodes, lengths):
        assert batch["starts"][row, first] and not batch["starts"][row, first + 1: first + n].any()
        assert torch.equal(batch["obs"][row, first: first + n + 1], torch.from_numpy(e["obs"]))  # incl. final obs
        assert torch.equal(batch["active"][row, first: first + n], torch.from_numpy(e["active"]))
        assert not batch["active"][row, first + n].any()  # the gap slot: returns cannot leak across episodes
