"""Training script of IntNet and its baselines (paper §III-C): synchronous A2C on whole episodes.

One file, read top to bottom (CleanRL style):
  1. `Args`        the whole configuration, one documented field each; `--help` is built from it.
  2. rollout       `collect_rollout` steps B streams (envs) in lockstep, one batched forward per
                   step for all B*N agents with gradients kept; each stream plays whole episodes
                   until it has batch_size env steps. The envs are engine.py's compiled twin of
                   env.py by default (`--backend engine`) or B env.py envs (`--backend highway-env`).
  3. learn         learner.py's update rules on the rollout's (B, T, N) tensors: Eq. (7) + Eq. (6) and
                   one optimiser step (`a2c_update`, the paper's), or PPO's epochs over the replayed
                   rollout (`ppo_update`, `--algo ppo`), with GAE and the centralised critic beside them.
  4. main loop     progress bar, progress.csv (one row per ceil(episodes / 1000) episodes: PROGRESS_ROWS) and
                   TensorBoard, atomic checkpoints (checkpoint.pt: the policy, what evaluate.py reads;
                   resume.pt: everything an exact --resume needs), NaN guard.
The evaluation rollout (one env.py episode at B = 1, no gradients) lives in evaluate.py.

Shapes: B streams (envs stepped together), T time steps, N agents (CAVs), O observation size,
A actions, R communication rounds.

Implementation details (paper Table V and IC3Net/MAGIC, whose trainer IntNet builds on):
  1. one update = whole episodes from each of `streams` envs until each has >= batch_size env
     steps, as IC3Net's and MAGIC's trainers collect batch_size steps in each of their nprocesses
     workers and sum the gradients (docs/extensions.md, "batch_size"); 25 by default, Table V's 200 with --table-v;
                                                                                 collect_rollout
  2. Monte-Carlo returns R_t = r_t + gamma R_{t+1}, gamma = 0.9, cut at every episode's end
     (a stream plays its episodes back to back);  learner.episode_returns / credited_returns
  3. A2C, Eq. (7): advantage R - V (V detached), value loss weighted by value_coeff = 0.01,
     summed over agent-steps and divided by the number of env steps (MAGIC); by default (not in
     the paper, docs/extensions.md) the advantage is standardised per update and an
     entropy bonus of 0.05 is added; --table-v = Eq. (7) as written;    actor_critic_loss
  4. the observation predictor f_obs is trained at the same time on the same transitions
     (Eq. 6), masked to agents that act at t and have a real observation at t+1; learner.compute_losses
  5. model.reward_type picks the reward (--reward overrides it, a diagnostic): "team" = the team
     reward (mean over CAVs) broadcast to every agent, "individual" = each CAV's own; learner.episode_returns
  6. RMSprop(alpha=0.97, eps=1e-6) as MAGIC, lr 1e-3 (Table V's 1e-4 with --table-v); no
     gradient clipping (MAGIC's default);                               learner.make_optimizer
  7. the rollout runs the model with gradients, so the loss differentiates exactly the actions
     taken (no second pass);                                                    collect_rollout
  8. seeds: training episode k (counted over all streams, in the order they start) uses the env
     seed of SeedSequence([seed, k]) (< 10**9); update u seeds torch with SeedSequence([seed,
     UPDATE_WORD, u]); evaluation episode i uses env seed 10**9 + i, so the two never overlap.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import importlib
import os
import random
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

import learner
from learner import ALGOS, CRITICS, NonFiniteLoss, a2c_update, adapt_price, make_optimizer, ppo_update
from learner import scheduled_entropy_coeff, scheduled_lr
from runfolder import CHECKPOINT, RESUME, ProgressLog, checkpoint_file, load_checkpoint, resume_file, rng_states
from runfolder import save_run, set_rng_states, update_row

METHODS = {
    # --method -> (module, class). The training loop below never looks at the method name again.
    "intnet": ("intnet", "IntNet"),
    "magic": ("baselines", "MAGIC"),
    "ic3net": ("baselines", "IC3Net"),
    "commnet": ("baselines", "CommNet"),
    "nocomm": ("baselines", "NoComm"),
}
SCENARIO_NAMES = ("highway", "intersection", "merge", "highway-far")  # env.SCENARIOS; highway-far: a variant
HORIZONS = range(1, 7)  # Fig. 8 explores H = 1..6
OPTIMIZERS = ("rmsprop", "adam")
REWARDS = ("method", "team", "individual")
LR_SCHEDULES = ("constant", "linear")
LOSS_SCALES = ("agent-steps", "env-steps")
CHANNEL_MODELS = ("independent", "gilbert")  # channel.CHANNEL_MODELS (not imported here: keeps --help light)
ENV_VERSIONS = ("v2", "v1")  # env.VERSIONS (not imported here: env.py pulls in highway-env)
OBSERVATIONS = ("paper", "target-speed", "speed-scaled", "target-speed+speed-scaled")  # engine.OBSERVATIONS
EVAL_SEED_OFFSET = 10**9
"""Evaluation episode i uses env seed EVAL_SEED_OFFSET + i; training env seeds are < 10**9."""
"""progress.csv / runs.csv: fraction of active agent-steps taking each action (a constant policy shows as 1.0)."""
BACKENDS = ("engine", "highway-env")  # engine.BACKENDS (not imported here: keeps --help light)
ENTROPY_COEFF = {"env-steps": 0.05, "agent-steps": 0.018}
"""--entropy-coeff's default under each --loss-scale. 0.018 = 0.05 / 2.75: 4 CAVs at the intersection weigh the bonus
as under the per-env-step scale with 0.05 (its trained 500k policies act with 2.62-2.75 CAVs per env step, measured
by collecting 8 rollouts of 16 streams with them); at 10 CAVs that scale gave it a weight of 0.05 / N, this one keeps it"""
UPDATE_WORD = 7919  # SeedSequence([seed, UPDATE_WORD, u]) seeds torch at update u
EXIT_BAD_ARGS, EXIT_NONFINITE, EXIT_INTERRUPTED = 2, 3, 130


@dataclass
class Args:
    scenario: str = "highway"
    """scenario of env.py (Table IV): highway | intersection | merge, or highway-far (the highway with a
    1000 m destination, a variant that the best constant action cannot solve)"""
    method: str = "intnet"
    """intnet | magic | ic3net | commnet | nocomm (model classes of intnet.py / baselines.py)"""
    seed: int = 0
    """run seed: model init and every training episode's env and torch seeds derive from it"""
    episodes: int = 5000
    """training budget in episodes (whole episodes, as the paper counts them); the run stops at
    the first update that reaches it"""
    backend: str = "engine"
    """simulator: engine (engine.py, env.py's compiled batched twin, checked step by step against it) |
    highway-env (B env.py envs, the reference, stepped one after another)"""
    streams: int = 16
    """envs stepped in lockstep; each plays whole episodes until it has --batch-size env steps per update
    (IC3Net/MAGIC: nprocesses = 16 workers x batch_size steps each)"""
    horizon: int = 2
    """IntNet prediction horizon H (1..6, Fig. 8); ignored by the baselines"""
    no_scheduler: bool = False
    """switch the learned scheduler off: fully connected within comm range (Table III)"""
    env_version: str = "v2"
    """scenario definition of env.py: v2 (highway-env's rewards, arrival that pays, a solvable
    intersection) | v1 (the first definition: the raw reward, kept so that runs trained with it can be re-evaluated)"""
    observation: str = "paper"
    """observation vector (engine.OBSERVATIONS; the deviations need --backend engine): paper (the paper's LiDAR + ego features) | target-speed (+ the
    target speed that FASTER/SLOWER set) | speed-scaled (LiDAR relative speeds / max speed instead of / 80) |
    target-speed+speed-scaled. Not paper: documented deviations that ask whether the policy can tell when it
    must brake (docs/coordination.md); run name suffix -o<observation>"""
    n_agents: Optional[int] = None
    """number of CAVs (default: the scenario's, Table IV; Table II uses 2..10 in the intersection)"""
    n_hdvs: Optional[int] = None
    """number of human drivers (default: the scenario's, Table IV). 0 at the intersection is the paper's Sec. IV
    reading ("solely with CAVs"), which Table IV's 2 HDVs contradict (docs/differences.md): a documented
    variant, run name suffix -hdv<N>, scored apart from the paper's cells (evaluate.py: scenario intersection-hdv<N>)"""
    out: str = "runs"
    """parent folder of the run folder <out>/<scenario>__<method>[-n<N>][-hdv<N>][-H<h>][-nosched][-r<reward>][-o<observation>][-tablev][-lrlinear][-ppo][-gae<L>][-central][-cc<LAMBDA>]__<seed>/ (suffixes only
    for non-default settings)"""
    resume: Optional[str] = None
    """run folder (or its resume.pt) to continue exactly: its resume.pt, or the full checkpoint.pt of a run from
    before resume.pt existed; --episodes may raise the budget"""
    init_from: Optional[str] = None
    """run folder (or its checkpoint.pt, policy-only ones too) whose weights start this run instead of a random
    init: a curriculum, e.g. over the CAV count (the weights are shared by the CAVs and blind to their number,
    so a 4-CAV policy fits an 8-CAV run). Only the weights carry over (the centralised critic's too, where both
    runs have one); the optimiser, the counters, the lr schedule and the episode seeds start fresh. The model's
    settings must match (method, horizon, scheduler, sizes). Not in the paper; run name suffix -init"""
    batch_size: int = 25
    """env steps per stream per update: each stream plays whole episodes until it has at least this many
    (16 streams x 25 = 400 per update; Table V's 200, per IC3Net/MAGIC process, with --table-v)"""
    lr: float = 1e-3
    """learning rate (Table V: 0.0001, with --table-v)"""
    lr_schedule: str = "constant"
    """constant (Table V) | linear: the learning rate falls linearly from --lr at episode 0 to 0 at --episodes
    (set before each update from the episodes trained so far; a --resume with another --episodes goes on
    falling from the lr the run had reached, to 0 at the new budget). Not in the paper; a non-constant
    schedule gets a -lr<schedule> run name suffix"""
    optimizer: str = "rmsprop"
    """rmsprop (MAGIC's: alpha 0.97, eps 1e-6) | adam"""
    gamma: float = 0.9
    """discount factor of the Monte-Carlo returns (Table V)"""
    value_coeff: float = 0.01
    """lambda of Eq. (7), weight of the value loss (Table V)"""
    advantage_norm: bool = True
    """standardise the advantages R - V over each update's active agent-steps (not in the paper nor in
    IC3Net/MAGIC; --no-advantage-norm or --table-v = Eq. (7) as written)"""
    loss_scale: str = "env-steps"
    """what the loss's terms are means over: env-steps (Eq. (7)'s sums divided by env steps, MAGIC's, as the paper;
    the entropy bonus and Eq. (6) are per acting agent-step, so at N acting CAVs the bonus weighs 1/N as much
    against the policy gradient) | agent-steps (every term per acting CAV and step, as PPO's losses always are, so
    no weight changes with the CAV count; not in the paper; run name suffix -lsagent)"""
    entropy_coeff: Optional[float] = None
    """entropy bonus weight (the paper names none; IC3Net/MAGIC default to 0, as --table-v); default: 0.05 under
    --loss-scale env-steps, ENTROPY_COEFF_PER_AGENT_STEP (0.018) under agent-steps, the same weight at 4 CAVs"""
    entropy_schedule: str = "constant"
    """constant | linear: the entropy bonus weight falls linearly from --entropy-coeff at episode 0 to 0 at
    --episodes (set before each update from the episodes trained so far, logged as entropy_coeff in
    progress.csv), so that exploration early on does not keep the last policies random. Not in the paper;
    run name suffix -ent<schedule>; a --resume cannot change such a run's budget"""
    reward: str = "method"
    """reward each agent is trained on: method (its paper's: the team reward for IntNet, CommNet and No-Comm,
    the agent's own for IC3Net and MAGIC) | team | individual (a diagnostic, not in the paper; run name
    suffix -rteam / -rindividual)"""
    table_v: bool = False
    """train with the paper's Table V settings instead of this project's defaults (docs/extensions.md):
    --lr 1e-4 --batch-size 200 --no-advantage-norm --entropy-coeff 0; flags given explicitly still win"""
    algo: str = "a2c"
    """update rule: a2c (Eq. 7: one gradient step per rollout, the paper's) | ppo (PPO's clipped surrogate,
    --ppo-epochs passes over each rollout in --ppo-minibatches slices of streams; learner.py, not in the
    paper; run name suffix -ppo)"""
    gae_lambda: float = 1.0
    """lambda of GAE(lambda) advantages (learner.gae_advantages); 1 = Eq. (7)'s Monte-Carlo A = R - V
    (the paper); below 1 bootstraps from the critic (run name suffix -gae<lambda>)"""
    critic: str = "shared"
    """shared (Fig. 2: the value is a linear head beside the policy's) | central (MAPPO's centralised value
    at training time: an MLP of its own on the agent's and the other CAVs' observations, learner.CentralCritic;
    the policy still acts on what it observes and hears; run name suffix -central)"""
    ppo_epochs: int = 4
    """--algo ppo: passes over each rollout"""
    ppo_minibatches: int = 4
    """--algo ppo: each pass splits the streams into this many slices, one gradient step each"""
    ppo_clip: float = 0.2
    """--algo ppo: epsilon of the clipped ratio pi / pi_old"""
    comm_cost: float = 0.0
    """price on bandwidth (not in the paper; channel.communication_price): add LAMBDA x (links used / links
    possible) per step of the learned graphs to the loss, through the schedulers' straight-through estimator;
    0 = the paper; IntNet and MAGIC (the methods with a learned scheduler); run name suffix -cc<LAMBDA>.
    With --comm-target, the price's starting value"""
    comm_target: Optional[float] = None
    """a graph-density target RHO in (0, 1) instead of a fixed price (not in the paper): the price becomes the
    Lagrange multiplier of "density <= RHO", raised after every update by --comm-target-step x (the update's
    density - RHO) and never below 0 (dual ascent, learner.adapt_price), starting at --comm-cost; logged as
    comm_lambda in progress.csv; run name suffix -ct<RHO>[s<STEP>]"""
    comm_target_step: float = 1e-3
    """--comm-target: the dual ascent's step size (price change per unit of density above the target)"""
    obs_loss_coeff: float = 1.0
    """weight of the observation-prediction loss Eq. (6) when the model predicts (IntNet)"""
    critic_warmup: int = 0
    """updates at the start of the run whose only step trains the critic on the value loss
    (learner.critic_warmup_update: the value head, or --critic central's network; the actor's weights do not
    move): for --init-from, whose trained actor would otherwise first learn from a new critic's errors. Not in
    the paper"""
    max_grad_norm: float = 0.0
    """clip the gradient norm to this value (0 = no clipping, as in MAGIC)"""
    learner_threads: int = 0
    """torch threads of the training process (0 = one per core: the lockstep batch of B*N agents runs
    about 1.1x faster on 2 threads than on 1; the engine itself uses one core)"""
    compile: bool = False
    """torch.compile the model's forward whatever the method (the default already compiles IntNet's and
    MAGIC's, COMPILED_BY_DEFAULT; the other models have nothing to fuse: python -m tools.bench compile)"""
    eager: bool = False
    """never torch.compile: run the model eagerly (bit for bit as any eager run of the same seed and code; a
    compiled run differs from it by float rounding). --compile and --eager are per process, not saved"""
    checkpoint_every: int = 500
    """write runs/.../resume.pt and checkpoint.pt every this many episodes (and always at the end)"""
    run_name: Optional[str] = None
    """run folder name (default: see --out)"""
    tensorboard: bool = True
    """TensorBoard events are written beside progress.csv; --no-tensorboard skips them"""
    debug_nan_at_update: int = -1
    """test hook: make the loss NaN at this update (1-based) to exercise the NaN guard (-1 = off)"""
    channel_loss: float = 0.0
    """V2V channel (channel.py, docs/extensions.md): probability p in [0, 1] that a link's packet is lost at a
    step; 0 = the paper's lossless links. A run trained with a channel gets a -p<p>[-d<d>][-ge<L>] name suffix"""
    channel_delay: int = 0
    """V2V channel: every delivered message is this many steps old (>= 0; nothing arrives before step d)"""
    channel_model: str = "independent"
    """V2V channel drops: independent per link and step | gilbert (bursty Gilbert-Elliott chain per link)"""
    channel_burst_length: float = 3.0
    """V2V channel, gilbert: mean loss-burst length in steps (>= 1; p <= L / (L + 1) unless p = 1)"""



    def __post_init__(self):
        if self.entropy_coeff is None:  # the bonus's default weight depends on what the loss is a mean over
            self.entropy_coeff = ENTROPY_COEFF.get(self.loss_scale, ENTROPY_COEFF["env-steps"])

