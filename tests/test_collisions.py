"""tools/collisions.py: each crash of a test episode told apart (CAV-CAV or CAV-HDV) from highway-env's flags."""

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tools import collisions  # noqa: E402
import evaluate  # noqa: E402
import rules  # noqa: E402
import train  # noqa: E402


def test_road_relation_follows_the_approach_roads():
    assert collisions.road_relation(0, 4) == "same road"  # CAV k enters on road k mod 4
    assert collisions.road_relation(0, 2) == collisions.road_relation(3, 1) == "opposite roads"
    assert collisions.road_relation(0, 1) == collisions.road_relation(0, 3) == "perpendicular roads"


def test_a_cav_driven_into_a_human_driver_is_a_cav_hdv_crash():
    env = train.make_env("intersection")
    first, _ = env.reset(seed=3)
    core = env.core
    cav = core.controlled_vehicles[0]
    hdv = next(v for v in core.road.vehicles if all(v is not c for c in core.controlled_vehicles))
    hdv.position, hdv.heading, hdv.speed = cav.position.copy(), cav.heading, cav.speed  # on top of cav_0
    env.step({a: 1 for a in env.agents})
    assert not env.agents and env.episode_metrics["collided"]
    crash = collisions.classify(core)
    assert crash["kind"] == "CAV-HDV" and crash["cavs"] == [0] and crash["pair"] is None


def test_always_faster_crashes_cavs_into_each_other_and_the_kinds_add_up():
    """Always FASTER at 4 CAVs: its crashes are CAVs that nobody slowed (no human driver in them on
    these seeds), each a pair on crossing roads, and the kinds add up to the collision rate."""
    env = train.make_env("intersection")

    def act(e, i):
        return evaluate.play_reference_episode(e, rules.make_policy("constant:FASTER", "intersection"), i)["metrics"]

    records = collisions.play(env, act, range(6))
    row = collisions.summarise("constant:FASTER", records, 4)
    assert row["collision_rate"] > 0 and row["CAV-CAV %"] + row["CAV-HDV %"] == pytest.approx(row["collision_rate"])
    pairs = [r for r in records if r.get("pair")]
    assert pairs and all(r["pair"][0] in ("perpendicular roads", "opposite roads") for r in pairs)
    assert all(len(r["cavs"]) >= 2 for r in records if r["kind"] == "CAV-CAV")
    env.reset(seed=train.eval_seeds(0)[0])
    turns = collisions.planned_turns(env.core)
    assert len(turns) == 4 and set(turns) <= set(collisions.TURNS)


def test_the_rule_without_the_human_drivers_turns_reserves_every_exit_they_may_take():
    """RuleHDVTurnsUnknown: a human driver on its approach may take any of the 3 exits other than its entry,
    so each is reserved (3 routes x the rule's HDV modes, against the rule's 1 x modes), the routes ending at
    3 different exits, one of them the driver's real one, all passing where the driver is; the CAVs keep
    their own routes; and it still drives the first test seed home."""
    env = train.make_env("intersection")
    env.reset(seed=train.eval_seeds(0)[0])
    known, blind = rules.make_policy("rule", "intersection"), collisions.reference_policy("rule-hdv-turns-unknown")
    known.reset(env, 0)
    blind.reset(env, 0)
    hdvs = [v for v in env.core.road.vehicles if all(v is not c for c in env.core.controlled_vehicles)]
    assert len(hdvs) == 2
    for h in hdvs:
        routes = blind.possible_routes(h)
        ends = {tuple(np.round(r.xy[-1], 1)) for r in routes}
        assert len(routes) == 3 and len(ends) == 3 and tuple(np.round(known.routes[id(h)].xy[-1], 1)) in ends
        assert all(np.linalg.norm(r.pose(np.array(r.project(h.position)))[0] - h.position) < 1.5 for r in routes)
    steps, modes = int(env.core.config["max_steps"]), len(known.HDV_MODES)
    assert len(known._hdv_reservations(steps)) == 2 * modes
    assert len(blind._hdv_reservations(steps)) == 2 * 3 * modes
    assert blind.routes.keys() == known.routes.keys()  # restored after the reservations
    metrics = evaluate.play_reference_episode(env, blind, 0)["metrics"]
    assert metrics["arrived_all"] and not metrics["collided"]


def test_a_run_trained_without_human_drivers_is_scored_beside_references_without_them(tmp_path):
    """tools.collisions without --n-hdvs plays each run, and the floors and rules beside it, with the human drivers
    the run trained with: a `--n-hdvs 0` run's reference rows have none on the road, and so does the run."""
    runs = tmp_path / "runs"
    result = subprocess.run([sys.executable, "train.py", "--scenario", "intersection", "--method", "nocomm", "--n-hdvs", "0",
                             "--batch-size", "10", "--episodes", "2", "--no-tensorboard", "--out", str(runs)],
                            cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert collisions.main(["--runs", str(runs), "--episodes", "2", "--results", str(tmp_path / "out")]) == 0
    with open(tmp_path / "out" / "collisions.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert {r["policy"] for r in rows} >= set(collisions.REFERENCES) and len(rows) == len(collisions.REFERENCES) + 1
    assert all(r["n_hdvs"] == "0" and r["CAV-HDV %"] == "0.0" for r in rows)
    assert collisions.played_hdvs({"n_hdvs": None}, None) == collisions.TABLE_IV_HDVS == 2
    assert collisions.played_hdvs({"n_hdvs": 0}, 3) == 3  # --n-hdvs overrides what the run trained with
