"""evaluate.py: the real script on checkpoints that train.py wrote, and the definitions behind the tables."""

import csv
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import evaluate  # noqa: E402
import report  # noqa: E402
import runfolder  # noqa: E402
import train  # noqa: E402

TINY = ["--scenario", "intersection", "--batch-size", "10", "--episodes", "3", "--no-tensorboard"]


def run_script(script, *flags, timeout=300):
    return subprocess.run([sys.executable, script, *flags], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory):
    """Two tiny training runs (IntNet with 2 streams, IC3Net with 1) written by train.py."""
    out = tmp_path_factory.mktemp("runs")
    for method, streams in (("intnet", "2"), ("ic3net", "1")):
        result = run_script("train.py", *TINY, "--method", method, "--streams", streams, "--out", str(out))
        assert result.returncode == 0, result.stderr
    return out


@pytest.fixture(scope="module")
def evaluated(runs_dir, tmp_path_factory):
    results = tmp_path_factory.mktemp("results")
    result = run_script("evaluate.py", "--runs", str(runs_dir), "--results", str(results), "--episodes", "2",
                        "--workers", "2", "--render")
    assert result.returncode == 0, result.stderr
    return results, result.stdout


def test_tables_and_figures_from_the_checkpoints(evaluated):
    results, _ = evaluated
    for name in ("table1_arrival", "table2_scalability", "table3_scheduler", "fig8_horizon"):
        assert (results / f"{name}.md").exists() and (results / f"{name}.csv").exists()
    for name in ("fig4_team_reward", "fig5_success", "fig6b_collision_vs_cavs", "fig7_comm_heatmaps", "fig8_horizon"):
        assert (results / f"{name}.png").stat().st_size > 1000
    table1 = (results / "table1_arrival.md").read_text()
    intnet_row = next(line for line in table1.splitlines() if line.startswith("| IntNet"))
    assert "(n=1)" in intnet_row.split("|")[3]  # the intersection cell has one seed (then a † if below the floor)
    assert "missing runs:" in table1 and "magic/intersection" in table1 and "intnet/highway" in table1
    assert "actions sampled" in table1 and "env seeds 1000000000+i" in table1
    # floor and ceiling rows on the same test seeds, in Table I and in their own table
    for label in ("*rule (privileged)*", "*random*", "*always SLOWER*", "*always FASTER*"):
        assert f"| {label} |" in table1
    assert "best constant action per scenario: Intersection: constant:" in table1
    reference = (results / "reference_policies.md").read_text()
    # only the references of the runs' cells (intersection, 4 CAVs): 5 constants, random, rule
    assert reference.count("| Intersection |") == 7 and "| Highway |" not in reference
    table2 = (results / "table2_scalability.md").read_text()
    row4 = next(line for line in table2.splitlines() if line.startswith("| 4 |"))
    assert row4.count("(n=1)") == 4  # IntNet and IC3Net at the default 4 CAVs: collision and arrival each
    assert "intnet/n=6" in table2  # listed as missing
    with open(results / "runs.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert {r["method"] for r in rows} == {"intnet", "ic3net"}
    assert all(r["eval_seeds"] == "1000000000..1000000001" and r["episodes"] == "2" for r in rows)
    assert all(r["links_outside_range"] == "0" for r in rows)  # no message beyond 60 m in any test episode


def test_each_run_gets_a_one_line_verdict_against_the_floors(evaluated):
    _, stdout = evaluated
    lines = [line for line in stdout.splitlines() if line.startswith("intersection__")]
    assert len(lines) == 2
    for line in lines:  # its arrival and collision beside the best constant action's and the rule's, and a verdict
        assert "(best constant)" in line and "| rule " in line and "->" in line


def test_render_gif_has_one_frame_per_step(evaluated):
    from PIL import Image

    results, _ = evaluated
    gifs = sorted(results.glob("*.gif"))
    assert [g.name for g in gifs] == ["intersection__ic3net__0_episode0.gif", "intersection__intnet__0_episode0.gif"]
    with Image.open(gifs[1]) as gif:
        assert 2 <= gif.n_frames <= 16  # at most 15 steps + the final frame
        frame = np.asarray(gif.convert("RGB"))
    assert frame.std() > 10  # a real rendered road, not a blank (black) frame


def test_evaluation_is_cached_and_repeatable(runs_dir, evaluated, tmp_path):
    results, _ = evaluated
    cache = runs_dir / "intersection__intnet__0" / "eval_sampled_2.json"
    first = json.loads(cache.read_text())
    # --force re-plays the same seeded test episodes in one process: identical numbers
    again = run_script("evaluate.py", "--runs", str(runs_dir / "intersection__intnet__0"), "--results", str(tmp_path),
                       "--episodes", "2", "--workers", "1", "--force", "--no-references")
    assert again.returncode == 0, again.stderr
    second = json.loads(cache.read_text())
    assert first["per_episode"] == second["per_episode"]


def test_cache_follows_the_checkpoints_content_not_its_mtime(runs_dir, evaluated, tmp_path, monkeypatch):
    """A copy of a run folder (a fresh clone: every file gets a new mtime) reuses its cached evaluation;
    a checkpoint with other contents (training went on) is evaluated again."""
    import shutil

    copy = tmp_path / "intersection__intnet__0"
    shutil.copytree(runs_dir / "intersection__intnet__0", copy, copy_function=shutil.copyfile)  # new mtimes
    run = evaluate.find_runs(str(copy))[0]
    args = evaluate.parse_args(["--runs", str(copy), "--episodes", "2", "--workers", "1"])

    def no_play(*a, **k):
        raise AssertionError("played an episode: the cache was not used")

    monkeypatch.setattr(evaluate, "run_episode", no_play)
    cached = json.loads((copy / "eval_sampled_2.json").read_text())
    assert evaluate.evaluate_run(run, args) == cached
    ckpt = runfolder.load_checkpoint(str(copy / "checkpoint.pt"))
    ckpt["episodes"] += 1  # as if training had gone on
    import torch

    torch.save(ckpt, copy / "checkpoint.pt")
    with pytest.raises(AssertionError, match="cache was not used"):
        evaluate.evaluate_run(run, args)


def test_engine_backend_plays_the_same_test_episodes(runs_dir, evaluated, tmp_path):
    """--backend engine evaluates on engine.py: the same test episodes, number for number, cached apart."""
    result = run_script("evaluate.py", "--runs", str(runs_dir / "intersection__intnet__0"), "--results", str(tmp_path),
                        "--episodes", "2", "--workers", "1", "--backend", "engine", "--no-references")
    assert result.returncode == 0, result.stderr
    on_env = json.loads((runs_dir / "intersection__intnet__0" / "eval_sampled_2.json").read_text())
    on_engine = json.loads((runs_dir / "intersection__intnet__0" / "eval_sampled_2_engine.json").read_text())
    assert on_env["per_episode"] == on_engine["per_episode"]
    refused = run_script("evaluate.py", "--runs", str(runs_dir), "--backend", "engine", "--render")
    assert refused.returncode == 2 and "--backend highway-env" in refused.stderr


def test_greedy_mode_is_stated(runs_dir, tmp_path):
    result = run_script("evaluate.py", "--runs", str(runs_dir), "--only", "*ic3net*", "--results", str(tmp_path),
                        "--episodes", "2", "--workers", "1", "--greedy", "--no-references")
    assert result.returncode == 0, result.stderr
    assert "actions greedy (argmax)" in (tmp_path / "table1_arrival.md").read_text()
    assert (runs_dir / "intersection__ic3net__0" / "eval_greedy_2.json").exists()


@pytest.mark.parametrize("flags, expected", [
    (["--episodes", "0"], "--episodes must be a positive integer"),
    (["--runs", "/no/such/folder"], "no such folder"),
])
def test_bad_flags_exit_2(flags, expected):
    result = run_script("evaluate.py", *flags)
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1 and expected in result.stderr


# ---------------------------------------------------------------------------------------------
# Definitions (in-process, no training)
# ---------------------------------------------------------------------------------------------
def test_graph_density_counts_possible_directed_links():
    """3 CAVs; 0-1 and 1-2 in range, 0-2 not: 4 possible directed links. Agent 1 hears 0 and 2,
    agent 0 hears nobody, agent 2 hears 1: 3 of 4 used; the diagonal never counts."""
    comm = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], dtype=bool)[None]
    adjacency = np.array([[0, 0, 0], [1, 1, 1], [0, 1, 0]], dtype=bool)[None, None]
    used, possible, outside = runfolder.link_counts(adjacency, comm)
    assert used.tolist() == [[3]] and possible.tolist() == [4] and outside.tolist() == [[0]]
    adjacency[0, 0, 0, 2] = True  # 0 hears 2, out of range: reported as a violation
    assert runfolder.link_counts(adjacency, comm)[2].tolist() == [[1]]