# ----------------------------------------------------------------------------------------------
# Command line: argparse built from the dataclass, so `--help` is the field docstrings.
# ----------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def _field_docs(cls) -> dict[str, str]:
    """The docstring written under each dataclass field (read from the source, as tyro does).
    Cached: reading and parsing the source is most of a parse_args call (tools/sweep.py makes one per run)."""
    import ast
    import inspect
    import textwrap

    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body, docs = tree.body[0].body, {}
    for node, nxt in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
            docs[node.target.id] = " ".join(str(nxt.value.value).split())
    return docs


class OneLineErrorParser(argparse.ArgumentParser):
    """argparse that reports a bad flag as one line (no usage block) and exits with code 2."""

    def error(self, message):
        self.exit(EXIT_BAD_ARGS, f"{self.prog}: error: {message} (see --help)\n")


def parser_from_dataclass(cls, description: str, epilog: str, choices: Optional[dict] = None) -> argparse.ArgumentParser:
    """One flag per field of a config dataclass, its docstring line as the help (train.py and evaluate.py)."""
    parser = OneLineErrorParser(description=description, epilog=epilog)
    docs = _field_docs(cls)
    choices = choices or {}
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        if f.type in (bool, "bool"):
            if f.default:  # a switch that is on by default is turned off with --no-<name>
                parser.add_argument("--no-" + f.name.replace("_", "-"), dest=f.name, action="store_false", help=docs[f.name])
            else:
                parser.add_argument(flag, action="store_true", help=docs[f.name])
            continue
        kind = {"int": int, "float": float, "str": str}[str(f.type).replace("Optional[", "").rstrip("]")]
        shown = "" if f.default is None else f" (default: {f.default})"
        parser.add_argument(flag, type=kind, default=f.default, choices=choices.get(f.name), help=docs[f.name] + shown)
    return parser


