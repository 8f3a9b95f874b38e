"""train.py: the real script on tiny budgets (subprocess), plus the properties the trainer relies on.

Tiny runs use the intersection (episodes of at most 15 steps) with 2 streams and --batch-size 10, so
an update is about two episodes per stream and a whole run takes seconds.
"""

import csv
import dataclasses
import json
import os
import signal
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import learner  # noqa: E402
import runfolder  # noqa: E402
import train  # noqa: E402

TINY = ["--scenario", "intersection", "--batch-size", "10", "--streams", "2", "--no-tensorboard"]
TIMING_COLUMNS = {"wall_s", "collect_s", "learn_s", "episodes_per_s", "env_steps_per_s"}


def run_train(*flags, timeout=240, compiling=False):
    """train.py in a subprocess; compiling: without the suite's TORCH_COMPILE_DISABLE (conftest.py), so that
    torch.compile compiles."""
    env = {k: v for k, v in os.environ.items() if not (compiling and k == "TORCH_COMPILE_DISABLE")}
    return subprocess.run([sys.executable, "train.py", *flags], cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                          env=env)


def read_rows(run_dir):
    with open(Path(run_dir) / "progress.csv") as fh:
        return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in csv.DictReader(fh)]


def params(run_dir):
    return runfolder.load_checkpoint(str(run_dir))["model"]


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
    for flag in ("--scenario", "--method", "--seed", "--episodes", "--streams", "--backend", "--horizon", "--no-scheduler",
                 "--n-agents", "--out", "--resume", "--batch-size", "--lr", "--debug-nan-at-update", "--table-v",
                 "--no-advantage-norm", "--entropy-coeff"):
        assert flag in result.stdout
    assert "10**9" in result.stdout  # the training / evaluation seed split is stated


# ---------------------------------------------------------------------------------------------
# A tiny run, resumed; the same seed gives the same run.
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """4-episode IntNet run with 2 streams, checkpoint every 2 episodes, TensorBoard on."""
    out = tmp_path_factory.mktemp("short")
    flags = [f for f in TINY if f != "--no-tensorboard"]
    result = run_train(*flags, "--episodes", "4", "--checkpoint-every", "2", "--out", str(out))
    assert result.returncode == 0, result.stderr
    return out / "intersection__intnet__0"


def test_run_folder_contents(short_run):
    assert {"config.json", "progress.csv", "checkpoint.pt", "resume.pt"} <= set(os.listdir(short_run))
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(short_run))
    config = json.loads((short_run / "config.json").read_text())
    assert config["args"]["batch_size"] == 10 and config["model_config"]["horizon"] == 2 and config["args"]["streams"] == 2
    assert config["args"]["backend"] == "engine"
    # checkpoint.pt: the policy (weights, config, counters), what evaluate.py reads; resume.pt: the whole run state
    ckpt, state = runfolder.load_checkpoint(str(short_run)), runfolder.load_checkpoint(str(short_run / "resume.pt"))
    assert ckpt["policy_only"] and not set(runfolder.RESUME_ONLY) & set(ckpt)
    assert {"model", "config", "episodes", "progress", "model_config", "method"} <= set(ckpt)
    assert {"model", "optimizer", "config", "episodes", "rng", "progress", "progress_log"} <= set(state)
    assert same_params(ckpt["model"], state["model"]) and ckpt["progress"] == state["progress"]
    assert ckpt["episodes"] >= 4 and ckpt["config"]["method"] == "intnet"
    assert runfolder.resume_file(str(short_run)) == str(short_run / "resume.pt")
    assert runfolder.resume_file(str(short_run / "checkpoint.pt")) == str(short_run / "resume.pt")
    rows = read_rows(short_run)
    assert int(rows[-1]["episodes"]) == ckpt["episodes"]
    assert all(int(r["env_steps"]) >= 2 * 10 * int(r["update"]) for r in rows)  # whole episodes, >= batch_size per stream
    assert all(int(r["links_outside_range"]) == 0 for r in rows)  # no message crossed the 60 m range
    assert all(np.isfinite(float(r["obs_loss"])) for r in rows)  # IntNet's predictor is trained (Eq. 6)
    # what shows a collapsed policy: entropy, the critic's explained variance, the action shares
    assert all(0 < float(r["entropy"]) <= np.log(5) + 1e-6 and float(r["explained_variance"]) <= 1 for r in rows)
    shares = np.array([[float(r[f]) for f in runfolder.ACTION_SHARE_FIELDS] for r in rows])
    assert np.allclose(shares.sum(1), 1.0, atol=1e-3) and (shares >= 0).all()  # (4 significant digits each)
    assert config["args"]["env_version"] == "v2"
    assert not [f for f in os.listdir(short_run) if ".tmp" in f]