def test_cells_are_mean_and_sample_std_over_seeds():
    assert evaluate.cell([10.0, 20.0, 30.0]) == "20.0 ± 10.0 (n=3)"
    assert evaluate.cell([42.0]) == "42.0 (n=1)"
    assert evaluate.cell([]) == "-"
    assert evaluate.cell([0.4, None], digits=2) == "0.40 (n=1)"  # No-Comm has no density


def test_bootstrap_ci_resamples_seeds_then_episodes_within_strata():
    """evaluate.stratified_bootstrap_ci: stage 1 (runs) widens the interval when seeds disagree, stage 2
    (episodes) gives one run an interval close to Wilson's, strata never mix, and it is repeatable."""
    ci = evaluate.stratified_bootstrap_ci
    rate = lambda k: 100.0 * (np.arange(100) < k)  # noqa: E731  a run with k of 100 test episodes arrived
    assert ci([[rate(100)] * 3]) == (100.0, 100.0)
    low, high = ci([[rate(90)]])                               # one run: the test episodes' noise only
    wilson = evaluate.wilson_interval(90, 100)
    assert abs(low - wilson[0]) < 2.5 and abs(high - wilson[1]) < 2.5
    agree = ci([[rate(50)] * 3])
    disagree = ci([[rate(0), rate(50), rate(100)]])            # same mean, seeds far apart
    assert disagree[1] - disagree[0] > 3 * (agree[1] - agree[0])
    assert disagree[0] <= 1.0 and disagree[1] >= 99.0          # all three seeds can be drawn alike (p = 1/27)
    # strata are resampled on their own: a stratum of 0s and one of 100s always average to 50
    assert ci([[rate(0)] * 3, [rate(100)] * 3]) == (50.0, 50.0)
    assert ci([[rate(90), rate(70)]]) == ci([[rate(90), rate(70)]])
    assert all(np.isnan(ci([[rate(90)], []])))                 # a stratum without runs: no interval


def test_table1_cells_and_csv_carry_the_ci_and_the_mean_over_the_paper_scenarios(tmp_path):
    results = [fake_result(sc, "intnet", s, a) for sc, rates in (("highway", (90.0, 70.0)), ("intersection", (60.0, 60.0)),
                                                                  ("merge", (30.0, 50.0))) for s, a in enumerate(rates)]
    report.make_tables(results, evaluate.Args(results=str(tmp_path)))
    with open(tmp_path / "table1_arrival.csv") as fh:
        rows = {r["scenario"]: r for r in csv.DictReader(fh) if r["method"] == "intnet"}
    hw = rows["highway"]
    assert (float(hw["ci95_low"]), float(hw["ci95_high"])) == evaluate.stratified_bootstrap_ci([[
        100.0 * (np.arange(100) < 90), 100.0 * (np.arange(100) < 70)]])
    assert float(hw["ci95_low"]) < 80.0 < float(hw["ci95_high"])
    mean3 = rows["mean:highway+intersection+merge"]
    assert float(mean3["mean"]) == 60.0 and float(mean3["ci95_low"]) < 60.0 < float(mean3["ci95_high"])
    assert rows["highway-far"]["ci95_low"] == "nan"           # no runs, no interval
    intnet = next(line for line in (tmp_path / "table1_arrival.md").read_text().splitlines() if line.startswith("| IntNet"))
    assert intnet.split("|")[6].strip() == f"60.0 [{float(mean3['ci95_low']):.1f}, {float(mean3['ci95_high']):.1f}]"


def fake_result(scenario, method, seed, arrival, n_agents=None, horizon=2, scheduler=True, density=0.5):
    return {"run": f"{scenario}__{method}__{seed}", "scenario": scenario, "method": method, "seed": seed,
            "n_agents": n_agents or evaluate.default_n(scenario), "horizon": horizon, "scheduler": scheduler,
            "trained_episodes": 1000, "mode": "sampled", "episodes": 100, "eval_seeds": "", "arrival_rate": arrival,
            "collision_rate": 100.0 - arrival, "team_return": 0.0, "graph_density": density, "links_outside_range": 0,
            "payload_bytes": 3152, "fleet_bytes_per_step": 1000.0, "env_version": "v2", "per_episode": [{"arrived_all": i < arrival} for i in range(100)]}


def fake_reference(policy, arrival, scenario="highway"):
    return {**fake_result(scenario, policy, None, arrival), "run": f"reference:{policy}", "discounted_team_return": 1.0}


def test_best_constant_is_the_highest_arrival_and_ties_go_to_the_action_that_changes_least():
    """On the intersection LANE_LEFT, IDLE and LANE_RIGHT drive alike (one lane per route): the tie is
    named IDLE; a strictly higher arrival rate wins whatever its name."""
    refs = {f"constant:{a}": fake_reference(f"constant:{a}", 31.0, "intersection")
            for a in ("LANE_LEFT", "IDLE", "LANE_RIGHT")}
    refs["constant:SLOWER"] = fake_reference("constant:SLOWER", 0.0, "intersection")
    assert evaluate.best_constant(refs) == ("constant:IDLE", 31.0)
    refs["constant:LANE_RIGHT"] = fake_reference("constant:LANE_RIGHT", 32.0, "intersection")
    assert evaluate.best_constant(refs) == ("constant:LANE_RIGHT", 32.0)
    assert evaluate.best_constant({"rule": fake_reference("rule", 99.0)}) is None


def test_learned_cell_that_does_not_beat_the_best_constant_is_flagged(tmp_path):
    """A learned highway cell at the best constant's arrival rate (or within its 95% interval) is
    marked; one clearly above is not; runs of another scenario version stay out of the tables."""
    refs = {("highway", 4): {"constant:SLOWER": fake_reference("constant:SLOWER", 92.0),
                             "constant:FASTER": fake_reference("constant:FASTER", 33.0),
                             "rule": fake_reference("rule", 99.0)}}
    args = evaluate.Args(results=str(tmp_path))
    results = [fake_result("highway", "nocomm", 0, 92.0), fake_result("highway", "intnet", 0, 100.0),
               {**fake_result("highway", "magic", 0, 100.0), "env_version": "v1"}]
    report.make_tables(results, args, refs)
    table1 = (tmp_path / "table1_arrival.md").read_text()
    row = lambda label: next(line for line in table1.splitlines() if line.startswith(f"| {label}"))  # noqa: E731
    assert row("No Comm").split("|")[2].strip() == "92.0 [86.0, 97.0] (n=1) †"  # one seed: the episodes' CI only
    assert "†" not in row("IntNet") and "100.0 [100.0, 100.0] (n=1)" in row("IntNet")
    assert row("MAGIC").split("|")[2].strip() == "-"  # a v1 run is not a v2 cell
    assert "| *always SLOWER* | 92.0 |" in table1 and "| *rule (privileged)* | 99.0 |" in table1
    assert "Highway: constant:SLOWER 92.0%" in table1 and "nocomm/highway" in table1
    assert evaluate.beats_floor([fake_result("highway", "x", 0, 97.0)], 92.0) is False  # 97/100: CI reaches 92
    assert evaluate.beats_floor([fake_result("highway", "x", 0, 99.0)], 92.0) is True


