"""Benchmarks: throughput figures and ratios against a baseline run in the same process.

    python -m tools.bench env     # env steps/s: this project's env vs stock highway-env + LidarObservation
    python -m tools.bench lidar   # one LiDAR pass: vectorised vs highway-env's LidarObservation, same state
    python -m tools.bench model   # IntNet forward+backward agent-steps/s on a 200-step rollout batch
    python -m tools.bench gemm    # float32 matrix-product GFLOP/s of one thread, at the shapes of IntNet's step
    python -m tools.bench train   # training env steps/s (learning included), engine vs highway-env backend
    python -m tools.bench compile # train.py --compile vs eager (--variants: inductor's options), IntNet, from one checkpoint
    python -m tools.bench split   # ms per lockstep step: forward, engine, update; --variants as compile (REV:NAME too)
    python -m tools.bench profile # where a training update's time goes (cProfile: collect, forward's parts, backward)
    python -m tools.bench engine  # engine.py vs env.py env steps/s per core, random actions, B = 256
    python -m tools.bench parity  # engine.py vs env.py step by step: 200 episodes per scenario and policy
    python -m tools.bench evaluate  # test episodes/s of committed runs: env.py one by one vs one engine batch

Machines are shared and noisy: each figure is the median of several repeats, and only ratios
measured in one run should be compared. These are benchmarks, not tests.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository root
if ROOT not in sys.path:  # `python tools/bench.py` works as well as `python -m tools.bench`
    sys.path.insert(0, ROOT)

import numpy as np


def _median_rate(fn, repeats: int) -> float:
    """Median over `repeats` of fn() -> (count, seconds)."""
    rates = []
    for _ in range(repeats):
        count, seconds = fn()
        rates.append(count / seconds)
    return statistics.median(rates)


# ------------------------------------------------------------------------------------- env
def _stock_env(scenario: str):
    """Stock highway-env on the same configuration, with highway-env's LidarObservation.

    highway and intersection: highway-env's own (multi-agent) env classes, configured like
    Table IV. merge: stock MergeEnv creates a single controlled vehicle (it cannot host 3 CAVs),
    so its figure is for 1 LiDAR observer and is marked as such.
    """
    from highway_env.envs.highway_env import HighwayEnv
    from highway_env.envs.intersection_env import MultiAgentIntersectionEnv
    from highway_env.envs.merge_env import MergeEnv

    from env import LIDAR_RANGE, LIDAR_RAYS, SCENARIOS

    table = SCENARIOS[scenario]
    lidar = {"type": "LidarObservation", "cells": LIDAR_RAYS, "maximum_range": LIDAR_RANGE}
    meta = {"type": "DiscreteMetaAction", "target_speeds": list(np.linspace(*table["speed_range"], 3))}
    common = {
        "simulation_frequency": table["simulation_frequency"],
        "policy_frequency": 1,
        "duration": table["max_steps"],
    }
    if scenario == "merge":
        return MergeEnv(config={**common, "observation": lidar, "action": meta}), 1
    multi = {
        **common,
        "controlled_vehicles": table["n_cavs"],
        "observation": {"type": "MultiAgentObservation", "observation_config": lidar},
        "action": {"type": "MultiAgentAction", "action_config": meta},
    }
    if scenario == "highway":
        return HighwayEnv(config={**multi, "vehicles_count": table["n_hdvs"], "lanes_count": 4}), table["n_cavs"]
    multi["action"]["action_config"]["lateral"] = True
    return MultiAgentIntersectionEnv(
        config={**multi, "initial_vehicle_count": table["n_hdvs"] + 1, "spawn_probability": 0.0}
    ), table["n_cavs"]


def _steps_per_second(step_fn, reset_fn, n_steps: int):
    """Run n_steps random-action steps (resets included in the time); -> (steps, seconds)."""
    rng = np.random.default_rng(0)
    reset_fn(0)
    start = time.perf_counter()
    episodes = 1
    for _ in range(n_steps):
        if step_fn(rng):
            reset_fn(episodes)
            episodes += 1
    return n_steps, time.perf_counter() - start


def _random_env_step(env):
    """One env.py step with uniform random actions -> (rng -> episode over?), for _steps_per_second."""
    def step(rng):
        env.step({a: int(rng.integers(5)) for a in env.agents})
        return not env.agents
    return step


def bench_env(n_steps: int, repeats: int) -> None:
    from env import SCENARIOS, make_env

    print(f"env steps/s, random actions, resets included; median of {repeats} x {n_steps} steps")
    print(f"{'scenario':<14}{'this env':>10}{'stock':>10}{'ratio':>8}  stock configuration")
    for scenario in SCENARIOS:
        env = make_env(scenario)
        ours = _random_env_step(env)
        stock, n_observers = _stock_env(scenario)

        def theirs(rng, stock=stock, n=n_observers):
            action = tuple(int(a) for a in rng.integers(5, size=n)) if n > 1 or scenario != "merge" else int(rng.integers(5))
            _, _, terminated, truncated, _ = stock.step(action)
            return terminated or truncated

        rate_ours = _median_rate(lambda: _steps_per_second(ours, lambda s: env.reset(seed=s), n_steps), repeats)
        rate_stock = _median_rate(lambda: _steps_per_second(theirs, lambda s: stock.reset(seed=s), n_steps), repeats)
        note = "stock MergeEnv: 1 controlled vehicle only" if scenario == "merge" else "same counts"
        print(f"{scenario:<14}{rate_ours:>10.1f}{rate_stock:>10.1f}{rate_ours / rate_stock:>7.2f}x  {note}")


def bench_lidar(n_states: int, repeats: int) -> None:
    """LiDAR alone: vectorised (all agents at once) vs LidarObservation (one agent at a time)."""
    from highway_env.envs.common.observation import LidarObservation

    from env import LIDAR_RANGE, LIDAR_RAYS, SCENARIOS, make_env

    print(f"LiDAR passes/s over all CAVs of a state (world frame); median of {repeats} x {n_states} states")
    print(f"{'scenario':<14}{'vectorised':>12}{'stock':>10}{'ratio':>8}")
    for scenario in SCENARIOS:
        env = make_env(scenario, lidar_frame="world")
        env.reset(seed=0)
        for _ in range(2):  # a state with vehicles in motion
            env.step({a: 1 for a in env.agents})
            if not env.agents:
                env.reset(seed=1)
        core = env.core
        active = np.flatnonzero(core.active)
        stock = []
        for i in active:
            observation = LidarObservation(core, cells=LIDAR_RAYS, maximum_range=LIDAR_RANGE)
            observation.observer_vehicle = core.controlled_vehicles[i]
            stock.append(observation)

        def vectorised():
            start = time.perf_counter()
            for _ in range(n_states):
                core.observation_type.lidar(active)
            return n_states, time.perf_counter() - start

        def reference():
            start = time.perf_counter()
            for _ in range(n_states):
                [o.observe() for o in stock]
            return n_states, time.perf_counter() - start

        ours, theirs = _median_rate(vectorised, repeats), _median_rate(reference, repeats)
        print(f"{scenario:<14}{ours:>12.1f}{theirs:>10.1f}{ours / theirs:>7.2f}x")


# ----------------------------------------------------------------------------------- model
def bench_model(repeats: int, episodes: int = 5, steps: int = 40, n_agents: int = 4, obs_dim: int = 133) -> None:
    """Forward + backward of a 200-step rollout batch (5 episodes x 40 steps x 4 agents).

    Table V sizes, one torch thread (as in the learner), random observations with all agents
    active and in range (the densest graph); Eq. (7) + Eq. (6) losses as in train.py.
    """
    import torch

    import baselines
    import intnet

    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = intnet.IntNetConfig()
    methods = {"nocomm": baselines.NoComm, "commnet": baselines.CommNet, "ic3net": baselines.IC3Net,
               "magic": baselines.MAGIC, "intnet": intnet.IntNet}
    obs = torch.rand(steps + 1, episodes, n_agents, obs_dim)
    comm = ~torch.eye(n_agents, dtype=torch.bool).expand(episodes, n_agents, n_agents)
    active = torch.ones(episodes, n_agents, dtype=torch.bool)
    rewards = torch.rand(episodes, steps, n_agents)
    mask = torch.ones(episodes, steps, n_agents)
    agent_steps = episodes * steps * n_agents
    print(f"forward+backward over {episodes} episodes x {steps} steps x {n_agents} agents = "
          f"{episodes * steps} env steps; median of {repeats}; 1 torch thread")
    print(f"{'method':<10}{'agent-steps/s':>15}{'ms/update':>11}{'vs nocomm':>11}")
    rates = {}
    for name, cls in methods.items():
        model = cls(obs_dim, 5, cfg)

        def update(model=model):
            start = time.perf_counter()
            state = model.initial_state(episodes, n_agents)
            log_prob, value, obs_loss = [], [], []
            for t in range(steps):
                out, state = model(obs[t], state, comm, active)
                log_prob.append(out.log_prob)
                value.append(out.value)
                if out.predicted_next_obs is not None:
                    obs_loss.append(intnet.obs_prediction_loss(out.predicted_next_obs, obs[t + 1], active))
            log_prob, value = torch.stack(log_prob, 1), torch.stack(value, 1)
            returns = intnet.discounted_returns(rewards, mask, cfg.gamma)
            loss = intnet.actor_critic_loss(log_prob, value, returns, mask, cfg.value_coeff)
            if obs_loss:
                loss = loss + torch.stack(obs_loss).mean()
            model.zero_grad()
            loss.backward()
            return agent_steps, time.perf_counter() - start

        update()  # warm-up
        rates[name] = _median_rate(update, repeats)
        print(f"{name:<10}{rates[name]:>15.0f}{1000 * agent_steps / rates[name]:>11.0f}"
              f"{rates[name] / rates['nocomm']:>10.2f}x")


# ----------------------------------------------------------------------------------- train
def bench_train(episodes: int, repeats: int, scenario: str = "highway") -> None:
    """Training throughput, learning included, of the one training loop on each simulator.

    Runs the real `train.py` (its default settings, --streams and --batch-size included) in a
    subprocess for `episodes` episodes into a temporary folder, once with --backend highway-env
    (B env.py envs) and once with --backend engine, for IntNet and No-Comm, and reads each
    progress.csv with runfolder.throughput (the first update, which includes start-up and numba's
    compilation, is left out). The process uses every core (torch: one thread per core, the
    default --learner-threads 0; the engine: one core).
    """
    import subprocess
    import tempfile

    import runfolder


    print(f"train.py --scenario {scenario} --episodes {episodes}: env steps/s (learning included) "
          f"and learning's share of wall time; median of {repeats}")
    with tempfile.TemporaryDirectory() as tmp:
        for method in ("intnet", "nocomm"):
            rates = {}
            for backend in ("highway-env", "engine"):
                values, shares = [], []
                for r in range(repeats):
                    name = f"{method}_{backend}_r{r}"
                    subprocess.run(
                        [sys.executable, "train.py", "--scenario", scenario, "--method", method, "--episodes",
                         str(episodes), "--backend", backend, "--out", tmp, "--run-name", name, "--no-tensorboard",
                         "--eager"],
                        check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                    )
                    stats = runfolder.throughput(f"{tmp}/{name}/progress.csv")
                    values.append(stats["env_steps_per_s"])
                    shares.append(stats["learn_fraction"])
                rates[backend] = statistics.median(values)
                print(f"  {method:<7} {backend:<12} {rates[backend]:8.1f} env steps/s, "
                      f"learning {100 * statistics.median(shares):4.1f}% of wall time", flush=True)
            print(f"  {method:<7} engine / highway-env: {rates['engine'] / rates['highway-env']:.1f}x")


# --------------------------------------------------------------------------------- compile
COMPILE_VARIANTS = {
    # name -> (train.py flags, environment variables); every compiled variant is PyTorch's inductor
    "eager": (["--eager"], {}),  # (a revision older than --eager runs eagerly without it)
    "compile": (["--compile"], {}),
    # inductor's C++ wrapper: the compiled graph's kernels are called from C++, not from generated Python
    "compile+cpp-wrapper": (["--compile"], {"TORCHINDUCTOR_CPP_WRAPPER": "1"}),
    # inductor times its own C++ GEMM templates against ATen's (MKL / oneDNN) for every matrix product shape
    "compile+autotune": (["--compile"], {"TORCHINDUCTOR_MAX_AUTOTUNE": "1",
                                         "TORCHINDUCTOR_MAX_AUTOTUNE_GEMM_BACKENDS": "CPP,ATEN"}),
}
"""variants of `python -m tools.bench compile --variants`: how train.py runs, not what it computes (same equations)"""


def bench_compile(episodes: int, scenario: str = "merge", method: str = "intnet", warm: int = 500,
                  variants=("eager", "compile")) -> None:
    """train.py eager and compiled (COMPILE_VARIANTS), from the same checkpoint, on the same episodes;
    ratios against the first variant.

    Trains `warm` episodes eagerly, copies the run folder once per variant, and continues each copy
    for `episodes` more (the first update after the resume, which holds any compilation, is left
    out, and timed apart). All continue from one policy on the same episode seeds, so they play
    nearly the same steps; each prints the median over its updates of the env steps/s (learning
    included), the median collect and learn seconds of an update, and its overall rate. One torch
    thread (--learner-threads 1, as the sweep's runs); PyTorch's compile cache is whatever this
    machine holds (the first update says how long the compile took).

    A variant written REV:NAME runs NAME with the train.py of git revision REV (`git archive REV`,
    unpacked in a temporary folder): the trainer of another version on the same checkpoint, e.g.
    `--variants f21e363:compile,compile` for an earlier main against this checkout. The start is
    trained by the first variant's train.py (an older train.py may not read a newer config): put
    the oldest revision first.
    """
    import csv
    import os
    import shutil
    import subprocess
    import tempfile

    import runfolder


    unknown = [v for v in variants if v.rpartition(":")[2] not in COMPILE_VARIANTS]
    if unknown:
        raise SystemExit(f"tools.bench compile: unknown variant(s) {', '.join(unknown)}; valid: {', '.join(COMPILE_VARIANTS)}, "
                         f"each optionally as REV:NAME (a git revision's train.py)")
    base = [sys.executable, "train.py", "--learner-threads", "1", "--no-tensorboard"]
    print(f"train.py --scenario {scenario} --method {method}: {', '.join(variants)}; {episodes} episodes each, "
          f"continued from one {warm}-episode checkpoint; env steps/s, learning included")
    with tempfile.TemporaryDirectory() as tmp:
        code = _variant_code(variants, tmp)
        # the start, eager, by the first variant's train.py (an older train.py may not read a newer config)
        first = code[variants[0].rpartition(":")[0]]
        subprocess.run(base + ["--scenario", scenario, "--method", method, "--episodes", str(warm), "--out", tmp,
                               "--run-name", "warm"] + _variant_flags(first, "eager")[0],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=first)
        with open(f"{tmp}/warm/progress.csv") as fh:
            warm_updates = len(list(csv.DictReader(fh)))
        rates = {}
        for name in variants:
            rev, _, how = name.rpartition(":")
            flags, env_vars = _variant_flags(code[rev], how)
            folder = f"{tmp}/{name.replace(':', '-')}"
            shutil.copytree(f"{tmp}/warm", folder)
            start = time.perf_counter()
            subprocess.run(base + ["--resume", folder, "--episodes", str(warm + episodes)] + flags,
                           check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           env={**os.environ, **env_vars}, cwd=code[rev])
            total = time.perf_counter() - start
            with open(f"{folder}/progress.csv") as fh:
                rows = list(csv.DictReader(fh))[warm_updates:]
            first_s = float(rows[0]["collect_s"]) + float(rows[0]["learn_s"])
            rest = rows[1:]
            if not rest:
                raise SystemExit(f"tools.bench compile: {name} played a single update; raise --episodes")
            stats = runfolder.throughput(f"{folder}/progress.csv", skip_updates=warm_updates + 1)
            rates[name] = statistics.median(float(r["env_steps_per_s"]) for r in rest)
            collect = statistics.median(float(r["collect_s"]) for r in rest)
            learn = statistics.median(float(r["learn_s"]) for r in rest)
            print(f"  {name:<22} median {rates[name]:7.1f} env steps/s over {len(rest)} updates "
                  f"(collect {collect * 1e3:.0f} ms, learn {learn * 1e3:.0f} ms; overall {stats['env_steps_per_s']:.1f}); "
                  f"first update {first_s:.1f} s; process {total:.0f} s", flush=True)
        for name in variants[1:]:  # ratios against the first variant
            print(f"  {name} / {variants[0]}: {rates[name] / rates[variants[0]]:.2f}x (medians of this run)")


# ---------------------------------------------------------------------------------- engine
def bench_engine(n_steps: int, repeats: int, n_envs: int = 256) -> None:
    """Env steps/s of engine.py (B envs in one process, one core) against env.py (one env), both
    with uniform random actions and their resets included, measured side by side in this run."""
    import engine
    from env import SCENARIOS, make_env

    print(f"env steps/s per core, random actions, resets included; median of {repeats}; "
          f"env.py: {n_steps} steps, engine: B = {n_envs} envs x {max(n_steps // 10, 5)} steps")
    print(f"{'scenario':<14}{'env.py':>10}{'engine':>12}{'ratio':>9}")
    for scenario in SCENARIOS:
        env = make_env(scenario)
        reference = _random_env_step(env)
        batched = engine.BatchedScenario(scenario, n_envs, seed=0)
        batched.reset()
        batched.step(np.ones((n_envs, batched.n_agents), dtype=np.int64))  # compile outside the timing

        def run_engine(batched=batched):
            rng = np.random.default_rng(0)
            steps = max(n_steps // 10, 5)
            start = time.perf_counter()
            for _ in range(steps):
                batched.step(rng.integers(0, 5, size=(n_envs, batched.n_agents)))
            return steps * n_envs, time.perf_counter() - start

        rate_ref = _median_rate(lambda: _steps_per_second(reference, lambda s: env.reset(seed=s), n_steps), repeats)
        rate_engine = _median_rate(run_engine, repeats)
        print(f"{scenario:<14}{rate_ref:>10.1f}{rate_engine:>12.1f}{rate_engine / rate_ref:>8.1f}x")


def bench_evaluate(episodes: int, repeats: int, scenarios=None, methods=None) -> None:
    """Test episodes/s of evaluate.py's two ways to play a run's test episodes, side by side in this run, one
    core: env.py one episode at a time (evaluate.run_episode, what --workers 1 does on the default backend) and
    the engine, all of them as one batch (evaluate.run_episodes_batched, --backend engine). Each committed
    Table I run of seed 0 (results/runs/<scenario>__<method>__0), the same test seeds; it also checks that both
    ways end every episode alike (length, outcome and team return)."""
    import torch

    import engine
    import evaluate
    import runfolder
    import train

    torch.set_num_threads(1)
    scenarios = scenarios or ["intersection", "highway", "merge", "highway-far"]
    methods = methods or list(train.METHODS)
    print(f"test episodes/s, {episodes} episodes (seeds 10**9 + i) per run and repeat, sampled actions, one core; "
          f"median of {repeats}")
    print(f"{'run':<28}{'env.py':>9}{'engine':>10}{'ratio':>9}  same episodes")
    ratios = []
    for scenario in scenarios:
        for method in methods:
            run = {"checkpoint": runfolder.checkpoint_file(f"results/runs/{scenario}__{method}__0")}
            method_name, spec, cfg, state, _ = evaluate.load_run(run)
            env, model = evaluate.build_env_and_model(method_name, {**spec, "backend": "highway-env"}, cfg, state)
            overrides = {k: v for k, v in spec.items() if k != "scenario"}
            played = {}

            def one_by_one():
                start = time.perf_counter()
                played["env.py"] = [evaluate.run_episode(env, model, *train.eval_seeds(i)) for i in range(episodes)]
                return episodes, time.perf_counter() - start

            def batched():
                start = time.perf_counter()
                batch = engine.BatchedScenario(scenario, episodes, **overrides)
                played["engine"] = evaluate.run_episodes_batched(batch, model, list(range(episodes)))
                return episodes, time.perf_counter() - start

            batched()  # numba's compile, outside the timing
            rate_ref, rate_engine = _median_rate(one_by_one, repeats), _median_rate(batched, repeats)
            ref, eng = (evaluate.summarise(played[k], evaluate.Args())["per_episode"] for k in ("env.py", "engine"))
            same = sum(evaluate.same_outcome(a, b) for a, b in zip(ref, eng))
            ratios.append(rate_engine / rate_ref)
            print(f"{scenario + '/' + method:<28}{rate_ref:>9.2f}{rate_engine:>10.1f}{rate_engine / rate_ref:>8.1f}x  "
                  f"{same}/{episodes}")
            env.close()
    print(f"median ratio {statistics.median(ratios):.1f}x")


def bench_parity(episodes: int, scenarios=None, policy_names=None) -> None:
    """engine.compare_episode over `episodes` seeds per scenario and policy: env.py and the engine
    stepped side by side with the same actions; every divergent episode is listed with its cause."""
    import engine
    import rules
    from env import SCENARIOS

    scenarios = scenarios or list(SCENARIOS)
    policy_names = policy_names or ["random", "rule", "constant:SLOWER", "constant:IDLE", "constant:FASTER"]
    print(f"engine.py vs env.py, {episodes} episodes (seeds 0..{episodes - 1}) per scenario and policy; "
          "obs within 1e-5, rewards within 1e-9, flags, comm masks and metrics identical")
    print(f"{'scenario':<14}{'policy':<18}{'episodes':>9}{'steps':>8}{'diverged':>10}")
    for scenario in scenarios:
        batched = engine.BatchedScenario(scenario, 1)
        for name in policy_names:
            policy = rules.make_policy(name, scenario)
            steps, divergences = 0, []
            for seed in range(episodes):
                n, divergence, _ = engine.compare_episode(scenario, seed, policy, engine=batched)
                steps += n
                if divergence is not None:
                    divergences.append(divergence)
            print(f"{scenario:<14}{name:<18}{episodes:>9}{steps:>8}{len(divergences):>10}", flush=True)
            for d in divergences:
                print(f"    seed {d.seed}, step {d.step}: {d.what}: {d.detail}")


# ------------------------------------------------------------------------------------ gemm
GEMM_SHAPES = ((64, 128, 512), (64, 256, 512), (64, 133, 128), (64, 128, 128), (128, 64, 512), (512, 64, 128),
               (256, 128, 512), (1024, 128, 512))
"""(M, K, N) of matrix products IntNet's step makes at B = 16 streams x N = 4 CAVs (64 rows: the LSTM cell's
gates, f_obs and the GAT projections; K = 64: their weight gradients), and larger M for comparison"""


def bench_gemm(repeats: int, calls: int = 2000) -> None:
    """The matrix-product rate of one torch thread (float32, GFLOP/s) for the shapes of GEMM_SHAPES:
    how fast the arithmetic that the equations fix can run on this core."""
    import torch

    torch.set_num_threads(1)
    print(f"float32 matrix products, 1 torch thread: GFLOP/s, median of {repeats} x {calls} products")
    for m, k, n in GEMM_SHAPES:
        a, b = torch.randn(m, k), torch.randn(k, n)
        for _ in range(50):
            a @ b

        def run(a=a, b=b):
            start = time.perf_counter()
            for _ in range(calls):
                a @ b
            return 2 * m * k * n * calls / 1e9, time.perf_counter() - start

        rate = _median_rate(run, repeats)
        print(f"  ({m} x {k}) x ({k} x {n}): {rate:6.1f} GFLOP/s, {2 * m * k * n / rate / 1e3:7.1f} us per product")
    _intnet_step_flops()


def _intnet_step_flops(obs_dim: int = 135, streams: int = 16, n_agents: int = 4, steps: int = 30) -> None:
    """The matrix-product FLOPs of one lockstep step of IntNet (Table V sizes, the intersection's observation,
    B = 16 streams x N = 4 CAVs, every link open), forward and backward as training runs them, counted by
    torch.utils.flop_counter over a `steps`-step rollout and its backward pass."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    import intnet

    torch.manual_seed(0)
    model = intnet.IntNet(obs_dim, 5)
    obs, comm = torch.randn(streams, n_agents, obs_dim), torch.ones(streams, n_agents, n_agents, dtype=torch.bool)
    active = torch.ones(streams, n_agents, dtype=torch.bool)
    counter = FlopCounterMode(display=False)
    with counter:
        state, loss = model.initial_state(streams, n_agents), 0.0
        for _ in range(steps):
            out, state = model(obs, state, comm, active)
            loss = loss + out.log_prob.sum() + out.value.sum() + out.predicted_next_obs.sum()
        forward = counter.get_total_flops()
        loss.backward()
    total = counter.get_total_flops()
    print(f"IntNet, one lockstep step of {streams} streams x {n_agents} CAVs (obs {obs_dim}): "
          f"{forward / steps / 1e6:.0f} MFLOP of matrix products forward, {(total - forward) / steps / 1e6:.0f} backward "
          f"(torch.utils.flop_counter over {steps} steps)")