def build_parser() -> argparse.ArgumentParser:
    return parser_from_dataclass(
        Args,
        description=__doc__.split("\n")[0],
        epilog=f"Training episode k uses the env seed drawn from SeedSequence([seed, k]) (env seeds "
        f"< 10**9); evaluate.py uses env seeds >= {EVAL_SEED_OFFSET}, so the two never overlap.",
        choices={"scenario": SCENARIO_NAMES, "method": tuple(METHODS), "horizon": tuple(HORIZONS), "optimizer": OPTIMIZERS, "reward": REWARDS, "lr_schedule": LR_SCHEDULES, "entropy_schedule": LR_SCHEDULES,
                 "env_version": ENV_VERSIONS, "observation": OBSERVATIONS, "channel_model": CHANNEL_MODELS, "backend": BACKENDS,
                 "algo": ALGOS, "critic": CRITICS, "loss_scale": LOSS_SCALES},
    )


def parse_args(argv=None) -> tuple[Args, set]:
    """Parse and validate every flag before any work starts (bad flag -> one line, exit code 2).

    Returns the Args and the set of fields given explicitly on the command line (for --resume).
    """
    parser = build_parser()
    args = Args(**vars(parser.parse_args(argv)))
    for action in parser._actions:
        action.default = argparse.SUPPRESS
    explicit = set(vars(parser.parse_args(argv)))
    if args.table_v:  # the paper's settings for every field not given explicitly; they count as given (--resume)
        args = dataclasses.replace(args, **{k: v for k, v in TABLE_V_SETTINGS.items() if k not in explicit})
        explicit = (explicit - {"table_v"}) | set(TABLE_V_SETTINGS)
    problems = []
    for name in ("episodes", "batch_size", "streams", "checkpoint_every", "ppo_epochs", "ppo_minibatches"):
        if getattr(args, name) <= 0:
            problems.append(f"--{name.replace('_', '-')} must be a positive integer, got {getattr(args, name)}")
    if args.learner_threads < 0:
        problems.append(f"--learner-threads must be >= 0 (0 = one per core), got {args.learner_threads}")
    if args.n_agents is not None and args.n_agents < 1:
        problems.append(f"--n-agents must be a positive integer, got {args.n_agents}")
    if args.n_hdvs is not None and not 0 <= args.n_hdvs <= 8:
        problems.append(f"--n-hdvs must be an integer in 0..8 (env.py), got {args.n_hdvs}")
    if not args.lr > 0:
        problems.append(f"--lr must be positive, got {args.lr}")
    if args.observation != "paper" and args.backend != "engine":
        problems.append(f"--observation {args.observation} exists on the engine only: use --backend engine")
    if not 0.0 <= args.gamma <= 1.0:
        problems.append(f"--gamma must be in [0, 1], got {args.gamma}")
    if not 0.0 <= args.gae_lambda <= 1.0:
        problems.append(f"--gae-lambda must be in [0, 1] (1 = Monte-Carlo returns, Eq. 7), got {args.gae_lambda}")
    if not 0.0 < args.ppo_clip < 1.0:
        problems.append(f"--ppo-clip must be in (0, 1), got {args.ppo_clip}")
    if args.critic_warmup < 0:
        problems.append(f"--critic-warmup must be >= 0 updates (0 = none), got {args.critic_warmup}")
    if args.comm_cost < 0:
        problems.append(f"--comm-cost must be >= 0 (0 = the paper: no price on links), got {args.comm_cost}")
    if args.comm_target is not None and not 0.0 < args.comm_target < 1.0:
        problems.append(f"--comm-target must be a graph density in (0, 1), got {args.comm_target}")
    if args.comm_target_step <= 0:
        problems.append(f"--comm-target-step must be positive, got {args.comm_target_step}")
    if (args.comm_cost > 0 or args.comm_target is not None) and (args.method not in ("intnet", "magic") or args.no_scheduler):
        problems.append(f"--comm-cost/--comm-target price the links of a learned scheduler: IntNet or MAGIC without --no-scheduler, "
                        f"not --method {args.method}{' --no-scheduler' if args.no_scheduler else ''}")
    if args.init_from is not None and args.resume is not None:
        problems.append("--init-from starts a new run from another run's weights; --resume continues a run: give one of them")
    if args.algo == "ppo" and args.ppo_minibatches > args.streams:
        problems.append(f"--ppo-minibatches {args.ppo_minibatches} must not exceed --streams {args.streams} "
                        f"(each slice holds whole streams)")
    if args.compile and args.eager:
        problems.append("--compile and --eager contradict each other: give one of them (neither: IntNet and MAGIC compile)")
    problems += channel_problems(args.channel_loss, args.channel_delay, args.channel_model, args.channel_burst_length)
    if problems:
        parser.error("; ".join(problems))
    return args, explicit