def test_table1_runs_lists_each_learned_run_beside_the_best_constant_and_the_rule(tmp_path):
    """table1_runs.md: one row per learned main-setting run with its entropy, critic and action shares,
    then the scenario's best constant action and the rule; the † follows the run's own arrival."""
    shares = {f: 0.0 for f in evaluate.runfolder.ACTION_SHARE_FIELDS}
    refs = {("merge", 3): {"constant:LANE_LEFT": {**fake_reference("constant:LANE_LEFT", 12.0, "merge"), **shares,
                                                  "share_LANE_LEFT": 1.0},
                           "constant:IDLE": {**fake_reference("constant:IDLE", 0.0, "merge"), **shares, "share_IDLE": 1.0},
                           "rule": {**fake_reference("rule", 97.0, "merge"), **shares, "share_IDLE": 0.7}}}
    learned = {**fake_result("merge", "intnet", 0, 66.0), "entropy": 0.7, "explained_variance": 0.18,
               "discounted_team_return": 5.29, **shares, "share_FASTER": 0.64, "share_SLOWER": 0.36}
    flat = {**fake_result("merge", "nocomm", 0, 13.0), "late_train_arrival": 40.2, "entropy": 0.01, "explained_variance": 0.5,
            "discounted_team_return": 3.6, **shares, "share_LANE_LEFT": 1.0}
    other = fake_result("merge", "intnet", 0, 90.0, horizon=4)  # not a main-setting run: not listed
    report.make_tables([learned, flat, other], evaluate.Args(results=str(tmp_path)), refs)
    rows = [line for line in (tmp_path / "table1_runs.md").read_text().splitlines() if line.startswith("| Lane Merging")]
    assert rows == [
        "| Lane Merging | No Comm | 0 | 1,000 | 13 † | 40 | 87 | 3.60 | 0.01 | 0.50 | 1.00 / 0.00 / 0.00 / 0.00 / 0.00 |",
        "| Lane Merging | IntNet (Ours) | 0 | 1,000 | 66 | - | 34 | 5.29 | 0.70 | 0.18 | 0.00 / 0.00 / 0.00 / 0.64 / 0.36 |",
        "| Lane Merging | *always LANE_LEFT* | - | - | 12 | - | 88 | 1.00 | - | - | 1.00 / 0.00 / 0.00 / 0.00 / 0.00 |",
        "| Lane Merging | *rule (privileged)* | - | - | 97 | - | 3 | 1.00 | - | - | 0.00 / 0.70 / 0.00 / 0.00 / 0.00 |"]
    with open(tmp_path / "table1_runs.csv") as fh:
        csv_rows = list(csv.DictReader(fh))
    assert [(r["policy"], r["beats_best_constant"]) for r in csv_rows] == [
        ("nocomm", "False"), ("intnet", "True"), ("constant:LANE_LEFT", ""), ("rule", "")]


def test_runs_md_lists_every_run_with_its_training_settings(tmp_path):
    settings = dict(lr=1e-3, lr_schedule="linear", batch_size=25, streams=16, advantage_norm=True, entropy_coeff=0.05, value_coeff=0.01,
                    gamma=0.9, reward="method", updates=506)
    results = [{**fake_result("merge", "nocomm", 0, 67.0), **settings}, fake_result("merge", "intnet", 0, 12.0)]
    report.make_tables(results, evaluate.Args(results=str(tmp_path)))
    rows = [line for line in (tmp_path / "runs.md").read_text().splitlines() if line.startswith("| merge__")]
    assert rows[0].startswith("| merge__nocomm__0 | 0.001 linear | 25 | 16 | yes | 0.05 | 0.01 | 0.9 | method | 1,000 | 506 | 67 | 33 |")
    assert rows[1].startswith("| merge__intnet__0 | - | - | - | - | - | - | - | - | 1,000 | - | 12 | 88 |")  # settings unknown
    with open(tmp_path / "runs.csv") as fh:
        assert next(csv.DictReader(fh))["batch_size"] == "25"


def test_constant_twin_names_the_constant_action_a_run_drives_like(tmp_path):
    """runs.md's constant twin: the constant action that ends the most test episodes exactly as the run
    does (length, flags and team return on the same seeds), whatever the run's action shares say."""
    def episodes(returns, steps=5):
        return [{"arrived_all": False, "collided": True, "team_return": g, "steps": steps} for g in returns]

    returns = [0.1 * i for i in range(100)]
    refs = {("intersection", 6): {
        "constant:FASTER": {**fake_reference("constant:FASTER", 6.0, "intersection"), "per_episode": episodes(returns)},
        "constant:IDLE": {**fake_reference("constant:IDLE", 8.0, "intersection"),
                          "per_episode": episodes(returns[:40] + [g + 0.5 for g in returns[40:]])},
        "rule": {**fake_reference("rule", 97.0, "intersection"),  # ends every episode as the run: not a constant
                 "per_episode": episodes(returns[:98] + [-1.0, -2.0])}}}
    twin = {**fake_result("intersection", "ic3net", 0, 6.0, n_agents=6),
            "per_episode": episodes(returns[:98] + [-1.0, -2.0])}
    longer = {**fake_result("intersection", "ic3net", 1, 6.0, n_agents=6), "per_episode": episodes(returns, steps=6)}
    elsewhere = {**fake_result("intersection", "ic3net", 2, 6.0, n_agents=8), "per_episode": episodes(returns)}
    assert evaluate.constant_twin(twin, refs[("intersection", 6)]) == ("FASTER", 98, 100)
    assert evaluate.constant_twin(longer, refs[("intersection", 6)]) == ("none", 0, 100)  # the steps count
    report.make_tables([twin, longer, elsewhere], evaluate.Args(results=str(tmp_path)), refs)
    rows = [line for line in (tmp_path / "runs.md").read_text().splitlines() if line.startswith("| intersection__")]
    assert [row.rsplit("|", 2)[1].strip() for row in rows] == ["FASTER 98/100", "none 0/100", "-"]  # n = 8: no refs
    with open(tmp_path / "runs.csv") as fh:
        assert [(r["constant_twin"], r["constant_twin_episodes"]) for r in csv.DictReader(fh)] == [
            ("FASTER", "98"), ("none", "0"), ("", "")]


