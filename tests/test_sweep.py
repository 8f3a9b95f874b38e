"""tools/sweep.py: which runs each table needs, and that a sweep starts, skips and resumes real runs.

The real sweeps use tiny budgets (intersection episodes, 2 streams, 10 env steps per update).
"""

import json
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import evaluate  # noqa: E402
from tools import sweep  # noqa: E402
import runfolder  # noqa: E402
import train  # noqa: E402

TINY = "--batch-size 10 --streams 2 --no-tensorboard"


def names(table, seeds=(0,)):
    return [r.name for r in sweep.table_runs(table, seeds)]


def test_each_table_lists_the_readme_runs():
    t1 = names("table1", (0, 1, 2))
    assert len(t1) == 5 * 4 * 3 and len(set(t1)) == len(t1)
    assert "intersection__intnet__0" in t1 and "highway-far__magic__2" in t1
    assert names("table2") == [f"intersection__{m}{'' if n == 4 else f'-n{n}'}__0" for m in ("intnet", "ic3net")
                               for n in (2, 4, 6, 8, 10)]
    assert names("table3") == ["intersection__intnet__0", "intersection__intnet-nosched__0"]
    assert names("fig8") == [f"merge__intnet{'' if h == 2 else f'-H{h}'}__0" for h in range(1, 7)]
    # shared runs are one folder: Table I's intersection IntNet run is Table II's 4-CAV and Table III's scheduler run
    every = {n for t in sweep.TABLES for n in names(t, (0, 1, 2))}
    assert len(every) == 60 + 8 * 3 + 1 * 3 + 5 * 3


def test_run_names_are_train_py_folders():
    run = sweep.Run(("--scenario", "intersection", "--method", "ic3net", "--n-agents", "8", "--seed", "1"))
    args, _ = train.parse_args(list(run.flags))
    assert run.name == "intersection__ic3net-n8__1" == train.default_run_name(args, 4)


def test_extra_flags_are_part_of_the_run_and_its_folder(tmp_path):
    """--train-flags that change train.py's folder name change sweep's too, so a rerun finds the run;
    a folder without a checkpoint (killed before its first one) is started again, not refused."""
    run = sweep.Run(("--scenario", "merge", "--method", "nocomm", "--seed", "0", "--reward", "individual", "--table-v"))
    assert run.name == "merge__nocomm-rindividual-tablev__0"
    (tmp_path / run.name).mkdir()
    argv, what = sweep.command(run, str(tmp_path), 100)
    assert what == "restart (no checkpoint yet) -> 100 episodes"
    assert argv[2:] == list(run.flags) + ["--episodes", "100", "--out", str(tmp_path), "--learner-threads", "1"]


def test_compile_goes_on_every_command_and_not_into_the_folder_name(tmp_path):
    run = sweep.Run(("--scenario", "merge", "--method", "intnet", "--seed", "0"))
    start, _ = sweep.command(run, str(tmp_path), 100, compile=True)
    assert start[-1] == "--compile" and run.name == "merge__intnet__0"
    assert train.main(["--scenario", "merge", "--method", "nocomm", "--episodes", "4", "--batch-size", "10", "--streams",
                       "2", "--no-tensorboard", "--out", str(tmp_path), "--run-name", run.name]) == 0  # a checkpoint
    resume, what = sweep.command(run, str(tmp_path), 100, compile=True)
    assert what.startswith("resume at") and resume[2:] == ["--resume", str(tmp_path / run.name), "--episodes", "100",
                                                           "--compile"]
    assert "--compile" not in sweep.command(run, str(tmp_path), 100)[0]


def sweep_cmd(*flags):
    """`python -m tools.sweep FLAGS` as a subprocess (the Ray test: Ray in a process of its own)."""
    return subprocess.run([sys.executable, "-m", "tools.sweep", *flags], cwd=ROOT, capture_output=True, text=True, timeout=400)


@pytest.fixture
def sweep_main(capsys):
    """sweep.main(FLAGS) in this process, like sweep_cmd but without a new interpreter importing torch
    each time (its runs are still train.py subprocesses). -> .returncode, .stdout, .stderr"""
    def call(*flags):
        try:
            rc = sweep.main(list(flags))
        except SystemExit as exit:  # argparse's error: exit code 2, the message on stderr
            rc = exit.code
        out, err = capsys.readouterr()
        return SimpleNamespace(returncode=rc, stdout=out, stderr=err)
    return call


