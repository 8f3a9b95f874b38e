"""What a run folder holds, and how train.py writes it (evaluate.py and tools/ read it back):

    config.json     every flag of the run (train.Args) and the model's config
    progress.csv    one row per ceil(--episodes / PROGRESS_ROWS) training episodes (ProgressLog), numbers at 4
                    significant digits, so a 500k-episode run's file stays <= 1,000 rows
    checkpoint.pt   the policy (policy_checkpoint): weights, config, counters; what evaluation, --init-from and a
                    committed run keep
    resume.pt       the whole run state (optimiser, RNG states, progress.csv's pending updates) for an exact
                    --resume; git ignores it

Every file is written atomically (a temporary file, then os.replace), so a crash or a kill never leaves a
damaged checkpoint. The per-update metrics (update_stats) and the graph-density ingredients (link_counts)
that training and evaluation share live here too.
"""

from __future__ import annotations

import csv
import json
import math
import os
import random
from typing import Optional

import numpy as np
import torch

from rules import ACTIONS

ACTION_NAMES = tuple(ACTIONS)  # env.py's meta-actions 0..4, in index order (rules.ACTIONS)
ACTION_SHARE_FIELDS = [f"share_{a}" for a in ACTION_NAMES]

# Graph density ingredients (training logs and evaluation).
# ----------------------------------------------------------------------------------------------
def link_counts(adjacency: np.ndarray, comm_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Graph density ingredients of one episode.

    adjacency (T, R, N, N) 0/1, [t, r, i, j] = 1 when i received from j in round r at step t;
    comm_mask (T, N, N) bool, possible links (both agents active and within comm range).
    Returns (used (T, R), possible (T,), outside (T, R)): off-diagonal links received, possible
    directed links, and links received that the comm range / active mask forbids (must be 0).
    """
    off_diag = ~np.eye(comm_mask.shape[-1], dtype=bool)
    used = (adjacency.astype(bool) & off_diag).sum(axis=(-1, -2))
    possible = (comm_mask & off_diag).sum(axis=(-1, -2))
    outside = (adjacency.astype(bool) & ~comm_mask[:, None] & off_diag).sum(axis=(-1, -2))
    return used, possible, outside


# ----------------------------------------------------------------------------------------------
# Checkpoints: checkpoint.pt (the policy) and resume.pt (the whole run state).
# ----------------------------------------------------------------------------------------------
def rng_states() -> dict:
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}


def set_rng_states(states: dict) -> None:
    random.setstate(states["python"])
    np.random.set_state(states["numpy"])
    torch.set_rng_state(states["torch"])


def save_checkpoint(path: str, payload: dict) -> None:
    """Atomic: write a temporary file in the same folder, then os.replace (a kill never corrupts)."""
    tmp = f"{path}.tmp{os.getpid()}"
    torch.save(payload, tmp)
    os.replace(tmp, path)


RESUME_ONLY = ("optimizer", "rng", "progress_log")
"""Run-state entries that only an exact --resume needs; evaluation reads the rest (model, config, counters)."""
CHECKPOINT, RESUME = "checkpoint.pt", "resume.pt"
"""A run folder's two files. checkpoint.pt: policy_checkpoint, the weights with their config and counters (what
evaluate.py, --init-from and a committed run keep). resume.pt: the whole run state, weights included, so that one
file is always consistent (git ignores it). Runs trained before resume.pt existed have a full checkpoint.pt."""


def policy_checkpoint(ckpt: dict) -> dict:
    """A run state without RESUME_ONLY (the optimiser's and the RNGs' state, progress.csv's pending updates): about
    half the file, the same policy, config and counters, so it evaluates exactly as the full one. train.py writes
    checkpoint.pt in this form; tools/thin_progress.py (and tools/sweep.py --slim) convert older full ones."""
    return {**{k: v for k, v in ckpt.items() if k not in RESUME_ONLY}, "policy_only": True}


def save_run(run_dir: str, state: dict) -> None:
    """resume.pt, then checkpoint.pt (its policy_checkpoint), each atomically: a kill between the two leaves a
    resume.pt one checkpoint ahead of checkpoint.pt, each consistent in itself."""
    save_checkpoint(os.path.join(run_dir, RESUME), state)
    save_checkpoint(os.path.join(run_dir, CHECKPOINT), policy_checkpoint(state))


def resume_file(path: str) -> str:
    """What --resume reads, given a run folder or one of its files: the folder's resume.pt, or its checkpoint.pt
    where it has none (a run trained before resume.pt existed, whose checkpoint.pt is full)."""
    if not os.path.isdir(path) and os.path.basename(path) != CHECKPOINT:
        return path  # resume.pt itself (or a file of another name)
    resume = os.path.join(os.path.dirname(checkpoint_file(path)), RESUME)
    return resume if os.path.isfile(resume) else checkpoint_file(path)


class DamagedRun(ValueError):
    """A run folder whose checkpoint.pt or config.json cannot be read; the message says which file and what to do."""


def checkpoint_file(path: str) -> str:
    """A run folder's checkpoint.pt, or `path` itself when it names the file (--resume, --init-from, evaluation)."""
    return os.path.join(path, CHECKPOINT) if os.path.isdir(path) else path


def load_checkpoint(path: str) -> dict:
    """A run's checkpoint.pt (given the file or its run folder); DamagedRun (one line) if it cannot be read."""
    path = checkpoint_file(path)
    try:
        # weights_only=False: the checkpoint holds RNG states and the config (our own file, trusted)
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise
    except Exception as err:  # truncated, zeroed or not a torch file: the unpickler raises many kinds
        raise DamagedRun(f"{path} cannot be read ({type(err).__name__}: {str(err).splitlines()[0][:80] if str(err) else 'no detail'}); "
                         f"it is damaged or truncated: retrain the run (its flags are the \"args\" of its config.json) "
                         f"or restore the file from git (git checkout -- {path})") from None
    return ckpt


CSV_FIELDS = ["update", "episodes", "env_steps", "wall_s", "arrival_rate", "collision_rate", "team_return",
              "episode_len", "loss", "ac_loss", "obs_loss", "entropy", "explained_variance", *ACTION_SHARE_FIELDS, "grad_norm", "lr", "entropy_coeff", "graph_density",
              "graph_density_step_mean", "links_outside_range", "clip_fraction", "comm_price", "comm_lambda", "collect_s", "learn_s",
              "episodes_per_s", "env_steps_per_s"]


def update_stats(rollout: dict) -> dict:
    """Per-update metrics: arrival/collision rates (%), team return and length of the episodes that
    ended, graph density, action shares.

    graph_density: links received / possible directed links (active, in-range pairs), pooled over
    every step and round of the rollout; graph_density_step_mean: the same ratio per (stream, step,
    round) with at least one possible link, averaged. NaN for No-Comm.
    """
    metrics = rollout["episodes"]
    adjacency = rollout["adjacency"].numpy()                       # (B, T, R, N, N)
    comm = rollout["comm_mask"].numpy()                            # (B, T, N, N)
    B, T, R, N, _ = adjacency.shape
    used, possible, outside = link_counts(adjacency.reshape(B * T, R, N, N), comm.reshape(B * T, N, N))
    keep = possible > 0
    ratios = (used[keep] / possible[keep, None]).ravel() if R else np.zeros(0)
    shares = np.bincount(rollout["actions"].numpy()[rollout["active"].numpy()], minlength=len(ACTION_NAMES))
    shares = shares[: len(ACTION_NAMES)] / max(shares.sum(), 1)
    mean = lambda key: float(np.mean([m[key] for m in metrics])) if metrics else float("nan")  # noqa: E731
    return {
        "arrival_rate": 100.0 * mean("arrived_all"),
        "collision_rate": 100.0 * mean("collided"),
        "team_return": mean("team_return"),
        "episode_len": mean("steps"),
        "graph_density": float(used.sum() / (possible.sum() * R)) if R and possible.sum() else float("nan"),
        "graph_density_step_mean": float(ratios.mean()) if len(ratios) else float("nan"),
        "links_outside_range": int(outside.sum()),
        **{field: float(share) for field, share in zip(ACTION_SHARE_FIELDS, shares)},
    }


def action_shares(episodes: list[dict]) -> dict:
    """Fraction of active agent-steps that took each action, pooled over the episodes."""
    counts = np.zeros(len(ACTION_NAMES))
    for e in episodes:
        counts += np.bincount(e["actions"][e["active"]], minlength=len(ACTION_NAMES))[: len(ACTION_NAMES)]
    shares = counts / max(counts.sum(), 1)
    return {field: float(share) for field, share in zip(ACTION_SHARE_FIELDS, shares)}


def throughput(progress_csv: str, skip_updates: int = 1) -> dict:
    """Training throughput of a run from its progress.csv (for tools/bench.py and docs/benchmarks.md).

    Skips the first `skip_updates` rows (they include start-up and numba's first compilation): updates, for a run
    of up to 1,000 episodes (PROGRESS_ROWS); collect_s and learn_s are sums over each row's updates.
    env_steps_per_s: env steps / wall time (collection, learning, logging, checkpoints all in);
    learn_fraction: learning time (losses, backward pass, optimiser step) / wall time; the forward
    pass runs during the rollout (collect_s).
    """
    with open(progress_csv) as fh:
        rows = list(csv.DictReader(fh))
    if len(rows) <= skip_updates:
        raise ValueError(f"{progress_csv}: needs more than {skip_updates} updates, has {len(rows)}")
    used = rows[skip_updates:]
    collect = sum(float(r["collect_s"]) for r in used)
    learn = sum(float(r["learn_s"]) for r in used)
    before = rows[skip_updates - 1] if skip_updates else {"env_steps": 0, "wall_s": 0.0}
    steps = int(rows[-1]["env_steps"]) - int(before["env_steps"])
    wall = float(rows[-1]["wall_s"]) - float(before["wall_s"])
    return {"updates": len(used), "env_steps": steps, "wall_s": wall, "collect_s": collect, "learn_s": learn,
            "env_steps_per_s": steps / wall, "learn_fraction": learn / wall}


# ----------------------------------------------------------------------------------------------
# progress.csv: one row per logging interval, whatever the budget.
# ----------------------------------------------------------------------------------------------
PROGRESS_ROWS = 1000
"""Choice: progress.csv gets one row per log_interval = ceil(--episodes / PROGRESS_ROWS) training episodes (the
first update to cross a multiple of it ends the row), so a 500k-episode run logs every 500 episodes (1,000 rows,
about 0.2 MB) and a run of up to 1,000 episodes every update. TensorBoard keeps every update."""
CSV_LAST = ("update", "episodes", "env_steps", "wall_s")  # cumulative: the row's last update's value
CSV_SUMS = ("links_outside_range", "collect_s", "learn_s")  # counts and seconds: summed over the row's updates
# episodes_per_s / env_steps_per_s: the row's episodes / env steps over its seconds; every other column (rates,
# returns, losses, shares, densities, lr, ...): the mean over the row's updates weighted by the episodes each ended,
# the weighting evaluate.py applies to the rows, so its windows over a thinned file sum the same episodes.


def log_interval(episodes: int) -> int:
    """Training episodes per progress.csv row of a run with a budget of `episodes` (PROGRESS_ROWS)."""
    return max(1, math.ceil(episodes / PROGRESS_ROWS))


def ends_row(before: int, episodes: int, interval: int) -> bool:
    """Whether an update that ends at `episodes` closes the row begun after `before`: it crossed a multiple of
    the interval (a run's last update closes its row too)."""
    return episodes // interval > before // interval


def thin_rows(rows: list[dict], before: dict) -> dict:
    """One progress.csv row for consecutive updates' rows ({column: number}, CSV_FIELDS or an older run's
    columns); before: the episodes and env_steps of the row before them (0 and 0 at a run's start)."""
    if len(rows) == 1:
        return dict(rows[0])
    episodes = np.diff([before["episodes"]] + [r["episodes"] for r in rows])  # each update's episodes: the weights
    steps = np.diff([before["env_steps"]] + [r["env_steps"] for r in rows])
    seconds = episodes / np.array([r["episodes_per_s"] for r in rows], dtype=float)  # each update's collect + learn
    row = {}
    for key in rows[0]:
        values = np.array([r[key] for r in rows], dtype=float)
        kept = ~np.isnan(values)  # (a NaN column, obs_loss of a model without f_obs, stays NaN)
        if key in CSV_LAST:
            row[key] = rows[-1][key]
        elif key in CSV_SUMS:
            row[key] = values.sum()
        elif key in ("episodes_per_s", "env_steps_per_s"):
            row[key] = (episodes if key == "episodes_per_s" else steps).sum() / seconds.sum()
        else:
            row[key] = float(np.average(values[kept], weights=episodes[kept])) if kept.any() else float("nan")
    return row


def csv_cell(value) -> str:
    """A progress.csv number: an integer as it is (update, episodes, env_steps), any other at 4 significant digits."""
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    return np.format_float_positional(float(value), precision=4, unique=False, fractional=False, trim="-")


class ProgressLog:
    """config.json, progress.csv (thinned: PROGRESS_ROWS) and TensorBoard (every update, x axis = training episodes).

    The updates since the last row wait in `pending`, which travels in resume.pt: on resume, the rows written
    after that state are dropped (a stop writes its partial row) and the pending updates come back, so a resumed
    run writes the rows an uninterrupted one would."""

    def __init__(self, run_dir: str, args, config: dict, resumed: Optional[dict], progress: dict):  # args: train.Args
        with open(os.path.join(run_dir, "config.json"), "w") as fh:
            json.dump(config, fh, indent=2)
        self.path, self.interval = os.path.join(run_dir, "progress.csv"), log_interval(args.episodes)
        self.pending = list((resumed or {}).get("progress_log", {}).get("pending", []))
        rows = []
        if resumed and os.path.exists(self.path):
            with open(self.path) as fh:
                written = progress["updates"] - len(self.pending)  # the updates the file's rows may hold
                rows = [r for r in csv.DictReader(fh) if int(r["update"]) <= written]
        with open(self.path, "w", newline="") as fh:
            writer = csv.DictWriter(fh, CSV_FIELDS)
            writer.writeheader()
            writer.writerows(rows)
        last = rows[-1] if rows else {"episodes": 0, "env_steps": 0}
        self.before = {k: int(float(last[k])) for k in ("episodes", "env_steps")}
        self.tb = None
        if args.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            # on resume, the events logged after the checkpoint are dropped
            self.tb = SummaryWriter(run_dir, purge_step=progress["episodes"] + 1 if resumed else None)
            self.tb.add_text("config", "```\n" + json.dumps(config, indent=2) + "\n```")

    def add(self, row: dict, last: bool) -> None:
        """One update's row ({CSV_FIELDS: number}): its TensorBoard scalars now, its progress.csv row once the
        interval is crossed, or at the run's `last` update."""
        if self.tb is not None:
            for k in CSV_FIELDS[4:]:
                if not math.isnan(row[k]):
                    self.tb.add_scalar(f"train/{k}", row[k], row["episodes"])
        self.pending.append(row)
        if last or ends_row(self.before["episodes"], row["episodes"], self.interval):
            self.flush()

    def flush(self) -> None:
        """The pending updates as one row (thin_rows), at 4 significant digits."""
        if self.pending:
            row = thin_rows(self.pending, self.before)
            with open(self.path, "a", newline="") as fh:
                csv.DictWriter(fh, CSV_FIELDS).writerow({k: csv_cell(row[k]) for k in CSV_FIELDS})
            self.pending, self.before = [], {k: row[k] for k in ("episodes", "env_steps")}

    def state(self) -> dict:
        """What resume.pt keeps of the log: the updates not yet in a row."""
        return {"pending": [dict(r) for r in self.pending]}

    def close(self) -> None:
        self.flush()  # a stopped run's partial row (resume.pt still holds its updates: a resume drops the row)
        if self.tb is not None:
            self.tb.close()


def update_row(progress: dict, rollout: dict, losses: dict, grad_norm, lr: float, timing: tuple) -> dict:
    """The numbers of the update that just ended, one per CSV_FIELDS column (NaN where a method has none)."""
    t0, t1, t2 = timing
    nan = float("nan")
    row = {"update": progress["updates"], "episodes": progress["episodes"], "env_steps": progress["env_steps"],
           "wall_s": progress["wall_s"], **update_stats(rollout),
           "obs_loss": nan, "clip_fraction": nan, "comm_price": nan, "comm_lambda": nan,
           **{k: float(v.detach()) if torch.is_tensor(v) else float(v) for k, v in losses.items()},
           "grad_norm": float(grad_norm), "lr": lr, "collect_s": t1 - t0, "learn_s": t2 - t1,
           "episodes_per_s": len(rollout["episodes"]) / (t2 - t0), "env_steps_per_s": rollout["env_steps"] / (t2 - t0)}
    return {k: row[k] for k in CSV_FIELDS}
