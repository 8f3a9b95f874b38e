"""Evaluation of trained runs and the paper's tables and figures (Tables I-III, Figs. 4-8).

    python evaluate.py                      # every run under runs/ -> results/
    python evaluate.py --runs runs/intersection__intnet__0 --render
    python evaluate.py --greedy             # argmax actions and gates instead of sampling
    python evaluate.py --runs results/runs --only 'merge__*' --channel-sweep   # V2V channel robustness figure

What it does, top to bottom (this file plays and summarises the test episodes; report.py renders 3, 4 and 6):
  1. finds every run folder (config.json + checkpoint.pt) under --runs;
  2. evaluates each checkpoint on --episodes (100) test episodes whose env seeds are
     10**9 + i, i = 0..99: disjoint from every training seed (< 10**9) and the same for every
     run, so methods are compared on the same traffic. Results are cached in the run folder;
  3. writes under --results the paper's tables as Markdown and CSV, mean +/- std over seeds,
     each built from whatever runs exist and listing the cells that have none:
       table1_arrival.{md,csv}    Table I: arrival % per method and scenario
       table2_scalability.{md,csv} Table II: collision % of IntNet and IC3Net, 2..10 CAVs, arrival % beside it
       table3_scheduler.{md,csv}  Table III: graph density and success, with/without scheduler (+ one row
                                  per price on links, --comm-cost, not in the paper)
       fig8_horizon.{md,csv}      Fig. 8: success vs prediction horizon H (lane merging)
       paper_comparison.{md,csv}  every cell beside the paper's number, and the paper's claims checked
       runs.{csv,md}              every evaluated run with its metrics, training settings and budget
     Runs trained under a V2V channel (channel.py) are listed in runs.csv only; the tables hold
     runs trained on the paper's lossless links. --channel-loss/--channel-delay evaluate every run
     under a channel instead (cached per channel) into runs_ch-<channel>.csv, tables untouched;
  4. plots (PNG): fig4_team_reward, fig5_success (learning curves, mean +/- std over seeds),
     fig6b_collision_vs_cavs, fig7_comm_heatmaps, fig8_horizon; fig_bandwidth (+ .csv: success vs graph
     density, No-Comm, IntNet at each price on links, IntNet without a scheduler);
  5. --render: a GIF of one evaluation episode per selected run, communication links drawn;
  6. --channel-sweep: every selected run over a grid of packet loss p x delay d (channel.py), on
     the same test seeds, without retraining -> fig_channel_robustness.{png,csv,md}.

Metrics (per test episode, from env.episode_metrics):
  arrival (success) rate  % of episodes in which every CAV reached its destination;
  collision rate          % of episodes in which at least one CAV crashed;
  team return             sum over steps of the team reward (mean over CAVs of their rewards);
  graph density           links received / possible directed links, pooled over the episode's
                          steps and communication rounds; a possible link is an ordered pair
                          (i, j), i != j, of active CAVs within the 60 m comm range. 1.0 = every
                          agent hears every in-range agent; undefined (-) for No-Comm.
  bytes                   payload bytes one agent sends per step (every round, float32) and the
                          fleet's bytes per step: one packet per directed link of the graph sent
                          (channel.py choice 7); 0 for No-Comm.
The std is the sample std (ddof=1) over seeds; a single seed shows no std.
"""

from __future__ import annotations

import csv
import fnmatch
import hashlib
import json
import math
import multiprocessing
import os
import signal
import sys
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

import learner
import runfolder

import train

EVAL_FORMAT = 4  # cached evaluations of an older format are recomputed (3: v1 individual-reward critics judged on
# v1 rewards; 4: bytes and links delivered)
SWEEP_LOSSES = "0,0.1,0.2,0.3,0.5,1"  # the default grid of packet loss p (+ 1: nothing received) ...
SWEEP_DELAYS = "0,1,2"              # ... and delay d (steps)


# Each field's docstring is its flag's --help (train.parser_from_dataclass): argparse formats it with %, so a
# bare percent sign in one crashes `python evaluate.py --help` (write "percent", or a doubled one).
@dataclass
class Args:
    runs: str = "runs"
    """folder holding run folders (or one run folder); comma-separate several"""
    results: Optional[str] = None
    """output folder of the tables, plots and GIFs (default: results/ inside the first --runs folder, e.g.
    runs/results, so evaluating your own runs never touches the committed results/; the committed tables are
    regenerated with --runs results/runs --results results). Reference-policy evaluations already cached in
    the committed results/reference/ are reused"""
    episodes: int = 100
    """test episodes per run (the paper: 100)"""
    first_episode: int = 0
    """index of the first test episode: the episodes are i = first..first+episodes-1 (env seeds 10**9 + i). The
    committed tables use 0; any other value plays test seeds the tables never saw (a held-out check that a
    result is not a property of 100 particular seeds), cached apart, for the runs and the reference policies alike"""
    greedy: bool = False
    """argmax actions/gates and no Gumbel noise (default: actions sampled from the policy, as in training)"""
    workers: int = 0
    """evaluation worker processes (0 = one per CPU core; 1 = in this process)"""
    only: Optional[str] = None
    """evaluate only runs whose folder name matches one of these comma-separated globs (e.g. 'intersection__*' or
    'merge__*,*__intnet__0')"""
    force: bool = False
    """re-evaluate even when a cached evaluation of the same checkpoint exists"""
    plots_only: bool = False
    """skip evaluation: only the learning curves (Figs. 4-5) from progress.csv"""
    render: bool = False
    """also save a GIF of one evaluation episode (links drawn) for each selected run"""
    render_episode: int = 0
    """which evaluation episode (index i, env seed 10**9 + i) to render / use for Fig. 7"""
    curve_window: int = 200
    """learning curves: moving average over this many training episodes"""
    env_version: str = "v2"
    """scenario definition whose runs fill the tables (env.py VERSIONS); runs of other versions are
    only listed in runs.csv"""
    backend: str = "highway-env"
    """simulator of the test episodes: highway-env (env.py, the reference; default) | engine (engine.py,
    the same episodes compiled, faster, a run's test episodes played as one batch (run_episodes_batched; one by
    one under an --eval channel); its evaluations are cached apart). Rendering uses env.py"""
    references: bool = True
    """skip the reference policies (each constant action, uniform random and the privileged rule of rules.py,
    as rules.make_policy builds them): neither evaluate them nor read their caches (by default they are played on the same test seeds
    for the scenarios and CAV counts of the evaluated runs, cached under --results/reference, and printed beside
    every run and in the tables). Faster, but the tables, runs.md and the plots then have no reference rows, no
    best-constant floor, no † verdicts and no constant twins, and --channel-sweep no floor; --method still
    evaluates its policy"""
    mixed_learners: bool = False
    """allow one table cell to hold runs trained with different learner settings (a folder that compares
    settings run by run: read its runs.csv, not the cell tables); default: refuse such a set of runs"""
    method: Optional[str] = None
    """evaluate one reference policy only (constant:<ACTION> | random | rule) on --scenario and
    print its metrics, instead of the runs"""
    scenario: str = "highway"
    """scenario for --method"""
    n_agents: Optional[int] = None
    """CAV count for --method (default: the scenario's)"""
    gamma: float = 0.9
    """discount of the discounted team return reported beside the team return (Table V)"""
    channel_loss: float = 0.0
    """evaluate every run under a V2V channel (channel.py) with this packet loss p in [0, 1] (default: lossless, as
    trained or not); results are cached per channel and go to <results>/runs_ch-<label>.csv; the tables are not
    rewritten"""
    channel_delay: int = 0
    """V2V channel for the evaluation: age d >= 0 (steps) of every delivered message"""
    channel_model: str = "independent"
    """V2V channel for the evaluation: independent | gilbert drops"""
    channel_burst_length: float = 3.0
    """V2V channel for the evaluation, gilbert: mean loss-burst length in steps"""
    channel_sweep: bool = False
    """evaluate the selected runs over --sweep-losses x --sweep-delays (No-Comm runs once, as a reference) and write
    fig_channel_robustness.{png,csv,md}; the tables are not rewritten"""
    sweep_losses: str = SWEEP_LOSSES
    """--channel-sweep: comma-separated packet losses p (1 = nothing received)"""
    sweep_delays: str = SWEEP_DELAYS
    """--channel-sweep: comma-separated delays d (steps)"""
    compare_with: Optional[str] = None
    """a table1_arrival.csv of another results folder (e.g. results/table1_arrival.csv): after the tables, write
    comparison.{md,csv}, each Table I cell of these runs inside, above or below that folder's 95 percent interval
    of the same cell, beside the same seeds' numbers there (report.compare_table1)"""


def episode_indices(args: Args) -> range:
    """The test episodes' indices i (env seed 10**9 + i): --first-episode .. --first-episode + --episodes - 1."""
    return range(args.first_episode, args.first_episode + args.episodes)


