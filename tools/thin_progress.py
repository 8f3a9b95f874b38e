"""Bring a trained run folder to the committed layout: a thinned progress.csv and a policy-only checkpoint.pt.

    python -m tools.thin_progress results/runs                        # every run folder in it, in place
    python -m tools.thin_progress results/runs/merge__intnet__0 --out /tmp/slim   # a copy in /tmp/slim/<run>/

train.py writes this layout itself since resume.pt exists; this tool converts the runs trained before it:
  - progress.csv: one row per runfolder.log_interval(--episodes) = ceil(episodes / 1000) training episodes, each
    row the updates since the row before aggregated as runfolder.thin_rows aggregates them (the last value of the
    cumulative columns, sums of counts and seconds, episode-weighted means of everything else), every number
    at 4 significant digits (runfolder.csv_cell). A file already thinned comes out unchanged. Cells an older
    train.py left empty (a column added later) stay empty.
  - checkpoint.pt: runfolder.policy_checkpoint of a full checkpoint (no optimiser, RNG or pending-log state),
    written beside it, read back and checked bitwise against the original weights (model and centralised
    critic) and entries before it replaces the file. evaluate.py caches each run's evaluation (eval_*.json)
    under the checkpoint's sha256 (checkpoint_sha256); the evaluations of the old file are re-keyed to the new
    file's digest, as tools/sweep.py --slim does, so nothing is evaluated again. Stale caches stay stale.
--out DIR copies each run folder (all its files but resume.pt) to DIR/<run> and converts the copy, leaving the
source untouched. Prints one line per run.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository root
if ROOT not in sys.path:  # `python tools/thin_progress.py` works as well as `python -m tools.thin_progress`
    sys.path.insert(0, ROOT)

import torch

import runfolder

import train

INTEGER_COLUMNS = ("update", "episodes", "env_steps")
"""progress.csv columns written as integers (runfolder.update_row's ints); every other cell is a float."""


def run_folders(paths: list[str]) -> list[str]:
    """The run folders (a config.json inside) among `paths` and, for a folder that is not one, its subfolders."""
    found = []
    for path in paths:
        if os.path.isfile(os.path.join(path, "config.json")):
            found.append(path)
        elif os.path.isdir(path):
            found += sorted(os.path.join(path, d) for d in os.listdir(path)
                            if os.path.isfile(os.path.join(path, d, "config.json")))
    return found


def thin_progress(rows: list[dict], interval: int) -> list[dict]:
    """progress.csv rows (strings, as csv.DictReader reads them) at `interval` episodes per row, as train.py's
    ProgressLog writes them: a row ends at the first update that crosses a multiple of the interval, and at the
    file's last row. -> the new rows, strings."""
    def number(key, cell):
        if cell == "":
            return float("nan")
        return int(float(cell)) if key in INTEGER_COLUMNS else float(cell)

    thinned, pending, before = [], [], {"episodes": 0, "env_steps": 0}
    for i, raw in enumerate(rows):
        pending.append(raw)
        episodes = int(float(raw["episodes"]))
        if i == len(rows) - 1 or runfolder.ends_row(before["episodes"], episodes, interval):
            row = runfolder.thin_rows([{k: number(k, v) for k, v in r.items()} for r in pending], before)
            # a column an older train.py had not yet (empty in every update of the row) stays empty
            thinned.append({k: "" if all(r[k] == "" for r in pending) else runfolder.csv_cell(v) for k, v in row.items()})
            pending, before = [], {"episodes": row["episodes"], "env_steps": row["env_steps"]}
    return thinned


def thin_csv(run_dir: str) -> str:
    """Rewrite run_dir/progress.csv thinned (atomically). -> what it did, in a few words."""
    path = os.path.join(run_dir, "progress.csv")
    if not os.path.exists(path):
        return "no progress.csv"
    with open(os.path.join(run_dir, "config.json")) as fh:
        interval = runfolder.log_interval(json.load(fh)["args"]["episodes"])
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        fields, rows = reader.fieldnames, list(reader)
    thinned = thin_progress(rows, interval)
    before = os.path.getsize(path)
    with open(path + ".tmp", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fields)
        writer.writeheader()
        writer.writerows(thinned)
    os.replace(path + ".tmp", path)
    return (f"progress.csv {len(rows):,} -> {len(thinned):,} rows of {interval} episodes "
            f"({before / 1e6:.2f} -> {os.path.getsize(path) / 1e6:.2f} MB)")


def same_bits(a, b) -> bool:
    """Whether two state dicts hold the same tensors bit for bit (names, dtypes, shapes and bytes)."""
    def raw(t):
        return t.detach().cpu().contiguous().reshape(-1).view(torch.uint8)

    return a.keys() == b.keys() and all(a[k].dtype == b[k].dtype and a[k].shape == b[k].shape
                                        and torch.equal(raw(a[k]), raw(b[k])) for k in a)


def slim_checkpoint(run_dir: str) -> str:
    """Replace run_dir/checkpoint.pt by its policy-only form once the written file is checked against the
    original, and re-key the cached evaluations of the old file (tools/sweep.py --slim calls it too). -> what it
    did, in a few words."""
    path = os.path.join(run_dir, runfolder.CHECKPOINT)
    if not os.path.exists(path):
        return "missing"
    full = runfolder.load_checkpoint(path)
    if full.get("policy_only"):
        return "already policy-only"
    import evaluate  # (evaluate.py pulls in highway-env: only for a checkpoint that changes)
    from tools.sweep import cached_evaluations

    caches, _ = cached_evaluations(run_dir)  # the evaluations of this very file (its digest, this EVAL_FORMAT)
    tmp = path + ".slim"
    runfolder.save_checkpoint(tmp, runfolder.policy_checkpoint(full))
    written = runfolder.load_checkpoint(tmp)
    kept = [k for k in full if k not in runfolder.RESUME_ONLY]
    tensors = [k for k in ("model", "critic") if k in full]
    if not (all(same_bits(full[k], written[k]) for k in tensors)
            and all(written[k] == full[k] for k in kept if k not in tensors)
            and set(written) == set(kept) | {"policy_only"}):
        os.remove(tmp)
        raise SystemExit(f"thin_progress.py: {path}: the policy-only checkpoint does not read back as the original's "
                         f"weights and entries; nothing was changed")
    size = os.path.getsize(path)
    os.replace(tmp, path)
    digest = evaluate.checkpoint_digest(path)
    for name, cached in caches.items():
        evaluate.write_json(os.path.join(run_dir, name), {**cached, "checkpoint_sha256": digest})
    return (f"{size / 1e6:.2f} -> {os.path.getsize(path) / 1e6:.2f} MB policy-only, weights bitwise "
            f"unchanged, {len(caches)} cached evaluation(s) re-keyed")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.thin_progress", description=__doc__.split("\n")[0],
                                     epilog="Run on finished runs: a progress.csv that goes on past its checkpoint "
                                            "is thinned as it stands.")
    parser.add_argument("runs", nargs="+", help="run folders, or folders of run folders (e.g. results/runs)")
    parser.add_argument("--out", default=None, help="write each converted run to OUT/<run> (default: in place)")
    args = parser.parse_args(argv)
    runs = run_folders(args.runs)
    if not runs:
        print(f"thin_progress.py: error: no run folder (a folder with a config.json) in {' '.join(args.runs)}",
              file=sys.stderr)
        return train.EXIT_BAD_ARGS
    for run_dir in runs:
        if args.out is not None:  # a copy: every file but the resume state, then converted in place
            copy = os.path.join(args.out, os.path.basename(os.path.normpath(run_dir)))
            os.makedirs(copy, exist_ok=True)
            for name in os.listdir(run_dir):
                if name != runfolder.RESUME and os.path.isfile(os.path.join(run_dir, name)):
                    shutil.copy2(os.path.join(run_dir, name), os.path.join(copy, name))
            run_dir = copy
        print(f"{run_dir}: {thin_csv(run_dir)}; checkpoint {slim_checkpoint(run_dir)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
