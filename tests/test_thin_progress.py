"""tools/thin_progress.py: an older run folder brought to the committed layout, on tiny runs trained here.

A run of an older train.py has a progress.csv with a row per update and a full checkpoint.pt (weights, optimiser,
RNG states). The tool must give the progress.csv that today's train.py writes for the same run (the same rows,
the same aggregation, 4 significant digits) and a policy-only checkpoint.pt with bitwise the same weights, and
carry evaluate.py's cached evaluations over to the new file's digest.
"""

import csv
import json
import os
import shutil

import numpy as np
import pytest

import evaluate
import runfolder
import train
from test_train import TIMING_COLUMNS, TINY, same_params
from tools import thin_progress

RUN = "intersection__nocomm__0"
FLAGS = [*TINY, "--method", "nocomm", "--episodes", "40", "--checkpoint-every", "1000"]


def raw_rows(run_dir):
    with open(os.path.join(run_dir, "progress.csv")) as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """(a run as an older train.py left it: a row per update, a full checkpoint.pt, no resume.pt; the same run as
    today's train.py writes it with rows of 10 episodes, PROGRESS_ROWS = 4)."""
    out = tmp_path_factory.mktemp("thin")
    assert train.main([*FLAGS, "--out", str(out / "old")]) == 0  # 40 episodes: a row per update
    old = out / "old" / RUN
    state = runfolder.load_checkpoint(str(old / "resume.pt"))
    state.pop("progress_log")
    runfolder.save_checkpoint(str(old / "checkpoint.pt"), state)  # a full checkpoint.pt, as older runs have
    os.remove(old / "resume.pt")
    rows_before = runfolder.PROGRESS_ROWS
    runfolder.PROGRESS_ROWS = 4
    try:
        assert train.main([*FLAGS, "--out", str(out / "new")]) == 0
    finally:
        runfolder.PROGRESS_ROWS = rows_before
    return old, out / "new" / RUN


def test_an_old_run_gets_the_rows_and_the_checkpoint_train_py_writes_today(runs, tmp_path, monkeypatch, capsys):
    old, new = runs
    src = tmp_path / "src" / RUN
    shutil.copytree(old, src)
    full = runfolder.load_checkpoint(str(src))
    digest = evaluate.checkpoint_digest(str(src / "checkpoint.pt"))
    (src / "eval_sampled_3.json").write_text(json.dumps({"checkpoint_sha256": digest, "format": evaluate.EVAL_FORMAT,
                                                         "arrival_rate": 50.0}))
    (src / "eval_sampled_100.json").write_text(json.dumps({"checkpoint_sha256": "0" * 64, "format": evaluate.EVAL_FORMAT}))
    before = {p.name: p.read_bytes() for p in src.iterdir()}
    monkeypatch.setattr(runfolder, "PROGRESS_ROWS", 4)  # as the `new` run was trained: rows of 10 episodes
    assert thin_progress.main([str(tmp_path / "src"), "--out", str(tmp_path / "dst")]) == 0
    assert "4 rows of 10 episodes" in capsys.readouterr().out
    assert {p.name: p.read_bytes() for p in src.iterdir()} == before  # --out leaves the source as it was
    dst = tmp_path / "dst" / RUN
    # progress.csv: train.py's rows, each number within the 4th significant digit (the tool sums 4-digit values)
    got, want = raw_rows(dst), raw_rows(new)
    assert len(got) == len(want) == 4 and list(got[0]) == runfolder.CSV_FIELDS
    for g, w in zip(got, want):
        assert [g[k] for k in ("update", "episodes", "env_steps", "links_outside_range")] == [
            w[k] for k in ("update", "episodes", "env_steps", "links_outside_range")]
        for k in set(runfolder.CSV_FIELDS) - TIMING_COLUMNS:  # (the two runs took their own time)
            assert float(g[k]) == pytest.approx(float(w[k]), rel=2e-3, abs=1e-6, nan_ok=True), k
    assert all(len(v.lstrip("-0.").replace(".", "")) <= 4 for r in got for v in r.values() if v != "nan")
    # checkpoint.pt: policy-only, the weights bit for bit, the entries evaluate.py reads unchanged
    slim = runfolder.load_checkpoint(str(dst))
    assert slim["policy_only"] and not set(runfolder.RESUME_ONLY) & set(slim)
    assert thin_progress.same_bits(slim["model"], full["model"]) and same_params(slim["model"], full["model"])
    assert all(slim[k] == full[k] for k in ("config", "model_config", "method", "episodes", "progress", "obs_dim"))
    assert (dst / "checkpoint.pt").stat().st_size < (src / "checkpoint.pt").stat().st_size
    # evaluate.py's cache of the old file follows it to the new digest; one of another checkpoint stays stale
    new_digest = evaluate.checkpoint_digest(str(dst / "checkpoint.pt"))
    cached = json.loads((dst / "eval_sampled_3.json").read_text())
    assert evaluate.cache_matches(cached, new_digest) and cached["arrival_rate"] == 50.0
    assert json.loads((dst / "eval_sampled_100.json").read_text())["checkpoint_sha256"] == "0" * 64
    # a second pass (in place, this time) changes nothing
    after = {p.name: p.read_bytes() for p in dst.iterdir()}
    assert thin_progress.main([str(dst)]) == 0
    assert "checkpoint already policy-only" in capsys.readouterr().out
    assert {p.name: p.read_bytes() for p in dst.iterdir()} == after


