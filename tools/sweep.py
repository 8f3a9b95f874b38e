"""All the training runs of one of the paper's tables (or figures) in one command, resumable.

    python -m tools.sweep table1                      # Table I + Figs. 4-5: 5 methods x 4 scenario columns x 3 seeds
    python -m tools.sweep table2 --episodes 20000     # Table II + Fig. 6b: IntNet and IC3Net, 2..10 CAVs
    python -m tools.sweep table3                      # Table III: IntNet with and without the scheduler
    python -m tools.sweep fig8                        # Fig. 8: IntNet on the merge, H = 1..6
    python -m tools.sweep all --dry-run               # print every train.py command and what it would do
    python -m tools.sweep table1 --address auto       # fan the runs out over a running Ray cluster
    python -m tools.sweep table1 --only 'intersection__*,merge__*'   # some runs (globs on folder names), glob by glob
    python -m tools.sweep table1 table3                # several tables, in this order (shared runs once)
    python -m tools.sweep coordination --seeds 0 --episodes 30000 --out runs/coordination   # docs/coordination.md

Each run is one `python train.py ...` process, the exact command docs/reproducing.md gives for that table,
with `--learner-threads 1` (one core per run). A run whose folder already holds a checkpoint is
continued with `--resume` (exact, see train.py) up to the budget, and a run that has reached it is
skipped, so a sweep that was stopped (a killed job, a Ctrl-C, a crash) is finished by running
the same command again. Runs shared between tables are one run folder (Table I's intersection
IntNet and IC3Net runs are Table II's 4-CAV cells, the IntNet one also Table III's "Scheduler" row;
Table I's merge IntNet run is Fig. 8's H = 2). `--train-flags` become part of every run's flags,
so a run's folder name follows them as train.py names it (e.g. --reward individual -> -rindividual).

Where the runs execute:
- Ray installed (`pip install "ray[default]"`, an optional extra, not in requirements.txt): each run
  is a Ray task that asks for `--cpus-per-run` CPUs. Without `--address` Ray starts on this machine
  and uses its cores (so 2 runs at a time on 2 cores); with `--address auto` or `--address
  HOST:PORT` it joins an existing cluster (`ray start --head` on one machine, `ray start
  --address ...` on the others) and the runs spread over every node. On a cluster, `--out` must
  be a folder that every node sees at the same path (NFS or similar) and every node needs this
  repository and its requirements at the same path: the tasks run train.py where they land.
- Ray not installed, or `--no-ray`: the runs go one after another in this process's machine.

Stopping: Ctrl-C (or killing sweep.py) stops its runs. Without Ray each run gets the Ctrl-C and
writes its checkpoint; on Ray a run may be killed with its worker and then continues from its last
periodic checkpoint (every 500 episodes by default), losing at most those episodes.

Then `python evaluate.py --runs <out>` fills the tables from the run folders. `--collect DIR` (run
nothing) copies every finished run's small files (config.json, progress.csv, the final checkpoint.pt
and commands.txt: the train.py commands the sweep ran, from its log; evaluate.py's cached
evaluations, eval_*.json, when there are any) into DIR/<run>/, the folder set this repository
commits (results/runs); TensorBoard events and progress bars stay behind.
"""

from __future__ import annotations

import argparse
import fnmatch
import functools
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from typing import Optional
from dataclasses import dataclass

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository root
if ROOT not in sys.path:  # `python tools/sweep.py` works as well as `python -m tools.sweep`
    sys.path.insert(0, ROOT)

HERE = ROOT
METHODS = ("nocomm", "ic3net", "commnet", "magic", "intnet")  # Table I's row order
TABLE1_SCENARIOS = ("highway", "intersection", "merge", "highway-far")  # highway-far: this project's extra column
TABLE2_CAVS = (2, 4, 6, 8, 10)
FIG8_HORIZONS = (1, 2, 3, 4, 5, 6)
PAPER_EPISODES = 100_000  # §IV: IntNet reaches high success by 100k episodes (the baselines need about 200k)
TABLES = ("table1", "table2", "table3", "fig8")
EXPERIMENTS = ("coordination", "bandwidth")  # not tables of the paper: docs/coordination.md, docs/bandwidth.md
BANDWIDTH_PRICES = (1e-4, 3e-4, 1e-3, 3e-3)
"""--comm-cost values of the bandwidth sweep (docs/bandwidth.md); 0, the paper's scheduler, is Table III's run"""
BANDWIDTH_TARGETS = ((0.4, 3e-4),)
"""(--comm-target, --comm-target-step) of the bandwidth sweep: a density target met by dual ascent on the price"""
PPO = ("--algo", "ppo", "--gae-lambda", "0.95", "--optimizer", "adam", "--lr", "3e-4", "--batch-size", "50",
       "--ppo-minibatches", "2", "--entropy-coeff", "0.01", "--value-coeff", "0.5", "--max-grad-norm", "0.5")