def test_sweep_starts_skips_and_resumes_runs(tmp_path, sweep_main):
    """Without Ray: both Table III runs start, a second call skips them, a larger budget resumes them
    exactly where their checkpoints stopped."""
    out = tmp_path / "runs"
    first = sweep_main("table3", "--seeds", "0", "--episodes", "4", "--out", str(out), "--no-ray", "--train-flags", TINY)
    assert first.returncode == 0, first.stdout + first.stderr
    for name in ("intersection__intnet__0", "intersection__intnet-nosched__0"):
        assert sweep.episodes_done(str(out / name)) >= 4
        assert (out / f"{name}.log").exists()
    config = runfolder.load_checkpoint(str(out / "intersection__intnet-nosched__0"))["config"]
    assert config["no_scheduler"] and config["batch_size"] == 10 and config["learner_threads"] == 1
    again = sweep_main("table3", "--seeds", "0", "--episodes", "4", "--out", str(out), "--no-ray")
    assert again.returncode == 0 and "nothing to run" in again.stdout and again.stdout.count("done (") == 2
    done = {n: sweep.episodes_done(str(out / n)) for n in ("intersection__intnet__0", "intersection__intnet-nosched__0")}
    budget = max(done.values()) + 10  # an update holds whole episodes, so a run may pass its budget a little
    more = sweep_main("table3", "--seeds", "0", "--episodes", str(budget), "--out", str(out), "--no-ray", "--dry-run")
    for n, before in done.items():
        assert f"{n:34s} resume at {before:,} -> {budget:,} episodes" in more.stdout
    assert more.stdout.count("--resume") == 2
    assert {n: sweep.episodes_done(str(out / n)) for n in done} == done  # a dry run runs nothing
    more = sweep_main("table3", "--seeds", "0", "--episodes", str(budget), "--out", str(out), "--no-ray")
    assert more.returncode == 0, more.stdout + more.stderr
    assert all(sweep.episodes_done(str(out / n)) >= budget for n in done)
    # --collect: the finished runs' small files and the exact commands, nothing else; unfinished runs stay out
    dest = tmp_path / "collected"
    # evaluate.py's cache of this checkpoint goes too; one of an earlier checkpoint (another digest) stays behind
    src = out / "intersection__intnet-nosched__0"
    digest = evaluate.checkpoint_digest(str(src / "checkpoint.pt"))
    (src / "eval_sampled_3.json").write_text(json.dumps({"checkpoint_sha256": digest, "format": evaluate.EVAL_FORMAT}))
    (src / "eval_sampled_100.json").write_text(json.dumps({"checkpoint_sha256": "0" * 64, "format": evaluate.EVAL_FORMAT}))
    (dest / src.name).mkdir(parents=True)
    (dest / src.name / "eval_sampled_100.json").write_text("{}")  # collected before: stale now, removed
    got = sweep_main("table3", "--seeds", "0", "--episodes", str(budget), "--out", str(out), "--collect", str(dest))
    assert got.returncode == 0 and got.stdout.count("collected (") == 2, got.stdout + got.stderr
    assert got.stdout.count("1 stale eval cache(s) left behind") == 1, got.stdout
    run = dest / "intersection__intnet-nosched__0"
    assert sorted(p.name for p in run.iterdir()) == ["checkpoint.pt", "commands.txt", "config.json", "eval_sampled_3.json",
                                                      "progress.csv"]
    commands = (run / "commands.txt").read_text().splitlines()
    assert commands[0].startswith("python train.py --scenario intersection --method intnet --no-scheduler --seed 0 ")
    assert commands[1] == f"python train.py --resume {out / run.name} --episodes {budget}" and len(commands) == 2
    assert sweep.episodes_done(str(run)) == sweep.episodes_done(str(out / run.name))
    later = sweep_main("table3", "--seeds", "0", "--episodes", str(budget + 10**6), "--out", str(out), "--collect",
                      str(tmp_path / "none"))
    assert later.stdout.count("not finished") == 2 and not (tmp_path / "none").exists()


def test_only_keeps_the_matching_runs_glob_by_glob(tmp_path, sweep_main):
    result = sweep_main("table1", "--seeds", "0,1", "--only", "merge__*,*__intnet__1", "--out", str(tmp_path), "--dry-run")
    assert result.returncode == 0, result.stderr
    listed = [line.split()[0] for line in result.stdout.splitlines() if "-> 100,000 episodes" in line]
    assert listed == ([f"merge__{m}__{s}" for s in (0, 1) for m in sweep.METHODS] +  # merge__intnet__1 once
                      ["highway__intnet__1", "intersection__intnet__1", "highway-far__intnet__1"])
    assert "13 runs" in result.stdout


def test_several_tables_run_in_the_order_given_and_shared_runs_once(tmp_path, sweep_main):
    result = sweep_main("table3", "table2", "--seeds", "0", "--only", "*intnet*", "--out", str(tmp_path), "--dry-run")
    assert result.returncode == 0, result.stderr
    listed = [line.split()[0] for line in result.stdout.splitlines() if "-> 100,000 episodes" in line]
    assert listed == ["intersection__intnet__0", "intersection__intnet-nosched__0"] + [
        f"intersection__intnet-n{n}__0" for n in (2, 6, 8, 10)]


