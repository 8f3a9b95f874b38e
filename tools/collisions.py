"""Who collides with whom: a run's test episodes at the intersection, each collision told apart.

A collision rate says how often a policy crashes, not what it failed to do. At the intersection a
crash is either two CAVs that did not yield to each other (the coordination that communication is
meant to buy) or a CAV that ran into one of the human drivers (IDM vehicles with random exits, which
no CAV can talk to). This script replays the test episodes that evaluate.py scores (the same env
seeds 10**9 + i, the same sampled actions, on env.py, the reference simulator) and, at the end of
each episode that ended in a crash, reads highway-env's `crashed` flags of every vehicle:

  CAV-CAV   two or more CAVs crashed and no human driver did
  CAV-HDV   a CAV and a human driver crashed (with or without a second CAV)

and, for a CAV-CAV crash of exactly two CAVs, how their approach roads meet (CAV k enters on road
k mod 4: the same road, perpendicular roads or opposite roads) and their planned turns (left /
straight / right), both read from the finished episode's own entry and exit roads. The same is done for the reference policies
(every constant action and the privileged rule of rules.py) on the same seeds, as floors, and for one
diagnostic rule, `RuleHDVTurnsUnknown`: the rule without the human drivers' planned exits, which no CAV
can read (how much of the rule's clean record is knowing where a human driver will turn?).

    python -m tools.collisions --runs results/budget/runs --only 'intersection__intnet*'
    python -m tools.collisions --runs results/nocomm_500k/runs --episodes 100 --first-episode 1000

Writes <results>/collisions.md and .csv (collisions_hdv<N>.* with --n-hdvs; default results: collisions/ inside the first --runs
folder, like evaluate.py's default, so the committed results are never overwritten).
"""

from __future__ import annotations

import csv
import os
import sys
from collections import Counter
from dataclasses import dataclass
from typing import Optional

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository root
if ROOT not in sys.path:  # `python tools/collisions.py` works as well as `python -m tools.collisions`
    sys.path.insert(0, ROOT)

import numpy as np
import torch

import env as env_module
import evaluate
import rules
import train

REFERENCES = ["constant:IDLE", "constant:FASTER", "constant:SLOWER", "rule", "rule-hdv-turns-unknown"]
"""Reference policies played beside the runs (the floors that crash, the ceiling, and the ceiling without the
human drivers' turns)."""
TURNS = tuple(env_module.IntersectionScenario.TURNS.values())  # left, straight, right (exit offset 1, 2, 3)
KINDS = ("CAV-CAV", "CAV-HDV")
TABLE_IV_HDVS = env_module.SCENARIOS["intersection"]["n_hdvs"]  # human drivers at the intersection (Table IV: 2)


@dataclass
class Args:
    runs: str = "runs"
    """folder holding run folders (or one run folder); comma-separate several"""
    only: Optional[str] = None
    """only runs whose folder name matches one of these comma-separated globs (evaluate.py's --only)"""
    episodes: int = 100
    """test episodes per run and reference policy"""
    first_episode: int = 0
    """index of the first test episode (evaluate.py's --first-episode: 0 = the tables' test seeds)"""
    greedy: bool = False
    """argmax actions (default: sampled, as evaluate.py and the tables)"""
    n_hdvs: Optional[int] = None
    """play the test episodes with this many human drivers instead of the scenario's 2 (Table IV): 0 is the
    intersection "solely with CAVs" of the paper's Sec. IV; the runs keep the weights they were trained with"""
    results: Optional[str] = None
    """output folder of collisions.md/.csv (default: collisions/ inside the first --runs folder)"""