def channel_problems(loss: float, delay: int, model: str, burst_length: float) -> list[str]:
    """The V2V channel flags' errors as --flag messages (train.py and evaluate.py), [] if valid."""
    import channel

    try:
        channel.check_channel(loss, delay, model, burst_length)
    except ValueError as err:
        flag = next(f for words, f in (("delay", "--channel-delay"), ("model", "--channel-model"),
                                       ("burst length must", "--channel-burst-length"), ("", "--channel-loss"))
                    if words in str(err))
        return [f"{flag}: {err}"]
    return []


# ----------------------------------------------------------------------------------------------
# Model and environment construction (the only place that knows about methods).
# ----------------------------------------------------------------------------------------------
def model_config(args: Args):
    """intnet.IntNetConfig from Table V defaults with this run's overrides (and its V2V channel)."""
    import intnet

    wanted = dict(batch_size=args.batch_size, learning_rate=args.lr, gamma=args.gamma, value_coeff=args.value_coeff,
                  horizon=args.horizon, use_scheduler=not args.no_scheduler, channel_loss=args.channel_loss,
                  channel_delay=args.channel_delay, channel_model=args.channel_model,
                  channel_burst_length=args.channel_burst_length)
    names = {f.name for f in dataclasses.fields(intnet.IntNetConfig)}
    return intnet.IntNetConfig(**{k: v for k, v in wanted.items() if k in names})


def available_cores() -> int:
    """CPU cores this process may use (the affinity mask where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def build_model(method: str, obs_dim: int, n_actions: int, cfg):
    module, cls = METHODS[method]
    return getattr(importlib.import_module(module), cls)(obs_dim, n_actions, cfg)


def env_kwargs(args: Args) -> dict:
    spec = dict(scenario=args.scenario, n_cavs=args.n_agents, version=args.env_version)
    if args.observation != "paper":  # only then: runs saved before the field existed keep the same spec
        spec["observation_variant"] = args.observation
    if args.n_hdvs is not None:  # likewise
        spec["n_hdvs"] = args.n_hdvs
    return spec


def scenario_label(scenario: str, n_hdvs: Optional[int]) -> str:
    """The name a run's scenario is scored under: the scenario itself, or '<scenario>-hdv<N>' when the run
    was trained with another human-driver count than Table IV's (--n-hdvs), so that its cells, floors and
    reference policies are its own."""
    import env as env_module

    if n_hdvs is None or n_hdvs == env_module.SCENARIOS[scenario]["n_hdvs"]:
        return scenario
    return f"{scenario}-hdv{n_hdvs}"


def parse_scenario_label(label: str) -> tuple[str, Optional[int]]:
    """scenario_label's inverse: 'intersection-hdv0' -> ('intersection', 0); 'merge' -> ('merge', None)."""
    base, sep, count = label.rpartition("-hdv")
    if sep and count.isdigit():
        return base, int(count)
    return label, None


def make_env(scenario: str, n_cavs=None, render_mode=None, version="v2", backend="highway-env",
             observation_variant="paper", n_hdvs=None):
    """One env with env.py's PettingZoo interface: env.py itself (highway-env, the reference), or
    engine.EngineParallelEnv (the same episodes on the compiled engine; no rendering). n_hdvs: None = the
    scenario's human-driver count (Table IV)."""
    if backend == "engine":
        import engine

        if render_mode is not None:
            raise ValueError("rendering needs the highway-env backend (env.py)")
        return engine.EngineParallelEnv(scenario, n_cavs=n_cavs, version=version, observation_variant=observation_variant,
                                        n_hdvs=n_hdvs)
    if backend != "highway-env":
        raise ValueError(f"unknown backend {backend!r}; valid: {list(BACKENDS)}")
    if observation_variant != "paper":
        raise ValueError(f"observation {observation_variant!r} exists on the engine only: use backend 'engine' "
                         f"(env.py keeps the paper's observation)")
    import env as env_module

    return env_module.make_env(scenario, n_cavs=n_cavs, render_mode=render_mode, version=version, n_hdvs=n_hdvs)


TABLE_V_SETTINGS = dict(lr=1e-4, batch_size=200, advantage_norm=False, entropy_coeff=0.0, loss_scale="env-steps")
"""What --table-v restores: Table V's learning rate and batch size (per stream, as IC3Net/MAGIC's
per-process batch_size), Eq. (7)'s raw advantage and no entropy bonus (IC3Net/MAGIC's defaults).
This project's defaults differ in exactly these four fields, and --loss-scale is Eq. (7)'s (docs/extensions.md)."""

LEGACY_FIELDS = ("workers",)
"""Args fields of runs trained by the multi-process trainer (a `workers` field): rollout worker processes."""