COORDINATION = {
    # candidate -> train.py flags beside --scenario intersection --method nocomm (docs/coordination.md)
    "a2c": (),
    "a2c-gae0.95": ("--gae-lambda", "0.95"),
    "a2c-central": ("--critic", "central"),
    "a2c-central-gae0.95": ("--critic", "central", "--gae-lambda", "0.95"),
    "a2c-individual": ("--reward", "individual"),
    "a2c-batch100": ("--batch-size", "100"),
    "a2c-entropy0": ("--entropy-coeff", "0"),
    "ppo": PPO,
    "ppo-central": PPO + ("--critic", "central"),
    "ppo-central-lr1e-3-batch100": ("--algo", "ppo", "--critic", "central", "--gae-lambda", "0.95", "--optimizer", "adam",
                                    "--lr", "1e-3", "--batch-size", "100", "--ppo-minibatches", "4", "--entropy-coeff",
                                    "0.01", "--value-coeff", "0.5", "--max-grad-norm", "0.5"),
}


@dataclass(frozen=True)
class Run:
    """One training run: the flags that define it (train.py's) and its folder under --out."""

    flags: tuple

    @functools.cached_property
    def name(self) -> str:
        """train.py's default run folder name for these flags (train.default_run_name); parsed once per run."""
        import env
        import train

        args, _ = train.parse_args(list(self.flags))
        return args.run_name or train.default_run_name(args, env.SCENARIOS[args.scenario]["n_cavs"])


def table_runs(table: str, seeds) -> list[Run]:
    """The runs of one table, as docs/reproducing.md lists them."""
    runs = []
    for s in seeds:
        seed = ("--seed", str(s))
        if table == "table1":
            runs += [Run(("--scenario", sc, "--method", m) + seed) for sc in TABLE1_SCENARIOS for m in METHODS]
        elif table == "table2":
            runs += [Run(("--scenario", "intersection", "--method", m) + (() if n == 4 else ("--n-agents", str(n))) + seed)
                     for m in ("intnet", "ic3net") for n in TABLE2_CAVS]
        elif table == "table3":
            runs += [Run(("--scenario", "intersection", "--method", "intnet") + extra + seed) for extra in ((), ("--no-scheduler",))]
        elif table == "coordination":  # one folder per candidate: several share train.py's default name
            runs += [Run(("--scenario", "intersection", "--method", "nocomm") + flags + seed
                         + ("--run-name", f"intersection__nocomm-{name}__{s}"))
                     for name, flags in COORDINATION.items()]
        elif table == "bandwidth":  # success vs density: No-Comm (0), IntNet at each price, no scheduler (1)
            base = ("--scenario", "intersection", "--method")
            runs += [Run(base + ("nocomm",) + seed), Run(base + ("intnet",) + seed),
                     Run(base + ("intnet", "--no-scheduler") + seed)]
            runs += [Run(base + ("intnet", "--comm-cost", f"{cost:g}") + seed) for cost in BANDWIDTH_PRICES]
            runs += [Run(base + ("intnet", "--comm-target", f"{rho:g}", "--comm-target-step", f"{step:g}") + seed)
                     for rho, step in BANDWIDTH_TARGETS]
        elif table == "fig8":
            runs += [Run(("--scenario", "merge", "--method", "intnet") + (() if h == 2 else ("--horizon", str(h))) + seed)
                     for h in FIG8_HORIZONS]
        else:
            raise ValueError(f"unknown table {table!r}; valid: {', '.join(TABLES + EXPERIMENTS)} or all")
    return runs