def parse_args(argv=None) -> Args:
    parser = train.parser_from_dataclass(Args, description=__doc__.split("\n")[0],
                                         epilog="Test episode i uses env seed 10**9 + i, as in evaluate.py.")
    args = Args(**vars(parser.parse_args(argv)))
    if args.n_hdvs is not None and not 0 <= args.n_hdvs <= 8:
        parser.error(f"--n-hdvs must be in 0..8 (env.py), got {args.n_hdvs}")
    if args.episodes <= 0 or args.first_episode < 0:
        parser.error(f"--episodes must be positive and --first-episode >= 0, got {args.episodes} and {args.first_episode}")
    for path in args.runs.split(","):
        if not os.path.isdir(path):
            parser.error(f"--runs {path}: no such folder")
    if args.results is None:  # beside evaluate.py's default results/ folder, inside the first --runs folder
        args.results = os.path.join(os.path.dirname(evaluate.default_results(args.runs)), "collisions")
    return args


def exit_routes(network, vehicle) -> list:
    """One route polyline per exit a vehicle on its approach road may take (every exit but its entry's), in exit
    order: what an observer who does not know its planned turn has to allow for."""
    approach = vehicle.route[0]  # ("o<k>", "ir<k>", 0): the approach road k
    k = approach[1][2:]
    return [rules._RoutePolyline(network, [approach, (f"ir{k}", f"il{x}", None), (f"il{x}", f"o{x}", None)])
            for x in range(4) if str(x) != k]


def possible_routes(routes: list, position: np.ndarray, off_route: float = 1.5) -> list:
    """The routes (of exit_routes) a vehicle at `position` may still be driving: those within `off_route` metres
    of it (all three on its approach, the one it took once it has turned), or the nearest one if a turn swings
    it wide."""
    off = [float(np.linalg.norm(r.pose(np.array(r.project(position)))[0] - position)) for r in routes]
    return [r for r, d in zip(routes, off) if d < off_route] or [routes[int(np.argmin(off))]]


class RuleHDVTurnsUnknown(rules.IntersectionRule):
    """rules.IntersectionRule without the human drivers' planned exits (a diagnostic, in no table). It still
    reads every vehicle's position and speed and the CAVs' routes, but a human driver on its approach may
    take any exit other than its entry, so the rule keeps clear of all three routes (each with the rule's
    HDV_MODES speed predictions); once the driver has turned, only the routes it is still on count."""

    name = "rule-hdv-turns-unknown"
    OFF_ROUTE = 1.5  # [m] a vehicle further than this from a route's polyline is no longer on that route

    def reset(self, env, seed: int) -> None:
        super().reset(env, seed)
        network, cavs = env.core.road.network, set(map(id, env.core.controlled_vehicles))
        self.exits = {id(v): exit_routes(network, v) for v in env.core.road.vehicles if id(v) not in cavs}

    def possible_routes(self, h) -> list:
        """The routes human driver h may still be driving (possible_routes)."""
        return possible_routes(self.exits[id(h)], h.position, self.OFF_ROUTE)

    def _hdv_reservations(self, steps_left: int) -> list:
        """The rule's reservations with each human driver on each of its possible routes: the rule's own
        method, called once per route index j with the j-th possible route of every human driver that has one."""
        known = self.routes
        candidates = {hid: self.possible_routes(h) for h in self.core.road.vehicles if (hid := id(h)) in self.exits}
        out = []
        try:
            for j in range(max(map(len, candidates.values()), default=0)):
                self.routes = {k: r for k, r in known.items() if k not in candidates}  # the CAVs' own routes
                self.routes.update({hid: c[j] for hid, c in candidates.items() if j < len(c)})
                out += super()._hdv_reservations(steps_left)
        finally:
            self.routes = known
        return out


def reference_policy(name: str):
    """A policy of REFERENCES: rules.make_policy's, or the diagnostic rule of this file."""
    import rules

    return RuleHDVTurnsUnknown() if name == RuleHDVTurnsUnknown.name else rules.make_policy(name, "intersection")


def road_relation(road_i: int, road_j: int) -> str:
    """How two approach roads (0..3, env.py's IntersectionScenario.entry) meet."""
    return {0: "same road", 2: "opposite roads"}.get((road_i - road_j) % 4, "perpendicular roads")