def test_resume_continues_exactly_and_same_seed_same_run(short_run, tmp_path):
    # Resume the 4-episode run to 8 episodes ...
    resumed = run_train("--resume", str(short_run), "--episodes", "8")
    assert resumed.returncode == 0, resumed.stderr
    # ... and train 8 episodes from scratch with the same seed and stream count.
    fresh = run_train(*TINY, "--episodes", "8", "--out", str(tmp_path))
    assert fresh.returncode == 0, fresh.stderr
    fresh_dir = tmp_path / "intersection__intnet__0"
    assert read_rows(short_run) == read_rows(fresh_dir)  # same updates, same losses, same metrics
    assert same_params(params(short_run), params(fresh_dir))
    assert runfolder.load_checkpoint(str(short_run))["episodes"] == runfolder.load_checkpoint(str(fresh_dir))["episodes"] >= 8


def test_compiled_resume_continues_the_same_run_up_to_float_rounding(tmp_path):
    """torch.compile of the model's forward (IntNet's default) changes speed, not the equations nor the
    random draws: resumed from one checkpoint, the compiled and the --eager run log the same updates
    (losses to float rounding, the same episodes) and end at the same parameters; a resume may
    switch it on or off, and the checkpoint's parameter names stay the module's."""
    first = run_train(*TINY, "--episodes", "4", "--out", str(tmp_path), "--eager", compiling=True)
    assert first.returncode == 0, first.stderr
    assert "compiles the model" not in first.stderr
    eager, compiled = tmp_path / "intersection__intnet__0", tmp_path / "compiled"
    shutil.copytree(eager, compiled)
    assert run_train("--resume", str(eager), "--episodes", "8", "--eager", compiling=True).returncode == 0
    result = run_train("--resume", str(compiled), "--episodes", "8", timeout=600, compiling=True)  # the default
    assert result.returncode == 0, result.stderr
    assert "the first update compiles the model (torch.compile, the default for intnet" in result.stderr
    rows_e, rows_c = read_rows(eager), read_rows(compiled)
    assert len(rows_e) == len(rows_c) > 1
    for a, b in zip(rows_e, rows_c):
        assert (a["update"], a["episodes"], a["env_steps"]) == (b["update"], b["episodes"], b["env_steps"])
        for key in ("loss", "ac_loss", "entropy", "obs_loss", "team_return"):  # (logged at 4 significant digits)
            assert float(a[key]) == pytest.approx(float(b[key]), rel=2e-3, abs=1e-6), key
    pe, pc = params(eager), params(compiled)
    assert pe.keys() == pc.keys()
    assert all(torch.allclose(pe[k], pc[k], rtol=1e-4, atol=1e-6) for k in pe)


def test_compiled_by_default_where_it_pays_and_eager_one_flag_away(monkeypatch):
    """IntNet and MAGIC compile unless --eager; the models with nothing to fuse run eagerly unless --compile;
    both flags at once are refused in one line; without a C++ compiler the error names --eager."""
    def args(*flags):
        return train.parse_args(["--scenario", "intersection", *flags])[0]

    assert train.compiles(args()) and train.compiles(args("--method", "magic"))
    assert not train.compiles(args("--eager")) and not train.compiles(args("--method", "nocomm"))
    assert train.compiles(args("--method", "nocomm", "--compile"))
    result = run_train("--scenario", "intersection", "--compile", "--eager")
    assert result.returncode == 2 and "--compile and --eager contradict each other" in result.stderr
    monkeypatch.setattr(train, "compile_disabled", lambda: False)
    monkeypatch.setattr("shutil.which", lambda name: None)
    assert "needs a C++ compiler" in train.compile_problem(args()) and "--eager" in train.compile_problem(args())
    assert train.compile_problem(args("--eager")) is None


