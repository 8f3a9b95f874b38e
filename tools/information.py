"""How much must a CAV know to get through the intersection? The rule with less information.

The ceiling of every intersection table, the privileged rule (rules.IntersectionRule), is a central
reservation planner: the CAVs plan one after another, first come first served, each against the
footprints that the CAVs before it have reserved, so every CAV knows every other CAV's route *and plan*.
A learned policy knows much less. No-Comm has its LiDAR: where the others are and how fast they close in,
not where they will turn nor what they will do next. IntNet adds what the messages within 60 m carry: the
senders' encoded observations (their planned turn is one of the observation's entries) and their
predicted action distributions, still not a plan. So a learner that falls short of the rule may be short of
information, not of learning. This script measures how far a rule gets with the information cut down, on
the test seeds evaluate.py uses (env seeds 10**9 + i), on env.py:

  rule              the privileged rule: every route and every plan (a central reservation list)
  rule-routes       decentralised: each CAV knows where every other CAV is, how fast it goes and where it
                    will turn, but not its plan. It yields to every CAV nearer the box than itself (which
                    everyone can measure), keeping clear of each as the rule keeps clear of a human driver,
                    whose plan it does not know either: holding its present speed or braking (--modes), along
                    its route; it ignores those further back, which yield to it. No reservations are shared.
  rule-routes-60    the same, seeing the others within the LiDAR's 80 m only and knowing the routes of those
                    within the comm range (60 m) only: any turn still open for the others (IntNet's reach,
                    if its messages told it the senders' turns)
  rule-local        the same, knowing no route: every other CAV within 80 m may take any turn its position
                    still allows (No-Comm's information, with perfect perception of positions and speeds)

All of them plan their own moves with the rule's planner (rules.IntersectionRule._plan: the same candidate
plans, rollouts, footprints and margins) and keep the rule's privileged view of the human drivers (on the
intersection without them, --n-hdvs 0, there are none). The decentralised rules replan every step (only the
first action of a plan is played), which absorbs part of their wrong predictions. They are diagnostics, in
no table of the paper: how much of the rule's 96-100% arrival is its shared plans, how much the others'
routes, and how much a CAV can do with what its own sensors show. They are not upper bounds on a learner:
a learner could do better with its information than this one fixed convention does.

    python -m tools.information --n-agents 4,8 --n-hdvs 0                 # -> runs/information/information.md
    python -m tools.information --n-agents 2,4,6,8,10 --n-hdvs 0 --results results/information

Writes <results>/information[_hdv<N>].md and .csv: per policy and CAV count the arrival, collision and timeout
rates, the discounted team return (gamma 0.9, evaluate.py's) and the CAV-CAV crashes by roads and turns
(collisions.classify).
"""

from __future__ import annotations

import csv
import math
import os
import sys
from collections import Counter
from dataclasses import dataclass
from typing import Optional

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository root
if ROOT not in sys.path:  # `python tools/information.py` works as well as `python -m tools.information`
    sys.path.insert(0, ROOT)

import numpy as np

import env as env_module
import evaluate
import learner
import rules
import train
from tools import collisions
from rules import ACTIONS