# ----------------------------------------------------------------------------------- split
def _unpack_revision(rev: str, folder: str) -> str:
    """git revision `rev` of this repository, unpacked into folder/code-<rev> -> that folder."""
    import os
    import subprocess

    here = ROOT
    target = os.path.join(folder, f"code-{rev}")
    os.makedirs(target)
    archive = subprocess.run(["git", "-C", here, "archive", rev], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", target], input=archive, check=True)
    return target


def _variant_code(variants, folder: str) -> dict:
    """{revision: folder of its files} for the REV:NAME variants ('' = this checkout), each unpacked once."""

    code = {"": ROOT}
    for variant in variants:
        rev = variant.rpartition(":")[0]
        if rev not in code:
            code[rev] = _unpack_revision(rev, folder)
    return code


def _variant_flags(code: str, how: str) -> tuple[list, dict]:
    """COMPILE_VARIANTS[how] for the train.py in folder `code`: one older than --eager runs eagerly without it."""
    import os

    flags, env_vars = COMPILE_VARIANTS[how]
    with open(os.path.join(code, "train.py")) as fh:
        if "eager: bool" not in fh.read():
            flags = [f for f in flags if f != "--eager"]
    return flags, env_vars


def _split_one(code: str, scenario: str, method: str, episodes: int, flags: list, warm: int = 300) -> None:
    """In this process, with the train.py of folder `code`: a `warm`-episode start, then `episodes` more on
    a resume, timed by wrappers around the model's forward, the engine's step, the collection and the
    update (plain clocks, not cProfile). Prints one line of seconds per part and the lockstep step count."""
    import collections
    import os
    import tempfile

    sys.path.insert(0, code)
    os.chdir(code)
    import train

    seconds, calls = collections.defaultdict(float), collections.Counter()

    def timed(name, fn):
        def wrapper(*a, **k):
            start = time.perf_counter()
            out = fn(*a, **k)
            seconds[name] += time.perf_counter() - start
            calls[name] += 1
            return out
        return wrapper

    make_envs, build_learner = train.make_envs, train.build_learner

    def timed_envs(args, n_envs=None):
        envs = make_envs(args, n_envs)
        envs.step = timed("engine", envs.step)
        return envs

    def timed_learner(args, dims):
        cfg, model, critic, optimizer = build_learner(args, dims)
        model.forward = timed("forward", model.forward)
        return cfg, model, critic, optimizer

    train.make_envs, train.build_learner = timed_envs, timed_learner
    train.collect_rollout = timed("collect", train.collect_rollout)
    train.a2c_update = timed("learn", train.a2c_update)
    with tempfile.TemporaryDirectory() as tmp:
        base = ["--learner-threads", "1", "--no-tensorboard"]
        train.main(["--scenario", scenario, "--method", method, "--episodes", str(warm), "--out", tmp,
                    "--run-name", "run"] + base + flags)  # the start, and any compile, not timed
        seconds.clear(), calls.clear()
        train.main(["--resume", f"{tmp}/run", "--episodes", str(warm + episodes)] + base + flags)
    steps = calls["forward"]
    print("SPLIT", steps, calls["collect"], *(f"{seconds[k]:.4f}" for k in ("collect", "forward", "engine", "learn")))


def bench_split(episodes: int, scenario: str, method: str, variants, repeats: int) -> None:
    """Where a training update's time goes, per lockstep step (one batched forward of the B streams),
    for each variant (COMPILE_VARIANTS, optionally REV:NAME for git revision REV's train.py), each
    in its own process, the variants interleaved `repeats` times; medians of the repeats."""
    import os
    import subprocess
    import tempfile

    print(f"train.py --scenario {scenario} --method {method}, {episodes} episodes after a 300-episode start, "
          f"1 torch thread; ms per lockstep step (median of {repeats})")
    print(f"{'variant':<24}{'forward':>9}{'engine':>8}{'other':>7}{'collect':>9}{'update':>8}{'total':>8}{'ratio':>7}")
    with tempfile.TemporaryDirectory() as tmp:
        code = _variant_code(variants, tmp)
        results = {v: [] for v in variants}
        for _ in range(repeats):
            for v in variants:
                rev, _, how = v.rpartition(":")
                flags, env_vars = _variant_flags(code[rev], how)
                out = subprocess.run([sys.executable, "-m", "tools.bench", "split", "--code", code[rev], "--scenario", scenario,
                                      "--method", method, "--episodes", str(episodes), "--train-flags=" + " ".join(flags)],
                                     check=True, capture_output=True, text=True, env={**os.environ, **env_vars}, cwd=ROOT)
                line = [ln for ln in out.stdout.splitlines() if ln.startswith("SPLIT")][-1].split()
                steps, (collect, forward, engine, learn) = int(line[1]), map(float, line[3:])
                results[v].append([1e3 * x / steps for x in (forward, engine, collect - forward - engine, collect, learn,
                                                              collect + learn)])
        base_total = None
        for v in variants:
            med = [statistics.median(r[i] for r in results[v]) for i in range(6)]
            base_total = base_total or med[5]
            print(f"{v:<24}" + "".join(f"{x:>{w}.2f}" for x, w in zip(med, (9, 8, 7, 9, 8, 8)))
                  + f"{base_total / med[5]:>6.2f}x")


# --------------------------------------------------------------------------------- profile
def _profiled():
    """(label, function) rows of bench_profile, outermost first: the indented rows are parts of the row above."""
    import inspect

    import torch

    import engine
    import intnet
    import learner
    import train

    rows = (("collect: the rollout", train.collect_rollout),
            ("  model forward (with autograd)", intnet.IntNet.forward),
            ("    H-step imagination (Eqs. 2-4)", intnet.IntNet.predict_intentions),
            ("    GAT attention (Eq. 5), all rounds", intnet.gat_attention),
            ("    schedulers", intnet.CommScheduler.forward),
            ("    encoder LSTM", intnet.ObservationEncoder.forward),
            ("    observation predictor f_obs", intnet.ObservationPredictor.forward),
            ("  simulator step (engine.py)", engine.BatchedScenario.step),
            ("learn: the update", train.a2c_update),
            ("  losses (Eqs. 6-7)", learner.compute_losses),
            ("  backward", torch.Tensor.backward),
            ("  optimiser step", torch.optim.RMSprop.step))
    return [(label, inspect.unwrap(fn).__code__) for label, fn in rows]


def bench_profile(episodes: int, scenario: str, method: str, warm: int = 200, compiled: bool = False) -> None:
    """Where the time of training goes: cProfile over `episodes` episodes of the real train.py (eager, one
    torch thread, the project's defaults, the engine). The profiled run starts from the weights of the committed
    100k-episode run results/runs/<scenario>__<method>__0 (--init-from: a trained policy plays episodes of the
    lengths that training spends most of its time on) when it exists, else continues a fresh `warm`-episode run; a short
    run before it in the same process keeps numba's and torch's start-up out of the profile. Prints each
    _profiled function's cumulative seconds and its share of the profiled wall time (cProfile counts a
    recursive function once). cProfile's overhead inflates Python-heavy rows: read the shares, not the seconds.
    compiled: train.py --compile (the start-up run compiles, so the profile holds no compile time); the parts
    inside the compiled forward then have no rows of their own, and a last row sums the matrix products
    (torch.mm, addmm, bmm: the arithmetic) wherever they ran, forward and backward."""
    import cProfile
    import os
    import pstats
    import tempfile

    import runfolder

    import train

    base = ["--scenario", scenario, "--method", method, "--learner-threads", "1", "--no-tensorboard"]
    base += ["--compile"] if compiled else ["--eager"]
    committed = os.path.join("results", "runs", f"{scenario}__{method}__0")
    with tempfile.TemporaryDirectory() as tmp:
        train.main(base + ["--episodes", "20", "--out", tmp, "--run-name", "startup"])  # start-up, not profiled
        if os.path.exists(os.path.join(committed, "checkpoint.pt")):  # its weights (policy-only is enough)
            argv = base + ["--init-from", committed, "--episodes", str(episodes), "--out", tmp, "--run-name", "run"]
            source = f"from the weights of {committed} (trained; --init-from)"
        else:
            train.main(base + ["--episodes", str(warm), "--out", tmp, "--run-name", "run"])
            start_episodes = runfolder.load_checkpoint(f"{tmp}/run")["episodes"]
            argv = ["--resume", f"{tmp}/run", "--episodes", str(start_episodes + episodes), "--learner-threads", "1"]
            argv += ["--compile"] if compiled else ["--eager"]
            source = f"continuing a fresh {warm}-episode run"
        profile = cProfile.Profile()
        start = time.perf_counter()
        profile.runcall(train.main, argv)
        total = time.perf_counter() - start
        stats = pstats.Stats(profile).stats
    cumulative = {key: row[3] for key, row in stats.items()}  # (file, line, name) -> cumulative seconds
    print(f"train.py {' '.join(base)}: {episodes} episodes {source}, {total:.1f} s profiled (cProfile on)")
    for label, code in _profiled():
        seconds = cumulative.get((code.co_filename, code.co_firstlineno, code.co_name))
        if seconds is not None:
            print(f"  {label:<40} {seconds:7.2f} s  {100 * seconds / total:5.1f}%")
    if compiled:  # inductor calls the matrix products from Python, so cProfile sees them (eager: from C++, unseen)
        products = sum(t for (_, _, name), t in cumulative.items()
                       if name in ("<built-in method torch.mm>", "<built-in method torch.addmm>", "<built-in method torch.bmm>"))
        print(f"  {'matrix products (mm, addmm, bmm), all':<40} {products:7.2f} s  {100 * products / total:5.1f}%")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=["env", "lidar", "model", "gemm", "train", "compile", "split", "profile", "engine",
                                         "parity", "evaluate"], help="what to benchmark")
    parser.add_argument("--repeats", type=int, default=5, help="repeats; the median is printed")
    parser.add_argument("--steps", type=int, default=300, help="env steps (env) or states (lidar) per repeat")
    parser.add_argument("--episodes", type=int, default=1200, help="training episodes per repeat (train), "
                        "per variant (compile), episodes per scenario and policy (parity, default 200)")
    parser.add_argument("--scenario", default="merge", help="scenario of compile (default: merge)")
    parser.add_argument("--method", default="intnet", help="method of compile (default: intnet)")
    parser.add_argument("--compile", action="store_true", help="profile: train with --compile (torch.compile)")
    parser.add_argument("--variants", default="eager,compile",
                        help=f"compile: comma-separated ways to run train.py, of {', '.join(COMPILE_VARIANTS)}, each "
                             "optionally as REV:NAME (git revision REV's train.py); ratios against the first "
                             "(default: eager,compile)")
    parser.add_argument("--code", help=argparse.SUPPRESS)  # split: the child process's train.py folder
    parser.add_argument("--train-flags", default="", help=argparse.SUPPRESS)  # split: the child's train.py flags
    args = parser.parse_args()
    if args.repeats < 1 or args.steps < 1 or args.episodes < 1:
        parser.error("--repeats, --steps and --episodes must be positive integers")
    if args.what == "env":
        bench_env(args.steps, args.repeats)
    elif args.what == "lidar":
        bench_lidar(args.steps, args.repeats)
    elif args.what == "model":
        bench_model(args.repeats)
    elif args.what == "train":
        bench_train(args.episodes, args.repeats)
    elif args.what == "compile":
        bench_compile(args.episodes, args.scenario, args.method, variants=tuple(args.variants.split(",")))
    elif args.what == "gemm":
        bench_gemm(args.repeats)
    elif args.what == "split" and args.code:
        _split_one(args.code, args.scenario, args.method, args.episodes, args.train_flags.split())
    elif args.what == "split":
        bench_split(args.episodes, args.scenario, args.method, tuple(args.variants.split(",")),
                    args.repeats if "--repeats" in sys.argv else 2)
    elif args.what == "profile":
        bench_profile(args.episodes if "--episodes" in sys.argv else 400, args.scenario, args.method, compiled=args.compile)
    elif args.what == "engine":
        bench_engine(args.steps, args.repeats)
    elif args.what == "parity":
        bench_parity(args.episodes if "--episodes" in sys.argv else 200)
    elif args.what == "evaluate":
        bench_evaluate(args.episodes if "--episodes" in sys.argv else 20, args.repeats,
                       [args.scenario] if "--scenario" in sys.argv else None,
                       [args.method] if "--method" in sys.argv else None)


if __name__ == "__main__":
    main()