def planned_turns(core) -> list[str]:
    """Each CAV's planned turn, from the episode's entry and exit roads (env.py's IntersectionScenario)."""
    return [core.TURNS[(exit_ - entry) % 4] for entry, exit_ in zip(core.entry, core.exit)]


def classify(core) -> dict:
    """The crash of a finished episode from highway-env's flags: kind, crashed CAVs, and for exactly two
    crashed CAVs with no human driver involved, how their roads meet and their planned turns."""
    cavs = list(core.controlled_vehicles)
    crashed = [k for k, v in enumerate(cavs) if v.crashed]
    hdvs = [v for v in core.road.vehicles if all(v is not c for c in cavs)]
    hdv_crashed = sum(bool(v.crashed) for v in hdvs)
    if not crashed:
        return {"kind": None}
    kind = "CAV-HDV" if hdv_crashed else "CAV-CAV"
    result = {"kind": kind, "cavs": crashed, "pair": None}
    if kind == "CAV-CAV" and len(crashed) == 2:
        i, j = crashed
        turns = planned_turns(core)
        result["pair"] = (road_relation(core.entry[i], core.entry[j]), "+".join(sorted((turns[i], turns[j]))))
    return result


def play(env, act_episode, indices) -> list[dict]:
    """Play the test episodes `indices` with act_episode(env, i) (which resets and plays episode i on env
    and returns its metrics); -> one record per episode: outcome and crash classification."""
    from tqdm import tqdm

    records = []
    for i in tqdm(indices, unit="ep", leave=False, dynamic_ncols=True):
        metrics = act_episode(env, i)
        crash = classify(env.core)  # the finished episode's state is still in env.core
        if bool(metrics["collided"]) != (crash["kind"] is not None):
            raise RuntimeError(f"episode {i}: env.py says collided={metrics['collided']} but the crashed flags say "
                               f"{crash['kind']}: the classification would not add up to the collision rate")
        records.append({"episode": i, "arrived_all": bool(metrics["arrived_all"]), "collided": bool(metrics["collided"]),
                        "steps": int(metrics["steps"]), "n_hdvs": int(env.core.config["n_hdvs"]), **crash})
    return records


def played_hdvs(spec: dict, override: Optional[int]) -> int:
    """The human drivers a run's test episodes are played with: --n-hdvs where given, else the count the
    run trained with (its spec's n_hdvs; None = Table IV's)."""
    if override is not None:
        return override
    return TABLE_IV_HDVS if spec.get("n_hdvs") is None else int(spec["n_hdvs"])


def summarise(name: str, records: list[dict], n_agents: int) -> dict:
    n = len(records)
    n_hdvs = {r["n_hdvs"] for r in records}  # read from the env that played them
    if len(n_hdvs) != 1:
        raise RuntimeError(f"{name}: episodes played with different human-driver counts {sorted(n_hdvs)}")
    kinds = Counter(r["kind"] for r in records if r["kind"])
    pairs = Counter(r["pair"] for r in records if r.get("pair"))
    crash_steps = [r["steps"] for r in records if r["collided"]]
    return {"policy": name, "n_agents": n_agents, "n_hdvs": n_hdvs.pop(), "episodes": n,
            "arrival_rate": 100.0 * sum(r["arrived_all"] for r in records) / n,
            "collision_rate": 100.0 * sum(r["collided"] for r in records) / n,
            **{f"{k} %": 100.0 * kinds[k] / n for k in KINDS},
            "median crash step": float(np.median(crash_steps)) if crash_steps else None,
            "CAV-CAV pairs": "; ".join(f"{rel}, {turns}: {c}" for (rel, turns), c in pairs.most_common())}