def test_figures_draw_the_best_constant_and_the_rule_beside_the_learned_points(tmp_path, monkeypatch):
    """Figs. 6b and 8 carry the floor (best constant by arrival, dotted) and the ceiling (rule, dashed)
    on the same test seeds: Fig. 8 as two levels, Fig. 6b as one point per CAV count."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    close = plt.close
    monkeypatch.setattr(plt, "close", lambda fig=None: None)  # keep the figures to read their lines
    refs = {("merge", 3): {"constant:LANE_LEFT": fake_reference("constant:LANE_LEFT", 12.0, "merge"),
                           "constant:IDLE": fake_reference("constant:IDLE", 0.0, "merge"),
                           "rule": fake_reference("rule", 97.0, "merge")}}
    for n, (idle, rule) in {2: (67.0, 100.0), 6: (8.0, 97.0)}.items():
        refs[("intersection", n)] = {"constant:IDLE": fake_reference("constant:IDLE", idle, "intersection"),
                                     "constant:SLOWER": fake_reference("constant:SLOWER", 0.0, "intersection"),
                                     "rule": fake_reference("rule", rule, "intersection")}
    results = [fake_result("merge", "intnet", 0, 80.0, horizon=h) for h in (1, 2)]
    results += [fake_result("intersection", "ic3net", 0, a, n_agents=n) for n, a in ((2, 90.0), (6, 6.0))]
    before = set(plt.get_fignums())
    report.plot_bars(results, evaluate.Args(results=str(tmp_path)), refs)
    fig6b, fig8 = [plt.figure(k) for k in sorted(set(plt.get_fignums()) - before)]
    lines = {line.get_label(): (list(line.get_xdata()), list(line.get_ydata()), line.get_linestyle())
             for line in fig8.axes[0].lines if not line.get_label().startswith("_")}
    assert lines["always LANE_LEFT (test)"][1:] == ([12.0, 12.0], ":")  # the merge's best constant by arrival
    assert lines["rule (privileged) (test)"][1:] == ([97.0, 97.0], "--")
    lines = {line.get_label(): (list(line.get_xdata()), list(line.get_ydata()))
             for line in fig6b.axes[0].lines if not line.get_label().startswith("_")}
    assert lines["best constant (IDLE, test)"] == ([2, 6], [33.0, 92.0])  # collision % of always-IDLE per count
    assert lines["rule (privileged, test)"] == ([2, 6], [0.0, 3.0])
    close(fig6b), close(fig8)


def test_tables_are_built_from_whatever_runs_exist(tmp_path):
    results = [fake_result("merge", "intnet", s, a) for s, a in ((0, 90.0), (1, 80.0))]
    results += [fake_result("merge", "intnet", 0, 50.0, horizon=4)]
    results += [fake_result("intersection", "intnet", 0, 70.0, scheduler=False, density=1.0)]
    results += [fake_result("intersection", "ic3net", 0, 60.0, n_agents=8)]
    args = evaluate.Args(results=str(tmp_path))
    report.make_tables(results, args)
    with open(tmp_path / "table1_arrival.csv") as fh:
        cell = next(r for r in csv.DictReader(fh) if r["method"] == "intnet" and r["scenario"] == "merge")
    assert float(cell["mean"]) == 85.0 and np.isclose(float(cell["std"]), np.std([90, 80], ddof=1))
    assert cell["n_seeds"] == "2"  # the H = 4 run is not a main-setting run
    fig8 = (tmp_path / "fig8_horizon.md").read_text()
    assert "| 2 | 85.0 ± 7.1 [76.5, 92.5] (n=2) |" in fig8 and "| 4 | 50.0 [40.0, 60.0] (n=1) |" in fig8 and "H=6" in fig8
    table3 = (tmp_path / "table3_scheduler.md").read_text()
    assert "| No Scheduler | 1.00 (n=1) | 3152 (n=1) | 1000 (n=1) | 70.0 [61.0, 78.0] (n=1) |" in table3  # density, bytes, success
    assert "missing runs: Scheduler" in table3
    table2 = (tmp_path / "table2_scalability.md").read_text()
    assert "| 8 | - | - | 40.0 (n=1) | 60.0 [50.0, 69.0] (n=1) |" in table2  # IC3Net at 8 CAVs: collision, then arrival


def test_late_training_arrival_weights_the_last_updates_by_their_episodes():
    """The last LATE_WINDOW episodes of progress.csv: each update weighted by the episodes it ended."""
    progress = {"episodes": np.array([1000.0, 4000.0, 6000.0, 6010.0]), "arrival_rate": np.array([0.0, 10.0, 50.0, 100.0])}
    # window 5000: the updates that end after episode 6010 - 5000, whole (3000 + 2000 + 10 episodes)
    assert evaluate.late_training_arrival(progress) == pytest.approx((10 * 3000 + 50 * 2000 + 100 * 10) / 5010)
    assert evaluate.late_training_arrival(progress, window=5) == 100.0  # whole updates: the last one alone
    # a log that ran past the evaluated checkpoint (6000 episodes): the rows after it stay out
    assert evaluate.late_training_arrival(progress, up_to=6000) == pytest.approx((10 * 3000 + 50 * 2000) / 5000)
    # a run (or checkpoint) shorter than the window has no "last 5k episodes": '-', not its whole mean
    assert evaluate.late_training_arrival(progress, up_to=4000) is None
    assert evaluate.late_training_arrival({"episodes": np.array([264.0, 528.0]), "arrival_rate": np.array([50.0, 68.0])}) is None
    assert evaluate.late_training_arrival(None) is None


def test_budgets_print_exactly_below_10k():
    assert [report.budget_text(n) for n in (528, 2179, 9999, 10_000, 100_015)] == ["528", "2,179", "9,999", "10k", "100k"]


def test_arrival_onset_is_the_first_block_of_training_episodes_that_arrives():
    """Blocks of LATE_WINDOW episodes, each update weighted by its episodes: the first block at 10% or more."""
    progress = {"episodes": np.array([4000.0, 5000.0, 7500.0, 10000.0, 12500.0]),
                "arrival_rate": np.array([0.0, 60.0, 4.0, 4.0, 60.0])}
    assert evaluate.arrival_onset(progress) == 5000  # (0 x 4000 + 60 x 1000) / 5000 = 12% in (0, 5000]
    # not 5000 at 20% (unweighted, that block would be 30%): 60% in (10000, 12500], the last, partial block,
    # which ends where the run ends
    assert evaluate.arrival_onset(progress, threshold=20.0) == 12500
    assert evaluate.arrival_onset({"episodes": np.array([264.0, 528.0]), "arrival_rate": np.array([50.0, 68.0])}) == 528
    assert evaluate.arrival_onset(progress, threshold=20.0, up_to=10000) is None  # the rows past the checkpoint stay out
    assert evaluate.arrival_onset(progress, threshold=61.0) is None and evaluate.arrival_onset(None) is None


def test_fig7_moments_entering_and_leaving():
    """Entering: the earliest step with the most possible links; leaving: the last with any."""
    possible_per_step = [2, 6, 6, 4, 2, 0]
    comm = np.zeros((6, 3, 3), dtype=bool)
    pairs = [(0, 1), (1, 0), (1, 2), (2, 1), (0, 2), (2, 0)]
    for t, k in enumerate(possible_per_step):
        for i, j in pairs[:k]:
            comm[t, i, j] = True
    episode = {"comm_mask": comm, "adjacency": np.zeros((6, 2, 3, 3), dtype=bool)}
    assert report.communication_moments(episode) == (1, 4)


def claims_results():
    """Three seeds of every cell, made so that each of the paper's five claims holds."""
    arrivals = {"nocomm": (60, 60, 10), "ic3net": (55, 70, 20), "commnet": (50, 40, 30), "magic": (70, 75, 60),
                "intnet": (95, 90, 92)}
    results = [fake_result(sc, m, s, a) for m, rates in arrivals.items() for sc, a in zip(report.PAPER_SCENARIOS, rates)
               for s in (0, 1, 2)]
    for n, (ours, theirs) in {2: (0, 0), 6: (3, 9), 8: (4, 12), 10: (5, 16)}.items():  # n = 4: Table I's runs
        results += [{**fake_result("intersection", m, s, 100.0 - c, n_agents=n), "collision_rate": c}
                    for m, c in (("intnet", ours), ("ic3net", theirs)) for s in (0, 1, 2)]
    at4 = {("intnet", 4): {"collision_rate": 2.0, "graph_density": 0.4}, ("ic3net", 4): {"collision_rate": 3.0}}
    results = [{**r, **at4.get((r["method"], r["n_agents"]), {})} if r["scenario"] == "intersection" else r for r in results]
    results += [fake_result("intersection", "intnet", s, 88.0, scheduler=False, density=1.0) for s in (0, 1, 2)]
    results += [fake_result("merge", "intnet", s, 80.0, horizon=h) for h in (1, 3, 4, 5, 6) for s in (0, 1, 2)]
    return results