@pytest.mark.parametrize("flags, expected", [
    (["table3", "--only", "merge__*"], "--only: 'merge__*' matches none of the 6 run folders of table3"),
    (["table1", "--only", "merge__*,intersecton__*"], "--only: 'intersecton__*' matches none of the 60"),
    (["table1", "tableX"], "unknown table 'tableX'"),
    (["table9"], "unknown table 'table9'"),
    (["table1", "--seeds", "a,b"], "--seeds must be comma-separated integers"),
    (["table1", "--episodes", "0"], "--episodes must be a positive integer"),
    (["table1", "--train-flags", "--bogus 1"], "is not valid for train.py"),
    (["tabel1"], "unknown table 'tabel1'"),
    ([], "name a table"),
    (["table3", "--slim", "results/runs"], "--slim DIR names no table"),
    (["--slim", "no/such/folder"], "no such folder"),
])
def test_bad_flags_exit_2(flags, expected, sweep_main):
    result = sweep_main(*flags, "--dry-run")
    assert result.returncode == 2 and expected in result.stderr, result.stderr


def test_sweep_on_ray_with_two_cpus(tmp_path):
    """Ray (optional extra): the same runs as Ray tasks on this machine."""
    pytest.importorskip("ray")
    out = tmp_path / "runs"
    result = sweep_cmd("table3", "--seeds", "0", "--episodes", "3", "--out", str(out), "--train-flags", TINY)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "2 runs on Ray (this machine)" in result.stdout
    for name in ("intersection__intnet__0", "intersection__intnet-nosched__0"):
        assert sweep.episodes_done(str(out / name)) >= 3


def test_a_stopped_sweep_stops_its_runs_the_clean_way(tmp_path):
    """The stop file a stopped sweep (Ctrl-C, SIGTERM) writes: a running run gets SIGTERM and leaves
    its checkpoint, a run not yet started does not start. (run_one as Ray runs it, without Ray.)"""
    out, stop = tmp_path / "runs", tmp_path / "runs" / sweep.STOP_FILE
    out.mkdir()
    run = sweep.Run(("--scenario", "intersection", "--method", "nocomm", "--seed", "0", *TINY.split()))
    argv, _ = sweep.command(run, str(out), 10**6)
    done = {}
    worker = threading.Thread(target=lambda: done.update(rc=sweep.run_one(argv, str(out / "a.log"), str(stop))[0]))
    worker.start()
    progress = out / run.name / "progress.csv"
    deadline = time.time() + 120
    while time.time() < deadline and not (progress.exists() and len(progress.read_text().splitlines()) > 2):
        time.sleep(0.5)
    stop.write_text("")
    worker.join(timeout=120)
    assert sweep.STOPPED == train.EXIT_INTERRUPTED  # a stopped sweep exits as its stopped runs do
    assert done["rc"] == train.EXIT_INTERRUPTED and sweep.episodes_done(str(out / run.name)) > 0
    assert "train.py: interrupted at" in (out / "a.log").read_text()
    assert sweep.run_one(argv, str(out / "b.log"), str(stop)) == (sweep.STOPPED, 0.0) and not (out / "b.log").exists()


def test_collect_finds_a_command_that_follows_a_killed_runs_progress_bar(tmp_path, monkeypatch):
    """A run killed mid-bar leaves no newline: the next command's "$ " line follows its bar."""
    out, dest = tmp_path / "runs", tmp_path / "dest"
    run = sweep.Run(("--scenario", "intersection", "--method", "nocomm", "--seed", "0"))
    (out / run.name).mkdir(parents=True)
    for name in sweep.COLLECTED:
        (out / run.name / name).write_text("")
    monkeypatch.setattr(sweep, "episodes_done", lambda path: 10)
    start = f"{sys.executable} train.py --scenario intersection --method nocomm --seed 0 --episodes 10"
    resume = f"{sys.executable} train.py --resume {out / run.name} --episodes 10"
    (out / f"{run.name}.log").write_text(f"$ {start}\n\rbar:  5%| 50/1000 [00:01]\rbar: 9%| 90/1000 [00:02]"
                                         f"$ {resume} --compile\n\rbar: 100%|\ndone\n")
    assert "2 command(s)" in sweep.collect(run, str(out), str(dest), 10)
    assert (dest / run.name / "commands.txt").read_text().splitlines() == [
        "python train.py --scenario intersection --method nocomm --seed 0 --episodes 10",
        f"python train.py --resume {out / run.name} --episodes 10 --compile"]


def test_the_bandwidth_sweep_spans_no_comm_every_price_and_no_scheduler():
    assert names("bandwidth") == (["intersection__nocomm__0", "intersection__intnet__0", "intersection__intnet-nosched__0"]
                                  + [f"intersection__intnet-cc{c:g}__0" for c in sweep.BANDWIDTH_PRICES]
                                  + [f"intersection__intnet-ct{r:g}s{s:g}__0" for r, s in sweep.BANDWIDTH_TARGETS])
    assert all(0 < c < 1 for c in sweep.BANDWIDTH_PRICES) and list(sweep.BANDWIDTH_PRICES) == sorted(sweep.BANDWIDTH_PRICES)