def saved_args(config: dict) -> Args:
    """Args of a saved run; runs saved before env_version existed were trained on v1, runs saved
    before the V2V channel existed (no channel_* fields) take the Args defaults: no channel; runs
    of the multi-process trainer (a `workers` field) were collected on env.py (highway-env) with
    batch_size steps in total per update."""
    config = dict(config)
    # Fields added after a run was saved take the value that run was trained with, not today's default.
    config.setdefault("advantage_norm", False)  # runs saved without the field: Eq. (7)'s raw advantage
    config.setdefault("loss_scale", "env-steps")  # runs saved without the field: Eq. (7) per env step
    if "workers" in config:
        config.setdefault("backend", "highway-env")
        config.setdefault("streams", max(int(config["workers"] or 1), 1))
    return Args(**{"env_version": "v1", **{k: v for k, v in config.items() if k not in LEGACY_FIELDS}})


def trained_channel(config_args: dict) -> str:
    """channel.channel_label of the channel a run was trained with ('none' for runs from before it)."""
    import channel

    a = dataclasses.asdict(saved_args(config_args))
    return channel.channel_label(a["channel_loss"], a["channel_delay"], a["channel_model"], a["channel_burst_length"])


def episode_seeds(run_seed: int, episode_index: int) -> tuple[int, int]:
    """(env seed, torch seed) of training episode `episode_index`; env seeds stay below 10**9."""
    env_word, torch_word = np.random.SeedSequence([run_seed, episode_index]).generate_state(2, dtype=np.uint64)
    return int(env_word % EVAL_SEED_OFFSET), int(torch_word % 2**63)


def eval_seeds(episode_index: int) -> tuple[int, int]:
    """(env seed, torch seed) of evaluation episode i: env seed 10**9 + i, shared by all runs."""
    torch_word = np.random.SeedSequence([EVAL_SEED_OFFSET, episode_index]).generate_state(1, dtype=np.uint64)[0]
    return EVAL_SEED_OFFSET + episode_index, int(torch_word % 2**63)



# ----------------------------------------------------------------------------------------------
# Rollout: B streams in lockstep, one batched forward per step, gradients kept.
# ----------------------------------------------------------------------------------------------
def make_envs(args: Args, n_envs: Optional[int] = None):
    """The run's B envs (engine.make_batch): episode k of the run gets env seed episode_seeds(seed, k)."""
    import engine

    spec = env_kwargs(args)
    return engine.make_batch(args.backend, spec.pop("scenario"), n_envs or args.streams, seed=args.seed,
                             episode_seed=lambda k: episode_seeds(args.seed, k)[0], **spec)


def collect_rollout(envs, model, quota: int) -> dict:
    """One update's data: every stream plays whole episodes, back to back, until it has played at
    least `quota` env steps, all B streams in lockstep (one batched forward for B*N agents per
    step, with gradients); a stream that has its quota waits, masked, for the others. Every
    stream starts the rollout at the first step of an episode and stops at the end of one.

    Returns (B streams, T = steps of the longest stream, N CAVs, O obs size, R comm rounds):
      log_prob, entropy, value (B, T, N) tensors with gradients; predicted (B, T, N, O) or None
      obs (B, T, N, O)       the observation each decision was taken on
      obs_next (B, T, N, O)  the observation after each step (Eq. 6's target); next_alive (B, T, N)
                             acted at t and neither terminated nor gone after it
      active (B, T, N)       acted at t; running (B, T) the stream played step t
      ends (B, T)            step t was the last of an episode
      actions (B, T, N); rewards (B, T, N) the acting CAVs' own rewards (PettingZoo's);
      cav_rewards (B, T, N)  every CAV's reward, arrived ones included; team_reward (B, T)
      tail_steps, tail_reward (B, T)   skipped steps of an all-arrived end (env.py v2) and their reward
      comm_mask (B, T, N, N); adjacency (B, T, R, N, N) links used
      link_usage (B, T, 2)   learned graphs' links used (with gradients) and possible, 0 in gaps; None without
      draws                  {key: (B, T, ...)} every random draw of the model (out.draws), to replay it
      episodes               env.py episode metrics of every episode that ended; env_steps (int)
    """
    B, N = envs.n_envs, envs.n_agents
    initial = model.initial_state(B, N)
    state = initial
    obs = torch.from_numpy(envs.obs.copy())
    steps = np.zeros(B, dtype=np.int64)
    running = np.ones(B, dtype=bool)
    record, outputs, episodes, drawn = {}, learner.StepOutputs(), [], []

    def keep(key, value):
        record.setdefault(key, []).append(value)

    while running.any():
        active = envs.active & running[:, None]
        comm = envs.comm.copy()
        out, state = model(obs, state, torch.from_numpy(comm), torch.from_numpy(active))
        actions = out.action.numpy()
        res = envs.step(actions, running)
        # (a copy of `running`: it changes in place below, and autograd keeps the mask for the backward pass)
        outputs.add(out, torch.tensor(running))
        keep("obs", obs.numpy())
        keep("active", active)
        keep("running", running.copy())
        keep("ends", res.done.copy())
        keep("next_alive", res.acting & ~(res.terminated[:, None] | res.arrived))
        keep("obs_next", res.final_obs)
        keep("actions", actions.astype(np.int64))
        keep("rewards", np.where(res.acting, res.rewards, 0.0).astype(np.float32))
        keep("cav_rewards", np.where(running[:, None], res.rewards, 0.0).astype(np.float32))
        keep("team_reward", res.team_reward.astype(np.float32))
        keep("tail_steps", res.tail_steps.astype(np.int64))
        keep("tail_reward", np.where(res.tail_steps > 0, res.tail_reward, 0.0).astype(np.float32))
        keep("comm_mask", comm & running[:, None, None])
        adjacency = [a.detach().numpy() > 0.5 for a in out.adjacency]
        keep("adjacency", np.stack(adjacency, 1) if adjacency else np.zeros((B, 0, N, N), dtype=bool))
        drawn.append(out.draws)  # to replay the step exactly (learner.replay_rollout, --algo ppo)
        episodes += [metrics for _, metrics in res.episodes]
        steps += running
        running &= ~(res.done & (steps >= quota))
        obs = torch.from_numpy(res.obs)
        if res.done.any():  # new episodes start in those rows: fresh recurrent state there
            state = learner.restart_rows(state, initial, torch.from_numpy(res.done))
    rollout = {k: torch.from_numpy(np.stack(v, axis=1)) for k, v in record.items()}
    rollout.update(outputs.stacked())
    rollout["draws"] = {k: torch.stack([torch.as_tensor(d[k]) for d in drawn], dim=1).detach() for k in drawn[0]}
    rollout["episodes"], rollout["env_steps"] = episodes, int(steps.sum())
    return rollout