def claim_verdicts(results, tmp_path):
    report.make_tables(results, evaluate.Args(results=str(tmp_path)))
    claims = [line for line in (tmp_path / "paper_comparison.md").read_text().splitlines() if "**" in line]
    assert len(claims) == 5
    return [line.rsplit("|", 2)[1].strip() for line in claims]


def test_paper_comparison_puts_each_cell_beside_the_paper(tmp_path):
    """paper_comparison.md: ours, our budget, the paper's value as printed and the difference, per cell."""
    report.make_tables(claims_results(), evaluate.Args(results=str(tmp_path)))
    text = (tmp_path / "paper_comparison.md").read_text()
    row = next(line for line in text.splitlines() if line.startswith("| Highway | IntNet (Ours) |"))
    assert row.startswith("| Highway | IntNet (Ours) | 95.0 ± 0.0 [") and row.endswith("(n=3) | 1,000 | 97.1 ± 2.6 | -2.1 |")
    assert "| 10 | IC3Net | 16.0 ± 0.0 (n=3) | 1,000 | 15.4 ± 7.4 | +0.6 |" in text  # no per-episode collisions: no CI
    assert "| 2 | IntNet (Ours) | 0.0 ± 0.0 (n=3) | 1,000 | 0.0 ± 0.12 | +0.0 |" in text   # the paper's digits
    assert "Intersection: IntNet 90.0 vs MAGIC 75.0;" in text
    with open(tmp_path / "paper_comparison.csv") as fh:
        row = next(r for r in csv.DictReader(fh) if r["cell"] == "ic3net/n=8")
    assert (float(row["paper_mean"]), float(row["paper_std"]), row["ours_n_seeds"]) == (12.3, 5.12, "3")
    assert float(row["difference"]) == pytest.approx(12.0 - 12.3)


def edit(results, change, **want):
    return [{**r, **change} if all(r.get(k) == v for k, v in want.items()) else r for r in results]


@pytest.mark.parametrize("case, breaks", [
    ("as made", None),
    ("MAGIC above IntNet at the intersection", 0),
    ("MAGIC's merge above its intersection", 1),
    ("IntNet's collisions rise fastest", 2),
    ("IntNet's collisions at 10 CAVs above IC3Net's", 2),
    ("the scheduler at 0.6 of the full density", 3),
    ("the scheduler loses success", 3),
    ("H = 3 above H = 2", 4),
])
def test_each_claim_fails_when_its_rule_does(case, breaks, tmp_path):
    """One change to the made-up cells breaks one claim, and that claim alone."""
    r = claims_results()
    if case == "MAGIC above IntNet at the intersection":
        r = edit(r, {"arrival_rate": 95.0}, method="magic", scenario="intersection")
    elif case == "MAGIC's merge above its intersection":
        r = edit(r, {"arrival_rate": 78.0}, method="magic", scenario="merge")
    elif case == "IntNet's collisions rise fastest":                # slope 1.6 vs 1.05, yet lower at 10 (15 vs 16)
        r = edit(r, {"collision_rate": 15.0}, method="intnet", n_agents=10)
        r = edit(r, {"collision_rate": 10.0}, method="ic3net", n_agents=2)
    elif case == "IntNet's collisions at 10 CAVs above IC3Net's":   # slope lower, yet higher at 10
        r = edit(r, {"collision_rate": 20.0}, method="intnet", n_agents=2)
        r = edit(r, {"collision_rate": 17.0}, method="intnet", n_agents=10)
    elif case == "the scheduler at 0.6 of the full density":
        r = edit(r, {"graph_density": 0.6}, method="intnet", scenario="intersection", scheduler=True, n_agents=4)
    elif case == "the scheduler loses success":                     # 90 [~86, ~94] against 99
        r = edit(r, {"arrival_rate": 99.0}, method="intnet", scenario="intersection", scheduler=False)
    elif case == "H = 3 above H = 2":
        r = edit(r, {"arrival_rate": 95.0}, method="intnet", scenario="merge", horizon=3)
    expected = ["**supported**"] * 5
    if breaks is not None:
        expected[breaks] = "**not supported**"
    assert claim_verdicts(r, tmp_path) == expected


def test_a_tie_with_the_merge_counts_as_the_merge_lowest(tmp_path):
    r = edit(claims_results(), {"arrival_rate": 10.0}, method="nocomm", scenario="intersection")  # 10 = its merge
    assert claim_verdicts(r, tmp_path)[1] == "**supported**"


def test_paper_comparison_verdicts_are_provisional_or_missing_without_three_seeds(tmp_path):
    results = [fake_result(sc, m, 0, 90.0 if m == "intnet" else 50.0) for m in report.METHOD_ORDER
               for sc in report.PAPER_SCENARIOS]
    report.make_tables(results, evaluate.Args(results=str(tmp_path)))
    claims = [line for line in (tmp_path / "paper_comparison.md").read_text().splitlines() if "**" in line]
    assert claims[0].endswith("| **supported** (provisional: 1 seed) |")
    assert claims[1].endswith("| **supported** (provisional: 1 seed) |")   # 50 everywhere: a tie counts
    assert all(line.endswith("| **not measured** |") for line in claims[2:])
    # a missing cell: the seed count is that of the cells that exist, and the gap is named
    results = [r for r in results if not (r["method"] == "magic" and r["scenario"] == "merge")]
    claims = claim_verdicts(results, tmp_path)
    assert claims[0] == "**supported** (provisional: 1 seed, some cells missing)"