def episodes_done(run_dir: str) -> int:
    """Training episodes a run folder's checkpoint holds (0 without one)."""
    path = os.path.join(run_dir, "checkpoint.pt")
    if not os.path.exists(path):
        return 0
    import runfolder

    return int(runfolder.load_checkpoint(path)["episodes"])


def command(run: Run, out: str, episodes: int, compile: bool = False) -> tuple[list[str], str]:
    """(train.py argv, what it does) for a run: start it, continue it, or nothing when it is done.
    A folder without a checkpoint (a run killed before its first one) is started afresh: train.py
    only refuses folders that hold a checkpoint. compile: --compile on either command (train.py's
    torch.compile, a property of the process, not of the run: the folder name stays)."""
    run_dir = os.path.join(out, run.name)
    done = episodes_done(run_dir)
    speed = ["--compile"] if compile else []
    if done >= episodes:
        return [], f"done ({done:,} episodes)"
    if done > 0:
        return ([sys.executable, "train.py", "--resume", run_dir, "--episodes", str(episodes), *speed],
                f"resume at {done:,} -> {episodes:,} episodes")
    what = "restart (no checkpoint yet)" if os.path.exists(run_dir) else "start"
    return ([sys.executable, "train.py", *run.flags, "--episodes", str(episodes), "--out", out,
             "--learner-threads", "1", *speed], f"{what} -> {episodes:,} episodes")


COLLECTED = ("config.json", "progress.csv", "checkpoint.pt")


def cached_evaluations(run_dir: str) -> tuple[dict, list]:
    """evaluate.py's cached evaluations (eval_*.json) in a run folder, split by whether they were computed
    from its checkpoint.pt as it is now: ({name: cached result}, [names of stale caches])."""
    import evaluate

    digest = evaluate.checkpoint_digest(os.path.join(run_dir, "checkpoint.pt"))
    current, stale = {}, []
    for name in sorted(n for n in os.listdir(run_dir) if fnmatch.fnmatch(n, "eval_*.json")):
        with open(os.path.join(run_dir, name)) as fh:
            cached = json.load(fh)
        if evaluate.cache_matches(cached, digest):
            current[name] = cached
        else:
            stale.append(name)
    return current, stale


def only_globs(only: str) -> list[str]:
    """--only's comma-separated globs on run folder names."""
    return [g.strip() for g in only.split(",") if g.strip()]


def slim_run(run_dir: str) -> str:
    """Replace a run folder's checkpoint.pt by its policy-only form (runfolder.policy_checkpoint: no optimiser or
    RNG state, about half the bytes), checked bitwise, and re-key the cached evaluations of the full checkpoint to
    the new file's digest, so nothing is evaluated again (tools/thin_progress.slim_checkpoint). -> one line."""
    from tools import thin_progress

    return thin_progress.slim_checkpoint(run_dir)


def collect(run: Run, out: str, dest: str, episodes: int) -> str:
    """Copy a finished run's small files from out/<run> to dest/<run> (what it did, as one line).
    commands.txt gets the "$ train.py ..." lines of the sweep's log, the exact commands that trained it."""
    src, dst = os.path.join(out, run.name), os.path.join(dest, run.name)
    done = episodes_done(src)
    if done < episodes:
        return f"not finished ({done:,} of {episodes:,} episodes): not collected"
    os.makedirs(dst, exist_ok=True)
    # evaluate.py's caches, those of this checkpoint only: one evaluated at 40k, before the run went on
    # to 100k, is stale and stays behind (an older copy of it in dst goes too)
    cached, stale = cached_evaluations(src)
    for name in COLLECTED + tuple(cached):
        shutil.copy2(os.path.join(src, name), os.path.join(dst, name))
    for name in stale:
        if os.path.exists(os.path.join(dst, name)):
            os.remove(os.path.join(dst, name))
    log = os.path.join(out, run.name + ".log")
    commands = []
    if os.path.exists(log):
        with open(log, errors="replace", newline="") as fh:
            # anywhere in the log: a run killed mid-bar leaves no newline, so the next "$ " follows its bar
            commands = [m.group(1).strip() for m in re.finditer(r"\$ (\S+ train\.py [^\r\n]*)", fh.read())]
    starts = [i for i, c in enumerate(commands) if "--resume" not in c]
    commands = commands[starts[-1]:] if starts else commands  # a restarted folder: from its last start on
    with open(os.path.join(dst, "commands.txt"), "w") as fh:
        if not starts:  # started by hand before the sweep: its settings are the args in config.json
            fh.write("# started outside sweep.py (its flags are the args in config.json)"
                     + ("; continued with:\n" if commands else "; no sweep log\n"))
        fh.write("".join(c.replace(sys.executable, "python").replace(HERE + os.sep, "") + "\n" for c in commands))
    left = f", {len(stale)} stale eval cache(s) left behind" if stale else ""
    return f"collected ({done:,} episodes, {len(commands)} command(s){left}) -> {dst}"


