"""Evaluation of trained runs and the paper's tables and figures (Tables I-III, Figs. 4-8).

    python evaluate.py                      # every run under runs/ -> results/
    python evaluate.py --runs runs/intersection__intnet__0 --render
    python evaluate.py --greedy             # argmax actions and gates instead of sampling
    python evaluate.py --runs results/runs --only 'merge__*' --channel-sweep   # V2V channel robustness figure

What it does, top to bottom:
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

import train

METHOD_ORDER = ["nocomm", "ic3net", "commnet", "magic", "intnet"]  # Table I's row order
METHOD_LABEL = {"nocomm": "No Comm", "ic3net": "IC3Net", "commnet": "CommNet", "magic": "MAGIC", "intnet": "IntNet (Ours)"}
SCENARIO_LABEL = {"highway": "Highway", "intersection": "Intersection", "merge": "Lane Merging",
                  "highway-far": "Highway 1000 m (variant)"}
PAPER_SCENARIOS = ("highway", "intersection", "merge")  # Table I's columns in the paper (highway-far is ours)
TABLE2_CAVS = [2, 4, 6, 8, 10]
FIG8_HORIZONS = [1, 2, 3, 4, 5, 6]
EVAL_FORMAT = 4  # cached evaluations of an older format are recomputed (3: v1 individual-reward critics judged on
# v1 rewards; 4: bytes and links delivered)
SWEEP_LOSSES = "0,0.1,0.2,0.3,0.5,1"  # the default grid of packet loss p (+ 1: nothing received) ...
SWEEP_DELAYS = "0,1,2"              # ... and delay d (steps)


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
    comparison.{md,csv}, each Table I cell of these runs inside, above or below that folder's 95% interval of the
    same cell, beside the same seeds' numbers there (compare_table1)"""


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