def markdown(rows: list[dict], args: Args) -> str:
    first = train.EVAL_SEED_OFFSET + args.first_episode
    cols = ["policy", "n_agents", "n_hdvs", "arrival_rate", "collision_rate", *[f"{k} %" for k in KINDS], "median crash step",
            "CAV-CAV pairs"]
    fmt = lambda v: "-" if v is None else (f"{v:.0f}" if isinstance(v, float) else str(v))  # noqa: E731
    hdvs = ("the human drivers each run trained with (n_hdvs; Table IV: 2)" if args.n_hdvs is None
            else f"{args.n_hdvs} human drivers, whatever the runs trained with")
    lines = [f"# Who collides with whom (intersection with {hdvs}, {args.episodes} test episodes, env seeds {first}..{first + args.episodes - 1}, "
             f"actions {'greedy' if args.greedy else 'sampled'}, env.py)", "",
             "| " + " | ".join(c.replace("_rate", " %") for c in cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in cols) + " |" for r in rows]
    lines += ["", "- n_hdvs: the human drivers on the road; each run's reference rows (the constants and the rules) are "
              "played with the run's CAVs and human drivers, on the same seeds.",
              "- CAV-CAV: two or more CAVs crashed and no human driver did; CAV-HDV: a human driver crashed too. "
              "The two add up to the collision rate (checked episode by episode).",
              "- CAV-CAV pairs: crashes of exactly two CAVs, by how their approach roads meet (CAV k enters on road "
              "k mod 4) and their planned turns.",
              f"- `python -m tools.collisions --runs {args.runs}" + (f" --only '{args.only}'" if args.only else "")
              + f" --episodes {args.episodes} --first-episode {args.first_episode}" + (" --greedy" if args.greedy else "")
              + (f" --n-hdvs {args.n_hdvs}" if args.n_hdvs is not None else "") + "`"]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)
    runs = [r for r in evaluate.find_runs(args.runs, args.only) if os.path.exists(r["checkpoint"])]
    if not runs:
        print(f"collisions.py: error: no run folders with a checkpoint under {args.runs}"
              f"{f' matching --only {args.only}' if args.only else ''}", file=sys.stderr)
        return train.EXIT_BAD_ARGS
    indices = range(args.first_episode, args.first_episode + args.episodes)
    loaded = []
    for run in runs:
        method, spec, cfg, state, _ = evaluate.load_run(run)
        if spec["scenario"] != "intersection" or spec.get("observation_variant", "paper") != "paper":
            print(f"collisions.py: skipping {run['name']}: the intersection with the paper's observation only", file=sys.stderr)
            continue
        spec = {**spec, "n_hdvs": played_hdvs(spec, args.n_hdvs)}  # --n-hdvs: the weights on another road
        loaded.append((run, method, spec, cfg, state))
    rows = []
    # the references at every (CAVs, human drivers) pair a run is played at: each run beside floors and rules on its own road
    for n, hdvs in sorted({(evaluate.run_key(run)["n_agents"], spec["n_hdvs"]) for run, _, spec, _, _ in loaded}):
        env = env_module.make_env("intersection", n_cavs=n, n_hdvs=hdvs)
        for name in REFERENCES:
            def act(e, i, name=name):
                return evaluate.play_reference_episode(e, reference_policy(name), i)["metrics"]
            rows.append(summarise(name, play(env, act, indices), n))
        env.close()
    for run, method, spec, cfg, state in loaded:
        env, model = evaluate.build_env_and_model(method, spec, cfg, state)

        def act(e, i):
            return evaluate.run_episode(e, model, *train.eval_seeds(i), greedy=args.greedy)["metrics"]
        label = os.path.relpath(run["dir"])  # the folder: runs of different folders may share a name
        rows.append(summarise(label, play(env, act, indices), evaluate.run_key(run)["n_agents"]))
        env.close()
        print(rows[-1], file=sys.stderr)
    os.makedirs(args.results, exist_ok=True)
    stem = "collisions" + ("" if args.n_hdvs is None else f"_hdv{args.n_hdvs}")
    with open(os.path.join(args.results, stem + ".csv"), "w", newline="") as fh:
        writer = csv.DictWriter(fh, list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    text = markdown(rows, args)
    with open(os.path.join(args.results, stem + ".md"), "w") as fh:
        fh.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