def _child_signals() -> None:
    """In the train.py child, before it starts: Ray's workers run with SIGINT blocked, which a child
    would inherit (it would never see a Ctrl-C), so SIGINT and SIGTERM are unblocked and set back to
    their defaults; and on Linux the child gets SIGTERM when its parent (the sweep, or the Ray worker)
    dies, which train.py answers like Ctrl-C: it writes its checkpoint and exits. Where Ray kills a
    worker's whole process group instead, the run keeps its last periodic checkpoint (train.py writes
    them atomically, every --checkpoint-every episodes). Either way a stopped sweep leaves no run
    behind, and the same command continues every run from its checkpoint."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG = 1


def run_one(argv: list[str], log_path: str, stop_file: Optional[str] = None) -> tuple[int, float]:
    """Run one train.py process (its progress bar and messages go to log_path). -> (exit code, seconds)

    stop_file (on Ray): a path in the runs' folder that the sweep's driver creates when it is stopped
    (Ctrl-C, SIGTERM). Polled every few seconds: a run not yet started then returns at once (exit
    code STOPPED), a running one is stopped the clean way, SIGTERM to train.py, which writes its
    checkpoint and exits. A file, not a Ray call: a task blocked in ray.get gives its CPU back to
    Ray, which would start one run too many; and the runs' folder is shared by every node anyway
    (the sweep reads the checkpoints there)."""
    start = time.time()
    stopped = (lambda: os.path.exists(stop_file)) if stop_file else (lambda: False)
    if stopped():
        return STOPPED, 0.0
    with open(log_path, "a") as log:
        log.write(("\n" if log.tell() else "") + "$ " + shlex.join(argv) + "\n")  # on a line of its own
        log.flush()
        child = subprocess.Popen(argv, cwd=HERE, stdout=log, stderr=subprocess.STDOUT, preexec_fn=_child_signals)
        while True:
            try:
                rc = child.wait(timeout=2.0)
                break
            except subprocess.TimeoutExpired:
                if stopped():
                    child.send_signal(signal.SIGTERM)
                    rc = child.wait()
                    break
    return rc, time.time() - start


STOPPED = 130  # exit code of a run that a stopped sweep did not start, or stopped: train.EXIT_INTERRUPTED, spelled
# out here so that sweep.py imports train (and torch) only when it needs it (tests/test_sweep.py checks the two agree)
STOP_FILE = ".sweep-stop"  # in the runs' folder, while a stopped sweep's runs write their checkpoints


def have_ray() -> bool:
    """Whether Ray is installed (found, not imported: a dry run or a bad flag should not pay Ray's import)."""
    import importlib.util

    return importlib.util.find_spec("ray") is not None


def run_all(todo: list[tuple[str, list[str], str]], use_ray: bool, address, cpus_per_run: float,
            out: str = ".") -> dict:
    """Run (name, argv, log) triples; -> {name: (exit code, seconds)}. Ctrl-C or SIGTERM stops every
    run (each writes its checkpoint) and raises KeyboardInterrupt."""
    from tqdm import tqdm

    results = {}
    bar = tqdm(total=len(todo), desc="runs", unit="run")
    if not use_ray:
        for name, argv, log in todo:
            bar.set_postfix_str(name)
            results[name] = run_one(argv, log)
            bar.update()
        bar.close()
        return results
    import ray

    ray.init(address=address, include_dashboard=False, log_to_driver=False,
             **({} if address else {"num_cpus": max(os.cpu_count() or 1, 1)}))
    remote = ray.remote(num_cpus=cpus_per_run)(run_one)
    stop_file = os.path.join(out, STOP_FILE)
    if os.path.exists(stop_file):  # left by an earlier sweep that was stopped
        os.remove(stop_file)
    pending = {remote.remote(argv, log, stop_file): name for name, argv, log in todo}

    def stop(signum, frame):  # SIGTERM (kill, a scheduler) ends the sweep the way Ctrl-C does
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        while pending:
            # a short wait, so that a signal reaches this loop (Python runs its handlers between waits)
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in ready:
                name = pending.pop(ref)
                try:
                    results[name] = ray.get(ref)
                except Exception as err:  # the task itself failed (a node lost, ...): report it, go on
                    print(f"{name}: Ray task failed: {err}", file=sys.stderr)
                    results[name] = (-1, 0.0)
                bar.set_postfix_str(name)
                bar.update()
    except KeyboardInterrupt:
        # Nothing new starts: the stop file makes every run_one return or SIGTERM its train.py, which
        # writes its checkpoint; the same command continues them.
        bar.close()
        print(f"\nsweep.py: stopping: {len(pending)} run(s) not finished; running ones write their checkpoints. "
              f"Run the same command again to continue them.", file=sys.stderr)
        open(stop_file, "w").close()  # runs not started return at once; running ones get SIGTERM
        ray.wait(list(pending), num_returns=len(pending), timeout=300)  # until they have written their checkpoints
        ray.shutdown()
        os.remove(stop_file)
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
    bar.close()
    ray.shutdown()
    return results


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("table", nargs="*", metavar="{" + ",".join(TABLES + EXPERIMENTS + ("all",)) + "}",
                        help="which tables' runs, in this order (all = every table's; a run shared by two is run once); "
                             "not tables of the paper: coordination, the learner candidates of docs/coordination.md; "
                             "bandwidth, IntNet at each price on links of BANDWIDTH_PRICES and density target of "
                             "BANDWIDTH_TARGETS, with its end points "
                             "(docs/bandwidth.md)")
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated run seeds (the paper: three) (default: 0,1,2)")
    parser.add_argument("--episodes", type=int, default=PAPER_EPISODES,
                        help=f"training budget of every run, in episodes (default: the paper's {PAPER_EPISODES:,})")
    parser.add_argument("--out", default="runs", help="parent folder of the run folders (default: runs)")
    parser.add_argument("--address", default=None,
                        help="Ray cluster to join (auto, or HOST:PORT); default: Ray on this machine's cores")
    parser.add_argument("--cpus-per-run", type=float, default=1.0, help="CPUs each Ray task asks for (default: 1)")
    parser.add_argument("--no-ray", action="store_true", help="run one after another even when Ray is installed")
    parser.add_argument("--dry-run", action="store_true", help="print each run's command and what it would do, run nothing")
    parser.add_argument("--only", default="",
                        help="comma-separated globs on run folder names: run only the matching runs, glob by glob, "
                             "each glob's in table order (e.g. 'intersection__*,merge__*' or '*__intnet__*'); "
                             "default: every run")
    parser.add_argument("--collect", default=None, metavar="DIR",
                        help="run nothing: copy each finished run's config.json, progress.csv, checkpoint.pt and "
                             "commands.txt into DIR/<run> (e.g. results/runs, the folders this repository commits)")
    parser.add_argument("--slim", default=None, metavar="DIR",
                        help="run nothing, name no table: make every run folder under DIR (those matching --only) "
                             "policy-only (checkpoint.pt without optimiser or RNG state, half the bytes; cached "
                             "evaluations re-keyed), as results/bandwidth/runs is kept; such a run evaluates but no "
                             "longer resumes")
    parser.add_argument("--compile", action="store_true",
                        help="pass --compile (torch.compile of the model) to every train.py command, starts and "
                             "resumes, whatever the method (IntNet and MAGIC compile without it: train.py's default); "
                             "not part of a run or its folder name")
    parser.add_argument("--train-flags", default="",
                        help="extra train.py flags for runs that start, one string (write a single flag as "
                             "--train-flags=--table-v; several: --train-flags '--backend highway-env --table-v')")
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        parser.error(f"--seeds must be comma-separated integers, got {args.seeds!r}")
    if not seeds:
        parser.error("--seeds is empty")
    if args.episodes <= 0:
        parser.error(f"--episodes must be a positive integer, got {args.episodes}")
    if args.cpus_per_run <= 0:
        parser.error(f"--cpus-per-run must be positive, got {args.cpus_per_run}")
    if args.slim:
        if args.table:
            parser.error("--slim DIR names no table: it slims the run folders already under DIR")
        if not os.path.isdir(args.slim):
            parser.error(f"--slim {args.slim}: no such folder (give the folder that holds the run folders, e.g. results/runs)")
        folders = sorted(n for n in os.listdir(args.slim) if os.path.exists(os.path.join(args.slim, n, "checkpoint.pt")))
        globs = only_globs(args.only)
        folders = [n for n in folders if not globs or any(fnmatch.fnmatchcase(n, g) for g in globs)]
        if not folders:
            parser.error(f"--slim {args.slim}: no run folder (with a checkpoint.pt) there"
                         + (f" matches --only {args.only!r}" if globs else ""))
        for name in folders:
            print(f"{name:34s} {slim_run(os.path.join(args.slim, name))}")
        return 0
    if not args.table:
        parser.error(f"name a table ({', '.join(TABLES + EXPERIMENTS)} or all), or --slim DIR")
    unknown = [t for t in args.table if t not in TABLES + EXPERIMENTS + ("all",)]
    if unknown:  # checked here, not by argparse's choices, which refuse an empty list of tables
        parser.error(f"unknown table {', '.join(map(repr, unknown))}; valid: {', '.join(TABLES + EXPERIMENTS)} or all")
    use_ray = have_ray() and not args.no_ray
    if args.address and not have_ray():
        parser.error("--address needs Ray: pip install 'ray[default]'")
    extra = tuple(shlex.split(args.train_flags))
    args.out = os.path.abspath(args.out)  # train.py runs in this folder: resolve the runs' folder once
    import train

    try:  # the extra flags are checked once, as train.py would check them
        train.parse_args(["--scenario", "merge", *extra])
    except SystemExit:
        parser.error(f"--train-flags {args.train_flags!r} is not valid for train.py (see python train.py --help)")

    runs, seen = [], set()
    for table in [t for name in args.table for t in (TABLES if name == "all" else (name,))]:
        for run in table_runs(table, seeds):
            run = Run(run.flags + extra)  # the extra flags are part of the run (and of its folder name)
            if run.name not in seen:
                seen.add(run.name)
                runs.append(run)
    if args.only:
        globs = only_globs(args.only)
        # in the order of the globs, each glob's runs in table order
        unmatched = [g for g in globs if not any(fnmatch.fnmatchcase(run.name, g) for run in runs)]
        if unmatched:  # a typo in one glob must not quietly drop its runs
            parser.error(f"--only: {', '.join(map(repr, unmatched))} matches none of the {len(runs)} run folders of "
                         f"{' '.join(args.table)} (names look like {runs[0].name}; see --dry-run without --only)")
        runs = list({run.name: run for g in globs for run in runs if fnmatch.fnmatchcase(run.name, g)}.values())
    if args.collect:
        for run in runs:
            print(f"{run.name:34s} {collect(run, args.out, os.path.abspath(args.collect), args.episodes)}")
        return 0
    os.makedirs(args.out, exist_ok=True)
    todo = []
    for run in runs:
        argv, what = command(run, args.out, args.episodes, args.compile)
        print(f"{run.name:34s} {what}" + (f"\n    {shlex.join(argv[1:])}" if args.dry_run and argv else ""))
        if argv:
            todo.append((run.name, argv, os.path.join(args.out, run.name + ".log")))
    where = "nothing to run" if not todo else (
        f"{len(todo)} runs on Ray ({args.address or 'this machine'})" if use_ray else f"{len(todo)} runs one after another")
    print(where + (" (dry run)" if args.dry_run else ""))
    if args.dry_run or not todo:
        return 0
    try:
        results = run_all(todo, use_ray, args.address, args.cpus_per_run, args.out)
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: the runs have written their checkpoints
        return STOPPED
    failed = {name: rc for name, (rc, _) in results.items() if rc != 0}
    for name, (rc, seconds) in sorted(results.items()):
        print(f"{name:34s} exit {rc}  {seconds / 60:.1f} min  log: {os.path.join(args.out, name + '.log')}")
    if failed:
        print(f"{len(failed)} run(s) failed: {', '.join(sorted(failed))}; run the same command again to continue them",
              file=sys.stderr)
        return 1
    print(f"all runs done; next: python evaluate.py --runs {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