# ----------------------------------------------------------------------------------------------
# Run folder, checkpoints, logs.
# ----------------------------------------------------------------------------------------------
def default_run_name(args: Args, default_n_cavs: int) -> str:
    variant = ""
    if args.n_agents is not None and args.n_agents != default_n_cavs:
        variant += f"-n{args.n_agents}"
    if scenario_label(args.scenario, args.n_hdvs) != args.scenario:
        variant += f"-hdv{args.n_hdvs}"
    if args.horizon != 2:
        variant += f"-H{args.horizon}"
    if args.no_scheduler:
        variant += "-nosched"
    if args.reward != "method":
        variant += f"-r{args.reward}"
    if args.observation != "paper":
        variant += f"-o{args.observation}"
    if args.table_v:
        variant += "-tablev"
    if args.lr_schedule != "constant":
        variant += f"-lr{args.lr_schedule}"
    if args.entropy_schedule != "constant":
        variant += f"-ent{args.entropy_schedule}"
    if args.init_from is not None:
        variant += "-init"
    if args.loss_scale != Args.loss_scale:
        variant += f"-ls{args.loss_scale.split('-')[0]}"
    if args.algo != "a2c":
        variant += f"-{args.algo}"
    if args.gae_lambda != 1.0:
        variant += f"-gae{args.gae_lambda:g}"
    if args.critic != "shared":
        variant += f"-{args.critic}"
    if args.comm_cost:
        variant += f"-cc{args.comm_cost:g}"
    if args.comm_target is not None:
        default_step = Args.comm_target_step
        variant += f"-ct{args.comm_target:g}" + ("" if args.comm_target_step == default_step else f"s{args.comm_target_step:g}")
    channel = trained_channel(dataclasses.asdict(args))
    if channel != "none":  # e.g. merge__intnet-p0.2__0
        variant += f"-{channel}"
    return f"{args.scenario}__{args.method}{variant}__{args.seed}"