def scenario_title(scenario: str) -> str:
    """A scenario's name in the tables; a run's --n-hdvs variant (intersection-hdv0) as its scenario's, marked."""
    base, n_hdvs = train.parse_scenario_label(scenario)
    return SCENARIO_LABEL[base] if n_hdvs is None else f"{SCENARIO_LABEL[base]}, {n_hdvs} HDVs (variant)"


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
    used, possible, outside = train.link_counts(episode["adjacency"], episode["comm_mask"])
    delivered, _, _ = train.link_counts(episode["delivered"], episode["comm_mask"])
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
    torch.Generator seeded with eval_seeds(i)[1] (intnet.row_generators), the seed run_episode gives torch's
    global RNG: row b draws the same numbers in the same order. The forward runs all B rows at once, so a
    matrix product may round differently in the last bit than at B = 1; a sampled action flips only where
    that moves a probability across its uniform draw (tests/test_evaluate.py checks each method's episodes
    equal). Finished envs stop stepping (running mask) until the longest episode ends. Without a V2V
    channel only (the channel draws from one generator per model): evaluate_run plays channels one by one.
    Returns run_episode's dicts, in the order of `indices`."""
    import intnet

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
    with torch.inference_mode(), intnet.row_generators(generators):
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
    ckpt = train.load_checkpoint(run["checkpoint"])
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

    ckpt = train.load_checkpoint(run["checkpoint"])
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
    maximise, train.discounted_team_return), the action shares (a constant policy shows 1.0), and
    for learned policies the mean policy entropy and the critic's explained variance on the test
    episodes (values against the returns the trainer would credit, train.episode_returns).
    """
    mode = "greedy" if args.greedy else "sampled"
    per_episode = []
    for e in episodes:
        m = e["metrics"]
        density = m["links_used"] / m["links_possible"] if m["links_possible"] and m["comm_rounds"] else None
        per_episode.append({"arrived_all": m["arrived_all"], "collided": m["collided"], "team_return": m["team_return"],
                            "discounted_team_return": train.discounted_team_return(e, gamma), "steps": m["steps"],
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
        **train.action_shares(episodes), "entropy": None, "explained_variance": None,
    }
    if reward_type is not None:  # a learned policy: its entropy and its critic on the test episodes
        entropy = np.concatenate([e["entropy"][e["active"]] for e in episodes])
        values, returns = [], []
        for e in episodes:
            one = {k: torch.as_tensor(e[k])[None] for k in ("active", "team_reward", "rewards", "cav_rewards",
                                                            "tail_steps", "tail_reward")}
            one["running"] = torch.ones(one["active"].shape[:2], dtype=torch.bool)
            active = one["active"][0]
            returns.append(train.episode_returns(one, reward_type, env_version, gamma)[0][active])
            values.append(torch.as_tensor(e["value"])[active])
        values, returns = torch.cat(values), torch.cat(returns)
        explained = train.explained_variance(values, returns, torch.ones_like(values, dtype=torch.bool))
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
# 3. Tables: mean +/- std over seeds of whatever runs exist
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


ANY = object()
"""select(..., comm_cost=ANY): runs at every price on links."""


def intersection_labels(results: list[dict], methods=("intnet", "ic3net")) -> set[str]:
    """The intersections (Table IV's and its --n-hdvs variants) that the runs of `methods` were trained on."""
    return {r["scenario"] for r in results if r["method"] in methods
            and train.parse_scenario_label(r["scenario"])[0] == "intersection"}


def intersection_scenario(results: list[dict], methods=("intnet", "ic3net")) -> str:
    """The intersection that a table's intersection cells are drawn on (Table I's column: every method; Table II
    and Fig. 6b: IntNet and IC3Net; Table III: IntNet): Table IV's ("intersection") whenever any run of `methods`
    was trained on it; otherwise the one --n-hdvs variant those runs were trained on (e.g. a folder of runs without
    the human drivers, "intersection-hdv0"), so that the table is not empty. Two variants and no "intersection"
    run: an error, since one table cannot hold two scenarios."""
    labels = intersection_labels(results, methods)
    if "intersection" in labels or not labels:
        return "intersection"
    if len(labels) > 1:
        raise SystemExit(f"evaluate.py: one table would mix intersection variants {sorted(labels)}: put each variant's "
                         f"runs in its own --results folder (evaluate.py --runs ... --only ...)")
    return labels.pop()


def table2_scenario(results: list[dict]) -> str:
    """The intersection that Table II and Fig. 6b are drawn on (intersection_scenario of IntNet's and IC3Net's runs)."""
    return intersection_scenario(results, ("intnet", "ic3net"))


def select(results: list[dict], comm_cost=0.0, comm_target=None, **want) -> list[dict]:
    """The results whose settings equal `want`. Runs trained with a price on links are not the paper's: by
    default only unpriced runs (comm_cost 0, no comm_target) are selected; comm_cost=LAMBDA picks one fixed
    price, comm_target=(RHO, STEP) one density target (whatever its starting price), comm_cost=ANY every run.
    A result without the fields (an older cache) is unpriced."""
    def priced_as_wanted(r):
        if comm_cost is ANY:
            return True
        if comm_target is not None:  # a density target, whatever price it started from
            return r.get("comm_target") == comm_target
        return r.get("comm_target") is None and r.get("comm_cost", 0.0) == comm_cost
    return [r for r in results if all(r[k] == v for k, v in want.items()) and priced_as_wanted(r)]


def link_prices(results: list[dict]) -> list[tuple[str, dict]]:
    """The prices on links of the IntNet intersection runs with a scheduler, other than none: (label, the
    select() arguments that pick its runs), fixed prices (--comm-cost) ascending, then density targets."""
    runs = select(results, comm_cost=ANY, scenario="intersection", method="intnet", n_agents=default_n("intersection"),
                  horizon=2, scheduler=True)
    fixed = sorted({r.get("comm_cost", 0.0) for r in runs if r.get("comm_target") is None} - {0.0})
    targets = sorted({tuple(r["comm_target"]) for r in runs if r.get("comm_target") is not None})
    return ([(f"price {cost:g}", {"comm_cost": cost}) for cost in fixed]
            + [(f"density target {rho:g} (step {step:g})", {"comm_target": (rho, step)}) for rho, step in targets])


def main_config(results: list[dict], scenario: str) -> list[dict]:
    """Runs with the paper's main settings: default CAV count, H = 2, scheduler on."""
    return select(results, scenario=scenario, n_agents=default_n(scenario), horizon=2, scheduler=True)


def read_rows(path: str) -> list[dict]:
    """A CSV written by write_table, as a list of dicts of strings."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def as_number(text) -> float:
    """A CSV field as a float ('' and 'None' read as nan)."""
    try:
        return float(text)
    except (TypeError, ValueError):
        return float("nan")


def compare_table1(results_dir: str, against: str) -> str:
    """comparison.{md,csv}: each Table I cell these runs fill, against the same cell of another results
    folder's table1_arrival.csv (--compare-with): inside, above or below that cell's 95% interval.

    This is the check that a change of settings (or of code) does not cost anything elsewhere: rerun seed 0
    of each cell with the change, evaluate it into its own folder with --compare-with results/table1_arrival.csv,
    and read one verdict per cell. One seed against a 3-seed interval is a screen, not a test: a cell that
    lands below is rerun at every seed before it is called moved. Beside the verdict stand the same seeds'
    numbers from the other folder's table1_runs.csv (a paired view: same seed, same test episodes) and this
    run's collision rate and discounted return, so that no arrival rate is read alone.

    Both folders must have been played on the same test episodes: their reference policies (the rule and
    the best constant action of table1_runs.csv) must agree, or this raises ValueError."""
    base = os.path.dirname(os.path.abspath(against))
    old_cells = {(r["method"], r["scenario"]): r for r in read_rows(against)}
    new_cells = [r for r in read_rows(os.path.join(results_dir, "table1_arrival.csv"))
                 if r["method"] in METHOD_ORDER and not r["scenario"].startswith("mean:") and int(r["n_seeds"] or 0) > 0]
    new_runs = read_rows(os.path.join(results_dir, "table1_runs.csv"))
    old_runs_path = os.path.join(base, "table1_runs.csv")
    old_runs = read_rows(old_runs_path) if os.path.exists(old_runs_path) else []
    refs_new = {(r["scenario"], r["policy"]): r for r in new_runs if r["seed"] in ("", "None")}
    refs_old = {(r["scenario"], r["policy"]): r for r in old_runs if r["seed"] in ("", "None")}
    for key in sorted(set(refs_new) & set(refs_old)):
        a, b = as_number(refs_new[key]["arrival_rate"]), as_number(refs_old[key]["arrival_rate"])
        if abs(a - b) > 1e-6:
            raise ValueError(f"--compare-with {against}: {key[1]} arrives in {b:.1f}% of its test episodes on {key[0]} "
                             f"there and {a:.1f}% here: the two tables were not played on the same test episodes "
                             f"(--episodes / --first-episode) or the same scenario version; compare like with like")
    rows, csv_rows = [], []
    for cell in new_cells:
        method, sc = cell["method"], cell["scenario"]
        new_mean = as_number(cell["mean"])
        old = old_cells.get((method, sc))
        old_n = int(old["n_seeds"] or 0) if old else 0
        low, high = (as_number(old["ci95_low"]), as_number(old["ci95_high"])) if old else (float("nan"),) * 2
        if old_n == 0:
            verdict = "no cell there"
        elif math.isnan(low):
            verdict = "no interval there"
        else:
            verdict = "below" if new_mean < low - 1e-9 else "above" if new_mean > high + 1e-9 else "inside"
        seeds = cell["seeds"].split()
        mine = [r for r in new_runs if r["policy"] == method and r["scenario"] == sc and r["seed"] in seeds]
        theirs = [r for r in old_runs if r["policy"] == method and r["scenario"] == sc and r["seed"] in seeds]

        def triple(runs):
            if len(runs) != len(seeds):
                return "-"
            return " / ".join(f"{np.mean([as_number(r[f]) for r in runs]):.{d}f}"
                              for f, d in (("arrival_rate", 0), ("collision_rate", 0), ("discounted_team_return", 2)))
        old_text = "-" if old_n == 0 else (
            f"{as_number(old['mean']):.1f}" + ("" if math.isnan(low) else f" [{low:.1f}, {high:.1f}]") + f" (n={old['n_seeds']})")
        rows.append([METHOD_LABEL.get(method, method), scenario_title(sc), " ".join(seeds), triple(mine),
                     old_text, triple(theirs), f"**{verdict}**"])
        csv_rows.append({"method": method, "scenario": sc, "seeds": " ".join(seeds), "arrival_rate": new_mean,
                         "other_mean": as_number(old["mean"]) if old else float("nan"), "other_ci95_low": low,
                         "other_ci95_high": high, "other_n_seeds": old_n,
                         "verdict": verdict})
    return write_table(os.path.join(results_dir, "comparison"), f"Table I's cells here against {against}",
                       ["Method", "Scenario", "Seeds", "Here: arrival % / collision % / discounted return",
                        "There: the cell's arrival % [95% CI] (n)", "There, same seeds: arrival / collision / return",
                        "Verdict (here's arrival against there's 95% CI)"], rows, csv_rows,
                       [f"here: {results_dir}; there: {against} (its interval: the two-stage bootstrap of Table I)",
                        "one seed against a cell's interval is a screen: a cell below is rerun at every seed before it "
                        "is called moved", "both folders' reference policies agree on every shared scenario "
                        "(same test episodes)"])


def write_table(path_stem: str, title: str, header: list[str], rows: list[list[str]], csv_rows: list[dict],
                notes: list[str]) -> str:
    md = [f"## {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    md += ["| " + " | ".join(r) + " |" for r in rows]
    md += [""] + [f"- {n}" for n in notes] + [""]
    with open(path_stem + ".md", "w") as fh:
        fh.write("\n".join(md))
    with open(path_stem + ".csv", "w", newline="") as fh:
        if csv_rows:
            writer = csv.DictWriter(fh, list(csv_rows[0]))
            writer.writeheader()
            writer.writerows(csv_rows)
    return "\n".join(md)


def stat_row(label: dict, runs: list[dict], metric: str) -> dict:
    mean, std, n = aggregate([r.get(metric) for r in runs])  # None (no such metric in an older result): no value
    low, high = runs_ci([runs], metric) if runs else (float("nan"), float("nan"))
    return {**label, "metric": metric, "mean": mean, "std": std, "ci95_low": low, "ci95_high": high, "n_seeds": n,
            "seeds": " ".join(str(r["seed"]) for r in runs),
            "trained_episodes": " ".join(str(r["trained_episodes"]) for r in runs)}


def budget_note(runs: list[dict]) -> str:
    budgets = sorted({r["trained_episodes"] for r in runs})
    return "training budgets (episodes) of the runs used: " + (", ".join(map(str, budgets)) if budgets else "none")


REFERENCE_LABEL = {"rule": "*rule (privileged)*", "random": "*random*", **{
    f"constant:{a}": f"*always {a}*" for a in train.ACTION_NAMES}}
REFERENCE_NOTE = ("rows/columns in italics are reference policies of rules.py on the same test seeds (no "
                  "training): the privileged rule policy reads the simulator's state (a ceiling), random and the "
                  "constant actions read nothing (floors)")


def of_version(results: list[dict], version: str) -> list[dict]:
    """The evaluated runs trained on scenario definition `version` (runs without one are v1)."""
    return [r for r in results if r.get("env_version", "v1") == version]


def reference_names(references: dict) -> list[str]:
    """Reference policies present, in table order: rule, random, then the constant actions."""
    present = {name for refs in references.values() for name in refs}
    return [n for n in REFERENCE_LABEL if n in present]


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


def floor_and_ceiling(refs: dict) -> list[str]:
    """Names of the best constant action (by arrival) and the rule among refs, those present: the two
    reference rows that Table III and Fig. 8 print beside their learned rows (same test seeds)."""
    floor = best_constant(refs)
    return ([floor[0]] if floor else []) + (["rule"] if "rule" in refs else [])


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


def reference_table(references: dict, args: Args) -> str:
    """Floors and ceilings per scenario: arrival, collision, team return and the discounted team
    return (gamma of Table V) of every reference policy, so the reward can be checked to ask for
    what the tables measure (the rule's discounted return should top every constant's)."""
    rows, csv_rows = [], []
    for (sc, n), refs in sorted(references.items()):
        for name in reference_names({0: refs}):
            r = refs[name]
            rows.append([scenario_title(sc), str(n), REFERENCE_LABEL[name], f"{r['arrival_rate']:.0f}",
                         f"{r['collision_rate']:.0f}", f"{r['team_return']:.2f}", f"{r['discounted_team_return']:.2f}"])
            csv_rows.append({"scenario": sc, "n_cavs": n, "policy": name, **{k: r[k] for k in (
                "arrival_rate", "collision_rate", "team_return", "discounted_team_return", *train.ACTION_SHARE_FIELDS)}})
    return write_table(os.path.join(args.results, "reference_policies"),
                       f"Reference policies (floors and ceilings), scenarios {args.env_version}",
                       ["Scenario", "CAVs", "Policy", "Arrival %", "Collision %", "Team return",
                        f"Discounted team return (gamma {args.gamma})"], rows, csv_rows,
                       [f"{args.episodes} test episodes, {seeds_label(args)}, policy seed i",
                        "team return: sum of the team reward over the episode, skipped all-arrived steps included; "
                        "discounted: R^0 as train.credited_returns computes it"])


def table1_runs(runs: list[dict], references: dict, args: Args, common: str) -> str:
    """table1_runs.{md,csv}: every learned run of Table I with its collision rate, discounted team
    return, the policy's entropy, the critic's explained variance and the share of each action, and
    per scenario the best constant action and the rule on the same test seeds. A learned policy whose
    action shares sit on one action and whose arrival a constant matches has learned nothing."""
    def shares(r):
        return " / ".join("-" if r.get(f) is None else f"{r[f]:.2f}" for f in train.ACTION_SHARE_FIELDS)

    def number(value, digits):
        return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"

    rows, csv_rows = [], []
    fields = ("arrival_rate", "late_train_arrival", "collision_rate", "discounted_team_return", "entropy",
              "explained_variance", *train.ACTION_SHARE_FIELDS)
    for sc in SCENARIO_LABEL:
        refs = references.get((sc, default_n(sc)), {})
        floor = best_constant(refs)
        learned = sorted(select(runs, scenario=sc), key=lambda r: (METHOD_ORDER.index(r["method"]), r["seed"]))
        for r in learned:
            beats = beats_floor([r], floor[1] if floor else None)
            rows.append([scenario_title(sc), METHOD_LABEL[r["method"]], str(r["seed"]), f"{r['trained_episodes']:,}",
                         f"{r['arrival_rate']:.0f}" + (" †" if beats is False else ""),
                         number(r.get("late_train_arrival"), 0), f"{r['collision_rate']:.0f}",
                         number(r.get("discounted_team_return"), 2), number(r.get("entropy"), 2),
                         number(r.get("explained_variance"), 2), shares(r)])
            csv_rows.append({"scenario": sc, "policy": r["method"], "seed": r["seed"], "trained_episodes": r["trained_episodes"],
                             **{k: r.get(k) for k in fields}, "beats_best_constant": beats})
        for ref_name in [floor[0], "rule"] if floor else []:
            ref = refs.get(ref_name)
            if ref is not None:
                rows.append([scenario_title(sc), REFERENCE_LABEL[ref_name], "-", "-", f"{ref['arrival_rate']:.0f}", "-",
                             f"{ref['collision_rate']:.0f}", number(ref.get("discounted_team_return"), 2), "-", "-",
                             shares(ref)])
                csv_rows.append({"scenario": sc, "policy": ref_name, "seed": None, "trained_episodes": None,
                                 **{k: ref.get(k) for k in fields}, "beats_best_constant": None})
    return write_table(os.path.join(args.results, "table1_runs"),
                       f"Table I, run by run: collisions, return, entropy, critic and actions, scenarios {args.env_version}",
                       ["Scenario", "Policy", "Seed", "Episodes", "Arrival %", f"Training arrival %, last {LATE_WINDOW // 1000}k episodes",
                        "Collision %",
                        f"Discounted team return (gamma {args.gamma})", "Entropy", "Explained variance",
                        "Action shares L / I / R / F / S"], rows, csv_rows,
                       [common, "each scenario's learned runs, then its best constant action (by arrival) and the "
                        "privileged rule on the same test seeds", "entropy: mean entropy of the policy on the test "
                        "episodes (ln 5 = 1.61 is uniform over the actions; IC3Net's adds its gate's, up to ln 10); explained variance: 1 - Var(R - V) / Var(R) of the critic on "
                        "the test episodes' credited returns", "† as in Table I", f"training arrival: the last "
                        f"{LATE_WINDOW:,} training episodes of progress.csv, played by the run's last policies (actions "
                        "sampled, training seeds); far from the test arrival, the final checkpoint is a lucky or unlucky "
                        "snapshot of a policy that still moves"])


def make_tables(results: list[dict], args: Args, references: Optional[dict] = None) -> str:
    references = references or {}
    all_results = results
    # the tables hold the paper's setting: runs trained and evaluated on lossless links (runs.csv lists all)
    results = [r for r in of_version(results, args.env_version)
               if r.get("train_channel", "none") == "none" and r.get("eval_channel", "none") == "none"]
    mode = "greedy (argmax)" if args.greedy else "sampled from the policy"
    common = (f"{args.episodes} test episodes per run, {seeds_label(args)}; actions {mode}; mean ± std "
              "(sample std) over seeds [95% CI: two-stage bootstrap, seeds then test episodes, evaluate.stratified_bootstrap_ci; "
              "with one seed it covers the test episodes' noise only], n = seeds")
    out = []

    # Table I: arrival % per method and scenario (main settings), then the reference rows. The intersection
    # column is Table IV's, or the one --n-hdvs variant the runs were trained on when none was trained on Table IV's.
    t1_intersection = intersection_scenario(results, tuple(METHOD_ORDER))
    columns = [t1_intersection if sc == "intersection" else sc for sc in SCENARIO_LABEL]
    rows, csv_rows, missing, used, flagged = [], [], [], [], []
    for method in METHOD_ORDER:
        row = [METHOD_LABEL[method]]
        for sc in columns:
            runs = select(main_config(results, sc), method=method)
            used += runs
            floor = best_constant(references.get((sc, default_n(sc)), {}))
            beats = beats_floor(runs, floor[1] if floor else None)
            stat = {**stat_row({"method": method, "scenario": sc}, runs, "arrival_rate"), "beats_best_constant": beats}
            row.append(stat_text(stat) + (" †" if beats is False else ""))
            csv_rows.append(stat)
            if not runs:
                missing.append(f"{method}/{sc}")
            if beats is False:
                flagged.append(f"{method}/{sc}")
        # the paper's three scenarios together: mean of the three cells, CI stratified by scenario (rliable)
        strata = [select(main_config(results, sc), method=method) for sc in columns if train.parse_scenario_label(sc)[0] in PAPER_SCENARIOS]
        if all(strata):
            means = [aggregate([r["arrival_rate"] for r in runs])[0] for runs in strata]
            low, high = runs_ci(strata, "arrival_rate")
            row.append(f"{np.mean(means):.1f}" + ("" if math.isnan(low) else f" [{low:.1f}, {high:.1f}]"))
            csv_rows.append({**stat_row({"method": method, "scenario": "mean:" + "+".join(PAPER_SCENARIOS)}, [], "arrival_rate"),
                             "mean": float(np.mean(means)), "ci95_low": low, "ci95_high": high,
                             "n_seeds": min(len(runs) for runs in strata), "beats_best_constant": None})
        else:
            row.append("-")
        rows.append(row)
    for name in reference_names({k: v for k, v in references.items() if k[0] in columns}):
        row = [REFERENCE_LABEL.get(name, name)]
        for sc in columns:
            ref = references.get((sc, default_n(sc)), {}).get(name)
            row.append("-" if ref is None else f"{ref['arrival_rate']:.1f}")
            if ref is not None:
                csv_rows.append({**stat_row({"method": name, "scenario": sc}, [ref], "arrival_rate"), "beats_best_constant": None})
        refs3 = [references.get((sc, default_n(sc)), {}).get(name) for sc in columns
                 if train.parse_scenario_label(sc)[0] in PAPER_SCENARIOS]
        row.append("-" if None in refs3 else f"{np.mean([r['arrival_rate'] for r in refs3]):.1f}")
        rows.append(row)
    floors = ", ".join(f"{scenario_title(sc)}: {f[0]} {f[1]:.1f}%" for sc in columns
                       if (f := best_constant(references.get((sc, default_n(sc)), {}))))
    out.append(write_table(os.path.join(args.results, "table1_arrival"), f"Table I: test arrival rate (%), scenarios {args.env_version}",
                           ["Method"] + [scenario_title(sc) for sc in columns] + ["Mean of the paper's 3"], rows, csv_rows,
                           [common, budget_note(used), "missing runs: " + (", ".join(missing) or "none"),
                            "runs on another intersection, not in this table (runs.md lists them): "
                            + (", ".join(sorted(intersection_labels(results, tuple(METHOD_ORDER)) - {t1_intersection})) or "none"),
                            REFERENCE_NOTE, "best constant action per scenario: " + (floors or "not evaluated"),
                            "† = does not beat the best constant action beyond its 95% interval (Wilson, test episodes "
                            "pooled over seeds): " + (", ".join(flagged) or "none"),
                            "Mean of the paper's 3: the mean of a method's Highway, Intersection and Lane Merging cells, "
                            "its 95% CI the bootstrap stratified by scenario (each scenario's runs resampled on their own)"]))

    # Table I per run: what each learned cell is made of, beside the best constant action and the rule.
    out.append(table1_runs(used, references, args, common))

    # Table II: collision % of IntNet and IC3Net vs CAV count (intersection, H = 2, scheduler on).
    rows, csv_rows, missing, used = [], [], [], []
    t2_scenario = table2_scenario(results)
    ref_names = reference_names({k: v for k, v in references.items() if k[0] == t2_scenario})
    for n in TABLE2_CAVS:
        row = [str(n)]
        for method in ("intnet", "ic3net"):
            runs = select(results, scenario=t2_scenario, method=method, n_agents=n, horizon=2, scheduler=True)
            used += runs
            for metric in ("collision_rate", "arrival_rate"):  # a policy that stops never collides: arrival beside it
                stat = stat_row({"n_cavs": n, "method": method}, runs, metric)
                row.append(stat_text(stat))
                csv_rows.append(stat)
            if not runs:
                missing.append(f"{method}/n={n}")
        for name in ref_names:
            ref = references.get((t2_scenario, n), {}).get(name)
            row.append("-" if ref is None else f"{ref['collision_rate']:.0f} ({ref['arrival_rate']:.0f})")
            if ref is not None:
                csv_rows.append(stat_row({"n_cavs": n, "method": name}, [ref], "collision_rate"))
                csv_rows.append(stat_row({"n_cavs": n, "method": name}, [ref], "arrival_rate"))
        rows.append(row)
    out.append(write_table(os.path.join(args.results, "table2_scalability"),
                           f"Table II: test collision rate (%) vs agent count ({scenario_title(t2_scenario)}, "
                           f"{args.env_version}), "
                           "with the arrival rate beside it",
                           ["Agent Count", "IntNet collision", "IntNet arrival", "IC3Net collision", "IC3Net arrival"]
                           + [REFERENCE_LABEL.get(n, n) for n in ref_names], rows, csv_rows,
                           [common, budget_note(used), "missing runs: " + (", ".join(missing) or "none"),
                            "runs on another intersection, not in this table (runs.md lists them): "
                            + (", ".join(sorted(intersection_labels(results) - {t2_scenario})) or "none"),
                            "arrival: % of test episodes in which every CAV arrived (the paper's Table II prints collision "
                            "only; a policy that brakes and times out has few collisions and no arrivals)",
                            REFERENCE_NOTE + "; their cells read collision % (arrival %)"]))

    # Table III: IntNet in the intersection with and without the scheduler.
    # Priced runs (--comm-cost, not in the paper) get one row each below the paper's two.
    rows, csv_rows, missing, used = [], [], [], []
    t3_scenario = intersection_scenario(results, ("intnet",))  # Table IV's, or the runs' one --n-hdvs variant
    cell = dict(scenario=t3_scenario, method="intnet", n_agents=default_n(t3_scenario), horizon=2)
    settings = [("No Scheduler", False, {}), ("Scheduler", True, {})]  # (label, scheduler, price: select's arguments)
    settings += [(f"Scheduler, {label}", True, price) for label, price in link_prices(results)]
    for label, sched, price in settings:
        runs = select(results, **cell, scheduler=sched, **price)
        used += runs
        columns = (("graph_density", 2), ("payload_bytes", 0), ("fleet_bytes_per_step", 0), ("arrival_rate", 1))
        stats = [stat_row({"setting": label}, runs, metric) for metric, _ in columns]
        rows.append([label] + [stat_text(stat, digits) for stat, (_, digits) in zip(stats, columns)])
        csv_rows += stats
        if not runs and not price:
            missing.append(label)
    refs = references.get((t3_scenario, default_n(t3_scenario)), {})  # floor and ceiling, same test seeds
    for name in floor_and_ceiling(refs):
        rows.append([REFERENCE_LABEL[name], "-", "-", "-", f"{refs[name]['arrival_rate']:.1f}"])
        csv_rows.append(stat_row({"setting": name}, [refs[name]], "arrival_rate"))
    out.append(write_table(os.path.join(args.results, "table3_scheduler"),
                           "Table III: effect of the communication scheduler (IntNet, "
                           + ("intersection" if t3_scenario == "intersection" else scenario_title(t3_scenario)) + ")",
                           ["", "Graph Density", "Bytes / agent / step", "Fleet bytes / step", "Success rate (%)"], rows, csv_rows,
                           [common, "graph density: links received / possible directed links between active "
                            "CAVs within 60 m, pooled over an episode's steps and both rounds, averaged over episodes",
                            "bytes / agent / step: the payload one agent sends per step in every round, its imagined "
                            "steps' rounds included (float32, channel.py); fleet bytes / step: one packet per directed "
                            "link of the learned graph, summed over rounds, mean over steps and episodes",
                            budget_note(used), "missing runs: " + (", ".join(missing) or "none"),
                            REFERENCE_NOTE + "; here the intersection's best constant action (by arrival) and the rule"]
                           + (["price: train.py --comm-cost LAMBDA (not in the paper), LAMBDA x graph density of the "
                               "learned graphs added to the loss (intnet.communication_price); density target: "
                               "--comm-target RHO, the price adapted by dual ascent (train.adapt_price); the paper's "
                               "rows are unpriced; success against density: fig_bandwidth.png"] if len(settings) > 2 else [])))

    # Fig. 8: success vs horizon H (IntNet, lane merging).
    rows, csv_rows, missing, used = [], [], [], []
    for h in FIG8_HORIZONS:
        runs = select(results, scenario="merge", method="intnet", n_agents=default_n("merge"), horizon=h, scheduler=True)
        used += runs
        stat = stat_row({"horizon": h}, runs, "arrival_rate")
        rows.append([str(h), stat_text(stat)])
        csv_rows.append(stat)
        if not runs:
            missing.append(f"H={h}")
    refs = references.get(("merge", default_n("merge")), {})  # floor and ceiling, same test seeds
    for name in floor_and_ceiling(refs):
        rows.append([REFERENCE_LABEL[name], f"{refs[name]['arrival_rate']:.1f}"])
        csv_rows.append(stat_row({"horizon": name}, [refs[name]], "arrival_rate"))
    out.append(write_table(os.path.join(args.results, "fig8_horizon"), "Fig. 8: test success rate (%) vs horizon H (lane merging)",
                           ["H", "Success rate (%)"], rows, csv_rows,
                           [common, budget_note(used), "missing runs: " + (", ".join(missing) or "none"),
                            REFERENCE_NOTE + "; here the merge's best constant action (by arrival) and the rule"]))

    out.append(paper_comparison(results, references, args))

    # Every run, for reference.
    for r in all_results:  # the constant action that ends the most test episodes as the run does (runs.md)
        same_env = r.get("env_version", "v2") == args.env_version  # the references ran on args.env_version
        twin = constant_twin(r, references.get((r["scenario"], r.get("n_agents")), {}) if same_env else {})
        r["constant_twin"], r["constant_twin_episodes"] = (twin[0], twin[1]) if twin else (None, None)
    with open(os.path.join(args.results, "runs.csv"), "w", newline="") as fh:
        fields = ["run", "env_version", "scenario", "method", "seed", "n_agents", "horizon", "scheduler", "comm_cost",
                  "comm_target", "train_channel", "eval_channel", "trained_episodes", "mode", "episodes", "eval_seeds", "arrival_rate", "collision_rate",
                  "team_return", "discounted_team_return", "graph_density", "payload_bytes", "fleet_bytes_per_step",
                  "delivered_fraction", "links_outside_range", "entropy", "explained_variance", *train.ACTION_SHARE_FIELDS,
                  *TRAINING_FIELDS, "updates", "late_train_arrival", "arrival_onset", "constant_twin", "constant_twin_episodes"]
        writer = csv.DictWriter(fh, fields)
        writer.writeheader()
        writer.writerows({k: r.get(k) for k in fields} for r in all_results)
    out.append(runs_table(all_results, args))
    return "\n".join(out)


def runs_table(results: list[dict], args: Args) -> str:
    """runs.md: every evaluated run, one row each, with the settings it was trained with, its budget
    and updates, and on the test episodes its arrival, collisions, entropy, critic explained
    variance and action shares (the same values as runs.csv)."""
    def value(r, key, fmt):
        v = r.get(key)
        return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)

    rows = [[r["run"], value(r, "lr", "g") + ("" if r.get("lr_schedule", "constant") == "constant" else f" {r['lr_schedule']}"),
             value(r, "batch_size", "d"), value(r, "streams", "d"),
             {True: "yes", False: "no"}.get(r.get("advantage_norm"), "-"), value(r, "entropy_coeff", "g") + ("" if r.get("entropy_schedule", "constant") == "constant" else f" {r['entropy_schedule']}"),
             value(r, "value_coeff", "g"), value(r, "gamma", "g"), r.get("reward") or "-",
             value(r, "trained_episodes", ","), value(r, "updates", ","), value(r, "arrival_rate", ".0f"),
             value(r, "collision_rate", ".0f"), value(r, "entropy", ".2f"), value(r, "explained_variance", ".2f"),
             " / ".join(value(r, f, ".2f") for f in train.ACTION_SHARE_FIELDS), value(r, "arrival_onset", ","),
             "-" if r.get("constant_twin") is None else f"{r['constant_twin']} {r['constant_twin_episodes']}/{r['episodes']}"]
            for r in results]
    md = ["## Every evaluated run", "", "| run | lr (schedule) | batch / stream | streams | adv. norm | entropy coeff | value coeff | "
          "gamma | reward | episodes | updates | test arrival % | collision % | entropy | explained variance | "
          f"L / I / R / F / S | training arrival ≥ {ONSET_ARRIVAL:.0f}% from episode | constant twin |", "|" + "---|" * 18] + ["| " + " | ".join(row) + " |" for row in rows]
    md += ["", f"- {args.episodes} test episodes per run, {seeds_label(args)}; the settings are the "
           "run's config.json (train.py's flags), updates its progress.csv",
           f"- training arrival ≥ {ONSET_ARRIVAL:.0f}% from episode: the end of the first block of {LATE_WINDOW:,} training "
           "episodes whose arrival (progress.csv) reaches it (evaluate.arrival_onset); '-': none does",
           "- constant twin: the constant action that ends the most of the run's test episodes exactly as the run "
           "does (same length, arrival, collision and team return on the same seed; evaluate.constant_twin); near "
           f"{args.episodes}/{args.episodes}, the run drives as that constant action does and has learned nothing; "
           "'-' where the scenario's references were not evaluated", ""]
    with open(os.path.join(args.results, "runs.md"), "w") as fh:
        fh.write("\n".join(md))
    return "\n".join(md)


# ----------------------------------------------------------------------------------------------
# 3b. Side by side with the paper: its reported numbers, ours, the difference, and its claims
# ----------------------------------------------------------------------------------------------
# The paper's numbers as printed (mean ± std over its three seeds, 100 test episodes); Fig. 8 has no
# printed numbers, only its claim (H = 2 best). They are targets to compare with, never used to compute ours.
PAPER_TABLE1 = {  # arrival %, Table I, as printed
    "nocomm": {"highway": "62.6 ± 3.6", "intersection": "65.3 ± 8.4", "merge": "10.3 ± 6.4"},
    "ic3net": {"highway": "59.5 ± 6.1", "intersection": "70.7 ± 6.3", "merge": "10.5 ± 8.3"},
    "commnet": {"highway": "64.1 ± 8.4", "intersection": "41.0 ± 8.2", "merge": "26.3 ± 7.6"},
    "magic": {"highway": "77.6 ± 8.1", "intersection": "75.4 ± 6.7", "merge": "66.1 ± 10.1"},
    "intnet": {"highway": "97.1 ± 2.6", "intersection": "89.7 ± 5.9", "merge": "93.2 ± 9.9"},
}
PAPER_TABLE2 = {  # collision %, Table II (intersection), as printed
    2: {"intnet": "0.0 ± 0.12", "ic3net": "0.0 ± 0.05"}, 4: {"intnet": "1.1 ± 1.5", "ic3net": "2.2 ± 1.8"},
    6: {"intnet": "1.7 ± 1.6", "ic3net": "8.6 ± 3.5"}, 8: {"intnet": "3.5 ± 4.5", "ic3net": "12.3 ± 5.12"},
    10: {"intnet": "5.2 ± 5.1", "ic3net": "15.4 ± 7.4"},
}
PAPER_TABLE3 = {  # Table III (IntNet, intersection): graph density, success %, as printed
    False: {"graph_density": "1.0 ± 0.0", "arrival_rate": "86.3 ± 5.1"},
    True: {"graph_density": "0.41 ± 0.4", "arrival_rate": "88.2 ± 5.8"},
}


def paper_value(printed: str) -> tuple[float, float]:
    """'62.6 ± 3.6' -> (62.6, 3.6): the paper's mean and std as numbers."""
    mean, std = printed.split("±")
    return float(mean), float(std)


def budget_text(episodes: int) -> str:
    """A training budget as the tables print it: exact below 10,000 episodes (528, 2,179), in thousands above."""
    return f"{episodes:,}" if episodes < 10_000 else f"{episodes / 1000:.0f}k"


def measured(runs: list[dict], metric: str, digits: int = 1) -> dict:
    """Our cell: mean, std, CI, n, budgets, and its text as the tables print it."""
    stat = stat_row({}, runs, metric)
    budgets = sorted({r["trained_episodes"] for r in runs})
    low_k, high_k = (budget_text(budgets[0]), budget_text(budgets[-1])) if budgets else ("-", "-")
    budget = low_k if low_k == high_k else f"{low_k}-{high_k}"
    return {"mean": stat["mean"], "std": stat["std"], "low": stat["ci95_low"], "high": stat["ci95_high"],
            "n": stat["n_seeds"], "budget": budget, "text": stat_text(stat, digits)}


def difference(ours: dict, paper: str, digits: int = 1) -> str:
    return "-" if ours["n"] == 0 else f"{ours['mean'] - paper_value(paper)[0]:+.{digits}f}"


def verdict(ok: Optional[bool], complete: bool, n_min: int) -> str:
    """supported / not supported / not measured; provisional below three seeds or with missing cells."""
    if ok is None:
        return "**not measured**"
    text = "**supported**" if ok else "**not supported**"
    caveats = [f"{n_min} seed{'s' if n_min != 1 else ''}"] if n_min < 3 else []
    caveats += [] if complete else ["some cells missing"]
    return text + (f" (provisional: {', '.join(caveats)})" if caveats else "")


def paper_comparison(results: list[dict], references: dict, args: Args) -> str:
    """paper_comparison.{md,csv}: every cell of Tables I-III beside the paper's (ours as mean ± std
    [95% CI] (n = seeds), our budget, the paper's value, ours minus the paper's), Fig. 8 by H, the
    reference rows, and each of the paper's claims checked by a rule fixed here (written beside it)."""
    md, csv_rows = [f"## Side by side with the paper (scenarios {args.env_version})", ""], []

    def add_csv(table, key, metric, ours, printed):
        paper = None if printed is None else paper_value(printed)
        csv_rows.append({"table": table, "cell": key, "metric": metric, "ours_mean": ours["mean"], "ours_std": ours["std"],
                         "ours_ci95_low": ours["low"], "ours_ci95_high": ours["high"], "ours_n_seeds": ours["n"],
                         "ours_budget": ours["budget"], "paper_mean": None if paper is None else paper[0],
                         "paper_std": None if paper is None else paper[1],
                         "difference": None if paper is None or ours["n"] == 0 else ours["mean"] - paper[0]})

    # Table I
    cells = {(m, sc): measured(select(main_config(results, sc), method=m), "arrival_rate")
             for m in METHOD_ORDER for sc in PAPER_SCENARIOS}
    md += ["### Table I: test arrival rate (%)", "",
           "| Scenario | Method | Ours: mean ± std [95% CI] (n = seeds) | Our budget | Paper | Ours − paper |",
           "|---|---|---|---|---|---|"]
    for sc in PAPER_SCENARIOS:
        for m in METHOD_ORDER:
            ours, paper = cells[(m, sc)], PAPER_TABLE1[m][sc]
            md.append(f"| {scenario_title(sc)} | {METHOD_LABEL[m]} | {ours['text']} | {ours['budget']} | "
                      f"{paper} | {difference(ours, paper)} |")
            add_csv("I", f"{m}/{sc}", "arrival_rate", ours, paper)
        refs = references.get((sc, default_n(sc)), {})
        floor = best_constant(refs)
        for name in ([floor[0]] if floor else []) + (["rule"] if "rule" in refs else []):
            md.append(f"| {scenario_title(sc)} | {REFERENCE_LABEL[name]} | {refs[name]['arrival_rate']:.1f} | - | - | - |")
    md.append("")

    # Table II
    t2 = {(m, n): measured(select(results, scenario="intersection", method=m, n_agents=n, horizon=2, scheduler=True),
                           "collision_rate") for n in TABLE2_CAVS for m in ("intnet", "ic3net")}
    md += ["### Table II: test collision rate (%) vs CAV count (intersection)", "",
           "| CAVs | Method | Ours: mean ± std [95% CI] (n) | Our budget | Paper | Ours − paper |", "|---|---|---|---|---|---|"]
    for n in TABLE2_CAVS:
        for m in ("intnet", "ic3net"):
            ours, paper = t2[(m, n)], PAPER_TABLE2[n][m]
            md.append(f"| {n} | {METHOD_LABEL[m]} | {ours['text']} | {ours['budget']} | {paper} | {difference(ours, paper)} |")
            add_csv("II", f"{m}/n={n}", "collision_rate", ours, paper)
    md.append("")

    # Table III
    t3 = {sched: {metric: measured(select(results, scenario="intersection", method="intnet", horizon=2, scheduler=sched,
                                          n_agents=default_n("intersection")), metric, digits)
                  for metric, digits in (("graph_density", 2), ("arrival_rate", 1))} for sched in (False, True)}
    md += ["### Table III: the scheduler (IntNet, intersection)", "",
           "| Setting | Metric | Ours: mean ± std [95% CI] (n) | Our budget | Paper | Ours − paper |", "|---|---|---|---|---|---|"]
    for sched, label in ((False, "No Scheduler"), (True, "Scheduler")):
        for metric, digits in (("graph_density", 2), ("arrival_rate", 1)):
            ours, paper = t3[sched][metric], PAPER_TABLE3[sched][metric]
            md.append(f"| {label} | {'graph density' if metric == 'graph_density' else 'success %'} | {ours['text']} | "
                      f"{ours['budget']} | {paper} | {difference(ours, paper, digits)} |")
            add_csv("III", f"{'scheduler' if sched else 'no scheduler'}", metric, ours, paper)
    md.append("")

    # Fig. 8
    f8 = {h: measured(select(results, scenario="merge", method="intnet", n_agents=default_n("merge"), horizon=h,
                             scheduler=True), "arrival_rate") for h in FIG8_HORIZONS}
    md += ["### Fig. 8: success (%) vs horizon H (IntNet, lane merging; the paper prints no numbers)", "",
           "| H | Ours: mean ± std [95% CI] (n) | Our budget |", "|---|---|---|"]
    md += [f"| {h} | {f8[h]['text']} | {f8[h]['budget']} |" for h in FIG8_HORIZONS]
    for h in FIG8_HORIZONS:
        add_csv("Fig8", f"H={h}", "arrival_rate", f8[h], None)
    md.append("")

    # The claims, each with its rule
    md += ["### The paper's claims, checked", "", "| Claim | Rule applied to our cells | Our numbers | Verdict |",
           "|---|---|---|---|"]
    # 1. IntNet best on all three scenarios
    have = [sc for sc in PAPER_SCENARIOS if all(cells[(m, sc)]["n"] for m in METHOD_ORDER)]
    lines, ok = [], (None if not have else True)
    for sc in have:
        rival = max((m for m in METHOD_ORDER if m != "intnet"), key=lambda m: cells[(m, sc)]["mean"])
        ours, best = cells[("intnet", sc)], cells[(rival, sc)]
        ok = ok and ours["mean"] > best["mean"]
        known = not any(math.isnan(x) for x in (ours["low"], ours["high"], best["low"], best["high"]))
        overlap = known and not (ours["low"] > best["high"] or ours["high"] < best["low"])
        lines.append(f"{scenario_title(sc)}: IntNet {ours['mean']:.1f} vs {METHOD_LABEL[rival]} {best['mean']:.1f}"
                     + (" (CIs overlap)" if overlap else ""))

    def fewest_seeds(group):  # over the cells that have runs (a missing cell is reported as such)
        return min((c["n"] for c in group if c["n"]), default=0)

    n_min = fewest_seeds(cells.values())
    md.append("| IntNet has the highest arrival rate in all three scenarios (Table I) | IntNet's mean above every "
              "baseline's in each scenario | " + ("; ".join(lines) or "-") + f" | {verdict(ok, len(have) == 3, n_min)} |")
    # 2. merge hardest for the baselines
    # Judged on the scenarios measured so far: a merge above one of them is not the lowest whatever the
    # missing cell gives, so a partial column can already refute the claim (the verdict says it is partial).
    measured_in = {m: [sc for sc in PAPER_SCENARIOS if cells[(m, sc)]["n"]] for m in METHOD_ORDER if m != "intnet"}
    baselines = [m for m, scs in measured_in.items() if "merge" in scs and len(scs) >= 2]
    merge_lowest = {m: cells[(m, "merge")]["mean"] <= min(cells[(m, sc)]["mean"] for sc in measured_in[m])
                    for m in baselines}  # a tie with another scenario counts as lowest
    ok = None if not baselines else all(merge_lowest.values())
    complete = len(baselines) == 4 and all(len(measured_in[m]) == 3 for m in baselines)
    md.append("| Lane merging is the hardest scenario for the baselines (§IV-A) | merge is each baseline's lowest arrival "
              "of the three (ties count) | " + ("; ".join(
                  f"{METHOD_LABEL[m]}: " + " / ".join(f"{cells[(m, sc)]['mean']:.1f}" if cells[(m, sc)]["n"] else "-"
                                                      for sc in PAPER_SCENARIOS)
                  + ("" if merge_lowest[m] else " (merge not lowest)") for m in baselines) or "-")
              + f" (highway / intersection / merge) | {verdict(ok, complete, n_min)} |")
    # 3. collisions grow more slowly with CAV count for IntNet
    ns = [n for n in TABLE2_CAVS if t2[("intnet", n)]["n"] and t2[("ic3net", n)]["n"]]
    if len(ns) >= 2:
        slope = {m: float(np.polyfit(ns, [t2[(m, n)]["mean"] for n in ns], 1)[0]) for m in ("intnet", "ic3net")}
        ok = slope["intnet"] < slope["ic3net"] and t2[("intnet", ns[-1])]["mean"] < t2[("ic3net", ns[-1])]["mean"]
        text = (f"slope IntNet {slope['intnet']:+.2f} vs IC3Net {slope['ic3net']:+.2f} points per CAV (n = {ns[0]}..{ns[-1]}); "
                f"at {ns[-1]} CAVs {t2[('intnet', ns[-1])]['mean']:.1f} vs {t2[('ic3net', ns[-1])]['mean']:.1f}")
    else:
        ok, text = None, "-"
    md.append("| IntNet's collision rate grows more slowly with the CAV count than IC3Net's (Table II) | least-squares "
              "slope of the mean collision % over the CAV counts, IntNet's below IC3Net's, and lower at the largest "
              f"count | {text} | {verdict(ok, len(ns) == len(TABLE2_CAVS), fewest_seeds(t2.values()))} |")
    # 4. scheduler halves density at no loss of success
    on, off = t3[True], t3[False]
    if on["graph_density"]["n"] and off["graph_density"]["n"] and not math.isnan(on["arrival_rate"]["high"]):
        ratio = on["graph_density"]["mean"] / off["graph_density"]["mean"]
        ok = ratio <= 0.5 and on["arrival_rate"]["high"] >= off["arrival_rate"]["mean"]
        text = (f"density {on['graph_density']['mean']:.2f} vs {off['graph_density']['mean']:.2f} (ratio {ratio:.2f}); "
                f"success {on['arrival_rate']['mean']:.1f} [{on['arrival_rate']['low']:.1f}, {on['arrival_rate']['high']:.1f}] "
                f"vs {off['arrival_rate']['mean']:.1f}")
    else:
        ok, text = None, "-"
    md.append("| The scheduler halves graph density at no loss of success (Table III) | density with the scheduler at most "
              "half of without, and the no-scheduler success inside or below the scheduler's 95% CI (lenient: with "
              f"three seeds only a large loss shows) | {text} | "
              f"{verdict(ok, True, fewest_seeds([on['arrival_rate'], off['arrival_rate']]))} |")
    # 5. H = 2 best
    hs = [h for h in FIG8_HORIZONS if f8[h]["n"]]
    if 2 in hs and len(hs) > 1:
        best_h = max(hs, key=lambda h: f8[h]["mean"])
        ok = best_h == 2
        text = ", ".join(f"H={h}: {f8[h]['mean']:.1f}" for h in hs)
    else:
        ok, text = None, "-"
    md.append("| H = 2 is the best prediction horizon (Fig. 8) | H = 2 has the highest mean success of H = 1..6 | "
              f"{text} | {verdict(ok, len(hs) == len(FIG8_HORIZONS), fewest_seeds(f8.values()))} |")
    md += ["", "- ours: " + f"{args.episodes} test episodes per run ({seeds_label(args)}), mean ± std "
           "(sample std) over seeds, [95% CI] the two-stage bootstrap of evaluate.stratified_bootstrap_ci; the paper: "
           "mean ± std over its three seeds as printed", "- our budget: training episodes of the runs in the cell; the "
           "paper trains 100k (IntNet) to about 200k (baselines) episodes", "- a verdict is provisional while a cell "
           "has fewer than three seeds or cells are missing; the rules were fixed before the runs and are not tuned", ""]
    path = os.path.join(args.results, "paper_comparison")
    with open(path + ".md", "w") as fh:
        fh.write("\n".join(md))
    with open(path + ".csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, list(csv_rows[0]))
        writer.writeheader()
        writer.writerows(csv_rows)
    return "\n".join(md)


# ----------------------------------------------------------------------------------------------
# 4. Plots
# ----------------------------------------------------------------------------------------------
def read_progress(run: dict) -> Optional[dict]:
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


def smoothed_curve(progress: dict, metric: str, window: int, grid: np.ndarray) -> np.ndarray:
    """Moving average of a per-update metric over ~`window` episodes, sampled on `grid` episodes."""
    episodes, per_update = progress["episodes"], episodes_per_update(progress)
    weighted = np.cumsum(progress[metric] * per_update)
    count = np.cumsum(per_update)
    lo = np.searchsorted(count, count - window, side="left")  # first update inside the window
    total = weighted - np.where(lo > 0, weighted[np.maximum(lo - 1, 0)], 0.0)
    n = count - np.where(lo > 0, count[np.maximum(lo - 1, 0)], 0.0)
    return np.interp(grid, episodes, total / n)


def draw_references(ax, refs: dict, metric: str) -> None:
    """The floor and the ceiling of a panel as horizontal lines: the best constant action (by arrival,
    dotted) and the rule (dashed), their `metric` on the test seeds (floor_and_ceiling)."""
    for name in floor_and_ceiling(refs):
        value = refs[name].get(metric)
        if value is not None:
            ax.axhline(value, color="0.35", lw=1.0, ls=":" if name.startswith("constant:") else "--",
                       label=REFERENCE_LABEL[name].strip("*") + " (test)")


def plot_learning_curves(runs: list[dict], args: Args, references: Optional[dict] = None) -> list[str]:
    """Figs. 4-5: team reward and success rate during training, mean +/- std across seeds, beside the
    scenario's best constant action and rule on the test seeds (when `references` holds them)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    # (metric, figure, y label, bounds of the metric: a rate's band is clipped to [0, 100], never its mean)
    for metric, fig_name, ylabel, bounds in (
            ("team_return", "fig4_team_reward", "team reward (episode return)", (None, None)),
            ("arrival_rate", "fig5_success", "success (arrival) rate (%)", (0, 100))):
        fig, axes = plt.subplots(1, len(SCENARIO_LABEL), figsize=(5 * len(SCENARIO_LABEL), 4))
        for ax, sc in zip(axes, SCENARIO_LABEL):
            for method in METHOD_ORDER:
                group = [r for r in runs if run_key(r)["scenario"] == sc and run_key(r)["method"] == method
                         and run_key(r)["n_agents"] == default_n(sc) and run_key(r)["horizon"] == 2 and run_key(r)["scheduler"]
                         and unpriced(run_key(r))]
                curves = [p for p in (read_progress(r) for r in group) if p is not None]
                if not curves:
                    continue
                end = min(p["episodes"][-1] for p in curves)
                grid = np.linspace(min(p["episodes"][0] for p in curves), end, 200)
                ys = np.stack([smoothed_curve(p, metric, args.curve_window, grid) for p in curves])
                mean, std = ys.mean(0), (ys.std(0, ddof=1) if len(ys) > 1 else np.zeros_like(grid))
                ax.plot(grid, mean, label=f"{METHOD_LABEL[method]} (n={len(ys)})")
                ax.fill_between(grid, np.clip(mean - std, *bounds), np.clip(mean + std, *bounds), alpha=0.25)
            if ax.lines:  # floors and ceiling only beside learned curves
                draw_references(ax, (references or {}).get((sc, default_n(sc)), {}), metric)
            ax.set_title(scenario_title(sc))
            ax.set_xlabel("training episodes")
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
            if ax.lines:
                ax.legend(fontsize=8)
            else:
                ax.text(0.5, 0.5, "no runs", ha="center", va="center", transform=ax.transAxes)
        fig.suptitle(f"{ylabel} during training (moving average over {args.curve_window} episodes; band = ±1 std over seeds)")
        fig.tight_layout()
        path = os.path.join(args.results, fig_name + ".png")
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def bandwidth_points(results: list[dict]) -> list[dict]:
    """The points of fig_bandwidth: success against graph density at the intersection (IntNet, 4 CAVs, H = 2),
    one per setting, mean ± std over seeds: No-Comm (density 0 by construction: no graph), IntNet at each
    price on links (--comm-cost; 0 = the paper's scheduler) and IntNet without a scheduler (every link in
    range: density 1). Settings without runs are left out."""
    cell = dict(scenario="intersection", n_agents=default_n("intersection"), horizon=2)
    settings = [("No-Comm", select(results, **cell, method="nocomm", scheduler=True), "none")]
    settings += [(f"IntNet, {label}", select(results, **cell, method="intnet", scheduler=True, **price), label)
                 for label, price in [("price 0", {})] + link_prices(results)]
    settings += [("IntNet, no scheduler", select(results, **cell, method="intnet", scheduler=False), "none")]
    points = []
    for label, runs, price in settings:
        if not runs:
            continue
        densities = [0.0] * len(runs) if label == "No-Comm" else [r.get("graph_density") for r in runs]
        (d_mean, d_std, _), (a_mean, a_std, n) = aggregate(densities), aggregate([r["arrival_rate"] for r in runs])
        points.append({"setting": label, "price": price, "n_seeds": n, "density_mean": d_mean, "density_std": d_std,
                       "arrival_mean": a_mean, "arrival_std": a_std,
                       "collision_mean": aggregate([r["collision_rate"] for r in runs])[0],
                       "seeds": " ".join(str(r["seed"]) for r in runs),
                       "densities": " ".join(f"{d:.2f}" for d in densities if d is not None),
                       "arrivals": " ".join(f"{r['arrival_rate']:.1f}" for r in runs)})
    return points


def plot_bandwidth(results: list[dict], args: Args, references: Optional[dict] = None) -> list[str]:
    """fig_bandwidth.{png,csv}: the price of bandwidth as a curve, success vs graph density (bandwidth_points),
    error bars = std over seeds in both axes, beside the intersection's best constant action and the rule.
    Drawn when the results hold at least one IntNet intersection run."""
    points = bandwidth_points(results)
    if not any(p["setting"].startswith("IntNet") for p in points):
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stem = os.path.join(args.results, "fig_bandwidth")
    with open(stem + ".csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, list(points[0]))
        writer.writeheader()
        writer.writerows(points)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for p in points:
        bars = ax.errorbar(p["density_mean"], p["arrival_mean"], xerr=np.nan_to_num(p["density_std"]),
                           yerr=np.nan_to_num(p["arrival_std"]), marker="o", capsize=3, linestyle="none",
                           label=f"{p['setting']} (n={p['n_seeds']})")
        # each seed as a small dot of the same colour: a mean over seeds that end at 0 and at 0.9 is no seed's
        seeds = [(float(d), float(a)) for d, a in zip(p["densities"].split(), p["arrivals"].split())]
        if len(seeds) > 1:
            ax.scatter(*zip(*seeds), s=12, alpha=0.45, color=bars[0].get_color())
    draw_references(ax, (references or {}).get(("intersection", default_n("intersection")), {}), "arrival_rate")
    ax.set_xlim(-0.05, 1.05)
    ax.set_xlabel("graph density (links used / links in range)")
    ax.set_ylabel("test success rate (%)")
    ax.set_title("Success vs bandwidth (IntNet, intersection)\nmean ± std over seeds; small dots: single seeds", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2)
    fig.tight_layout()
    fig.savefig(stem + ".png", dpi=110)
    plt.close(fig)
    return [stem + ".png", stem + ".csv"]


def plot_bars(results: list[dict], args: Args, references: Optional[dict] = None) -> list[str]:
    """Fig. 6b (collision vs CAV count) and Fig. 8 (success vs H) from the evaluated runs, beside the
    best constant action and the rule on the same test seeds (when `references` holds them)."""
    references = references or {}
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    t2_scenario = table2_scenario(results)
    fig, ax = plt.subplots(figsize=(5.5, 4.8))
    for method in ("intnet", "ic3net"):
        stats = [aggregate([r["collision_rate"] for r in select(results, scenario=t2_scenario, method=method,
                                                                 n_agents=n, horizon=2, scheduler=True)]) for n in TABLE2_CAVS]
        xs = [n for n, s in zip(TABLE2_CAVS, stats) if s[2]]
        if xs:
            mean = np.array([s[0] for s in stats if s[2]])
            std = np.nan_to_num(np.array([s[1] for s in stats if s[2]]))
            ax.errorbar(xs, mean, yerr=std, marker="o", capsize=3, label=METHOD_LABEL[method])
    floors, floor_names, rules = [], set(), []  # per CAV count its own floor (best constant by arrival) and ceiling
    for n in TABLE2_CAVS:
        refs = references.get((t2_scenario, n), {})
        floor = best_constant(refs)
        if floor:
            floors.append((n, refs[floor[0]]["collision_rate"]))
            floor_names.add(floor[0].split(":", 1)[1])
        if "rule" in refs:
            rules.append((n, refs["rule"]["collision_rate"]))
    if ax.lines:
        for points, style, label in ((floors, ":", f"best constant ({'/'.join(sorted(floor_names))}, test)"),
                                     (rules, "--", "rule (privileged, test)")):
            if points:
                ax.plot(*zip(*points), color="0.35", lw=1.0, ls=style, label=label)
    ax.set_xlabel("number of CAVs")
    ax.set_ylabel("test collision rate (%)")
    ax.set_title("Fig. 6b: collision rate vs agent count (intersection)" if t2_scenario == "intersection"
                 else f"Fig. 6b: collision rate vs agent count\n({scenario_title(t2_scenario)})")
    ax.grid(alpha=0.3)
    if ax.lines:  # below the axes: inside, it hid the rule's line at 5-10 CAVs
        ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2)
    fig.tight_layout()
    written.append(os.path.join(args.results, "fig6b_collision_vs_cavs.png"))
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 4))
    stats = [aggregate([r["arrival_rate"] for r in select(results, scenario="merge", method="intnet",
                                                           n_agents=default_n("merge"), horizon=h, scheduler=True)])
             for h in FIG8_HORIZONS]
    xs = [h for h, s in zip(FIG8_HORIZONS, stats) if s[2]]
    if xs:
        ax.errorbar(xs, [s[0] for s in stats if s[2]], yerr=np.nan_to_num([s[1] for s in stats if s[2]]),
                    marker="o", capsize=3, label="IntNet (mean ± std over seeds)")
        draw_references(ax, references.get(("merge", default_n("merge")), {}), "arrival_rate")
        ax.legend(fontsize=8)
    ax.set_xlabel("prediction horizon H")
    ax.set_ylabel("test success rate (%)")
    ax.set_title("Fig. 8: success vs horizon (lane merging)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    written.append(os.path.join(args.results, "fig8_horizon.png"))
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)
    return written


def communication_moments(episode: dict) -> tuple[int, int]:
    """Fig. 7's two moments: entering = earliest step with the most possible links (all CAVs
    close, approaching the intersection); leaving = last step with any possible link (most CAVs
    have exited; the links left are between CAVs still inside)."""
    _, possible, _ = train.link_counts(episode["adjacency"], episode["comm_mask"])
    entering = int(np.argmax(possible))
    leaving = int(np.nonzero(possible)[0][-1]) if possible.any() else len(possible) - 1
    return entering, leaving


def plot_comm_heatmaps(run: dict, args: Args) -> Optional[str]:
    """Fig. 7: communication graphs (who receives from whom) at two moments of one test episode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    method, spec, cfg, state, _ = load_run(run)
    env, model = build_env_and_model(method, spec, cfg, state)
    episode = run_episode(env, model, *train.eval_seeds(args.render_episode), greedy=args.greedy)
    env.close()
    rounds = episode["adjacency"].shape[1]
    if rounds == 0:
        return None
    moments = dict(zip(("entering", "leaving"), communication_moments(episode)))
    fig, axes = plt.subplots(rounds, 2, figsize=(8, 3.8 * rounds), squeeze=False)
    n = episode["comm_mask"].shape[-1]
    used_or_not = matplotlib.colors.ListedColormap(["#3b4cc0", "#f6d55c"])  # 0 = not used, 1 = used
    for col, (name, t) in enumerate(moments.items()):
        possible = episode["comm_mask"][t]
        for r in range(rounds):
            ax = axes[r, col]
            ax.set_facecolor("lightgrey")  # masked cells: link impossible (self, out of range, inactive)
            ax.imshow(np.ma.masked_where(~possible, episode["adjacency"][t, r].astype(float)), cmap=used_or_not,
                      vmin=0, vmax=1)
            for i in range(n):
                for j in range(n):
                    ax.text(j, i, str(int(episode["adjacency"][t, r, i, j])) if possible[i, j] else "-",
                            ha="center", va="center", fontsize=9)
            ax.set_xticks(range(n))
            ax.set_yticks(range(n))
            ax.set_xlabel("sender j (vehicle id)")
            ax.set_ylabel("receiver i (vehicle id)")
            ax.set_title(f"{name} (step {t}), round {r + 1}", fontsize=10)
    fig.suptitle(f"Fig. 7: communication graphs, {run['name']}, test episode {args.render_episode}\n"
                 "1 = i received from j, 0 = possible link not used, grey '-' = impossible (self, >60 m, inactive)",
                 fontsize=10)
    fig.tight_layout()
    path = os.path.join(args.results, "fig7_comm_heatmaps.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
# 6. V2V channel robustness (channel.py; docs/channel.md): arrival and collision vs packet loss and delay
# ----------------------------------------------------------------------------------------------
SWEEP_FIELDS = ["run", "method", "train_channel", "channel_model", "channel_loss", "channel_delay", "episodes",
                "arrival_rate", "arrival_low95", "arrival_high95", "collision_rate", "team_return",
                "delivered_fraction", "graph_density", "payload_bytes", "fleet_bytes_per_step", "trained_episodes"]


def channel_sweep(runs: list[dict], args: Args) -> list[str]:
    """Evaluate each run, weights unchanged, under every (p, d) of --sweep-losses x --sweep-delays on the
    same test episodes (No-Comm once: it sends nothing), then write fig_channel_robustness.{csv,md,png}.

    The channel draws its randomness from its own generator (channel.py choice 6), so every grid point of
    a run sees the same traffic and samples from the same action stream until the channel changes
    what it sees: the points differ by the channel, not by the luck of the draw.
    """
    import time

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    start = time.time()
    losses = parse_sweep(args.sweep_losses, float, "sweep-losses")
    delays = parse_sweep(args.sweep_delays, int, "sweep-delays")
    rows = []
    for run in runs:
        if not os.path.exists(run["checkpoint"]):
            print(f"skipping {run['name']}: no checkpoint.pt yet", file=sys.stderr)
            continue
        key = run_key(run)
        grid = [(0.0, 0)] if key["method"] == "nocomm" else [(p, d) for d in delays for p in losses]
        for p, d in grid:
            channel = dict(channel_loss=p, channel_delay=d, channel_model=args.channel_model,
                           channel_burst_length=args.channel_burst_length)
            r = evaluate_run(run, args, channel)
            arrived = [e["arrived_all"] for e in r["per_episode"]]
            low, high = wilson_interval(int(sum(arrived)), len(arrived))
            rows.append({**{k: r.get(k) for k in SWEEP_FIELDS}, "arrival_low95": low, "arrival_high95": high,
                         "scenario": key["scenario"], "n_agents": key["n_agents"]})
            print(f"{run['name']}  p={p:g} d={d}: arrival {r['arrival_rate']:.0f}%  collision {r['collision_rate']:.0f}%  "
                  f"delivered {r['delivered_fraction'] if r['delivered_fraction'] is not None else float('nan'):.2f}  "
                  f"fleet bytes/step {r['fleet_bytes_per_step']:.0f}")
    if not rows:
        print("--channel-sweep: no run with a checkpoint selected", file=sys.stderr)
        return []
    # the best constant action of each scenario on the same seeds: what a policy without inputs reaches
    import rules

    cells = sorted({(r["scenario"], r["n_agents"]) for r in rows})
    references = evaluate_references([(sc, n, name) for sc, n in cells for name in rules.policy_names()
                                      if name.startswith("constant:")], args) if args.references else {}
    floors = {cell: best_constant(refs) for cell, refs in references.items()}
    elapsed = time.time() - start
    half = [(r["arrival_high95"] - r["arrival_low95"]) / 2 for r in rows]

    stem = os.path.join(args.results, "fig_channel_robustness")
    names = list(dict.fromkeys(r["run"] for r in rows))
    header = ["Run", "trained on", "d"] + [f"p = {p:g}" for p in losses]
    table = []
    for name in names:
        mine = [r for r in rows if r["run"] == name]
        for d in sorted({r["channel_delay"] for r in mine}):
            by_p = {r["channel_loss"]: r for r in mine if r["channel_delay"] == d}
            table.append([name, mine[0]["train_channel"], str(d)] + [
                f"{by_p[p]['arrival_rate']:.0f} / {by_p[p]['collision_rate']:.0f}" if p in by_p else "-" for p in losses])
    bytes_notes = sorted({(r["method"], r["payload_bytes"]) for r in rows})
    fleet = {r["run"]: r["fleet_bytes_per_step"] for r in rows if r["channel_loss"] == 0 and r["channel_delay"] == 0}
    notes = [f"cells: test arrival % / collision % on {args.episodes} test episodes ({seeds_label(args)}), "
             f"actions {'greedy' if args.greedy else 'sampled'}; weights as trained (no retraining); channel model "
             f"{args.channel_model}" + (f" (mean burst {args.channel_burst_length:g} steps)" if args.channel_model == "gilbert" else ""),
             "p = probability that a link's packet is lost at a step; d = age in steps of every delivered message "
             "(channel.py); No-Comm sends nothing and is evaluated once",
             "bytes one agent sends per step: " + ", ".join(f"{m} {b}" for m, b in bytes_notes),
             "fleet bytes per step at p = 0, d = 0 (one packet per link of the graph sent): "
             + ", ".join(f"{n} {b:.0f}" for n, b in fleet.items()),
             "best constant action on the same seeds (arrival / collision %): " + (", ".join(
                 f"{sc} (n={n}): {f[0]} {f[1]:.0f} / {references[(sc, n)][f[0]]['collision_rate']:.0f}"
                 for (sc, n), f in floors.items() if f) or "not evaluated"),
             "95% Wilson intervals of each arrival rate are in the CSV (arrival_low95, arrival_high95); their half "
             f"width here is {min(half):.0f}-{max(half):.0f} points. The points of one run are paired (same test "
             "seeds, same action stream until what the agents hear differs), which helps, but a difference of a "
             "few points between two cells is within noise",
             "trained on: the channel the run was trained under (none = the paper's lossless links)",
             f"sweep wall time {elapsed:.0f} s (--workers {args.workers}; cached evaluations are reused)"]
    write_table(stem, "V2V channel robustness: test arrival / collision (%) vs packet loss p and delay d",
                header, table, [], notes)
    with open(stem + ".csv", "w", newline="") as fh:  # write_table wrote an empty CSV: the sweep's rows go there
        writer = csv.DictWriter(fh, SWEEP_FIELDS)
        writer.writeheader()
        writer.writerows({k: r[k] for k in SWEEP_FIELDS} for r in rows)

    # one column per delay d, arrival on top and collision below; x = p, one line per run
    metrics = (("arrival_rate", "test arrival rate (%)"), ("collision_rate", "test collision rate (%)"))
    fig, axes = plt.subplots(2, len(delays), figsize=(4.2 * len(delays) + 3.5, 7.5), squeeze=False, sharey="row")
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for col, d in enumerate(delays):
        for row, (metric, ylabel) in enumerate(metrics):
            ax = axes[row, col]
            for k, name in enumerate(names):
                mine = [r for r in rows if r["run"] == name]
                if mine[0]["method"] == "nocomm":  # sends nothing: the same at every p and d
                    ax.axhline(mine[0][metric], color="grey", linestyle="-.", label=f"{name} (sends nothing)")
                    continue
                line = sorted((r for r in mine if r["channel_delay"] == d), key=lambda r: r["channel_loss"])
                ax.plot([r["channel_loss"] for r in line], [r[metric] for r in line], marker="o", markersize=4,
                        color=colours[k % len(colours)], label=name)
                if metric == "arrival_rate":  # the 95% interval of each point
                    ax.fill_between([r["channel_loss"] for r in line], [r["arrival_low95"] for r in line],
                                    [r["arrival_high95"] for r in line], color=colours[k % len(colours)], alpha=0.08)
            for (sc, n), f in floors.items():  # the best constant action (by arrival), both of its rates
                if f:
                    ax.axhline(references[(sc, n)][f[0]][metric], color="black", linestyle=(0, (1, 3)),
                               label=f"always {f[0].split(':')[-1]} (best constant action), {sc}")
            ax.set_title(f"delay d = {d} step{'s' if d != 1 else ''}", fontsize=10)
            ax.set_xlabel("packet loss probability p per link and step")
            if col == 0:
                ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=8, loc="center left", bbox_to_anchor=(1 - 3.4 / fig.get_figwidth(), 0.5))
    fig.suptitle(f"V2V channel robustness: {args.episodes} test episodes per point (band: 95% interval of the arrival "
                 f"rate), weights as trained, {args.channel_model} drops", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1 - 3.5 / fig.get_figwidth(), 1))
    fig.savefig(stem + ".png", dpi=110)
    plt.close(fig)
    print(f"channel sweep: {len(rows)} evaluations in {elapsed:.0f} s")
    return [stem + ".png", stem + ".csv", stem + ".md"]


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
        written = channel_sweep(runs, args)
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
    written = plot_learning_curves(version_runs, args, references)
    if not args.plots_only:
        results = []
        for run in runs:
            if not os.path.exists(run["checkpoint"]):
                print(f"skipping {run['name']}: no checkpoint.pt yet", file=sys.stderr)
                continue
            try:
                result = evaluate_run(run, args)
            except train.DamagedRun as err:
                print(f"evaluate.py: skipping {run['name']}: {err}", file=sys.stderr)
                continue
            result = {**result, **training_settings(run, result["trained_episodes"])}
            results.append(result)
        if references:
            print(reference_table(references, args))
        print(make_tables(results, args, references))
        print("\nEvery run against the floors (same test seeds):")
        for result in results:
            key = (result["scenario"], result["n_agents"])
            print(run_line(result, references.get(key, {}) if result.get("env_version") == args.env_version else {}))
        if args.compare_with is not None:
            print("\n" + compare_table1(args.results, args.compare_with))
            written.append(os.path.join(args.results, "comparison.md"))
        results = of_version(results, args.env_version)
        written += plot_bars(results, args, references)
        written += plot_bandwidth(results, args, references)
        fig7_runs = [r for r in version_runs if os.path.exists(r["checkpoint"]) and run_key(r)["scenario"] == "intersection"
                     and run_key(r)["method"] == "intnet" and run_key(r)["n_agents"] == default_n("intersection")]
        fig7_runs.sort(key=lambda r: (not run_key(r)["scheduler"], not unpriced(run_key(r)), run_key(r)["horizon"] != 2,
                                      run_key(r)["seed"]))
        if fig7_runs:
            path = plot_comm_heatmaps(fig7_runs[0], args)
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