def test_rerun_refuses_to_overwrite(short_run):
    result = run_train(*TINY, "--episodes", "4", "--out", str(short_run.parent))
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
    result = run_train(*TINY, "--method", "commnet", "--episodes", "50", "--checkpoint-every", "1",
                       "--debug-nan-at-update", "3", "--out", str(tmp_path))
    assert result.returncode == train.EXIT_NONFINITE
    assert "loss is nan at update 3" in result.stderr and "last good checkpoint" in result.stderr
    run_dir = tmp_path / "intersection__commnet__0"
    ckpt = runfolder.load_checkpoint(str(run_dir))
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
    behind. (A budget of 1,000 episodes logs every update: runfolder.log_interval.)"""
    run_dir = tmp_path / "intersection__nocomm__0"
    csv_path = run_dir / "progress.csv"
    stderr_path = tmp_path / "stderr.txt"
    with open(stderr_path, "w") as stderr_file:  # a file, not a pipe: the progress bar cannot fill it and block
        proc = subprocess.Popen([sys.executable, "train.py", *TINY, "--method", "nocomm", "--episodes", "1000",
                                 "--checkpoint-every", "100000", "--out", str(tmp_path)],
                                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=stderr_file, text=True,
                                start_new_session=True)  # its own process group, so the finally reaches all of it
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
    ckpt = runfolder.load_checkpoint(str(run_dir))
    rows = read_rows(run_dir)
    assert ckpt["progress"]["updates"] == len(rows) >= 2 and ckpt["episodes"] == int(rows[-1]["episodes"]) < 1000
    assert f"holds {ckpt['episodes']} episodes" in stderr  # the message names the checkpoint's count, not a guess


def test_a_stop_mid_update_names_the_checkpoint_it_leaves(tmp_path, monkeypatch, capsys):
    """A second Ctrl-C can land after an update has counted its episodes but before it is logged and saved:
    the message must give the checkpoint's episode count (where --resume starts), not the unsaved one."""
    calls = {"n": 0}
    real_stats = runfolder.update_stats

    def stopped_in_third_update(rollout):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt  # after progress["episodes"] grew, before the row and the checkpoint
        return real_stats(rollout)

    monkeypatch.setattr(runfolder, "update_stats", stopped_in_third_update)
    status = train.main([*TINY, "--method", "nocomm", "--episodes", "100000", "--checkpoint-every", "1",
                         "--out", str(tmp_path)])
    stderr = capsys.readouterr().err
    ckpt = runfolder.load_checkpoint(str(tmp_path / "intersection__nocomm__0"))
    reached = int(stderr.split("interrupted at ")[1].split()[0])
    assert status == train.EXIT_INTERRUPTED and ckpt["progress"]["updates"] == 2
    assert reached > ckpt["episodes"] and f"holds {ckpt['episodes']} episodes" in stderr, stderr


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    path = str(tmp_path / "checkpoint.pt")
    runfolder.save_checkpoint(path, {"episodes": 1})

    def dies_mid_write(obj, f):
        with open(f, "wb") as fh:
            fh.write(b"half a checkpoint")
        raise KeyboardInterrupt  # killed while writing

    monkeypatch.setattr(torch, "save", dies_mid_write)
    with pytest.raises(KeyboardInterrupt):
        runfolder.save_checkpoint(path, {"episodes": 2})
    monkeypatch.undo()
    assert runfolder.load_checkpoint(path)["episodes"] == 1  # the previous checkpoint is intact


# ---------------------------------------------------------------------------------------------
# The run folder's layout: a thinned progress.csv, checkpoint.pt (the policy) beside resume.pt.
# ---------------------------------------------------------------------------------------------
def row_ends(episodes: list[int], interval: int) -> list[bool]:
    """Which of a run's updates (cumulative episodes) end a progress.csv row (runfolder.ends_row)."""
    ends, before = [], 0
    for e in episodes:
        ends.append(runfolder.ends_row(before, e, interval))
        before = e if ends[-1] else before
    return ends