def test_find_runs_keeps_folders_matching_any_of_the_globs(tmp_path):
    for name in ("merge__intnet__0", "merge__nocomm__0", "highway__intnet__1", "intersection__magic__0"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text("{}")
    names = lambda only: [r["name"] for r in evaluate.find_runs(str(tmp_path), only)]  # noqa: E731
    assert names("merge__*,*__intnet__1") == ["highway__intnet__1", "merge__intnet__0", "merge__nocomm__0"]
    assert names("intersection__*") == ["intersection__magic__0"] and len(names(None)) == 4


def test_table3_carries_the_intersections_best_constant_and_the_rule(tmp_path):
    refs = {("intersection", 4): {"constant:IDLE": fake_reference("constant:IDLE", 31.0, "intersection"),
                                  "constant:FASTER": fake_reference("constant:FASTER", 22.0, "intersection"),
                                  "rule": fake_reference("rule", 99.0, "intersection")}}
    report.make_tables([fake_result("intersection", "intnet", 0, 70.0)], evaluate.Args(results=str(tmp_path)), refs)
    table3 = (tmp_path / "table3_scheduler.md").read_text()
    assert "| *always IDLE* | - | - | - | 31.0 |" in table3 and "| *rule (privileged)* | - | - | - | 99.0 |" in table3
    assert "always FASTER" not in table3


def fake_run_folder(root, name, **args):
    import dataclasses

    a = dataclasses.asdict(train.Args(**args))
    (root / name).mkdir()
    (root / name / "config.json").write_text(json.dumps({"args": a, "n_agents": 4}))


def test_a_table_cell_refuses_runs_of_different_learner_settings(tmp_path, capsys):
    runs = tmp_path / "runs"
    runs.mkdir()
    fake_run_folder(runs, "merge__nocomm__0", scenario="merge", method="nocomm", seed=0)
    fake_run_folder(runs, "merge__nocomm-lrlinear__1", scenario="merge", method="nocomm", seed=1, lr_schedule="linear")
    fake_run_folder(runs, "merge__intnet__0", scenario="merge", method="intnet", seed=0, lr=1e-4)  # a cell of its own
    with pytest.raises(SystemExit) as refused:
        evaluate.main(["--runs", str(runs), "--results", str(tmp_path / "out"), "--no-references"])
    message = str(refused.value)
    assert "(merge nocomm)" in message and "merge__nocomm__0 (lr_schedule=constant)" in message
    assert "merge__nocomm-lrlinear__1 (lr_schedule=linear)" in message and "merge__intnet__0" not in message
    found = evaluate.find_runs(str(runs))
    evaluate.check_one_learner_per_cell(found, allow=True)   # --mixed-learners: named, not refused
    assert "mixes runs trained with different learner settings" in capsys.readouterr().err
    evaluate.check_one_learner_per_cell([r for r in found if "lrlinear" not in r["name"]])  # one setting per cell: fine
    fake_run_folder(runs, "merge__nocomm-entlinear__2", scenario="merge", method="nocomm", seed=2, entropy_schedule="linear")
    with pytest.raises(SystemExit, match=r"merge__nocomm-entlinear__2 \(entropy_schedule=linear\)"):
        evaluate.check_one_learner_per_cell([r for r in evaluate.find_runs(str(runs)) if "lrlinear" not in r["name"]])


def test_a_partial_table1_already_refutes_merge_hardest_when_merge_beats_a_measured_scenario(tmp_path):
    """Without the highway column: a baseline whose merge arrival is above its intersection arrival
    cannot have the merge as its lowest, whatever the highway gives; one that is below still could."""
    results = [r for r in claims_results() if r["scenario"] != "highway"]
    assert claim_verdicts(results, tmp_path)[1] == "**supported** (provisional: some cells missing)"
    easy_merge = [{**r, "arrival_rate": 85.0} if (r["scenario"], r["method"], r["n_agents"]) == ("merge", "ic3net", 3)
                  else r for r in results]
    assert claim_verdicts(easy_merge, tmp_path)[1] == "**not supported** (provisional: some cells missing)"


def priced(result, cost):
    """A fake result of a run trained with --comm-cost cost (run_key's comm_cost)."""
    return {**result, "run": result["run"].replace("intnet", f"intnet-cc{cost:g}"), "comm_cost": cost}


def test_a_price_on_links_keeps_its_runs_out_of_the_papers_cells_and_gives_them_their_own_row(tmp_path):
    """A run trained with --comm-cost is not the paper's scheduler: it must not enter Table I's IntNet cell or
    Table III's Scheduler row (run_key separates it); Table III gives each price a row of its own, sorted."""
    results = [fake_result("intersection", "intnet", s, 70.0, density=1.0) for s in (0, 1)]
    results += [priced(fake_result("intersection", "intnet", s, a, density=d), 1e-3)
                for s, a, d in ((0, 40.0, 0.2), (1, 50.0, 0.4))]
    results += [priced(fake_result("intersection", "intnet", 0, 60.0, density=0.8), 1e-4)]
    report.make_tables(results, evaluate.Args(results=str(tmp_path)))
    table3 = (tmp_path / "table3_scheduler.md").read_text()
    assert "| Scheduler | 1.00 ± 0.00 " in table3  # the two unpriced runs only
    rows = [line for line in table3.splitlines() if line.startswith("| Scheduler, price")]
    assert [r.split(" | ")[0] for r in rows] == ["| Scheduler, price 0.0001", "| Scheduler, price 0.001"]
    assert "| 0.30 ± 0.14 " in rows[1] and "45.0 ± 7.1" in rows[1]
    with open(tmp_path / "table1_arrival.csv") as fh:
        cell = next(r for r in csv.DictReader(fh) if r["method"] == "intnet" and r["scenario"] == "intersection")
    assert float(cell["mean"]) == 70.0 and cell["n_seeds"] == "2"


def test_a_density_target_is_a_setting_of_its_own_whatever_price_it_starts_from(tmp_path):
    """--comm-target runs (dual ascent from --comm-cost) form one Table III row per (target, step), apart from
    the fixed prices and from the paper's unpriced scheduler, even when they start at price 0."""
    target = lambda r, rho, step: {**r, "comm_target": (rho, step)}  # noqa: E731
    results = [fake_result("intersection", "intnet", 0, 70.0, density=1.0),
               target(fake_result("intersection", "intnet", 0, 50.0, density=0.4), 0.4, 1e-3),
               target(fake_result("intersection", "intnet", 1, 60.0, density=0.5), 0.4, 1e-3),
               target(fake_result("intersection", "intnet", 0, 20.0, density=0.0), 0.4, 1e-4),
               priced(fake_result("intersection", "intnet", 0, 30.0, density=0.0), 1e-3)]
    report.make_tables(results, evaluate.Args(results=str(tmp_path)))
    table3 = (tmp_path / "table3_scheduler.md").read_text()
    labels = [line.split(" | ")[0] for line in table3.splitlines() if line.startswith("| Scheduler")]
    assert labels == ["| Scheduler", "| Scheduler, price 0.001", "| Scheduler, density target 0.4 (step 0.0001)",
                      "| Scheduler, density target 0.4 (step 0.001)"]
    assert "| Scheduler | 1.00 (n=1) " in table3 and "| 0.45 ± 0.07 " in table3 and "55.0 ± 7.1" in table3
    assert [p["setting"] for p in report.bandwidth_points(results)][-2:] == [
        "IntNet, density target 0.4 (step 0.0001)", "IntNet, density target 0.4 (step 0.001)"]


def test_the_bandwidth_curve_runs_from_no_comm_at_density_0_to_no_scheduler_at_1(tmp_path):
    results = [fake_result("intersection", "nocomm", 0, 50.0, density=float("nan")),
               fake_result("intersection", "intnet", 0, 70.0, density=0.9),
               fake_result("intersection", "intnet", 0, 68.0, scheduler=False, density=1.0),
               priced(fake_result("intersection", "intnet", 0, 40.0, density=0.1), 3e-3),
               priced(fake_result("intersection", "intnet", 1, 60.0, density=0.5), 3e-3),
               fake_result("merge", "intnet", 0, 90.0, density=0.3)]  # another scenario: not a point
    points = report.bandwidth_points(results)
    assert [p["setting"] for p in points] == ["No-Comm", "IntNet, price 0", "IntNet, price 0.003", "IntNet, no scheduler"]
    assert [p["density_mean"] for p in points] == [0.0, 0.9, pytest.approx(0.3), 1.0]
    assert points[2]["arrival_mean"] == 50.0 and points[2]["n_seeds"] == 2 and points[2]["seeds"] == "0 1"
    written = report.plot_bandwidth(results, evaluate.Args(results=str(tmp_path)))
    assert [os.path.basename(w) for w in written] == ["fig_bandwidth.png", "fig_bandwidth.csv"]
    with open(tmp_path / "fig_bandwidth.csv") as fh:
        assert [r["setting"] for r in csv.DictReader(fh)] == [p["setting"] for p in points]
    assert report.plot_bandwidth(results[:1], evaluate.Args(results=str(tmp_path / "none"))) == []  # no IntNet run


def test_a_slimmed_run_evaluates_as_before_from_its_re_keyed_cache_and_refuses_to_resume(runs_dir, evaluated, tmp_path):
    """sweep.slim_run: the checkpoint loses the optimiser and RNG state only, so the slim file evaluates to
    exactly the cached result (which it re-keys instead of evaluating again); --resume refuses it in one line."""
    import shutil
    from tools import sweep

    run_dir = tmp_path / "intersection__intnet__0"
    shutil.copytree(runs_dir / "intersection__intnet__0", run_dir)
    cache_name = next(n for n in os.listdir(run_dir) if n.startswith("eval_"))
    # a run trained before resume.pt existed: one full checkpoint.pt, its evaluation keyed by that file
    os.replace(run_dir / "resume.pt", run_dir / "checkpoint.pt")
    cached = json.loads((run_dir / cache_name).read_text())
    cached["checkpoint_sha256"] = evaluate.checkpoint_digest(str(run_dir / "checkpoint.pt"))
    (run_dir / cache_name).write_text(json.dumps(cached))
    full = runfolder.load_checkpoint(str(run_dir))
    before = json.loads((run_dir / cache_name).read_text())
    assert "re-keyed" in sweep.slim_run(str(run_dir)) and sweep.slim_run(str(run_dir)) == "already policy-only"
    slim = runfolder.load_checkpoint(str(run_dir))
    assert set(full) - set(slim) == set(runfolder.RESUME_ONLY) and slim["policy_only"]
    assert all(torch.equal(full["model"][k], slim["model"][k]) for k in full["model"])
    after = json.loads((run_dir / cache_name).read_text())
    assert after["checkpoint_sha256"] == evaluate.checkpoint_digest(str(run_dir / "checkpoint.pt")) != before["checkpoint_sha256"]
    assert {k: v for k, v in after.items() if k != "checkpoint_sha256"} == {k: v for k, v in before.items() if k != "checkpoint_sha256"}
    run = evaluate.find_runs(str(tmp_path))[0]
    args = evaluate.Args(runs=str(tmp_path), episodes=before["episodes"], workers=1)
    assert evaluate.evaluate_run(run, args)["per_episode"] == before["per_episode"]  # the cache hits
    fresh = evaluate.evaluate_run(run, dataclasses.replace(args, force=True))  # played again from the slim file
    assert fresh["per_episode"] == before["per_episode"] and fresh["arrival_rate"] == before["arrival_rate"]
    result = run_script("train.py", "--resume", str(run_dir), "--episodes", "6")
    assert result.returncode == 2 and "holds the policy only" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize("method", list(train.METHODS))
def test_batched_test_episodes_are_the_episodes_played_one_by_one(method):
    """run_episodes_batched (evaluate.py --backend engine): 8 test episodes as one engine batch, each row
    drawing from its own generator seeded as run_episode seeds torch, give run_episode's episodes: the
    same actions, observations, rewards, links, draws and metrics; log-probabilities, entropies and values
    to float rounding (a B = 8 matrix product may round differently from B = 1)."""
    import engine
    import intnet

    torch.manual_seed(0)
    spec = {"scenario": "intersection", "backend": "engine"}
    env, model = evaluate.build_env_and_model(method, spec, dataclasses.asdict(intnet.IntNetConfig()))
    one = [evaluate.run_episode(env, model, *train.eval_seeds(i)) for i in range(8)]
    many = evaluate.run_episodes_batched(engine.BatchedScenario("intersection", 8), model, list(range(8)))
    assert len({len(e["actions"]) for e in one}) > 1, "episodes of one length would not test the running mask"
    for a, b in zip(one, many):
        assert a["metrics"] == b["metrics"]
        for key in a["draws"]:
            np.testing.assert_array_equal(a["draws"][key], b["draws"][key])
        for key in ("log_prob", "entropy", "value"):
            np.testing.assert_allclose(a[key], b[key], atol=1e-5)
        for key in set(a) - {"draws", "metrics", "log_prob", "entropy", "value"}:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_reference_caches_are_keyed_by_the_simulator_that_played_them(tmp_path):
    """A cached reference evaluation is reused only while the sources that played it are unchanged: env.py,
    rules.py for both backends, and engine.py for the engine's. The committed env.py caches
    (results/reference) carry today's key, so a fresh clone reuses them."""
    import glob
    import shutil

    committed = [json.loads(open(p).read())["source"] for p in glob.glob(os.path.join(evaluate.COMMITTED_RESULTS, "reference", "*.json"))]
    assert committed and set(committed) == {evaluate.source_fingerprint("highway-env")}
    here = os.path.dirname(os.path.abspath(evaluate.__file__))
    for name in ("env.py", "rules.py", "engine.py"):
        shutil.copy(os.path.join(here, name), tmp_path / name)
    keys = {}
    for edited in (None, "engine.py", "rules.py"):
        if edited is not None:
            with open(tmp_path / edited, "a") as fh:
                fh.write("\n# an edit\n")
        keys[edited] = tuple(evaluate.source_fingerprint(backend, str(tmp_path)) for backend in ("highway-env", "engine"))
    assert keys[None] == (evaluate.source_fingerprint("highway-env"), evaluate.source_fingerprint("engine"))
    assert keys[None][0] != keys[None][1]
    assert keys["engine.py"][0] == keys[None][0] and keys["engine.py"][1] != keys[None][1]
    assert keys["rules.py"][0] != keys["engine.py"][0] and keys["rules.py"][1] != keys["engine.py"][1]


def test_first_episode_plays_held_out_seeds_cached_apart(runs_dir, evaluated, tmp_path):
    """--first-episode K plays test episodes K.. (env seeds 10**9 + K + i): the same episodes an evaluation
    from 0 plays at those indices, never the committed ones, and cached under another name."""
    import shutil

    copy = tmp_path / "intersection__intnet__0"
    shutil.copytree(runs_dir / "intersection__intnet__0", copy, ignore=shutil.ignore_patterns("eval_*.json"))
    run = evaluate.find_runs(str(copy))[0]
    common = ["--runs", str(copy), "--workers", "1", "--backend", "engine", "--no-references"]
    from_zero = evaluate.evaluate_run(run, evaluate.parse_args(common + ["--episodes", "3"]))
    held_out = evaluate.evaluate_run(run, evaluate.parse_args(common + ["--episodes", "2", "--first-episode", "1"]))
    assert held_out["eval_seeds"] == "1000000001..1000000002" and held_out["episodes"] == 2
    assert held_out["per_episode"] == from_zero["per_episode"][1:]
    assert (copy / "eval_sampled_2from1_engine.json").exists() and not (copy / "eval_sampled_2_engine.json").exists()
    args = evaluate.parse_args(common + ["--episodes", "2", "--first-episode", "1"])
    assert evaluate.reference_cache("r", "intersection", 4, "rule", args).endswith("__rule_2from1_engine.json")
    assert "held-out env seeds 1000000001..1000000002" == evaluate.seeds_label(args)
    with pytest.raises(SystemExit):
        evaluate.parse_args(common + ["--first-episode", "-1"])


def test_table2_is_drawn_on_the_runs_intersection_variant_when_no_table_iv_run_exists(tmp_path):
    """A folder of runs trained without the human drivers (scenario intersection-hdv0) gets a Table II of its own
    runs and references, titled with its variant; beside a Table IV run the table stays on Table IV's intersection
    and names the variant it leaves out; two variants and no Table IV run cannot share one table."""
    results = [fake_result("intersection-hdv0", "intnet", s, a, n_agents=6) for s, a in ((0, 70.0), (1, 50.0))]
    results += [fake_result("intersection-hdv0", "ic3net", 0, 20.0, n_agents=6)]
    refs = {("intersection-hdv0", 6): {"rule": fake_reference("rule", 99.0, "intersection-hdv0")}}
    report.make_tables(results, evaluate.Args(results=str(tmp_path)), refs)
    table2 = (tmp_path / "table2_scalability.md").read_text()
    assert "0 HDVs (variant)" in table2.splitlines()[0]
    row6 = next(line for line in table2.splitlines() if line.startswith("| 6 |"))
    assert row6 == "| 6 | 40.0 ± 14.1 (n=2) | 60.0 ± 14.1 [45.5, 74.0] (n=2) | 80.0 (n=1) | 20.0 [13.0, 28.0] (n=1) | 1 (99) |"
    assert "intnet/n=6" not in table2 and "intnet/n=4" in table2
    report.make_tables(results + [fake_result("intersection", "intnet", 0, 60.0, n_agents=6)],
                       evaluate.Args(results=str(tmp_path)), refs)
    table2 = (tmp_path / "table2_scalability.md").read_text()
    assert "| 6 | 40.0 (n=1)" in table2 and "not in this table (runs.md lists them): intersection-hdv0" in table2
    with pytest.raises(SystemExit, match="mix intersection variants"):
        report.table2_scenario(results + [fake_result("intersection-hdv1", "intnet", 0, 60.0, n_agents=6)])


def test_tables_i_and_iii_take_the_runs_intersection_variant_when_no_table_iv_run_exists(tmp_path):
    """A folder of runs trained without the human drivers fills Table I's intersection column and Table III with
    its own runs and its own variant's references (not left empty, not mixed with Table IV's references); beside a
    Table IV run the column stays Table IV's and names the variant it leaves out."""
    results = [fake_result("intersection-hdv0", "intnet", s, a) for s, a in ((0, 98.0), (1, 94.0))]
    results += [fake_result("intersection-hdv0", "intnet", 0, 90.0, scheduler=False)]
    results += [fake_result("intersection-hdv0", "nocomm", 0, 95.0)]
    refs = {("intersection-hdv0", 4): {"rule": fake_reference("rule", 100.0, "intersection-hdv0"),
                                       "constant:IDLE": fake_reference("constant:IDLE", 31.0, "intersection-hdv0")},
            ("intersection", 4): {"rule": fake_reference("rule", 99.0, "intersection")}}
    report.make_tables(results, evaluate.Args(results=str(tmp_path)), refs)
    table1 = (tmp_path / "table1_arrival.md").read_text().splitlines()
    header = table1[2]
    assert "Intersection, 0 HDVs (variant)" in header
    column = header.split(" | ").index("Intersection, 0 HDVs (variant)")
    cells = {line.split(" | ")[0].lstrip("| "): line.split(" | ")[column] for line in table1[4:] if line.startswith("|")}
    assert cells["IntNet (Ours)"].startswith("96.0 ± 2.8") and cells["No Comm"].startswith("95.0")
    assert cells["*rule (privileged)*"] == "100.0" and cells["*always IDLE*"] == "31.0"
    table3 = (tmp_path / "table3_scheduler.md").read_text()
    assert "0 HDVs (variant)" in table3.splitlines()[0] and "missing runs: none" in table3
    assert "| No Scheduler | 0.50 (n=1) | 3152 (n=1) | 1000 (n=1) | 90.0" in table3
    assert "| Scheduler |" in table3 and "| 96.0 ± 2.8" in table3.split("| Scheduler |")[1].splitlines()[0]
    report.make_tables(results + [fake_result("intersection", "nocomm", 0, 55.0)], evaluate.Args(results=str(tmp_path)), refs)
    table1 = (tmp_path / "table1_arrival.md").read_text()
    assert "| Intersection |" in table1 and "not in this table (runs.md lists them): intersection-hdv0" in table1


def write_table1(folder, cells, runs):
    """A results folder's table1_arrival.csv and table1_runs.csv with the fields evaluate.py writes."""
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "table1_arrival.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, ["method", "scenario", "metric", "mean", "std", "ci95_low", "ci95_high", "n_seeds", "seeds"])
        writer.writeheader()
        for method, scenario, mean, low, high, seeds in cells:
            writer.writerow({"method": method, "scenario": scenario, "metric": "arrival_rate", "mean": mean, "std": "",
                             "ci95_low": low, "ci95_high": high, "n_seeds": len(seeds.split()), "seeds": seeds})
    with open(folder / "table1_runs.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, ["scenario", "policy", "seed", "arrival_rate", "collision_rate", "discounted_team_return"])
        writer.writeheader()
        for scenario, policy, seed, arrival, collision, ret in runs:
            writer.writerow({"scenario": scenario, "policy": policy, "seed": seed, "arrival_rate": arrival,
                             "collision_rate": collision, "discounted_team_return": ret})


def test_compare_with_places_each_cell_against_the_other_interval(tmp_path):
    """--compare-with: a cell below the other folder's 95% interval reads 'below', one in it 'inside', one over
    it 'above'; the same seed's numbers there stand beside it; a cell the other folder lacks says so."""
    there, here = tmp_path / "there", tmp_path / "here"
    write_table1(there, [("nocomm", "merge", 80, 70, 90, "0 1 2"), ("intnet", "merge", 85, 80, 89, "0 1 2"),
                         ("magic", "merge", 86, 81, 91, "0 1 2")],
                 [("merge", "nocomm", 0, 78, 20, 5.9), ("merge", "nocomm", 1, 88, 10, 6.2), ("merge", "intnet", 0, 84, 15, 6.0), ("merge", "magic", 0, 90, 9, 6.1),
                  ("merge", "rule", "", 97, 0, 6.03)])
    write_table1(here, [("nocomm", "merge", 69, "", "", "0"), ("intnet", "merge", 85, "", "", "0"),
                        ("magic", "merge", 92, "", "", "0"), ("commnet", "merge", 75, "", "", "0"),
                        ("ic3net", "merge", "", "", "", "")],  # a cell without runs is not compared
                 [("merge", "nocomm", 0, 69, 30, 5.1), ("merge", "intnet", 0, 85, 14, 6.0), ("merge", "magic", 0, 92, 8, 6.2),
                  ("merge", "commnet", 0, 75, 25, 5.5), ("merge", "rule", "", 97, 0, 6.03)])
    text = report.compare_table1(str(here), str(there / "table1_arrival.csv"))
    with open(here / "comparison.csv") as fh:
        verdicts = {r["method"]: r["verdict"] for r in csv.DictReader(fh)}
    assert verdicts == {"nocomm": "below", "intnet": "inside", "magic": "above", "commnet": "no cell there"}
    no_comm = next(line for line in text.splitlines() if line.startswith("| No Comm"))
    assert "69 / 30 / 5.10" in no_comm and "80.0 [70.0, 90.0] (n=3)" in no_comm and "78 / 20 / 5.90" in no_comm


def test_compare_with_refuses_tables_of_other_test_episodes(tmp_path):
    """Two folders whose reference policies disagree were not played on the same test episodes: no verdicts."""
    there, here = tmp_path / "there", tmp_path / "here"
    write_table1(there, [("nocomm", "merge", 80, 70, 90, "0 1 2")], [("merge", "rule", "", 97, 0, 6.03)])
    write_table1(here, [("nocomm", "merge", 80, "", "", "0")], [("merge", "rule", "", 93, 0, 5.9)])
    with pytest.raises(ValueError, match="not played on the same test episodes"):
        report.compare_table1(str(here), str(there / "table1_arrival.csv"))
    with pytest.raises(SystemExit):
        evaluate.parse_args(["--runs", str(tmp_path), "--compare-with", str(there / "table1_runs.csv")])
    with pytest.raises(SystemExit):  # the table compared against would be rewritten by this evaluation
        evaluate.parse_args(["--runs", str(tmp_path), "--results", str(there), "--compare-with", str(there / "table1_arrival.csv")])