def test_at_its_own_budget_an_old_run_keeps_a_row_per_update(runs, tmp_path):
    """At 40 episodes (log_interval 1) the rows stay the updates: only the digits change."""
    old, _ = runs
    shutil.copytree(old, tmp_path / RUN)
    assert thin_progress.main([str(tmp_path / RUN)]) == 0
    got, want = raw_rows(tmp_path / RUN), raw_rows(old)
    assert [r["update"] for r in got] == [r["update"] for r in want]
    assert [float(r["team_return"]) for r in got] == pytest.approx([float(r["team_return"]) for r in want], rel=1e-3)


def test_a_500k_episode_log_thins_to_1000_rows_that_evaluate_reads_alike(tmp_path):
    """A synthetic per-update log of a 500,000-episode run (updates of 16 to 80 episodes): at most 1,000 rows of 500
    episodes, and evaluate.py's readers of progress.csv (the late training arrival over the last 5,000 episodes, the
    by-block means over 50,000) give the same answer, to the row boundaries (<= 500 episodes at each window edge)."""
    rng = np.random.default_rng(1)
    run = tmp_path / "highway__nocomm__0"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"args": {"episodes": 500_000}}))
    rows, episodes, steps, u = [], 0, 0, 0
    while episodes < 500_000:
        n = int(rng.integers(16, 81))
        u, episodes, steps = u + 1, episodes + n, steps + 12 * n
        row = {k: f"{rng.random():.6f}" for k in runfolder.CSV_FIELDS}
        row.update(update=u, episodes=episodes, env_steps=steps, links_outside_range=0,
                   arrival_rate=f"{min(100.0, episodes / 4000 + 10 * rng.random()):.6f}", lr="")  # lr: an older column
        rows.append(row)
    with open(run / "progress.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, runfolder.CSV_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    before = evaluate.read_progress({"dir": str(run)})
    assert thin_progress.main([str(run)]) == 0
    after = evaluate.read_progress({"dir": str(run)})
    thinned = raw_rows(run)
    assert len(thinned) <= 1000 < len(rows) and thinned[-1]["episodes"] == str(episodes)
    assert all(r["lr"] == "" for r in thinned)  # an empty column stays empty
    assert after["update"][-1] == before["update"][-1] == u  # training_settings' update count
    late = [evaluate.late_training_arrival(p) for p in (before, after)]
    assert late[1] == pytest.approx(late[0], abs=1.0)
    blocks = [evaluate.block_means(p, "arrival_rate", 50_000)[0] for p in (before, after)]
    assert np.allclose(blocks[1], blocks[0], rtol=1e-2)
    assert evaluate.arrival_onset(after) == evaluate.arrival_onset(before)
    assert (run / "progress.csv").stat().st_size < 300_000