def test_progress_rows_per_interval_and_a_stopped_run_resumes_to_the_same_rows(tmp_path, monkeypatch):
    """progress.csv gets a row per ceil(episodes / PROGRESS_ROWS) episodes, each aggregating the updates since the
    row before (here PROGRESS_ROWS = 4 at 40 episodes: rows of 10), and training is the same run as with a row per
    update. The updates since the last row travel in resume.pt: a run stopped by a Ctrl-C in the middle of a row
    writes its partial row, and resumed it writes the uninterrupted run's rows and ends at its weights."""
    flags = [*TINY, "--method", "nocomm", "--episodes", "40", "--checkpoint-every", "1000"]
    run = "intersection__nocomm__0"
    assert train.main([*flags, "--out", str(tmp_path / "every")]) == 0  # 40 episodes: a row per update
    monkeypatch.setattr(runfolder, "PROGRESS_ROWS", 4)
    assert runfolder.log_interval(40) == 10 and runfolder.log_interval(500_000) == 125_000
    assert train.main([*flags, "--out", str(tmp_path / "thin")]) == 0
    every, thin = read_rows(tmp_path / "every" / run), read_rows(tmp_path / "thin" / run)
    assert same_params(params(tmp_path / "every" / run), params(tmp_path / "thin" / run))
    episodes = [int(r["episodes"]) for r in every]
    ends = row_ends(episodes, 10)
    assert [r["update"] for r in thin] == [r["update"] for r, end in zip(every, ends[:-1] + [True]) if end]
    assert len(every) > len(thin) == 4 and thin[-1]["episodes"] == every[-1]["episodes"]
    first = [r for r in every if int(r["update"]) <= int(thin[0]["update"])]  # the first row's updates
    weights = np.diff([0] + [int(r["episodes"]) for r in first])
    for key in ("arrival_rate", "entropy", "loss"):  # episode-weighted means (of values logged at 4 digits)
        mean = np.average([float(r[key]) for r in first], weights=weights)
        assert float(thin[0][key]) == pytest.approx(mean, rel=2e-3, abs=1e-6), key
    assert int(thin[0]["links_outside_range"]) == sum(int(r["links_outside_range"]) for r in first) == 0
    # Ctrl-C during the first update that does not end a row: the stop writes a partial row, resume.pt keeps it
    stop_at = next(u for u, end in enumerate(ends, start=1) if not end)
    real_stats, calls = runfolder.update_stats, {"n": 0}

    def ctrl_c_during(rollout):
        calls["n"] += 1
        if calls["n"] == stop_at:
            os.kill(os.getpid(), signal.SIGINT)  # the first signal: the run stops cleanly after this update
        return real_stats(rollout)

    monkeypatch.setattr(runfolder, "update_stats", ctrl_c_during)
    assert train.main([*flags, "--out", str(tmp_path / "stopped")]) == train.EXIT_INTERRUPTED
    monkeypatch.setattr(runfolder, "update_stats", real_stats)
    stopped = tmp_path / "stopped" / run
    state = runfolder.load_checkpoint(str(stopped / "resume.pt"))
    assert state["progress"]["updates"] == stop_at and len(state["progress_log"]["pending"]) >= 1
    assert int(read_rows(stopped)[-1]["update"]) == stop_at  # the partial row
    assert train.main(["--resume", str(stopped)]) == 0
    assert read_rows(stopped) == thin and same_params(params(stopped), params(tmp_path / "thin" / run))


def test_a_run_from_before_resume_pt_resumes_from_its_full_checkpoint(tmp_path):
    """A run folder of an older train.py holds one full checkpoint.pt and no resume.pt: --resume reads it and
    continues exactly (the next checkpoint writes both files). A policy-only checkpoint.pt without resume.pt (a
    committed run) is refused in one line."""
    old = tmp_path / "old" / "intersection__nocomm__0"
    assert run_train(*TINY, "--method", "nocomm", "--episodes", "4", "--out", str(old.parent)).returncode == 0
    state = runfolder.load_checkpoint(str(old / "resume.pt"))
    state.pop("progress_log")  # what an older train.py wrote as checkpoint.pt
    runfolder.save_checkpoint(str(old / "checkpoint.pt"), state)
    os.remove(old / "resume.pt")
    assert runfolder.resume_file(str(old)) == str(old / "checkpoint.pt")
    resumed = run_train("--resume", str(old), "--episodes", "8")
    assert resumed.returncode == 0, resumed.stderr
    whole = run_train(*TINY, "--method", "nocomm", "--episodes", "8", "--out", str(tmp_path / "whole"))
    assert whole.returncode == 0, whole.stderr
    assert read_rows(old) == read_rows(tmp_path / "whole" / old.name)
    assert same_params(params(old), params(tmp_path / "whole" / old.name))
    assert (old / "resume.pt").exists() and runfolder.load_checkpoint(str(old))["policy_only"]
    os.remove(old / "resume.pt")
    refused = run_train("--resume", str(old), "--episodes", "12")
    assert refused.returncode == 2 and "holds the policy only" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1