class DecentralisedRule(rules.IntersectionRule):
    """The rule's planner without the central reservation list (see the module docstring): CAV i plans against
    the CAVs nearer the box than itself, seen within SEE_RANGE, each predicted in every mode of MODES along its
    route (known within ROUTES_RANGE, else every route its position allows)."""

    name = "rule-routes"
    SEE_RANGE = math.inf  # [m] the other CAVs a CAV sees
    ROUTES_RANGE = math.inf  # [m] the other CAVs whose planned turn a CAV knows
    OFF_ROUTE = 1.5  # [m] collisions.possible_routes: a vehicle further than this from a route is not on it
    MODES = ("constant", "brake")  # the ways another CAV may drive next (predicted): --modes

    def reset(self, env, seed: int) -> None:
        super().reset(env, seed)
        core = env.core
        # per CAV: (route polyline, s at which it arrives) for each exit it may take
        self.exits = []
        for v in core.controlled_vehicles:
            routes = collisions.exit_routes(core.road.network, v)
            self.exits.append([(r, self.exit_s(r)) for r in routes])

    def exit_s(self, route) -> float:
        """s along `route` at which a CAV on it arrives (env.py: exit_distance metres along its exit lane)."""
        exit_offset = next(off for (start, _), off in route.lane_offset.items() if start.startswith("il"))
        return exit_offset + self.core.exit_distance

    def predicted(self, j: int, steps_left: int, route_known: bool) -> list:
        """Footprints of CAV j for the rest of the episode, one per mode of MODES (as the rule predicts a human
        driver, whose plan it does not know either): "constant", holding its present speed (IDLE with the target
        at that speed), and "brake", SLOWER at every step; along its own route if `route_known`, else along each
        route its position still allows."""
        v = self.core.controlled_vehicles[j]
        if route_known:
            candidates = [(self.routes[id(v)], self.arrive_s[j])]
        else:
            open_routes = collisions.possible_routes([r for r, _ in self.exits[j]], v.position, self.OFF_ROUTE)
            candidates = [(r, s) for r, s in self.exits[j] if any(r is o for o in open_routes)]
        plans = {"constant": ACTIONS["IDLE"], "brake": ACTIONS["SLOWER"]}
        footprints = []
        for route, arrive_s in candidates:
            for mode in self.MODES:
                plan = np.full((1, steps_left), plans[mode])
                s, _ = self._rollout(route.project(v.position), v.speed, v.speed, plan)
                arrived = s[0] >= arrive_s
                step_of = np.arange(s.shape[1]) // self.frequency  # as _presence: on the road up to its arrival step
                last_step = step_of[np.argmax(arrived)] if arrived.any() else step_of[-1]
                xy, heading = route.pose(s[0])
                footprints.append({"xy": xy, "heading": heading, "present": step_of <= last_step, "ignore": None})
        return footprints

    def act(self, env) -> dict:
        core = self.core
        steps_left = max(int(core.config["max_steps"]) - int(core.step_count), 1)
        driving = [int(a.split("_")[1]) for a in env.agents]
        cavs = core.controlled_vehicles
        progress = {i: self.routes[id(cavs[i])].project(cavs[i].position) for i in driving}
        to_box = {i: self.box_s[i] - progress[i] for i in driving}  # < 0 once in the box: nearest of all
        hdv_reservations = self._hdv_reservations(steps_left)
        cache = {}

        def footprints(j, known):
            if (j, known) not in cache:
                cache[(j, known)] = self.predicted(j, steps_left, known)
            return cache[(j, known)]

        chosen = {}
        for i in driving:
            reserved = list(hdv_reservations)
            for j in driving:
                # yield to the CAVs nearer the box (ties, which the spawn rules make rare, by index)
                if j == i or (to_box[j], j) > (to_box[i], i):
                    continue
                distance = float(np.linalg.norm(cavs[j].position - cavs[i].position))
                if distance <= self.SEE_RANGE:
                    reserved += footprints(j, distance <= self.ROUTES_RANGE)
            actions, _, _ = self._plan(i, progress[i], steps_left, reserved)
            chosen[i] = int(actions[0])
        return {f"cav_{i}": chosen[i] for i in driving}


class DecentralisedRuleInRange(DecentralisedRule):
    name = "rule-routes-60"
    SEE_RANGE = env_module.LIDAR_RANGE
    ROUTES_RANGE = env_module.COMM_RANGE


class LocalRule(DecentralisedRule):
    name = "rule-local"
    SEE_RANGE = env_module.LIDAR_RANGE
    ROUTES_RANGE = -1.0  # no route is known


POLICIES = {"rule": rules.IntersectionRule, "rule-routes": DecentralisedRule,
            "rule-routes-60": DecentralisedRuleInRange, "rule-local": LocalRule}
"""The rules of this script, from the most information to the least."""


@dataclass
class Args:
    n_agents: str = "4,8"
    """comma-separated CAV counts"""
    n_hdvs: Optional[int] = 0
    """human drivers on the intersection (0: the paper's Sec. IV "solely with CAVs"; 2: Table IV's)"""
    policies: str = ",".join(POLICIES)
    """comma-separated rules of this script: rule, rule-routes, rule-routes-60, rule-local (POLICIES)"""
    episodes: int = 100
    """test episodes per policy and CAV count"""
    first_episode: int = 0
    """index of the first test episode (evaluate.py's --first-episode: 0 = the tables' test seeds)"""
    modes: str = "constant,brake"
    """how a CAV predicts the others it yields to (the decentralised rules): comma-separated of constant (holding
    its present speed), brake (SLOWER at every step)"""
    results: str = os.path.join("runs", "information")
    """output folder (the committed one, results/information, only when named)"""


def parse_args(argv=None) -> Args:
    parser = train.parser_from_dataclass(Args, description=__doc__.split("\n")[0],
                                         epilog="Test episode i uses env seed 10**9 + i, as in evaluate.py.")
    args = Args(**vars(parser.parse_args(argv)))
    try:
        counts = [int(n) for n in args.n_agents.split(",")]
    except ValueError:
        parser.error(f"--n-agents takes comma-separated integers, got {args.n_agents!r}")
    if any(not 1 <= n <= 10 for n in counts):
        parser.error(f"--n-agents: each count must be in 1..10 (env.py's intersection), got {args.n_agents}")
    unknown = [p for p in args.policies.split(",") if p not in POLICIES]
    if unknown:
        parser.error(f"--policies: unknown {unknown}; valid: {', '.join(POLICIES)}")
    modes = args.modes.split(",")
    if not modes or any(m not in ("constant", "brake") for m in modes) or len(set(modes)) != len(modes):
        parser.error(f"--modes: comma-separated of constant, brake, each once; got {args.modes!r}")
    if args.n_hdvs is not None and not 0 <= args.n_hdvs <= 8:
        parser.error(f"--n-hdvs must be in 0..8 (env.py), got {args.n_hdvs}")
    if args.episodes <= 0 or args.first_episode < 0:
        parser.error(f"--episodes must be positive and --first-episode >= 0, got {args.episodes} and {args.first_episode}")
    return args


