"""A new user's first commands: the README's run and evaluate commands, as written (plus a tiny budget),
leave the committed results/ untouched, and evaluate.py's no-run and bad-folder cases say so in one line."""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY_TRAIN = ["--episodes", "4", "--streams", "2", "--batch-size", "10", "--no-tensorboard"]
TINY_EVAL = ["--episodes", "2", "--workers", "1"]


def readme_commands() -> list[list[str]]:
    """The `python ...` lines of the README's first bash block (install / run / evaluate / test)."""
    block = re.search(r"```bash\n(.*?)```", (ROOT / "README.md").read_text(), re.S).group(1)
    return [line.split("#")[0].split() for line in block.splitlines() if line.startswith("python ")]


def committed_results_status() -> str:
    return subprocess.run(["git", "status", "--porcelain", "--", "results"], cwd=ROOT, capture_output=True,
                          text=True).stdout


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="needs the git checkout")
def test_readme_quick_start_leaves_the_committed_results_untouched(tmp_path):
    """The README's run and evaluate commands in a fresh working folder whose results/ is the repository's
    (a link): the run goes to runs/, the evaluation to runs/results/, and git sees nothing new in results/."""
    for entry in ROOT.iterdir():
        if entry.suffix == ".py" or entry.name in ("results", "exercises"):
            (tmp_path / entry.name).symlink_to(entry)
    before = committed_results_status()
    commands = readme_commands()
    scripts = [c[1] for c in commands]
    assert scripts == ["train.py", "evaluate.py"], commands
    for command in commands:
        extra = TINY_TRAIN if command[1] == "train.py" else TINY_EVAL
        result = subprocess.run([sys.executable, *command[1:], *extra], cwd=tmp_path, capture_output=True, text=True,
                                timeout=400)
        assert result.returncode == 0, result.stderr[-2000:]
    assert (tmp_path / "runs" / "highway__intnet__0" / "checkpoint.pt").exists()
    assert (tmp_path / "runs" / "results" / "table1_arrival.md").exists()
    assert "highway__intnet__0: arrival" in result.stdout and "(best constant)" in result.stdout
    assert committed_results_status() == before


def test_evaluate_with_no_runs_exits_2_in_one_line_and_writes_nothing(tmp_path):
    (tmp_path / "empty").mkdir()
    result = subprocess.run([sys.executable, "evaluate.py", "--runs", str(tmp_path / "empty")], cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1 and "no run folders" in result.stderr
    assert os.listdir(tmp_path / "empty") == []  # no results/ folder, no empty tables


def test_default_results_folder_sits_in_the_runs_folder():
    import evaluate

    assert evaluate.parse_args(["--runs", "results/runs"]).results == os.path.join("results/runs", "results")
    assert evaluate.parse_args(["--runs", "results/runs", "--results", "results"]).results == "results"
    one_run = next(p for p in sorted((ROOT / "results" / "runs").iterdir()) if (p / "config.json").exists())
    assert evaluate.parse_args(["--runs", str(one_run)]).results == str(one_run.parent / "results")


def test_a_damaged_run_folder_gets_one_line_from_resume_and_evaluate_skips_it(tmp_path):
    """A truncated resume.pt (what --resume reads) and checkpoint.pt (what evaluate.py reads): train.py --resume and
    evaluate.py name the file and what to do in one line; evaluate.py skips that run (and one whose config.json is
    unreadable) and evaluates the others."""
    tiny = [sys.executable, "train.py", "--scenario", "intersection", "--method", "nocomm", *TINY_TRAIN]
    for seed in ("0", "1", "2"):
        result = subprocess.run([*tiny, "--seed", seed, "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                                timeout=300)
        assert result.returncode == 0, result.stderr
    damaged, damaged_state = (tmp_path / "intersection__nocomm__1" / name for name in ("checkpoint.pt", "resume.pt"))
    for path in (damaged, damaged_state):
        path.write_bytes(path.read_bytes()[:1000])
    (tmp_path / "intersection__nocomm__2" / "config.json").write_text('{"args": {"scen')
    resume = subprocess.run([sys.executable, "train.py", "--resume", str(damaged.parent), "--episodes", "8"], cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert resume.returncode == 2 and "Traceback" not in resume.stderr
    assert len(resume.stderr.strip().splitlines()) == 1
    assert str(damaged_state) in resume.stderr and "retrain" in resume.stderr
    result = subprocess.run([sys.executable, "evaluate.py", "--runs", str(tmp_path), "--no-references", *TINY_EVAL],
                            cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0 and "Traceback" not in result.stderr, result.stderr[-2000:]
    skipped = [line for line in result.stderr.splitlines() if "skipping" in line]
    assert len(skipped) == 2 and any(str(damaged) in s for s in skipped) and any("config.json" in s for s in skipped)
    assert "intersection__nocomm__0: arrival" in result.stdout