def test_a_500k_episode_run_logs_at_most_1000_rows(tmp_path):
    """The logger alone, fed 500,000 episodes in updates of 16 to 80 episodes (16 streams): rows of 500 episodes,
    at most 1,000 of them, every one a multiple of 500 crossed, the last at the run's end; sums and episode-weighted
    means over the rows are those over the updates (to 4 significant digits)."""
    args = train.Args(episodes=500_000, tensorboard=False)
    log = runfolder.ProgressLog(str(tmp_path), args, {}, None, {"updates": 0, "episodes": 0})
    rng = np.random.default_rng(0)
    progress, arrived, steps = {"updates": 0, "episodes": 0, "env_steps": 0}, 0.0, 0
    while progress["episodes"] < args.episodes:
        n = int(rng.integers(16, 81))
        progress.update(updates=progress["updates"] + 1, episodes=progress["episodes"] + n,
                        env_steps=progress["env_steps"] + 10 * n)
        row = {k: float(rng.random()) for k in runfolder.CSV_FIELDS}
        row.update(update=progress["updates"], episodes=progress["episodes"], env_steps=progress["env_steps"],
                   links_outside_range=0, arrival_rate=100.0 * rng.random())
        arrived += row["arrival_rate"] * n
        log.add(row, last=progress["episodes"] >= args.episodes)
    log.close()
    with open(tmp_path / "progress.csv") as fh:
        rows = list(csv.DictReader(fh))
    ends = [int(r["episodes"]) for r in rows]
    assert len(rows) <= 1000 and ends[-1] == progress["episodes"] and int(rows[-1]["update"]) == progress["updates"]
    assert all(e // 500 > b // 500 for b, e in zip([0] + ends, ends))
    per_row = np.diff([0] + ends)
    assert np.average([float(r["arrival_rate"]) for r in rows], weights=per_row) == pytest.approx(
        arrived / progress["episodes"], rel=1e-4)
    assert (tmp_path / "progress.csv").stat().st_size < 300_000


# ---------------------------------------------------------------------------------------------
# In-process properties of the loop (real env, real models).
# ---------------------------------------------------------------------------------------------
def test_training_and_evaluation_seeds_are_disjoint():
    env_seeds = [train.episode_seeds(seed, k)[0] for seed in range(3) for k in range(2000)]
    assert max(env_seeds) < train.EVAL_SEED_OFFSET <= min(train.eval_seeds(i)[0] for i in range(100))
    assert len(set(env_seeds)) == len(env_seeds)


def test_both_simulators_train_the_same_model(tmp_path):
    """--backend engine (the default) and --backend highway-env (B env.py envs) play the same episodes:
    the same seeds give bit-identical runs, logs and weights (engine.py's parity, seen from training)."""
    for backend in ("engine", "highway-env"):
        result = run_train(*TINY, "--scenario", "merge", "--episodes", "6", "--backend", backend,
                           "--out", str(tmp_path), "--run-name", backend)
        assert result.returncode == 0, result.stderr
    assert read_rows(tmp_path / "engine") == read_rows(tmp_path / "highway-env")
    assert same_params(params(tmp_path / "engine"), params(tmp_path / "highway-env"))


def make_rollout(method, streams=3, quota=12, scenario="highway"):
    torch.manual_seed(0)
    args = train.Args(scenario=scenario, method=method, streams=streams)
    envs = train.make_envs(args)
    envs.reset()
    model = train.build_model(method, envs.obs_dim, 5, train.model_config(args))
    return args, model, envs, train.collect_rollout(envs, model, quota)


@pytest.mark.parametrize("method", list(train.METHODS))
def test_lockstep_rollout_gives_a_finite_update(method):
    """One batched forward per step for all streams: gradients reach the weights through the rollout
    itself (no second pass), and one update is finite and changes the weights."""
    args, model, envs, rollout = make_rollout(method)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    losses = learner.compute_losses(rollout, model.reward_type, args)
    assert ("obs_loss" in losses) == (method == "intnet")
    assert torch.isfinite(losses["loss"]) and rollout["log_prob"].requires_grad
    optimizer = learner.make_optimizer(model, args)
    optimizer.zero_grad()
    losses["loss"].backward()
    optimizer.step()
    assert any(not torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_streams_play_whole_episodes_until_their_quota():
    """Each stream runs from an episode's first step to an episode's last, at least `quota` steps, then
    waits masked; the returns stop at every episode's end; the next update starts fresh episodes."""
    args, model, envs, rollout = make_rollout("nocomm", streams=4, quota=12)
    running, ends, active = rollout["running"].numpy(), rollout["ends"].numpy(), rollout["active"].numpy()
    for b in range(4):
        played = int(running[b].sum())
        assert running[b, :played].all() and not running[b, played:].any()  # a prefix: then it waits
        assert played >= 12 and ends[b, played - 1]  # its quota, ending at an episode's end
        assert not active[b, played:].any()
    assert rollout["env_steps"] == int(running.sum())
    assert len(rollout["episodes"]) == int(ends.sum())
    returns = learner.episode_returns(rollout, "team", "v2", args.gamma)
    last = torch.from_numpy(ends)
    tail = args.gamma * learner.tail_value(rollout["tail_steps"], rollout["tail_reward"], args.gamma)
    team = rollout["team_reward"] + tail
    assert torch.allclose(returns[last][:, 0], team[last])  # R at an episode's last step: its own reward only
    assert (envs.step_count == 0).all()  # every stream waits at the start of its next episode
    # the recurrent state starts afresh at every episode start within a stream
    b, t = [(b, t) for b, t in zip(*np.nonzero(ends[:, :-1])) if running[b, t + 1]][0]
    with torch.no_grad():
        out, _ = model(rollout["obs"][b:b + 1, t + 1], model.initial_state(1, envs.n_agents),
                       rollout["comm_mask"][b:b + 1, t + 1], rollout["active"][b:b + 1, t + 1])
    assert torch.allclose(out.value[0], rollout["value"][b, t + 1].detach(), atol=1e-6)


# ---------------------------------------------------------------------------------------------
# This project's learner defaults (docs/learners.md), the paper's Table V one flag away.
# ---------------------------------------------------------------------------------------------
def test_table_v_flag_restores_the_papers_settings_and_explicit_flags_win():
    args, _ = train.parse_args([])
    assert (args.lr, args.batch_size, args.advantage_norm, args.entropy_coeff) == (1e-3, 25, True, 0.05)
    paper, _ = train.parse_args(["--table-v"])
    assert {k: getattr(paper, k) for k in train.TABLE_V_SETTINGS} == train.TABLE_V_SETTINGS
    assert (paper.lr, paper.batch_size, paper.advantage_norm, paper.entropy_coeff) == (1e-4, 200, False, 0.0)
    assert paper.gamma == args.gamma and paper.value_coeff == args.value_coeff == 0.01  # Table V in both
    mixed, _ = train.parse_args(["--table-v", "--lr", "3e-4", "--entropy-coeff", "0.01"])
    assert (mixed.lr, mixed.batch_size, mixed.advantage_norm, mixed.entropy_coeff) == (3e-4, 200, False, 0.01)
    off, _ = train.parse_args(["--no-advantage-norm"])
    assert off.advantage_norm is False and off.lr == 1e-3


def test_runs_saved_before_advantage_norm_load_with_the_raw_advantage():
    """A config without the field was trained on Eq. (7)'s raw advantage: it must not take today's default."""
    old = {k: v for k, v in train.Args().__dict__.items() if k not in ("advantage_norm", "table_v")}
    assert train.saved_args(old).advantage_norm is False
    assert train.saved_args({**old, "advantage_norm": True}).advantage_norm is True


def test_reward_override_is_recorded_and_named(tmp_path):
    """--reward individual trains No-Comm (a team-reward method) on each CAV's own reward: the run's
    name and config say so, and evaluate.py reads the reward type from the config."""
    args, _ = train.parse_args(["--method", "nocomm", "--reward", "individual"])
    assert train.default_run_name(args, 4) == "highway__nocomm-rindividual__0"
    assert train.default_run_name(train.parse_args(["--method", "nocomm"])[0], 4) == "highway__nocomm__0"
    result = run_train(*TINY, "--method", "nocomm", "--reward", "individual", "--episodes", "2", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    config = json.loads((tmp_path / "intersection__nocomm-rindividual__0" / "config.json").read_text())
    assert config["reward_type"] == "individual" and config["args"]["reward"] == "individual"


def test_resume_with_table_v_compares_the_settings_it_stands_for(short_run):
    """--table-v on --resume means its four settings: refused for a run trained with this project's defaults."""
    args, explicit = train.parse_args(["--resume", str(short_run), "--table-v"])
    with pytest.raises(ValueError, match="conflicts with the resumed run's value"):
        train.resolve_resume(args, explicit)
    args, explicit = train.parse_args(["--resume", str(short_run)])
    assert train.resolve_resume(args, explicit)[0].lr == 1e-3


def test_linear_lr_schedule_falls_to_zero_at_the_budget(tmp_path):
    """--lr-schedule linear: each update's lr is --lr x (1 - episodes so far / --episodes), logged per
    update; the run is named for it and a constant schedule logs --lr throughout."""
    args, _ = train.parse_args(["--lr-schedule", "linear", "--lr", "0.002", "--episodes", "100"])
    assert train.default_run_name(args, 4) == "highway__intnet-lrlinear__0"
    assert [learner.scheduled_lr(args, e) for e in (0, 25, 100, 130)] == [0.002, 0.0015, 0.0, 0.0]
    assert learner.scheduled_lr(train.parse_args(["--lr", "0.002"])[0], 99) == 0.002
    result = run_train(*TINY, "--method", "nocomm", "--lr-schedule", "linear", "--episodes", "12", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    rows = read_rows(tmp_path / "intersection__nocomm-lrlinear__0")
    done = [0] + [int(r["episodes"]) for r in rows[:-1]]
    assert len(rows) > 2 and [float(r["lr"]) for r in rows] == pytest.approx([1e-3 * (1 - d / 12) for d in done], rel=1e-3)
    result = run_train(*TINY, "--method", "nocomm", "--episodes", "4", "--out", str(tmp_path))
    assert all(float(r["lr"]) == 1e-3 for r in read_rows(tmp_path / "intersection__nocomm__0"))


def test_linear_entropy_schedule_weighs_each_updates_loss(tmp_path):
    """--entropy-schedule linear: each update's loss is ac_loss - c x entropy with c = --entropy-coeff x
    (1 - episodes so far / --episodes), logged per update; the run is named for it, and its budget cannot be
    changed on --resume (the schedule would bend mid-run)."""
    args, _ = train.parse_args(["--entropy-schedule", "linear", "--entropy-coeff", "0.04", "--episodes", "100"])
    assert train.default_run_name(args, 4) == "highway__intnet-entlinear__0"
    assert [learner.scheduled_entropy_coeff(args, e) for e in (0, 25, 100, 130)] == pytest.approx([0.04, 0.03, 0.0, 0.0])
    assert learner.scheduled_entropy_coeff(train.parse_args(["--entropy-coeff", "0.04"])[0], 99) == 0.04
    result = run_train(*TINY, "--method", "nocomm", "--entropy-schedule", "linear", "--episodes", "12", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    run = tmp_path / "intersection__nocomm-entlinear__0"
    rows = read_rows(run)
    done = [0] + [int(r["episodes"]) for r in rows[:-1]]
    coeffs = [float(r["entropy_coeff"]) for r in rows]
    assert len(rows) > 2 and coeffs == pytest.approx([0.05 * (1 - d / 12) for d in done], rel=1e-3)
    # No-Comm has no Eq. (6) term and no price: the logged loss is Eq. (7)'s minus this update's entropy bonus
    # (each of the three logged at 4 significant digits, so within half a unit of the 4th digit of each)
    for r, c in zip(rows, coeffs):
        loss, ac, bonus = float(r["loss"]), float(r["ac_loss"]), c * float(r["entropy"])
        assert abs(loss - (ac - bonus)) <= 1e-3 * (abs(loss) + abs(ac) + bonus) + 1e-9
    refused = run_train("--resume", str(run), "--episodes", "24")
    assert refused.returncode == 2 and "linear entropy schedule" in refused.stderr


def test_linear_lr_schedule_goes_on_falling_when_a_resume_changes_the_budget(tmp_path):
    """A run stopped at d of a 24-episode budget and resumed to 48 continues from its lr, 1e-3 (1 - d/24),
    down to 0 at 48: no jump back up; a run that finished its schedule is not extended at lr 0."""
    run = tmp_path / "intersection__nocomm-lrlinear__0"
    assert run_train(*TINY, "--method", "nocomm", "--lr-schedule", "linear", "--episodes", "8", "--out",
                     str(tmp_path)).returncode == 0
    refused = run_train("--resume", str(run), "--episodes", "16")
    assert refused.returncode == 2 and "finished its linear lr schedule at 8 episodes" in refused.stderr
    ckpt = runfolder.load_checkpoint(str(run / "resume.pt"))   # as if it had been stopped at d of a 24-episode budget
    ckpt["config"]["episodes"] = 24
    runfolder.save_checkpoint(str(run / "resume.pt"), ckpt)
    d = ckpt["episodes"]
    assert run_train("--resume", str(run), "--episodes", "48").returncode == 0
    rows = read_rows(run)
    resumed = [r for r in rows if int(r["update"]) > ckpt["progress"]["updates"]]
    lr0 = 1e-3 * (1 - d / 24)
    done = [d] + [int(r["episodes"]) for r in resumed[:-1]]
    assert [float(r["lr"]) for r in resumed] == pytest.approx([lr0 * (1 - (e - d) / (48 - d)) for e in done], rel=1e-3)
    assert runfolder.load_checkpoint(str(run))["progress"]["lr_anchor"] == pytest.approx([d, lr0])


def test_init_from_starts_a_new_run_from_the_source_weights(short_run, tmp_path):
    """--init-from (a curriculum over the CAV count): the 2-CAV run starts from the 4-CAV run's weights (an lr
    of 1e-9 leaves them where they were), with fresh counters, and says where it came from; a source of another
    method or shape, or --init-from beside --resume, is refused in one line before anything is written."""
    result = run_train(*TINY, "--n-agents", "2", "--episodes", "1", "--lr", "1e-9", "--init-from", str(short_run),
                       "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    run = tmp_path / "intersection__intnet-n2-init__0"
    source, started = runfolder.load_checkpoint(str(short_run)), runfolder.load_checkpoint(str(run))
    assert source["model"].keys() == started["model"].keys()
    assert all(torch.allclose(source["model"][k], started["model"][k], atol=1e-6) for k in source["model"])
    assert started["progress"]["updates"] == 1 and started["n_agents"] == 2
    assert json.loads((run / "config.json").read_text())["args"]["init_from"] == str(short_run)
    for flags, message in ((["--method", "nocomm"], "holds a model of --method intnet"),
                           (["--horizon", "3"], "horizon (2 there, 3 here)"),
                           (["--scenario", "merge"], "obs_dim"), (["--observation", "target-speed"], "obs_dim")):
        refused = run_train(*TINY, *flags, "--episodes", "1", "--init-from", str(short_run), "--out", str(tmp_path / "no"))
        assert refused.returncode == 2 and message in refused.stderr and len(refused.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "no").exists()
    refused = run_train("--resume", str(run), "--init-from", str(short_run))
    assert refused.returncode == 2 and "give one of them" in refused.stderr
    refused = run_train(*TINY, "--episodes", "1", "--init-from", str(tmp_path), "--out", str(tmp_path / "no"))
    assert refused.returncode == 2 and "no checkpoint.pt there" in refused.stderr and not (tmp_path / "no").exists()


def test_an_observation_deviation_is_named_and_evaluated_on_its_own_observation():
    """--observation: the run name says it (-o<variant>), the paper's runs keep their env spec, and a
    saved run's spec (what evaluate.py rebuilds the env from) builds the variant's observation, which
    the model's input layer was sized for."""
    import evaluate
    import intnet

    paper = train.Args(scenario="intersection", method="nocomm")
    variant = train.Args(scenario="intersection", method="nocomm", observation="target-speed")
    assert "observation_variant" not in train.env_kwargs(paper)
    assert train.default_run_name(variant, 4) == "intersection__nocomm-otarget-speed__0"
    saved = train.saved_args(json.loads(json.dumps(dataclasses.asdict(variant))))
    spec = {**train.env_kwargs(saved), "backend": "engine"}
    env, model = evaluate.build_env_and_model("nocomm", spec, dataclasses.asdict(intnet.IntNetConfig()))
    obs, _ = env.reset(seed=0)
    assert obs["cav_0"].shape == (136,) and model.encoder.embed.in_features == 136


def test_n_hdvs_variant_trains_and_is_scored_apart(tmp_path):
    """--n-hdvs 0: the run's envs hold no human driver, its folder is named -hdv0, and evaluate.py scores it
    under its own scenario label, whose reference policies play the same variant."""
    import engine
    import evaluate

    args, _ = train.parse_args(["--scenario", "intersection", "--method", "nocomm", "--n-hdvs", "0", "--out", str(tmp_path)])
    assert train.default_run_name(args, 4) == "intersection__nocomm-hdv0__0"
    envs = train.make_envs(args, n_envs=2)
    assert envs.n_hdvs == 0 and envs.n_slots == 4  # 4 CAVs and nothing else on the road
    assert train.scenario_label("intersection", 2) == "intersection"  # Table IV's count: the paper's cell
    assert train.parse_scenario_label("intersection-hdv0") == ("intersection", 0)
    assert train.parse_scenario_label("highway-far") == ("highway-far", None)
    run = {"config": {"args": dataclasses.asdict(args), "n_agents": 4}}
    assert evaluate.run_key(run)["scenario"] == "intersection-hdv0"
    evaluate._reference_envs.clear()
    evaluate.reference_episode(("intersection-hdv0", 4, "v2", "constant:SLOWER", 0, "highway-env"))
    core = evaluate._reference_envs[("intersection-hdv0", 4, "v2", "highway-env")].core
    assert len(core.road.vehicles) == len(core.controlled_vehicles) == 4
    assert isinstance(envs, engine.BatchedScenario)
    with pytest.raises(SystemExit):
        train.parse_args(["--n-hdvs", "9"])