class _StopRequest:
    """Ctrl-C / SIGTERM handler that stops at a safe point.

    The first signal only sets `requested`; the loop raises KeyboardInterrupt itself right after the
    update in progress, where the state is consistent and a checkpoint can record it. A second signal
    stops at once (the last checkpoint is kept).
    """

    def __init__(self):
        self.requested = False

    def __call__(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def check(self):
        if self.requested:
            raise KeyboardInterrupt


# ----------------------------------------------------------------------------------------------
# Opening a run: --resume, --init-from, the run folder, the learner.
# ----------------------------------------------------------------------------------------------
def resolve_resume(args: Args, explicit: set) -> tuple[Args, dict]:
    """Continue a run: its saved config wins; only --episodes (the budget) may change, and --compile /
    --eager (speed, not the equations) are this process's own."""
    path = resume_file(args.resume)
    ckpt = load_checkpoint(path)
    if ckpt.get("policy_only"):
        raise ValueError(f"{path} holds the policy only (no optimiser or RNG state) and no resume.pt is beside it "
                         f"(a committed run), so it evaluates but cannot continue exactly; retrain it with the command "
                         f"in its commands.txt, or take its full checkpoint from git history (docs/reproducing.md)")
    saved = saved_args(ckpt["config"])
    for name in sorted(explicit - {"resume", "episodes", "compile", "eager"}):
        if getattr(args, name) != getattr(saved, name):
            raise ValueError(f"--{name.replace('_', '-')} {getattr(args, name)} conflicts with the "
                             f"resumed run's value {getattr(saved, name)}; only --episodes (and --compile / --eager, "
                             f"given per process) may change on --resume")
    if ("episodes" in explicit and saved.lr_schedule != "constant" and args.episodes > saved.episodes
            and ckpt["episodes"] >= saved.episodes):
        raise ValueError(f"{args.resume} finished its {saved.lr_schedule} lr schedule at {saved.episodes} episodes "
                         f"(lr 0); extending it to {args.episodes} would train at lr 0: start a new run with "
                         f"--episodes {args.episodes} instead")
    if "episodes" in explicit and saved.entropy_schedule != "constant" and args.episodes != saved.episodes:
        raise ValueError(f"{args.resume} was trained with a {saved.entropy_schedule} entropy schedule that ends at its "
                         f"budget of {saved.episodes} episodes; a new budget would bend the schedule mid-run: start a "
                         f"new run with --episodes {args.episodes} instead")
    if "episodes" in explicit:
        saved.episodes = args.episodes
    saved.compile, saved.eager = args.compile, args.eager  # how this process runs, not a property of the run
    saved.resume = args.resume
    return saved, ckpt


class RunError(ValueError):
    """A run that cannot start (a bad --resume, an unsupported CAV count, a folder that holds a run): one line."""


def open_run(args: Args, explicit: frozenset) -> tuple[Args, Optional[dict], Optional[dict], str, dict]:
    """Resolve --resume and --init-from, check the scenario with one env, pick and create the run folder.
    -> (args, checkpoint to resume or None, checkpoint whose weights start the run (--init-from) or None, run folder,
    dims {obs_dim, n_actions, n_agents}); RunError (one line) otherwise."""
    import env as env_module

    ckpt = None
    if args.resume is not None:
        if not os.path.isfile(resume_file(args.resume)):
            raise RunError(f"--resume {args.resume}: no checkpoint.pt there (give a run folder, its resume.pt or "
                           f"its checkpoint.pt)")
        args, ckpt = resolve_resume(args, set(explicit))
    if args.init_from is not None and not os.path.isfile(checkpoint_file(args.init_from)):
        raise RunError(f"--init-from {args.init_from}: no checkpoint.pt there (give a run folder or its checkpoint)")
    # Build one env first: a CAV count the scenario does not support fails here, before any work.
    probe = make_env(args.scenario, n_cavs=args.n_agents, version=args.env_version, observation_variant=args.observation,
                     backend="highway-env" if args.observation == "paper" else "engine", n_hdvs=args.n_hdvs)  # deviations: engine only
    agent0 = probe.possible_agents[0]
    dims = dict(obs_dim=int(probe.observation_space(agent0).shape[0]), n_actions=int(probe.action_space(agent0).n),
                n_agents=len(probe.possible_agents))
    probe.close()
    init = check_init_source(args, dims) if ckpt is None and args.init_from is not None else None
    if ckpt is not None:
        run_dir = os.path.dirname(os.path.abspath(args.resume)) if os.path.isfile(args.resume) else os.path.abspath(args.resume)
    else:
        default_n = env_module.SCENARIOS[args.scenario]["n_cavs"]
        run_dir = os.path.join(args.out, args.run_name or default_run_name(args, default_n))
    if ckpt is None and any(os.path.exists(os.path.join(run_dir, f)) for f in (CHECKPOINT, RESUME)):
        raise RunError(f"{run_dir} already holds a run; continue it with --resume {run_dir}, or pick another --run-name/--out")
    os.makedirs(run_dir, exist_ok=True)
    return args, ckpt, init, run_dir, dims


COMPILED_BY_DEFAULT = ("intnet", "magic")
"""Methods whose forward train.py compiles unless --eager: IntNet 1.4-1.9x and MAGIC 1.4x faster training
with PyTorch's inductor, No-Comm 1.02x (docs/benchmarks.md#compile)."""


def compiles(args: Args) -> bool:
    """Whether this process runs the model through torch.compile: --compile, else the method's default,
    never with --eager (nor when PyTorch's own TORCH_COMPILE_DISABLE=1 turns compiling off)."""
    return not args.eager and (args.compile or args.method in COMPILED_BY_DEFAULT)


def compile_disabled() -> bool:
    """PyTorch's own switch: TORCH_COMPILE_DISABLE=1 makes every torch.compile run eagerly (the test suite sets it)."""
    import torch._dynamo

    return bool(torch._dynamo.config.disable)


def compile_problem(args: Args) -> Optional[str]:
    """Why this process cannot compile the model (inductor on a CPU builds C++: it needs a compiler), or None."""
    import shutil

    if not compiles(args) or compile_disabled():
        return None
    if not any(shutil.which(c) for c in (os.environ.get("CXX", ""), "g++", "clang++", "c++") if c):
        return (f"torch.compile of the model ({'--compile' if args.compile else f'the default for --method {args.method}'}) "
                f"needs a C++ compiler (g++ or clang++) on PATH, none found: install one, or pass --eager")
    return None


def build_learner(args: Args, dims: dict):
    """The model (seeded), the centralised critic (--critic central) and the optimiser over both; the model's
    forward compiled where compiles(args). -> (model config, model, critic or None, optimizer)"""
    # Seeding (learner side): python, numpy, torch. Rollout seeds derive from (seed, episode index).
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    cfg = model_config(args)
    model = build_model(args.method, dims["obs_dim"], dims["n_actions"], cfg)
    critic = None
    if args.critic == "central":  # MAPPO's centralised value, training time only (learner.py)
        critic = learner.CentralCritic(dims["obs_dim"], cfg.enc_hid_size)
    optimizer = make_optimizer(model, args, critic)
    if compiles(args):  # the module's own forward, compiled: its parameters and state_dict stay as they are
        from torch._inductor import config as inductor_config

        # Random draws (actions, Gumbel noise) from torch's global generator as in eager mode, never from
        # inductor's own: a compiled run samples what the eager one samples, up to float rounding (today's
        # multinomial and exponential_ fall back to eager anyway; this keeps it so if inductor changes).
        inductor_config.fallback_random = True
        model.forward = torch.compile(model.forward)
    return cfg, model, critic, optimizer


INIT_FIELDS = ("enc_hid_size", "gat_num_heads", "gat_num_heads_out", "gat_hid_size", "gat_encoder_out_size",
               "gat_encoder_num_heads", "obs_predictor_hid_size", "comm_passes", "gumbel_temperature", "horizon",
               "use_scheduler")
"""The model_config fields that shape (or, the Gumbel temperature, drive) the weights: --init-from needs them equal."""


def check_init_source(args: Args, dims: dict) -> dict:
    """--init-from: the source must hold a model of this run's method with the same weight shapes (INIT_FIELDS,
    observation size, action count); its CAV count, scenario and learner settings may differ.
    -> the source checkpoint; RunError otherwise."""
    source = load_checkpoint(args.init_from)
    if source.get("method") != args.method:
        raise RunError(f"--init-from {args.init_from} holds a model of --method {source.get('method')}; this run "
                       f"trains --method {args.method}: give a run of the same method")
    want, have = dataclasses.asdict(model_config(args)), source.get("model_config", {})
    differ = [f"{k} ({have.get(k)} there, {want[k]} here)" for k in INIT_FIELDS if have.get(k) != want[k]]
    differ += [f"{k} ({source.get(k)} there, {dims[k]} here)" for k in ("obs_dim", "n_actions") if source.get(k) != dims[k]]
    if differ:
        raise RunError(f"--init-from {args.init_from}: its model differs from this run's in {', '.join(differ)}, so "
                       f"its weights do not fit (match --horizon / --no-scheduler; a scenario with the same observation)")
    return source


def restore(ckpt: Optional[dict], init: Optional[dict], args: Args, model, critic, optimizer, envs) -> dict:
    """The run's progress counters: fresh, or the checkpoint's with its weights, optimiser state and RNG states
    restored; the B streams start at the episodes the counters say (exactly where a checkpoint left them).
    init (--init-from, a fresh run only): the weights that start the run, the centralised critic's where it has one."""
    progress = dict(episodes=0, updates=0, env_steps=0, wall_s=0.0, episodes_started=0, stream_episodes=None,
                    lr_anchor=None, comm_lambda=args.comm_cost)
    if init is not None:  # a curriculum's next stage: weights only (check_init_source checked they fit)
        model.load_state_dict(init["model"])
        if critic is not None and "critic" in init:
            critic.load_state_dict(init["critic"])
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        if critic is not None:
            critic.load_state_dict(ckpt["critic"])
        optimizer.load_state_dict(ckpt["optimizer"])
        progress = {**progress, **ckpt["progress"]}
        set_rng_states(ckpt["rng"])
        old_budget = ckpt["config"]["episodes"]
        if args.lr_schedule != "constant" and old_budget != args.episodes:  # a new budget: go on from today's lr
            before = dataclasses.replace(args, episodes=old_budget)
            progress["lr_anchor"] = [progress["episodes"], scheduled_lr(before, progress["episodes"], progress["lr_anchor"])]
    if progress["stream_episodes"] is None:  # a new run (or one of the multi-process trainer): next seeds
        if progress["episodes"]:
            print(f"train.py: note: {args.resume} was trained by the multi-process trainer; it continues with "
                  f"fresh episode seeds from episode {progress['episodes']}", file=sys.stderr)
        envs._episodes_started = progress["episodes"]
        envs.reset()
    else:  # exactly where the checkpoint was: each stream restarts its (unplayed) current episode
        envs.restart(progress["stream_episodes"], progress["episodes_started"])
    return progress


# ----------------------------------------------------------------------------------------------
# Main loop.
# ----------------------------------------------------------------------------------------------
def announce_compiling(args: Args) -> None:
    """One stderr line before a slow first start: numba compiling the engine, torch.compile the model."""
    if args.backend == "engine":
        import engine

        if not engine.compiled_cache_exists():
            print("train.py: compiling the engine (numba), once per machine, about 35 s; later runs start in seconds",
                  file=sys.stderr, flush=True)
    if compiles(args) and not compile_disabled():
        print(f"train.py: the first update compiles the model (torch.compile{'' if args.compile else f', the default for {args.method}'}; "
              f"--eager skips it): a minute or two the first time on a machine, seconds once PyTorch's cache holds it",
              file=sys.stderr, flush=True)


def learn(update_rule, model, critic, optimizer, rollout: dict, reward_type: str, args: Args, progress: dict,
          max_steps: int) -> tuple[dict, float, float]:
    """Step 2 of an update: this update's lr, entropy weight and link price, then its update rule (learner.py:
    one A2C step on the whole rollout, Eq. 7 + Eq. 6, or PPO's epochs over it). -> (losses, grad_norm, lr)"""
    lr = scheduled_lr(args, progress["episodes"], progress["lr_anchor"])
    for group in optimizer.param_groups:
        group["lr"] = lr
    price = progress["comm_lambda"]  # the price on links this update pays: --comm-cost, or dual ascent's
    update_args = dataclasses.replace(args, entropy_coeff=scheduled_entropy_coeff(args, progress["episodes"]),
                                      **({} if args.comm_target is None else {"comm_cost": price}))
    if progress["updates"] < args.critic_warmup:  # the critic alone, the actor still
        update_rule = learner.critic_warmup_update
    losses, grad_norm = update_rule(model, critic, optimizer, rollout, reward_type, update_args,
                                    progress["updates"] + 1, max_steps)
    losses["entropy_coeff"] = update_args.entropy_coeff  # logged: --entropy-schedule's weight of this update
    if "comm_price" in losses:
        losses["comm_lambda"] = price
        if args.comm_target is not None:  # dual ascent on "density <= RHO", for the next update
            progress["comm_lambda"] = adapt_price(price, float(losses["comm_price"]), args)
    return losses, grad_norm, lr


def show_progress(bar, progress: dict, args: Args, episodes: list, recent: deque, seconds: float) -> None:
    """The live progress bar: episodes so far, this update's speed, the last 100 episodes' arrival, collisions and
    return."""
    recent.extend(episodes)
    bar.update(min(progress["episodes"], args.episodes) - bar.n)
    bar.set_postfix({"ep/s": f"{len(episodes) / seconds:.1f}",
                     "arrive%": f"{100 * np.mean([m['arrived_all'] for m in recent]):.0f}",
                     "collide%": f"{100 * np.mean([m['collided'] for m in recent]):.0f}",
                     "return": f"{np.mean([m['team_return'] for m in recent]):.2f}"})


def saved_state(run_dir: str) -> Optional[str]:
    """The file a --resume of this folder starts from (None before the first checkpoint), for the stop messages."""
    path = resume_file(run_dir)
    return path if os.path.exists(path) else None


def train(args: Args, explicit: frozenset = frozenset()) -> int:
    """Run (or continue) one training run; returns the process exit code."""
    import env as env_module
    from tqdm import tqdm

    try:
        args, ckpt, init, run_dir, dims = open_run(args, explicit)
        problem = compile_problem(args)
        if problem:
            raise RunError(problem)
    except ValueError as err:  # RunError, DamagedRun, a --resume conflict, an unsupported CAV count, no compiler
        print(f"train.py: error: {err}", file=sys.stderr)
        return EXIT_BAD_ARGS
    torch.set_num_threads(args.learner_threads or available_cores())
    stop = _StopRequest()  # Ctrl-C and `kill` / a scheduler's stop: the same clean path
    previous_handlers = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    cfg, model, critic, optimizer = build_learner(args, dims)
    reward_type = model.reward_type if args.reward == "method" else args.reward
    max_steps = env_module.SCENARIOS[args.scenario]["max_steps"]
    update_rule = ppo_update if args.algo == "ppo" else a2c_update
    announce_compiling(args)
    envs = make_envs(args)  # the B streams; every update starts each one at a fresh episode
    progress = restore(ckpt, init, args, model, critic, optimizer, envs)
    config = {"args": dataclasses.asdict(args), "model_config": dataclasses.asdict(cfg), **dims,
              "model_class": ".".join(METHODS[args.method]), "reward_type": reward_type, "torch": torch.__version__}
    log = ProgressLog(run_dir, args, config, ckpt, progress)

    def run_state() -> dict:  # what resume.pt holds; checkpoint.pt gets its policy_checkpoint (save_run)
        return {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "config": dataclasses.asdict(args),
                **({} if critic is None else {"critic": critic.state_dict()}),
                "model_config": dataclasses.asdict(cfg), "method": args.method, **dims, "episodes": progress["episodes"],
                "progress": {k: (list(v) if isinstance(v, list) else v) for k, v in progress.items()}, "rng": rng_states(),
                "progress_log": log.state()}

    recent = deque(maxlen=100)  # episode metrics for the live progress bar
    bar = tqdm(total=args.episodes, initial=min(progress["episodes"], args.episodes), unit="ep", dynamic_ncols=True,
               desc=f"{args.scenario}/{args.method}/s{args.seed}")
    start, start_wall = time.time(), progress["wall_s"]
    saved_episodes, in_update, status = progress["episodes"], False, 0
    try:
        while progress["episodes"] < args.episodes:
            # 1. Collect: the B streams in lockstep, whole episodes until each has batch_size steps.
            t0, in_update = time.time(), True
            model.train()
            update_seed = np.random.SeedSequence([args.seed, UPDATE_WORD, progress["updates"]]).generate_state(1)[0]
            torch.manual_seed(int(update_seed))  # this update's sampling (actions, Gumbel noise, channel)
            # (PPO replays the rollout with gradients later; A2C differentiates the collection itself)
            with torch.no_grad() if args.algo == "ppo" else contextlib.nullcontext():
                rollout = collect_rollout(envs, model, args.batch_size)
            episodes = rollout["episodes"]
            t1 = time.time()

            # 2. Learn: one A2C step on the whole rollout (Eq. 7 + Eq. 6), or PPO's epochs over it.
            losses, grad_norm, lr = learn(update_rule, model, critic, optimizer, rollout, reward_type, args, progress,
                                          max_steps)
            progress.update(updates=progress["updates"] + 1, episodes=progress["episodes"] + len(episodes),
                            env_steps=progress["env_steps"] + rollout["env_steps"],
                            stream_episodes=envs.episode_index.tolist(),  # each stream's next, unplayed episode
                            episodes_started=int(envs._episodes_started), wall_s=start_wall + time.time() - start)
            t2 = time.time()

            # 3. Log: progress.csv (one row per interval), TensorBoard scalars, progress bar.
            log.add(update_row(progress, rollout, losses, grad_norm, lr, (t0, t1, t2)),
                    last=progress["episodes"] >= args.episodes)
            del rollout, losses  # the rollout's autograd graph
            in_update = False  # only now is the update complete, logs included: a checkpoint may record it
            stop.check()
            show_progress(bar, progress, args, episodes, recent, t2 - t0)

            # 4. Checkpoint every `checkpoint_every` episodes: resume.pt, then the policy-only checkpoint.pt.
            if progress["episodes"] // args.checkpoint_every > saved_episodes // args.checkpoint_every:
                save_run(run_dir, run_state())
                saved_episodes = progress["episodes"]
        save_run(run_dir, run_state())
    except NonFiniteLoss as err:
        bar.close()
        print(f"\ntrain.py: stopping: {err}. The model was not updated; the last good checkpoint "
              f"({saved_state(run_dir) or 'none written yet'}) is kept. Try a lower --lr or --max-grad-norm.",
              file=sys.stderr)
        status = EXIT_NONFINITE
    except KeyboardInterrupt:
        bar.close()
        if not in_update:  # between updates the state is consistent: save it so --resume continues from here
            save_run(run_dir, run_state())
            saved_episodes = progress["episodes"]
        # A second signal mid-update leaves `progress` ahead of the file: name what --resume will really start from.
        saved = saved_state(run_dir)
        held = f"checkpoint {saved} holds {saved_episodes} episodes" if saved else "no checkpoint written yet"
        print(f"\ntrain.py: interrupted at {progress['episodes']} episodes; {held} "
              f"(continue with --resume {run_dir})", file=sys.stderr)
        status = EXIT_INTERRUPTED
    finally:
        bar.close()
        for sig, handler in previous_handlers.items():
            signal.signal(sig, handler)
        log.close()
    if status == 0:
        print(f"done: {progress['episodes']} episodes, {progress['env_steps']} env steps in {progress['wall_s']:.0f} s; "
              f"run folder {run_dir}")
    return status


def main(argv=None) -> int:
    args, explicit = parse_args(argv)
    return train(args, explicit)


if __name__ == "__main__":
    sys.exit(main())