def seeds_label(args: Args) -> str:
    """'env seeds 10**9+i' for the committed test episodes (i = 0..), else the exact range of held-out seeds."""
    if args.first_episode == 0:
        return f"env seeds {train.EVAL_SEED_OFFSET}+i"
    first = train.EVAL_SEED_OFFSET + args.first_episode
    return f"held-out env seeds {first}..{first + args.episodes - 1}"


def episodes_suffix(args: Args) -> str:
    """Cache-name part of the test episodes: '100' for the committed ones, '100from1000' for held-out ones."""
    return f"{args.episodes}" + ("" if args.first_episode == 0 else f"from{args.first_episode}")


def parse_sweep(text: str, kind, name: str) -> list:
    """'0,0.1,0.2' -> [0.0, 0.1, 0.2]; ValueError naming the flag on a bad entry."""
    try:
        return [kind(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--{name} must be comma-separated {kind.__name__}s, got {text!r}") from None


def eval_channel(args: Args) -> dict:
    """The V2V channel the evaluation runs under (intnet.IntNetConfig's channel_* fields)."""
    return dict(channel_loss=args.channel_loss, channel_delay=args.channel_delay, channel_model=args.channel_model,
                channel_burst_length=args.channel_burst_length)


def parse_args(argv=None) -> Args:
    parser = train.parser_from_dataclass(
        Args, description=__doc__.split("\n")[0],
        epilog=f"Evaluation episode i uses env seed {train.EVAL_SEED_OFFSET} + i; training env seeds are below 10**9.")
    args = Args(**vars(parser.parse_args(argv)))
    import rules

    if args.method is not None and args.method not in rules.policy_names():
        parser.error(f"--method {args.method!r} is not a reference policy; valid: {', '.join(rules.policy_names())}")
    if args.env_version not in train.ENV_VERSIONS:
        parser.error(f"--env-version must be one of {', '.join(train.ENV_VERSIONS)}, got {args.env_version!r}")
    if args.backend not in train.BACKENDS:
        parser.error(f"--backend must be one of {', '.join(train.BACKENDS)}, got {args.backend!r}")
    if args.backend != "highway-env" and args.render:
        parser.error("--render draws env.py's frames: use it with --backend highway-env")
    if args.scenario not in train.SCENARIO_NAMES:
        parser.error(f"--scenario must be one of {', '.join(train.SCENARIO_NAMES)}, got {args.scenario!r}")
    if args.episodes <= 0:
        parser.error(f"--episodes must be a positive integer, got {args.episodes}")
    if args.first_episode < 0 or args.first_episode + args.episodes > 10**9:
        parser.error(f"--first-episode must be >= 0 with --first-episode + --episodes <= 10**9 (env seeds stay below "
                     f"2 * 10**9), got {args.first_episode}")
    if args.workers < 0 or args.render_episode < 0 or args.curve_window <= 0:
        parser.error("--workers and --render-episode must be >= 0 and --curve-window positive")
    problems = train.channel_problems(args.channel_loss, args.channel_delay, args.channel_model, args.channel_burst_length)
    try:
        for p in parse_sweep(args.sweep_losses, float, "sweep-losses"):
            problems += [f"--sweep-losses: {e}" for e in train.channel_problems(p, 0, args.channel_model, args.channel_burst_length)]
        for d in parse_sweep(args.sweep_delays, int, "sweep-delays"):
            problems += [f"--sweep-delays: {e}" for e in train.channel_problems(0.0, d, "independent", 3.0)]
    except ValueError as err:
        problems.append(str(err))
    if problems:
        parser.error("; ".join(problems))
    for path in args.runs.split(",") if args.method is None else []:
        if not os.path.isdir(path):
            parser.error(f"--runs {path}: no such folder")
    if args.compare_with is not None and not (os.path.isfile(args.compare_with)
                                              and os.path.basename(args.compare_with) == "table1_arrival.csv"):
        parser.error(f"--compare-with must name a table1_arrival.csv that evaluate.py wrote (e.g. "
                     f"results/table1_arrival.csv), got {args.compare_with!r}")
    if args.results is None:
        args.results = default_results(args.runs)
    if args.compare_with is not None and os.path.abspath(os.path.dirname(args.compare_with)) == os.path.abspath(args.results):
        parser.error(f"--compare-with {args.compare_with} lies in --results {args.results}, which this evaluation "
                     f"rewrites: compare against another folder's table")
    return args


COMMITTED_RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
"""The tables and figures the repository ships; written only when --results names this folder."""


def default_results(runs: str) -> str:
    """results/ inside the first --runs folder (beside the run folders; the parent of a single run folder)."""
    root = runs.split(",")[0]
    if os.path.exists(os.path.join(root, "config.json")):
        root = os.path.dirname(os.path.normpath(root)) or "."
    return os.path.join(root, "results")


# ----------------------------------------------------------------------------------------------
# 1. Runs
# ----------------------------------------------------------------------------------------------
def find_runs(roots: str, only: Optional[str] = None) -> list[dict]:
    """Every run folder (holding config.json) under the comma-separated roots whose name matches one of
    the comma-separated globs `only` (all without)."""
    globs = [g.strip() for g in only.split(",") if g.strip()] if only else []
    runs = []
    for root in roots.split(","):
        candidates = [root] if os.path.exists(os.path.join(root, "config.json")) else [
            os.path.join(root, d) for d in sorted(os.listdir(root))]
        for path in candidates:
            cfg_path = os.path.join(path, "config.json")
            if not os.path.isfile(cfg_path) or (globs and not any(fnmatch.fnmatch(os.path.basename(path), g) for g in globs)):
                continue
            try:
                with open(cfg_path) as fh:
                    config = json.load(fh)
            except (json.JSONDecodeError, UnicodeDecodeError) as err:
                print(f"evaluate.py: skipping {path}: its config.json cannot be read ({type(err).__name__}); "
                      f"restore it from git or retrain the run", file=sys.stderr)
                continue
            runs.append({"dir": path, "name": os.path.basename(os.path.normpath(path)), "config": config,
                         "checkpoint": os.path.join(path, "checkpoint.pt")})
    return runs


TRAINING_FIELDS = ("lr", "lr_schedule", "batch_size", "streams", "advantage_norm", "entropy_coeff", "value_coeff", "gamma", "reward",
                   "algo", "gae_lambda", "critic")
"""The learner settings listed beside each run in runs.csv / runs.md (train.Args fields)."""


LATE_WINDOW = 5000  # episodes: the end of training that late_training_arrival averages over


def late_training_arrival(progress: Optional[dict], window: int = LATE_WINDOW,
                          up_to: Optional[int] = None) -> Optional[float]:
    """Arrival % of the last `window` training episodes up to episode `up_to` (default: the last row; the
    checkpoint's count, for a run whose log has run past its checkpoint), each update weighted by its episodes.

    Beside the final checkpoint's test arrival: those episodes were played by the last few hundred
    policies of the run, not one, so a run whose final checkpoint is an unlucky (or lucky) snapshot of
    a policy that still moves shows it as a gap between the two. None without a progress.csv."""
    if progress is None:
        return None
    episodes, per_update = progress["episodes"], episodes_per_update(progress)
    end = episodes[-1] if up_to is None else up_to
    late = (episodes > end - window) & (episodes <= end)
    if not late.any() or end < window:  # a run shorter than the window has no "last 5k episodes" ("-")
        return None
    return float(np.sum(progress["arrival_rate"][late] * per_update[late]) / np.sum(per_update[late]))


ONSET_ARRIVAL = 10.0  # %: the training arrival at which arrival_onset says a run has started to arrive


def arrival_onset(progress: Optional[dict], threshold: float = ONSET_ARRIVAL, window: int = LATE_WINDOW,
                  up_to: Optional[int] = None) -> Optional[int]:
    """The training episode count at which a run started to arrive: the end of the first block of `window`
    episodes ((0, window], (window, 2 window], ...) whose training arrival, each update weighted by its
    episodes, reaches `threshold` %. None if none does up to `up_to` (default: the last row), or without a
    progress.csv. Runs of one budget that start late have fewer episodes left to learn in."""
    if progress is None:
        return None
    episodes = progress["episodes"]
    last = episodes[episodes <= (episodes[-1] if up_to is None else up_to)][-1]
    arrival, played = block_means(progress, "arrival_rate", window, up_to)
    first = np.flatnonzero((played > 0) & (arrival >= threshold))
    # the end of that block: window x its number, or the run's last episode for a run that ends inside it
    return int(min((first[0] + 1) * window, last)) if first.size else None


def block_means(progress: dict, metric: str, window: int, up_to: Optional[int] = None) -> tuple:
    """A per-update metric of progress.csv averaged over blocks of `window` training episodes ((0, window],
    (window, 2 window], ...), each update weighted by its episodes, up to `up_to` (default: the last row)
    -> (means, episodes per block); a block with no episode has mean nan. The training arrival / collision
    "by block" of docs/coordination.md: `python -c "import evaluate as e; print(e.block_means(e.read_progress(
    {'dir': 'RUN'}), 'arrival_rate', 50000)[0].round())"`."""
    episodes, per_update = progress["episodes"], episodes_per_update(progress)
    rows = episodes <= (episodes[-1] if up_to is None else up_to)
    block = ((episodes[rows] - 1) // window).astype(int)  # an update ending at episode e is in block ceil(e / window) - 1
    total = np.bincount(block, weights=progress[metric][rows] * per_update[rows])
    played = np.bincount(block, weights=per_update[rows])
    with np.errstate(invalid="ignore", divide="ignore"):
        return total / played, played


def read_progress(run: dict) -> Optional[dict]:
    """A run's progress.csv (one row per logging interval, runfolder.ProgressLog) as arrays per column; None without one."""
    path = os.path.join(run["dir"], "progress.csv")
    if not os.path.exists(path):
        return None
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return None
    return {k: np.array([float(r[k]) for r in rows]) for k in ("update", "episodes", "team_return", "arrival_rate",
                                                                 "collision_rate")}


def episodes_per_update(progress: dict) -> np.ndarray:
    """Episodes each update of progress.csv ended (its episodes column is cumulative)."""
    return np.diff(np.concatenate([[0.0], progress["episodes"]]))


def training_settings(run: dict, trained_episodes: Optional[int] = None) -> dict:
    """A run's learner settings (its config.json, through train.saved_args for runs saved before a
    field existed), its number of updates and its late training arrival (progress.csv, up to the
    evaluated checkpoint's `trained_episodes`); derived, so never cached."""
    args = train.saved_args(run["config"]["args"])
    progress = read_progress(run)
    return {**{k: getattr(args, k) for k in TRAINING_FIELDS},
            "entropy_schedule": args.entropy_schedule,  # (in runs.md's entropy column, not a runs.csv column)
            "updates": int(progress["update"][-1]) if progress is not None else None,
            "late_train_arrival": late_training_arrival(progress, up_to=trained_episodes),
            "arrival_onset": arrival_onset(progress, up_to=trained_episodes)}


def run_key(run: dict) -> dict:
    """The settings that place a run in a table cell."""
    a, n = run["config"]["args"], run["config"]["n_agents"]
    return {"scenario": train.scenario_label(a["scenario"], a.get("n_hdvs")), "method": a["method"], "seed": a["seed"], "n_agents": n,
            "horizon": a["horizon"], "scheduler": not a["no_scheduler"], "env_version": a.get("env_version", "v1"),
            "train_channel": train.trained_channel(a),
            # a price on links (--comm-cost, or a density target --comm-target): a paper cell only without either
            "comm_cost": float(a.get("comm_cost", 0.0)), "comm_target": price_target(a)}


def unpriced(key: dict) -> bool:
    """Whether a run (its run_key, or a result) was trained without a price on links: the paper's setting."""
    return key.get("comm_cost", 0.0) == 0 and key.get("comm_target") is None


def price_target(a: dict):
    """A run's density target and step as one hashable value: None (a fixed price or none), else (RHO, STEP)."""
    return None if a.get("comm_target") is None else (float(a["comm_target"]), float(a["comm_target_step"]))


def of_version(results: list[dict], version: str) -> list[dict]:
    """The evaluated runs trained on scenario definition `version` (runs without one are v1)."""
    return [r for r in results if r.get("env_version", "v1") == version]


def check_one_learner_per_cell(runs: list[dict], allow: bool = False) -> None:
    """Refuse a set of runs in which one table cell (scenario, method, CAVs, H, scheduler, env version,
    training channel) would average runs trained with different learner settings (TRAINING_FIELDS, the entropy schedule,
    the optimizer, --table-v, --init-from and --observation, e.g. a -lrlinear run beside constant-lr ones): run_key does not
    separate them, so the cell's mean would silently mix two experiments. Each setting belongs in
    its own --runs folder (one folder per learner setting), or is picked out with --only. allow
    (--mixed-learners): print the mix instead, for a folder that compares settings run by run."""
    cells: dict = {}
    for run in runs:
        key = run_key(run)
        cell = tuple((k, v) for k, v in key.items() if k != "seed")
        a = train.saved_args(run["config"]["args"])
        learner = tuple((f, getattr(a, f)) for f in TRAINING_FIELDS + ("entropy_schedule", "optimizer", "table_v"))
        learner += (("init_from", a.init_from is not None),)  # a curriculum's stage (--init-from) vs a random init
        learner += (("observation", a.observation),)  # an observation deviation vs the paper's
        cells.setdefault(cell, {}).setdefault(learner, []).append(run["name"])
    for cell, by_learner in cells.items():
        if len(by_learner) > 1:
            settings = list(by_learner)
            differ = [f for i, (f, _) in enumerate(settings[0]) if len({s[i][1] for s in settings}) > 1]
            groups = "; ".join(f"{', '.join(names)} ({', '.join(f'{f}={dict(s)[f]}' for f in differ)})"
                               for s, names in by_learner.items())
            message = (f"one table cell ({dict(cell)['scenario']} {dict(cell)['method']}) mixes runs trained with "
                       f"different learner settings: {groups}.")
            if allow:
                print(f"evaluate.py: --mixed-learners: {message} Its table cells average them; runs.csv lists them "
                      f"one by one.", file=sys.stderr)
                continue
            raise SystemExit(f"evaluate.py: {message} A cell averages one experiment: put each setting's runs in "
                             f"its own --runs folder, pick them with --only, or pass --mixed-learners to compare "
                             f"them run by run (runs.csv).")


def default_n(scenario: str) -> int:
    import env

    return env.SCENARIOS[train.parse_scenario_label(scenario)[0]]["n_cavs"]


# ----------------------------------------------------------------------------------------------
# Rollout: one whole episode at B=1, no gradients; everything the learner needs is recorded.
# ----------------------------------------------------------------------------------------------
def _stack_agents(values: dict, agents, shape, dtype):
    """dict agent -> value into an array with the agents on axis 0 (zeros for absent agents)."""
    out = np.zeros((len(agents),) + shape, dtype=dtype)
    present = np.zeros(len(agents), dtype=bool)
    for i, a in enumerate(agents):
        if a in values:
            out[i], present[i] = values[a], True
    return out, present


def run_episode(env, model, env_seed: int, torch_seed: int, greedy: bool = False, on_step=None) -> dict:
    """Play one whole episode with the model at B=1 without gradients (torch.inference_mode).

    Returns numpy arrays (T = episode length, N = CAVs, O = obs size, R = comm rounds):
      obs (T+1, N, O) float32    observation before each step and the final one (zeros if absent)
      obs_valid (T+1, N) bool    the env returned an observation for this agent at that time
      active (T, N) bool         agent acted at step t (in env.agents before the step)
      next_alive (T, N) bool     agent acted at t and was neither terminated nor absent after it
      comm_mask (T, N, N) bool   env.comm_mask the decision at t was taken with
      actions (T, N) int64, log_prob, entropy, value (T, N) float32 (the policy's, at each decision)
      rewards (T, N) float32         the PettingZoo rewards (acting agents only; 0 elsewhere)
      cav_rewards (T, N) float32     every CAV's reward, arrived ones included (infos["cav_rewards"])
      team_reward (T,) float32; tail_steps (T,) int64, tail_reward (T,) float32: nonzero at the last
                                 step of an episode that ended because every CAV arrived (env.py v2)
      adjacency (T, R, N, N) bool  links used (sent) in each comm round (R = 0 for No-Comm)
      delivered (T, R, N, N) bool  links whose packet arrived (a V2V channel, channel.py; = adjacency without)
      draws dict[str, (T, ...)]  the model's out.draws, B axis removed, to replay the exact rollout
      metrics dict               env.episode_metrics plus graph-density counts, links delivered and bytes sent
                                 (channel.round_bytes: one packet per link of the graph sent, float32)
    `on_step(env, t, out, comm_mask, active)`, if given, is called before each env.step (render).
    """
    torch.manual_seed(torch_seed)
    agents = list(env.possible_agents)
    obs_dim = env.observation_space(agents[0]).shape[0]
    obs_dict, _ = env.reset(seed=env_seed)
    obs, valid = _stack_agents(obs_dict, agents, (obs_dim,), np.float32)
    record = {k: [] for k in ("active", "next_alive", "comm_mask", "actions", "log_prob", "rewards", "team_reward",
                              "cav_rewards", "tail_steps", "tail_reward", "entropy", "value", "adjacency", "delivered")}
    obs_list, valid_list, draws_list = [obs], [valid], []
    state = model.initial_state(1, len(agents))
    t = 0
    with torch.inference_mode():  # no autograd bookkeeping at all (faster than no_grad)
        while env.agents:
            active = np.array([a in env.agents for a in agents])
            comm = np.asarray(env.comm_mask, dtype=bool).copy()
            out, state = model(torch.from_numpy(obs)[None], state, torch.from_numpy(comm)[None],
                               torch.from_numpy(active)[None], greedy=greedy)
            if on_step is not None:
                on_step(env, t, out, comm, active)
            action = out.action[0].numpy()
            obs_dict, rewards, terms, truncs, infos = env.step({a: int(action[i]) for i, a in enumerate(agents) if active[i]})
            obs, valid = _stack_agents(obs_dict, agents, (obs_dim,), np.float32)
            terminated, _ = _stack_agents(terms, agents, (), bool)
            info = next(iter(infos.values()))  # the team-level entries are the same in every agent's info
            record["active"].append(active)
            record["next_alive"].append(active & valid & ~terminated)
            record["comm_mask"].append(comm)
            record["actions"].append(action.astype(np.int64))
            record["log_prob"].append(out.log_prob[0].numpy().astype(np.float32))
            record["entropy"].append(out.entropy[0].numpy().astype(np.float32))
            record["value"].append(out.value[0].numpy().astype(np.float32))
            record["rewards"].append(_stack_agents(rewards, agents, (), np.float32)[0])
            record["team_reward"].append(np.float32(info["team_reward"]))
            record["cav_rewards"].append(np.asarray(info["cav_rewards"], dtype=np.float32))
            record["tail_steps"].append(np.int64(info["tail_steps"]))
            record["tail_reward"].append(np.float32(info.get("tail_reward", 0.0)))
            adj = [a[0].numpy() > 0.5 for a in out.adjacency]
            record["adjacency"].append(np.stack(adj) if adj else np.zeros((0, len(agents), len(agents)), dtype=bool))
            got = adj if out.delivered is None else [a[0].numpy() > 0.5 for a in out.delivered]
            record["delivered"].append(np.stack(got) if got else np.zeros((0, len(agents), len(agents)), dtype=bool))
            draws_list.append({k: v[0].numpy() for k, v in out.draws.items()})
            obs_list.append(obs)
            valid_list.append(valid)
            t += 1
    return finish_episode(record, obs_list, valid_list, draws_list, dict(env.episode_metrics), model)


def finish_episode(record: dict, obs_list: list, valid_list: list, draws_list: list, env_metrics: dict, model) -> dict:
    """run_episode's per-step lists -> its episode dict (arrays, draws, metrics with the link counts)."""
    episode = {k: np.stack(v) for k, v in record.items()}
    episode["obs"], episode["obs_valid"] = np.stack(obs_list), np.stack(valid_list)
    episode["draws"] = {k: np.stack([d[k] for d in draws_list]) for k in draws_list[0]}
    used, possible, outside = runfolder.link_counts(episode["adjacency"], episode["comm_mask"])
    delivered, _, _ = runfolder.link_counts(episode["delivered"], episode["comm_mask"])
    layout = model.payload_layout()  # what one agent sends per step, round by round (channel.py)
    import channel

    metrics = dict(env_metrics)
    metrics.update(links_used=int(used.sum()), links_possible=int(possible.sum() * used.shape[1]),
                   links_outside_range=int(outside.sum()), comm_rounds=int(used.shape[1]),
                   links_delivered=int(delivered.sum()), payload_bytes=channel.bytes_per_agent_step(layout),
                   bytes_sent=float((used * channel.round_bytes(layout, used.shape[1])).sum()))
    episode["metrics"] = metrics
    return episode


BATCH_EPISODES = 100  # test episodes per engine batch (evaluate_run with --backend engine)
EPISODE_FIELDS = ("active", "next_alive", "comm_mask", "actions", "log_prob", "rewards", "team_reward", "cav_rewards",
                  "tail_steps", "tail_reward", "entropy", "value", "adjacency", "delivered")


def run_episodes_batched(batch, model, indices: list, greedy: bool = False) -> list[dict]:
    """Test episodes `indices` played as one batch on the engine (a BatchedScenario of len(indices) envs):
    the episodes run_episode plays one by one, bit for bit where the arithmetic is.

    Episode i starts env b from env seed eval_seeds(i)[0], and every random draw of row b comes from a
    torch.Generator seeded with eval_seeds(i)[1] (learner.row_generators), the seed run_episode gives torch's
    global RNG: row b draws the same numbers in the same order. The forward runs all B rows at once, so a
    matrix product may round differently in the last bit than at B = 1; a sampled action flips only where
    that moves a probability across its uniform draw (tests/test_evaluate.py checks each method's episodes
    equal). Finished envs stop stepping (running mask) until the longest episode ends. Without a V2V
    channel only (the channel draws from one generator per model): evaluate_run plays channels one by one.
    Returns run_episode's dicts, in the order of `indices`."""
    B, agents = len(indices), [f"cav_{k}" for k in range(batch.n_agents)]
    if batch.n_envs != B:
        raise ValueError(f"the batch has {batch.n_envs} envs for {B} episodes")
    seeds = [train.eval_seeds(i) for i in indices]
    generators = [torch.Generator().manual_seed(torch_seed) for _, torch_seed in seeds]
    obs = batch.reset(seeds=[env_seed for env_seed, _ in seeds])
    active, comm = batch.active.copy(), batch.comm.copy()
    records = [{k: [] for k in EPISODE_FIELDS} for _ in range(B)]
    obs_lists = [[obs[b].copy()] for b in range(B)]
    valid_lists = [[np.ones(len(agents), dtype=bool)] for _ in range(B)]
    draws_lists, metrics = [[] for _ in range(B)], [None] * B
    running = np.ones(B, dtype=bool)
    state = model.initial_state(B, len(agents))
    with torch.inference_mode(), learner.row_generators(generators):
        while running.any():
            out, state = model(torch.from_numpy(obs), state, torch.from_numpy(comm), torch.from_numpy(active), greedy=greedy)
            action = out.action.numpy().astype(np.int64)
            res = batch.step(np.where(active, action, 1), running)
            adjacency = [a.numpy() > 0.5 for a in out.adjacency]
            delivered = adjacency if out.delivered is None else [a.numpy() > 0.5 for a in out.delivered]
            next_obs = np.where(res.acting[..., None], res.final_obs, 0.0).astype(np.float32)
            for b in np.flatnonzero(running):
                r = records[b]
                r["active"].append(active[b].copy())
                r["next_alive"].append(res.acting[b] & ~(res.terminated[b] | res.arrived[b]))
                r["comm_mask"].append(comm[b].copy())
                r["actions"].append(action[b])
                r["log_prob"].append(out.log_prob[b].numpy().astype(np.float32))
                r["entropy"].append(out.entropy[b].numpy().astype(np.float32))
                r["value"].append(out.value[b].numpy().astype(np.float32))
                r["rewards"].append(np.where(res.acting[b], res.rewards[b], 0.0).astype(np.float32))
                r["team_reward"].append(np.float32(res.team_reward[b]))
                r["cav_rewards"].append(res.rewards[b].astype(np.float32))
                r["tail_steps"].append(np.int64(res.tail_steps[b]))
                r["tail_reward"].append(np.float32(res.tail_reward if res.tail_steps[b] else 0.0))
                empty = np.zeros((0, len(agents), len(agents)), dtype=bool)
                r["adjacency"].append(np.stack([a[b] for a in adjacency]) if adjacency else empty)
                r["delivered"].append(np.stack([a[b] for a in delivered]) if delivered else empty)
                draws_lists[b].append({k: v[b].numpy() for k, v in out.draws.items()})
                obs_lists[b].append(next_obs[b])
                valid_lists[b].append(res.acting[b].copy())
            for b, episode_metrics in res.episodes:
                metrics[b], running[b] = dict(episode_metrics), False
            obs, active, comm = next_obs, res.active, res.comm_mask  # (a finished env's rows: its next episode, unused)
    return [finish_episode(records[b], obs_lists[b], valid_lists[b], draws_lists[b], metrics[b], model) for b in range(B)]


# ----------------------------------------------------------------------------------------------
# Evaluation workers (evaluate.py): a multiprocessing Pool; each keeps an env.py env and a model.
# ----------------------------------------------------------------------------------------------
_worker: dict = {}


def build_env_and_model(method: str, env_spec: dict, cfg_dict: dict, state_dict: Optional[dict] = None):
    """One env and one model (weights from `state_dict`, numpy arrays, if given) for rollouts."""
    import intnet

    env = train.make_env(env_spec["scenario"], n_cavs=env_spec.get("n_cavs"), render_mode=env_spec.get("render_mode"),
                   version=env_spec.get("version", "v2"), backend=env_spec.get("backend", "highway-env"),
                   observation_variant=env_spec.get("observation_variant", "paper"), n_hdvs=env_spec.get("n_hdvs"))
    agent = env.possible_agents[0]
    model = train.build_model(method, env.observation_space(agent).shape[0], env.action_space(agent).n, intnet.IntNetConfig(**cfg_dict))
    if state_dict is not None:
        model.load_state_dict({k: torch.from_numpy(v) for k, v in state_dict.items()})
    model.eval()
    return env, model


def init_worker(method: str, env_spec: dict, cfg_dict: dict, state_dict: Optional[dict] = None) -> None:
    """Pool initializer: one thread, ignore Ctrl-C (the learner handles it), build env + model."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)
    env, model = build_env_and_model(method, env_spec, cfg_dict, state_dict)
    _worker.update(env=env, model=model)


def eval_episode(task: tuple) -> dict:
    """Evaluation episode i with the worker's model (evaluate.py): seeds from eval_seeds(i)."""
    i, greedy = task
    episode = run_episode(_worker["env"], _worker["model"], *train.eval_seeds(i), greedy=greedy)
    episode["index"] = i
    return episode


# ----------------------------------------------------------------------------------------------
# 2. Evaluation of one checkpoint
# ----------------------------------------------------------------------------------------------
def load_run(run: dict):
    """(method, env spec, model config dict, numpy state dict, trained episodes) of a checkpoint."""
    ckpt = runfolder.load_checkpoint(run["checkpoint"])
    state = {k: v.numpy() for k, v in ckpt["model"].items()}
    spec = train.env_kwargs(train.saved_args(ckpt["config"]))
    return ckpt["method"], spec, ckpt["model_config"], state, ckpt["episodes"]


def checkpoint_digest(path: str) -> str:
    """SHA-256 of a checkpoint file: the key of the evaluations cached beside it. Its content, not its
    modification time: a fresh clone (or a copy) gives every committed checkpoint a new mtime, and an
    mtime key would re-evaluate all of them; a checkpoint that training overwrote has a new digest."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def cache_matches(cached: dict, digest: str) -> bool:
    """Whether a cached evaluation (an eval_*.json) was computed from the checkpoint with this digest,
    in this EVAL_FORMAT; tools.sweep's --collect uses it to leave stale caches behind."""
    return cached.get("checkpoint_sha256") == digest and cached.get("format") == EVAL_FORMAT


def evaluate_run(run: dict, args: Args, channel: Optional[dict] = None) -> dict:
    """Play args.episodes test episodes (seeds 10**9 + i) with the run's checkpoint; cached.

    channel: the V2V channel to evaluate under (channel_* fields of intnet.IntNetConfig), default
    eval_channel(args); it replaces whatever channel the run was trained with, weights unchanged."""
    import channel as channel_module
    from tqdm import tqdm

    channel = eval_channel(args) if channel is None else channel
    label = channel_module.channel_label(channel["channel_loss"], channel["channel_delay"], channel["channel_model"],
                                         channel["channel_burst_length"])
    mode = "greedy" if args.greedy else "sampled"
    suffix = "" if label == "none" else f"_ch-{label}"
    suffix += "" if args.backend == "highway-env" else f"_{args.backend}"
    cache = os.path.join(run["dir"], f"eval_{mode}_{episodes_suffix(args)}{suffix}.json")
    digest = checkpoint_digest(run["checkpoint"])
    if not args.force and os.path.exists(cache):
        with open(cache) as fh:
            cached = json.load(fh)
        if cache_matches(cached, digest):
            return {**cached, **run_key(run)}  # the settings as run_key reads them today (a cache may predate a field)
    method, spec, cfg, state, trained = load_run(run)
    if spec.get("observation_variant", "paper") != "paper" and args.backend != "engine":
        raise SystemExit(f"evaluate.py: {run['name']} was trained with --observation {spec['observation_variant']}, "
                         f"which exists on the engine only: evaluate it with --backend engine")
    spec = {**spec, "backend": args.backend}
    cfg = {**cfg, **channel}  # older checkpoints have no channel fields: IntNetConfig's defaults are "no channel"
    tasks = [(i, args.greedy) for i in episode_indices(args)]
    bar = dict(total=len(tasks), unit="ep", desc=run["name"], dynamic_ncols=True, leave=False)
    if args.backend == "engine" and label == "none":  # one batch of all the test episodes (run_episodes_batched)
        import engine

        _, model = build_env_and_model(method, spec, cfg, state)
        overrides = {k: v for k, v in spec.items() if k not in ("scenario", "backend")}
        with tqdm(total=len(tasks), **{k: v for k, v in bar.items() if k != "total"}) as progress:
            episodes = []
            for start in range(0, len(tasks), BATCH_EPISODES):
                indices = [i for i, _ in tasks[start:start + BATCH_EPISODES]]
                batch = engine.BatchedScenario(spec["scenario"], len(indices), **overrides)
                episodes += run_episodes_batched(batch, model, indices, greedy=args.greedy)
                progress.update(len(indices))
    elif args.workers == 1:
        env, model = build_env_and_model(method, spec, cfg, state)
        episodes = [run_episode(env, model, *train.eval_seeds(i), greedy=args.greedy) for i, _ in tqdm(tasks, **bar)]
        env.close()
    else:
        workers = min(args.workers or train.available_cores(), args.episodes)
        with multiprocessing.get_context("spawn").Pool(workers, initializer=init_worker,
                                                       initargs=(method, spec, cfg, state)) as pool:
            episodes = list(tqdm(pool.imap(eval_episode, tasks, chunksize=1), **bar))
    critic_values_of(run, episodes)
    reward_type = run["config"].get("reward_type", "team")
    result = {"run": run["name"], **run_key(run), "eval_channel": label, **channel, "trained_episodes": trained,
              **summarise(episodes, args, reward_type=reward_type, gamma=run["config"]["args"]["gamma"],
                          env_version=run_key(run)["env_version"]),
              "checkpoint_sha256": digest, "format": EVAL_FORMAT}
    write_json(cache, result)
    return result


def critic_values_of(run: dict, episodes: list[dict]) -> None:
    """A run trained with --critic central: its policy's own value head was never trained, so each test
    episode's "value" becomes the centralised critic's (learner.CentralCritic, from the checkpoint) on the
    recorded observations, and the explained variance of the tables is that critic's. Other runs: unchanged."""
    if run["config"]["args"].get("critic", "shared") != "central":
        return
    import learner

    ckpt = runfolder.load_checkpoint(run["checkpoint"])
    critic = learner.CentralCritic(run["config"]["obs_dim"], ckpt["model_config"]["enc_hid_size"])
    critic.load_state_dict(ckpt["critic"])
    import env

    max_steps = env.SCENARIOS[run["config"]["args"]["scenario"]]["max_steps"]
    with torch.no_grad():
        for e in episodes:  # one episode as a rollout of one stream (learner.critic_values reads obs, active, ends)
            T = e["active"].shape[0]
            ends = torch.zeros(1, T, dtype=torch.bool)
            ends[0, -1] = True
            one = {"obs": torch.as_tensor(e["obs"][:T])[None], "active": torch.as_tensor(e["active"])[None], "ends": ends}
            e["value"] = learner.critic_values(critic, one, max_steps)[0].numpy()


def summarise(episodes: list[dict], args: Args, reward_type: Optional[str] = None, gamma: float = 0.9,
              env_version: str = "v2") -> dict:
    """Metrics of a set of test episodes (learned or reference), shared by every row of every table.

    Besides the paper's metrics: the discounted team return (what the team-reward learners
    maximise, learner.discounted_team_return), the action shares (a constant policy shows 1.0), and
    for learned policies the mean policy entropy and the critic's explained variance on the test
    episodes (values against the returns the trainer would credit, learner.episode_returns).
    """
    mode = "greedy" if args.greedy else "sampled"
    per_episode = []
    for e in episodes:
        m = e["metrics"]
        density = m["links_used"] / m["links_possible"] if m["links_possible"] and m["comm_rounds"] else None
        per_episode.append({"arrived_all": m["arrived_all"], "collided": m["collided"], "team_return": m["team_return"],
                            "discounted_team_return": learner.discounted_team_return(e, gamma), "steps": m["steps"],
                            "graph_density": density, "links_outside_range": m["links_outside_range"],
                            # bytes the fleet sends per step (one packet per link sent) and the share that arrived
                            "fleet_bytes_per_step": m.get("bytes_sent", 0.0) / max(m["steps"], 1),
                            "delivered_fraction": (m.get("links_delivered", m["links_used"]) / m["links_used"]
                                                   if m["links_used"] else None)})
    densities = [p["graph_density"] for p in per_episode if p["graph_density"] is not None]
    delivered = [p["delivered_fraction"] for p in per_episode if p["delivered_fraction"] is not None]
    result = {
        "mode": mode, "episodes": len(episodes),
        "eval_seeds": f"{train.EVAL_SEED_OFFSET + args.first_episode}..{train.EVAL_SEED_OFFSET + args.first_episode + len(episodes) - 1}",
        "arrival_rate": 100.0 * np.mean([p["arrived_all"] for p in per_episode]),
        "collision_rate": 100.0 * np.mean([p["collided"] for p in per_episode]),
        "team_return": float(np.mean([p["team_return"] for p in per_episode])),
        "discounted_team_return": float(np.mean([p["discounted_team_return"] for p in per_episode])),
        "graph_density": float(np.mean(densities)) if densities else None,
        "payload_bytes": episodes[0]["metrics"].get("payload_bytes", 0) if episodes else 0,
        "fleet_bytes_per_step": float(np.mean([p["fleet_bytes_per_step"] for p in per_episode])),
        "delivered_fraction": float(np.mean(delivered)) if delivered else None,
        "links_outside_range": int(sum(p["links_outside_range"] for p in per_episode)),
        **runfolder.action_shares(episodes), "entropy": None, "explained_variance": None,
    }
    if reward_type is not None:  # a learned policy: its entropy and its critic on the test episodes
        entropy = np.concatenate([e["entropy"][e["active"]] for e in episodes])
        values, returns = [], []
        for e in episodes:
            one = {k: torch.as_tensor(e[k])[None] for k in ("active", "team_reward", "rewards", "cav_rewards",
                                                            "tail_steps", "tail_reward")}
            one["running"] = torch.ones(one["active"].shape[:2], dtype=torch.bool)
            active = one["active"][0]
            returns.append(learner.episode_returns(one, reward_type, env_version, gamma)[0][active])
            values.append(torch.as_tensor(e["value"])[active])
        values, returns = torch.cat(values), torch.cat(returns)
        explained = learner.explained_variance(values, returns, torch.ones_like(values, dtype=torch.bool))
        result["entropy"] = float(entropy.mean())
        result["explained_variance"] = None if math.isnan(explained) else explained
    result["per_episode"] = per_episode
    return result


def play_reference_episode(env, policy, episode_index: int) -> dict:
    """One test episode (env seed 10**9 + i, policy seed i) of a reference policy, recorded like
    run_episode records a learned one (the fields summarise() reads)."""
    env_seed, _ = train.eval_seeds(episode_index)
    agents = list(env.possible_agents)
    env.reset(seed=env_seed)
    policy.reset(env, episode_index)
    record = {k: [] for k in ("active", "actions", "team_reward", "tail_steps", "tail_reward")}
    while env.agents:
        active = np.array([a in env.agents for a in agents])
        actions = policy.act(env)
        _, _, _, _, infos = env.step(actions)
        info = next(iter(infos.values()))
        record["active"].append(active)
        record["actions"].append(np.array([actions.get(a, 1) for a in agents], dtype=np.int64))
        record["team_reward"].append(np.float32(info["team_reward"]))
        record["tail_steps"].append(np.int64(info["tail_steps"]))
        record["tail_reward"].append(np.float32(info["tail_reward"]))
    episode = {k: np.stack(v) for k, v in record.items()}
    episode["metrics"] = {**env.episode_metrics, "links_used": 0, "links_possible": 0, "links_outside_range": 0,
                          "comm_rounds": 0}
    return episode


_reference_envs: dict = {}  # per worker process: (scenario, n_cavs, version, backend) -> env


def reference_episode(task: tuple) -> dict:
    """Worker task (scenario, n_cavs, version, policy name, episode index, backend) -> recorded episode."""
    import rules

    scenario, n, version, name, i, backend = task
    key = (scenario, n, version, backend)
    base, n_hdvs = train.parse_scenario_label(scenario)  # e.g. intersection-hdv0: a run's --n-hdvs variant
    if key not in _reference_envs:
        _reference_envs[key] = train.make_env(base, n_cavs=n, version=version, backend=backend, n_hdvs=n_hdvs)
    return play_reference_episode(_reference_envs[key], rules.make_policy(name, base), i)


def source_fingerprint(backend: str = "highway-env", folder: Optional[str] = None) -> str:
    """Hash of the files that define the scenarios and the reference policies (cache key): env.py,
    and rules.py, and engine.py too for the engine's evaluations (an edit of the engine
    makes them stale; env.py's stay valid). `folder`: where the files are (default: this file's)."""
    here = folder or os.path.dirname(os.path.abspath(__file__))
    digest = hashlib.sha256()
    for name in ("env.py", "rules.py") + (("engine.py",) if backend == "engine" else ()):
        with open(os.path.join(here, name), "rb") as fh:
            digest.update(fh.read())
    return digest.hexdigest()[:16]


def reference_cache(results: str, scenario: str, n: int, name: str, args: Args) -> str:
    stem = f"{args.env_version}_{scenario}-n{n}__{name.replace(':', '-')}_{episodes_suffix(args)}"
    stem += "" if args.backend == "highway-env" else f"_{args.backend}"
    return os.path.join(results, "reference", stem + ".json")


def cached_reference(scenario: str, n: int, name: str, args: Args, fingerprint: str) -> Optional[dict]:
    """A reference evaluation cached under --results, else in the committed results/reference/ (read only),
    if it was made from today's env.py and rules.py; None otherwise (or with --force)."""
    if args.force:
        return None
    for folder in dict.fromkeys([args.results, COMMITTED_RESULTS]):
        path = reference_cache(folder, scenario, n, name, args)
        if os.path.exists(path):
            with open(path) as fh:
                cached = json.load(fh)
            if cached.get("source") == fingerprint:
                return cached
    return None


def ignore_sigint() -> None:
    """Pool initializer: Ctrl-C is the main process's to handle (it keeps what is cached, one line)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def evaluate_references(wanted: list[tuple[str, int, str]], args: Args) -> dict:
    """Reference policies on the args.episodes test episodes of each (scenario, CAV count, policy)
    in `wanted`, in one worker pool with a progress bar; each is cached under <results>/reference/ as
    soon as its episodes are played (a Ctrl-C keeps those), keyed by the sources of env.py
    and rules.py (and engine.py on the engine). -> {(scenario, n): {policy: result}}"""
    from tqdm import tqdm

    fingerprint = source_fingerprint(args.backend)
    out, todo = {}, []
    for scenario, n, name in wanted:
        cached = cached_reference(scenario, n, name, args, fingerprint)
        if cached is not None:
            out.setdefault((scenario, n), {})[name] = cached
        else:
            todo.append((scenario, n, name))
    if not todo:
        return out
    cells = ", ".join(f"{sc} n={n}" for sc, n in dict.fromkeys((sc, n) for sc, n, _ in todo))
    print(f"reference policies: {len(todo)} to evaluate ({cells}), {args.episodes} test episodes each; "
          f"cached under {os.path.join(args.results, 'reference')}", file=sys.stderr)
    tasks = [(sc, n, args.env_version, name, i, args.backend) for sc, n, name in todo for i in episode_indices(args)]
    workers = min(args.workers or train.available_cores(), len(tasks))
    pool = None if workers == 1 else multiprocessing.get_context("spawn").Pool(workers, initializer=ignore_sigint)
    try:
        stream = map(reference_episode, tasks) if pool is None else pool.imap(reference_episode, tasks, chunksize=4)
        episodes, done = [], 0
        for episode in tqdm(stream, total=len(tasks), unit="ep", desc="reference policies", dynamic_ncols=True):
            episodes.append(episode)
            if len(episodes) == args.episodes:  # one reference policy done: cache it now
                scenario, n, name = todo[done]
                done += 1
                result = {"run": f"reference:{name}", "scenario": scenario, "method": name, "seed": None, "n_agents": n,
                          "horizon": None, "scheduler": None, "env_version": args.env_version, "trained_episodes": 0,
                          **summarise(episodes, args, gamma=args.gamma), "source": fingerprint}
                write_json(reference_cache(args.results, scenario, n, name, args), result)
                out.setdefault((scenario, n), {})[name] = result
                episodes = []
    finally:
        if pool is not None:
            pool.terminate()
    return out


def write_json(path: str, payload: dict) -> None:
    """Atomic JSON write (a temporary file, then os.replace): a kill never leaves half a cache."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + ".tmp", "w") as fh:
        json.dump(payload, fh)
    os.replace(path + ".tmp", path)


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a rate (in %) from `successes` of `n` episodes."""
    if n == 0:
        return float("nan"), float("nan")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return 100 * (centre - half), 100 * (centre + half)


def beats_floor(runs: list[dict], floor: float) -> Optional[bool]:
    """Does a learned cell beat the best constant action beyond its 95% interval? The interval is
    Wilson's over all its test episodes pooled across seeds; None without runs or floor."""
    if not runs or floor is None or math.isnan(floor):
        return None
    flags = [p["arrived_all"] for r in runs for p in r["per_episode"]]
    low, _ = wilson_interval(int(sum(flags)), len(flags))
    return bool(low > floor)


# ----------------------------------------------------------------------------------------------
# 3. Statistics of the tables (report.py renders them): mean +/- std over seeds of whatever runs exist
# ----------------------------------------------------------------------------------------------
def aggregate(values: list[float]) -> tuple[float, float, int]:
    values = [v for v in values if v is not None and not math.isnan(v)]
    if not values:
        return float("nan"), float("nan"), 0
    return float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else float("nan"), len(values)


def cell(values: list[float], digits: int = 1, ci: Optional[tuple] = None) -> str:
    """'mean ± std (n=seeds)', with ' [low, high]' (the bootstrap 95% CI) when `ci` is given and finite."""
    return cell_text(*aggregate(values), digits=digits, ci=ci)


def cell_text(mean: float, std: float, n: int, digits: int = 1, ci: Optional[tuple] = None) -> str:
    if n == 0:
        return "-"
    text = f"{mean:.{digits}f}" + (f" ± {std:.{digits}f}" if n > 1 else "")
    if ci is not None and not any(math.isnan(x) for x in ci):
        text += f" [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"
    return f"{text} (n={n})"


# The 95% interval beside mean ± std. Three seeds give a sample std that is itself very uncertain, and a
# run's rate is an estimate from 100 test episodes, so the interval is a bootstrap in two stages. Stage 1 is
# rliable's stratified bootstrap (Agarwal et al., NeurIPS 2021): within every stratum (one cell; for an
# aggregate over scenarios, one scenario each) the runs are resampled with replacement. Stage 2 is this
# project's addition: each run drawn has its test episodes resampled with replacement. The statistic is the
# one the tables print: the mean over runs (and over strata) of each run's rate. Percentile interval,
# BOOTSTRAP_REPS replicates, a fixed generator seed: the same runs give the same interval every time. With
# three seeds its coverage is only approximate (bootstrap_coverage: 98% when the seeds' true rates are
# equal, 86% and 81% when they spread with a std of 8 and 15 points, the paper's range).
BOOTSTRAP_REPS = 10_000
EPISODE_FIELD = {"arrival_rate": ("arrived_all", 100.0), "collision_rate": ("collided", 100.0),
                 "graph_density": ("graph_density", 1.0)}  # metric -> (per-episode field, scale)


def episode_values(run: dict, metric: str) -> Optional[np.ndarray]:
    """The per-test-episode values whose mean is run[metric] (None for a metric without them)."""
    if metric not in EPISODE_FIELD or "per_episode" not in run:
        return None
    key, scale = EPISODE_FIELD[metric]
    values = [p[key] for p in run["per_episode"] if p.get(key) is not None]
    return scale * np.asarray(values, dtype=float) if values else None


def stratified_bootstrap_ci(strata: list[list[np.ndarray]], reps: int = BOOTSTRAP_REPS, confidence: float = 0.95,
                            seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap CI of mean_s mean_r mean_e x[s][r][e] (s strata, r runs, e episodes).

    strata: per stratum, its runs, each an array of per-episode values. Every replicate resamples each
    stratum's runs with replacement (rliable's StratifiedBootstrap), then, for every run drawn, that
    run's episodes with replacement. -> (low, high); (nan, nan) when a stratum has no run."""
    if not strata or any(not runs for runs in strata) or any(len(x) == 0 for runs in strata for x in runs):
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    total = np.zeros(reps)
    for runs in strata:
        picks = rng.integers(0, len(runs), size=(reps, len(runs)))        # stage 1: runs, with replacement
        stratum = np.zeros(reps)
        for slot in range(len(runs)):
            for r, x in enumerate(runs):
                rows = np.flatnonzero(picks[:, slot] == r)
                if rows.size:                                          # stage 2: that run's episodes
                    stratum[rows] += x[rng.integers(0, len(x), size=(rows.size, len(x)))].mean(axis=1)
        total += stratum / len(runs)
    total /= len(strata)
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(total, [tail, 100 - tail])
    return float(low), float(high)


def bootstrap_coverage(seed_sd: float, trials: int = 400, rate: float = 0.7, seeds: int = 3, episodes: int = 100,
                       reps: int = 2000, seed: int = 1) -> float:
    """How often stratified_bootstrap_ci's 95% interval holds the true mean rate, simulated: each trial
    draws `seeds` true rates ~ N(rate, seed_sd) (clipped to [0, 1]) and `episodes` Bernoulli test
    episodes for each. docs/results.md quotes seed_sd 0, 0.08, 0.15:
        python -c "import evaluate; print([evaluate.bootstrap_coverage(s) for s in (0, 0.08, 0.15)])"
    """
    rng = np.random.default_rng(seed)
    hits = 0
    for t in range(trials):
        true = np.clip(rng.normal(rate, seed_sd, seeds), 0.0, 1.0)
        runs = [100.0 * (rng.random(episodes) < p) for p in true]
        low, high = stratified_bootstrap_ci([runs], reps=reps, seed=t)
        hits += low <= 100.0 * rate <= high
    return hits / trials


def runs_ci(strata_runs: list[list[dict]], metric: str) -> tuple[float, float]:
    """stratified_bootstrap_ci of a metric over runs grouped in strata ((nan, nan) without per-episode values)."""
    strata = [[episode_values(r, metric) for r in runs] for runs in strata_runs]
    if any(v is None for runs in strata for v in runs):
        return float("nan"), float("nan")
    return stratified_bootstrap_ci(strata)


def stat_text(stat: dict, digits: int = 1) -> str:
    """A stat_row as the tables print it: mean ± std [CI] (n=seeds); no CI without per-episode values."""
    return cell_text(stat["mean"], stat["std"], stat["n_seeds"], digits, (stat["ci95_low"], stat["ci95_high"]))


# ----------------------------------------------------------------------------------------------
# 4. Reference policies beside a learned run: the best constant action, and the run's constant twin
# ----------------------------------------------------------------------------------------------
# Ties between constant actions go to the one that changes least. On the intersection a lane change is a
# no-op (each CAV follows its own route), so LANE_LEFT, IDLE and LANE_RIGHT drive alike and IDLE names them.
TIE_ORDER = ("IDLE", "FASTER", "SLOWER", "LANE_LEFT", "LANE_RIGHT")


def best_constant(refs: dict) -> Optional[tuple[str, float]]:
    """(name, arrival %) of the constant action with the highest test arrival rate (ties: TIE_ORDER)."""
    def rank(name):
        action = name.split(":", 1)[1]
        return TIE_ORDER.index(action) if action in TIE_ORDER else len(TIE_ORDER)

    constants = [(name, r["arrival_rate"]) for name, r in refs.items() if name.startswith("constant:")]
    return min(constants, key=lambda x: (-x[1], rank(x[0]))) if constants else None


def same_outcome(a: dict, b: dict, tol: float = 1e-6) -> bool:
    """Two test episodes (per_episode entries, same env seed) that end alike: the same length, the
    same arrival and collision flags and the same team return to `tol`. Two policies whose episodes
    end alike on the same seeds drove alike: the rewards sum every CAV's speed at every step."""
    keys = ("steps", "arrived_all", "collided")
    if any(a.get(k) != b.get(k) for k in keys) or "team_return" not in a or "team_return" not in b:
        return False
    return abs(a["team_return"] - b["team_return"]) <= tol


def constant_twin(result: dict, refs: dict) -> Optional[tuple[str, int, int]]:
    """(constant action, episodes, of how many) that ends the most of a learned run's test episodes
    as the run does (same_outcome, same env seeds), or None without constant-action references. A run
    whose twin matches nearly every episode drives as that constant action does: it has learned
    nothing, however its action shares look (an action that changes nothing, e.g. FASTER at the top
    speed, looks different in the shares only). Where no constant action ends a single episode as the
    run does, the twin is "none" (naming the first of several 0-episode ties would suggest a likeness)."""
    mine = result.get("per_episode") or []
    best = None
    for name, ref in refs.items():
        theirs = ref.get("per_episode") or []
        if not name.startswith("constant:") or len(theirs) != len(mine) or not mine:
            continue
        same = sum(same_outcome(a, b) for a, b in zip(mine, theirs))
        if best is None or same > best[1]:
            best = (name.split(":", 1)[1], same, len(mine))
    return ("none", 0, best[2]) if best and best[1] == 0 else best


# ----------------------------------------------------------------------------------------------
# 5. GIF with communication links
# ----------------------------------------------------------------------------------------------
def render_gif(run: dict, args: Args) -> str:
    """Save one evaluation episode as a GIF: each frame is the state the agents acted on, with
    every link used that step drawn from sender to receiver (round 1 blue, round 2 orange)."""
    from PIL import Image, ImageDraw

    method, spec, cfg, state, _ = load_run(run)
    env, model = build_env_and_model(method, {**spec, "render_mode": "rgb_array"}, cfg, state)
    frames = []
    colours = [(30, 110, 255), (255, 140, 0), (200, 0, 200)]

    scale = 2  # highway-env's frames are small (600 x 150 on the highway): draw on a 2x enlargement

    def enlarged(frame):
        image = Image.fromarray(frame)
        return image.resize((image.width * scale, image.height * scale), Image.NEAREST)

    def draw(env, t, out, comm, active):
        image = enlarged(env.render())
        pixels = env.pixel_positions() * scale
        canvas = ImageDraw.Draw(image)
        for r, adjacency in enumerate(out.adjacency):
            receivers, senders = np.nonzero(adjacency[0].numpy() > 0.5)
            for i, j in zip(receivers, senders):
                if i == j:
                    continue
                shift = 3 * r  # rounds side by side
                (x0, y0), (x1, y1) = pixels[j] + shift, pixels[i] + shift
                canvas.line([(x0, y0), (x1, y1)], fill=colours[r % 3], width=2)
                canvas.ellipse([x1 - 3, y1 - 3, x1 + 3, y1 + 3], fill=colours[r % 3])  # dot at the receiver
        for i, (x, y) in enumerate(pixels):
            if active[i]:
                canvas.text((x + 6, y - 12), str(i), fill=(0, 0, 0))
        canvas.text((5, 5), f"{run['name']}  step {t}", fill=(0, 0, 0))
        frames.append(image)

    episode = run_episode(env, model, *train.eval_seeds(args.render_episode), greedy=args.greedy, on_step=draw)
    final = enlarged(env.render())
    m = episode["metrics"]
    ImageDraw.Draw(final).text((5, 5), f"end: arrived_all={m['arrived_all']} collided={m['collided']}", fill=(0, 0, 0))
    frames.append(final)
    env.close()
    path = os.path.join(args.results, f"{run['name']}_episode{args.render_episode}.gif")
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=400, loop=0)
    return path


# ----------------------------------------------------------------------------------------------
# 6. main: evaluate the runs and the reference policies, then report.py writes the tables and figures
# ----------------------------------------------------------------------------------------------
def run_line(result: dict, refs: dict) -> str:
    """One line per evaluated run with its verdict: test arrival and collision beside the best constant
    action's and the rule's on the same test seeds; a † when the lower end of its 95% (Wilson) interval
    does not exceed the best constant action's arrival (beats_floor), with its constant twin."""
    line = f"{result['run']}: arrival {result['arrival_rate']:.1f}%  collision {result['collision_rate']:.1f}%"
    floor = best_constant(refs)
    if floor is not None:
        f = refs[floor[0]]
        line += f"  | always {floor[0].split(':', 1)[1]} (best constant) {f['arrival_rate']:.0f}% / {f['collision_rate']:.0f}%"
    if "rule" in refs:
        line += f"  | rule {refs['rule']['arrival_rate']:.0f}% / {refs['rule']['collision_rate']:.0f}%"
    beats = beats_floor([result], floor[1]) if floor is not None else None
    if beats is True:
        line += "  -> beats the best constant action"
    elif beats is False:
        twin = constant_twin(result, refs)
        line += f"  -> † does not beat always {floor[0].split(':', 1)[1]} beyond its 95% interval"
        line += f" (constant twin {twin[0]} {twin[1]}/{twin[2]})" if twin else ""
    else:
        line += "  (no references evaluated: no verdict)"
    density = "-" if result["graph_density"] is None else f"{result['graph_density']:.2f}"
    return (line + f"\n    team return {result['team_return']:.2f}  density {density}  bytes/agent/step "
            f"{result['payload_bytes']}  ({result['episodes']} episodes, {result['mode']}, trained "
            f"{result['trained_episodes']:,} episodes)")


def main(argv=None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)  # B = 1 rollouts: extra threads only add overhead
    try:
        return evaluate_main(args)
    except KeyboardInterrupt:
        print(f"\nevaluate.py: interrupted; every evaluation finished so far is cached (run folders, "
              f"{os.path.join(args.results, 'reference')}): the same command continues from there", file=sys.stderr)
        return 130


def evaluate_main(args: Args) -> int:
    import report  # the tables and figures; imported here, not at the top, as report.py imports this module

    if args.method is None:
        runs = find_runs(args.runs, args.only)
        if not runs:
            print(f"evaluate.py: error: no run folders (config.json) under {args.runs}"
                  f"{f' matching --only {args.only}' if args.only else ''}; nothing written", file=sys.stderr)
            return train.EXIT_BAD_ARGS
    os.makedirs(args.results, exist_ok=True)
    if args.method is not None:  # one reference policy on one scenario
        n = args.n_agents or default_n(args.scenario)
        r = evaluate_references([(args.scenario, n, args.method)], args)[(args.scenario, n)][args.method]
        print(f"{args.method} on {args.scenario} (n={n}, {args.env_version}): arrival {r['arrival_rate']:.1f}%  "
              f"collision {r['collision_rate']:.1f}%  team return {r['team_return']:.2f}  discounted "
              f"{r['discounted_team_return']:.3f}  ({r['episodes']} episodes)")
        return 0
    check_one_learner_per_cell(runs, args.mixed_learners)
    if args.channel_sweep:  # the robustness figure only; the tables are not rewritten
        written = report.channel_sweep(runs, args)
        print("wrote:", *written, sep="\n  ")
        return 0
    label = train.trained_channel({f: getattr(args, f) for f in eval_channel(args)})
    if label != "none":  # every run under one channel: a CSV of its own, the tables (lossless links) untouched
        results = [evaluate_run(run, args) for run in runs if os.path.exists(run["checkpoint"])]
        path = os.path.join(args.results, f"runs_ch-{label}.csv")
        fields = ["run", "method", "train_channel", "eval_channel", "arrival_rate", "collision_rate", "team_return",
                  "graph_density", "delivered_fraction", "payload_bytes", "fleet_bytes_per_step", "trained_episodes"]
        with open(path, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fields)
            writer.writeheader()
            writer.writerows({k: r.get(k) for k in fields} for r in results)
        for r in results:
            print(f"{r['run']} under channel {label}: arrival {r['arrival_rate']:.1f}%  collision {r['collision_rate']:.1f}%  "
                  f"delivered {r['delivered_fraction'] if r['delivered_fraction'] is not None else float('nan'):.2f}")
        print("wrote:", path, sep="\n  ")
        return 0
    # the learning curves and Fig. 7 show runs trained on the paper's lossless links, as the tables
    version_runs = [r for r in runs if run_key(r)["env_version"] == args.env_version and run_key(r)["train_channel"] == "none"]
    references = {}
    if args.references and not args.plots_only:  # --plots-only stays cheap: its curves go without the lines
        import rules

        # the references of the scenarios and CAV counts of the runs evaluated, no others
        cells = sorted({(run_key(r)["scenario"], run_key(r)["n_agents"]) for r in runs
                        if run_key(r)["env_version"] == args.env_version})
        wanted = [(sc, n, name) for sc, n in cells for name in rules.policy_names()
                  if name != "rule" or train.parse_scenario_label(sc)[0] in rules.rule_policies()]
        references = evaluate_references(wanted, args)
    written = report.plot_learning_curves(version_runs, args, references)
    if not args.plots_only:
        results = []
        for run in runs:
            if not os.path.exists(run["checkpoint"]):
                print(f"skipping {run['name']}: no checkpoint.pt yet", file=sys.stderr)
                continue
            try:
                result = evaluate_run(run, args)
            except runfolder.DamagedRun as err:
                print(f"evaluate.py: skipping {run['name']}: {err}", file=sys.stderr)
                continue
            result = {**result, **training_settings(run, result["trained_episodes"])}
            results.append(result)
        if references:
            print(report.reference_table(references, args))
        print(report.make_tables(results, args, references))
        print("\nEvery run against the floors (same test seeds):")
        for result in results:
            key = (result["scenario"], result["n_agents"])
            print(run_line(result, references.get(key, {}) if result.get("env_version") == args.env_version else {}))
        if args.compare_with is not None:
            print("\n" + report.compare_table1(args.results, args.compare_with))
            written.append(os.path.join(args.results, "comparison.md"))
        results = of_version(results, args.env_version)
        written += report.plot_bars(results, args, references)
        written += report.plot_bandwidth(results, args, references)
        fig7_runs = [r for r in version_runs if os.path.exists(r["checkpoint"]) and run_key(r)["scenario"] == "intersection"
                     and run_key(r)["method"] == "intnet" and run_key(r)["n_agents"] == default_n("intersection")]
        fig7_runs.sort(key=lambda r: (not run_key(r)["scheduler"], not unpriced(run_key(r)), run_key(r)["horizon"] != 2,
                                      run_key(r)["seed"]))
        if fig7_runs:
            path = report.plot_comm_heatmaps(fig7_runs[0], args)
            written += [path] if path else []
        else:
            print("Fig. 7: no IntNet intersection run with a checkpoint; heatmaps not drawn", file=sys.stderr)
        if args.render:
            for run in runs:
                if os.path.exists(run["checkpoint"]):
                    written.append(render_gif(run, args))
    print("wrote:", *written, sep="\n  ")
    return 0


if __name__ == "__main__":
    sys.exit(main())