def play(name: str, n_agents: int, args: Args) -> dict:
    """The test episodes of one rule at one CAV count -> its row."""
    from tqdm import tqdm

    env = env_module.make_env("intersection", n_cavs=n_agents, n_hdvs=args.n_hdvs)
    records = []
    indices = range(args.first_episode, args.first_episode + args.episodes)
    for i in tqdm(indices, desc=f"{name} n={n_agents}", unit="ep", leave=False, dynamic_ncols=True):
        policy = POLICIES[name]()
        if isinstance(policy, DecentralisedRule):
            policy.MODES = tuple(args.modes.split(","))
        episode = evaluate.play_reference_episode(env, policy, i)
        crash = collisions.classify(env.core)
        records.append({"arrived_all": bool(episode["metrics"]["arrived_all"]),
                        "collided": bool(episode["metrics"]["collided"]),
                        "discounted_team_return": learner.discounted_team_return(episode, 0.9), **crash})
    env.close()
    n = len(records)
    pairs = Counter(r["pair"] for r in records if r.get("pair"))
    arrival = 100.0 * sum(r["arrived_all"] for r in records) / n
    collision = 100.0 * sum(r["collided"] for r in records) / n
    modes = args.modes if issubclass(POLICIES[name], DecentralisedRule) else "-"
    return {"policy": name, "modes": modes, "n_agents": n_agents, "n_hdvs": args.n_hdvs, "episodes": n,
            "arrival_rate": arrival, "collision_rate": collision, "timeout_rate": 100.0 - arrival - collision,
            "discounted_team_return": float(np.mean([r["discounted_team_return"] for r in records])),
            "CAV-HDV %": 100.0 * sum(r["kind"] == "CAV-HDV" for r in records) / n,
            "CAV-CAV pairs": "; ".join(f"{rel}, {turns}: {c}" for (rel, turns), c in pairs.most_common())}


def markdown(rows: list[dict], args: Args) -> str:
    first = train.EVAL_SEED_OFFSET + args.first_episode
    cols = ["policy", "modes", "n_agents", "arrival_rate", "collision_rate", "timeout_rate", "discounted_team_return",
            "CAV-HDV %", "CAV-CAV pairs"]
    fmt = lambda v: f"{v:.2f}" if isinstance(v, float) and abs(v) < 20 and v != int(v) else (  # noqa: E731
        f"{v:.0f}" if isinstance(v, float) else str(v))
    lines = [f"# The intersection rule with less information ({args.n_hdvs} human drivers, {args.episodes} test "
             f"episodes, env seeds {first}..{first + args.episodes - 1}, env.py)", "",
             "| " + " | ".join(c.replace("_rate", " %").replace("_", " ") for c in cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in cols) + " |" for r in rows]
    lines += ["", "- rule: the privileged rule (every route and plan, a central reservation list); rule-routes: "
              "decentralised, each CAV yields to the CAVs nearer the box, keeping clear of each one holding its speed or "
              "braking (--modes) along its known route; rule-routes-60: the same, seeing 80 m and knowing routes within 60 m; rule-local: no "
              "routes known, any turn still open (information.py's docstring).",
              "- timeout: neither every CAV arrived nor any crashed by the last step; discounted team return: gamma 0.9, "
              "as evaluate.py's.",
              "- CAV-CAV pairs: crashes of exactly two CAVs, by how their approach roads meet and their planned turns "
              "(collisions.classify).",
              f"- `python -m tools.information --n-agents {args.n_agents} --n-hdvs {args.n_hdvs} --policies {args.policies} "
              f"--modes {args.modes} --episodes {args.episodes} --first-episode {args.first_episode}`"]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    args = parse_args(argv)
    os.makedirs(args.results, exist_ok=True)
    stem = os.path.join(args.results, "information" + ("" if args.n_hdvs == 0 else f"_hdv{args.n_hdvs}")
                        + ("" if args.modes == Args.modes else "_" + args.modes.replace(",", "+")))
    rows = []
    for n in [int(x) for x in args.n_agents.split(",")]:
        for name in args.policies.split(","):
            rows.append(play(name, n, args))
            r = rows[-1]
            print(f"{name} n={n}: arrival {r['arrival_rate']:.0f}%  collision {r['collision_rate']:.0f}%  "
                  f"timeout {r['timeout_rate']:.0f}%  discounted return {r['discounted_team_return']:.2f}", file=sys.stderr)
            with open(stem + ".md", "w") as fh:  # rewritten after every row: a kill keeps what was played
                fh.write(markdown(rows, args))
            with open(stem + ".csv", "w", newline="") as fh:
                writer = csv.DictWriter(fh, list(rows[0]))
                writer.writeheader()
                writer.writerows(rows)
    print(f"wrote {stem}.md and .csv", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
