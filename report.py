"""The paper's tables and figures (Tables I-III, Figs. 4-8), rendered from what evaluate.py measured.

Input: evaluate.py's evaluated runs (one dict per run: summarise's metrics and per-episode outcomes, run_key's
settings, training_settings) and its reference policies on the same test seeds ({(scenario, CAVs): {policy:
result}}); the learning curves also read each run's progress.csv. Output, under --results:
  make_tables           table1_arrival, table1_runs, table2_scalability, table3_scheduler, fig8_horizon,
                        paper_comparison, runs (.md and .csv); reference_table: reference_policies.{md,csv}
  compare_table1        comparison.{md,csv} (--compare-with): Table I against another results folder's
  plot_learning_curves  fig4_team_reward.png, fig5_success.png (Figs. 4-5)
  plot_bars             fig6b_collision_vs_cavs.png, fig8_horizon.png (Figs. 6b and 8)
  plot_comm_heatmaps    fig7_comm_heatmaps.png (Fig. 7, one test episode played again)
  plot_bandwidth        fig_bandwidth.{png,csv}: success against graph density
  channel_sweep         fig_channel_robustness.{png,csv,md} (--channel-sweep: the runs evaluated under V2V channels)
The statistics (mean ± std, the two-stage bootstrap CI, the floor test, the constant twin) are evaluate.py's;
this module arranges them, and plays episodes only for Fig. 7 and the channel sweep (through evaluate.py).
"""

from __future__ import annotations

import csv
import math
import os
import sys
from typing import Optional

import numpy as np

import runfolder

import train
from evaluate import (LATE_WINDOW, ONSET_ARRIVAL, TRAINING_FIELDS, Args, aggregate, beats_floor, best_constant,
                      build_env_and_model, constant_twin, default_n, episodes_per_update, evaluate_references,
                      evaluate_run, load_run, of_version, parse_sweep, read_progress, run_episode, run_key, runs_ci,
                      seeds_label, stat_text, unpriced, wilson_interval)

# ----------------------------------------------------------------------------------------------
# 1. Cells: the labels of the tables, and which runs fill which cell
# ----------------------------------------------------------------------------------------------
METHOD_ORDER = ["nocomm", "ic3net", "commnet", "magic", "intnet"]  # Table I's row order
METHOD_LABEL = {"nocomm": "No Comm", "ic3net": "IC3Net", "commnet": "CommNet", "magic": "MAGIC", "intnet": "IntNet (Ours)"}
SCENARIO_LABEL = {"highway": "Highway", "intersection": "Intersection", "merge": "Lane Merging",
                  "highway-far": "Highway 1000 m (variant)"}
PAPER_SCENARIOS = ("highway", "intersection", "merge")  # Table I's columns in the paper (highway-far is ours)
TABLE2_CAVS = [2, 4, 6, 8, 10]
FIG8_HORIZONS = [1, 2, 3, 4, 5, 6]


def scenario_title(scenario: str) -> str:
    """A scenario's name in the tables; a run's --n-hdvs variant (intersection-hdv0) as its scenario's, marked."""
    base, n_hdvs = train.parse_scenario_label(scenario)
    return SCENARIO_LABEL[base] if n_hdvs is None else f"{SCENARIO_LABEL[base]}, {n_hdvs} HDVs (variant)"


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


# ----------------------------------------------------------------------------------------------
# 2. Tables: mean +/- std over seeds of whatever runs exist, as Markdown and CSV
# ----------------------------------------------------------------------------------------------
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
    f"constant:{a}": f"*always {a}*" for a in runfolder.ACTION_NAMES}}
REFERENCE_NOTE = ("rows/columns in italics are reference policies of rules.py on the same test seeds (no "
                  "training): the privileged rule policy reads the simulator's state (a ceiling), random and the "
                  "constant actions read nothing (floors)")


def reference_names(references: dict) -> list[str]:
    """Reference policies present, in table order: rule, random, then the constant actions."""
    present = {name for refs in references.values() for name in refs}
    return [n for n in REFERENCE_LABEL if n in present]


def floor_and_ceiling(refs: dict) -> list[str]:
    """Names of the best constant action (by arrival) and the rule among refs, those present: the two
    reference rows that Table III and Fig. 8 print beside their learned rows (same test seeds)."""
    floor = best_constant(refs)
    return ([floor[0]] if floor else []) + (["rule"] if "rule" in refs else [])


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
                "arrival_rate", "collision_rate", "team_return", "discounted_team_return", *runfolder.ACTION_SHARE_FIELDS)}})
    return write_table(os.path.join(args.results, "reference_policies"),
                       f"Reference policies (floors and ceilings), scenarios {args.env_version}",
                       ["Scenario", "CAVs", "Policy", "Arrival %", "Collision %", "Team return",
                        f"Discounted team return (gamma {args.gamma})"], rows, csv_rows,
                       [f"{args.episodes} test episodes, {seeds_label(args)}, policy seed i",
                        "team return: sum of the team reward over the episode, skipped all-arrived steps included; "
                        "discounted: R^0 as learner.credited_returns computes it"])


def table1_runs(runs: list[dict], references: dict, args: Args, common: str) -> str:
    """table1_runs.{md,csv}: every learned run of Table I with its collision rate, discounted team
    return, the policy's entropy, the critic's explained variance and the share of each action, and
    per scenario the best constant action and the rule on the same test seeds. A learned policy whose
    action shares sit on one action and whose arrival a constant matches has learned nothing."""
    def shares(r):
        return " / ".join("-" if r.get(f) is None else f"{r[f]:.2f}" for f in runfolder.ACTION_SHARE_FIELDS)

    def number(value, digits):
        return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"

    rows, csv_rows = [], []
    fields = ("arrival_rate", "late_train_arrival", "collision_rate", "discounted_team_return", "entropy",
              "explained_variance", *runfolder.ACTION_SHARE_FIELDS)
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
    """Every table, each as Markdown and CSV under args.results: Tables I-III, Fig. 8's, the paper comparison,
    runs.csv and runs.md. `results`: evaluate.py's evaluated runs (summarise, run_key, training_settings);
    `references`: {(scenario, CAVs): {policy: result}} on the same test seeds, or none (then the tables have no
    reference rows, floors, † or twins). -> the tables' Markdown, as evaluate.py prints it."""
    references = references or {}
    all_results = results
    # the tables hold the paper's setting: runs trained and evaluated on lossless links (runs.csv lists all)
    results = [r for r in of_version(results, args.env_version)
               if r.get("train_channel", "none") == "none" and r.get("eval_channel", "none") == "none"]
    mode = "greedy (argmax)" if args.greedy else "sampled from the policy"
    common = (f"{args.episodes} test episodes per run, {seeds_label(args)}; actions {mode}; mean ± std "
              "(sample std) over seeds [95% CI: two-stage bootstrap, seeds then test episodes, evaluate.stratified_bootstrap_ci; "
              "with one seed it covers the test episodes' noise only], n = seeds")
    table1, used = table1_arrival(results, references, args, common)
    out = [table1]
    # Table I per run: what each learned cell is made of, beside the best constant action and the rule.
    out.append(table1_runs(used, references, args, common))
    out.append(table2_scalability(results, references, args, common))
    out.append(table3_scheduler(results, references, args, common))
    out.append(fig8_horizon_table(results, references, args, common))
    out.append(paper_comparison(results, references, args))
    # Every run, for reference.
    runs_csv(all_results, references, args)
    out.append(runs_table(all_results, args))
    return "\n".join(out)


def table1_arrival(results: list[dict], references: dict, args: Args, common: str) -> tuple[str, list[dict]]:
    """table1_arrival.{md,csv}: Table I's cells, each row's mean of the paper's three scenarios and the reference
    rows. `common`: the note every table opens with. -> (its Markdown, the runs in its cells)."""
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
    table = write_table(os.path.join(args.results, "table1_arrival"), f"Table I: test arrival rate (%), scenarios {args.env_version}",
                        ["Method"] + [scenario_title(sc) for sc in columns] + ["Mean of the paper's 3"], rows, csv_rows,
                        [common, budget_note(used), "missing runs: " + (", ".join(missing) or "none"),
                         "runs on another intersection, not in this table (runs.md lists them): "
                         + (", ".join(sorted(intersection_labels(results, tuple(METHOD_ORDER)) - {t1_intersection})) or "none"),
                         REFERENCE_NOTE, "best constant action per scenario: " + (floors or "not evaluated"),
                         "† = does not beat the best constant action beyond its 95% interval (Wilson, test episodes "
                         "pooled over seeds): " + (", ".join(flagged) or "none"),
                         "Mean of the paper's 3: the mean of a method's Highway, Intersection and Lane Merging cells, "
                         "its 95% CI the bootstrap stratified by scenario (each scenario's runs resampled on their own)"])
    return table, used


def table2_scalability(results: list[dict], references: dict, args: Args, common: str) -> str:
    """table2_scalability.{md,csv}: Table II's collision % (arrival % beside it) per CAV count, and the references."""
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
    return write_table(os.path.join(args.results, "table2_scalability"),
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
                        REFERENCE_NOTE + "; their cells read collision % (arrival %)"])


def table3_scheduler(results: list[dict], references: dict, args: Args, common: str) -> str:
    """table3_scheduler.{md,csv}: Table III's graph density, bytes and success with and without the scheduler."""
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
    return write_table(os.path.join(args.results, "table3_scheduler"),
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
                           "learned graphs added to the loss (channel.communication_price); density target: "
                           "--comm-target RHO, the price adapted by dual ascent (learner.adapt_price); the paper's "
                           "rows are unpriced; success against density: fig_bandwidth.png"] if len(settings) > 2 else []))


def fig8_horizon_table(results: list[dict], references: dict, args: Args, common: str) -> str:
    """fig8_horizon.{md,csv}: Fig. 8's success % per prediction horizon H, as a table (plot_bars draws it)."""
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
    return write_table(os.path.join(args.results, "fig8_horizon"), "Fig. 8: test success rate (%) vs horizon H (lane merging)",
                       ["H", "Success rate (%)"], rows, csv_rows,
                       [common, budget_note(used), "missing runs: " + (", ".join(missing) or "none"),
                        REFERENCE_NOTE + "; here the merge's best constant action (by arrival) and the rule"])


def runs_csv(results: list[dict], references: dict, args: Args) -> None:
    """runs.csv: every evaluated run (channels and other scenario versions included), its settings and metrics,
    and its constant twin, which is set on each result here for runs_table too."""
    for r in results:  # the constant action that ends the most test episodes as the run does (runs.md)
        same_env = r.get("env_version", "v2") == args.env_version  # the references ran on args.env_version
        twin = constant_twin(r, references.get((r["scenario"], r.get("n_agents")), {}) if same_env else {})
        r["constant_twin"], r["constant_twin_episodes"] = (twin[0], twin[1]) if twin else (None, None)
    with open(os.path.join(args.results, "runs.csv"), "w", newline="") as fh:
        fields = ["run", "env_version", "scenario", "method", "seed", "n_agents", "horizon", "scheduler", "comm_cost",
                  "comm_target", "train_channel", "eval_channel", "trained_episodes", "mode", "episodes", "eval_seeds", "arrival_rate", "collision_rate",
                  "team_return", "discounted_team_return", "graph_density", "payload_bytes", "fleet_bytes_per_step",
                  "delivered_fraction", "links_outside_range", "entropy", "explained_variance", *runfolder.ACTION_SHARE_FIELDS,
                  *TRAINING_FIELDS, "updates", "late_train_arrival", "arrival_onset", "constant_twin", "constant_twin_episodes"]
        writer = csv.DictWriter(fh, fields)
        writer.writeheader()
        writer.writerows({k: r.get(k) for k in fields} for r in results)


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
             " / ".join(value(r, f, ".2f") for f in runfolder.ACTION_SHARE_FIELDS), value(r, "arrival_onset", ","),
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


# ----------------------------------------------------------------------------------------------
# 3. Side by side with the paper: its reported numbers, ours, the difference, and its claims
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
    # our cells (measured), keyed as the paper's tables are: Table I, Table II, Table III, Fig. 8
    cells = {(m, sc): measured(select(main_config(results, sc), method=m), "arrival_rate")
             for m in METHOD_ORDER for sc in PAPER_SCENARIOS}
    t2 = {(m, n): measured(select(results, scenario="intersection", method=m, n_agents=n, horizon=2, scheduler=True),
                           "collision_rate") for n in TABLE2_CAVS for m in ("intnet", "ic3net")}
    t3 = {sched: {metric: measured(select(results, scenario="intersection", method="intnet", horizon=2, scheduler=sched,
                                          n_agents=default_n("intersection")), metric, digits)
                  for metric, digits in (("graph_density", 2), ("arrival_rate", 1))} for sched in (False, True)}
    f8 = {h: measured(select(results, scenario="merge", method="intnet", n_agents=default_n("merge"), horizon=h,
                             scheduler=True), "arrival_rate") for h in FIG8_HORIZONS}
    for lines, rows in (paper_table1(cells, references), paper_table2(t2), paper_table3(t3), paper_fig8(f8)):
        md += lines
        csv_rows += rows
    md += paper_claims(cells, t2, t3, f8)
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


def paper_csv_row(table: str, key: str, metric: str, ours: dict, printed: Optional[str]) -> dict:
    """One row of paper_comparison.csv: our cell (measured) beside the paper's printed value (None: none printed)."""
    paper = None if printed is None else paper_value(printed)
    return {"table": table, "cell": key, "metric": metric, "ours_mean": ours["mean"], "ours_std": ours["std"],
            "ours_ci95_low": ours["low"], "ours_ci95_high": ours["high"], "ours_n_seeds": ours["n"],
            "ours_budget": ours["budget"], "paper_mean": None if paper is None else paper[0],
            "paper_std": None if paper is None else paper[1],
            "difference": None if paper is None or ours["n"] == 0 else ours["mean"] - paper[0]}


def paper_table1(cells: dict, references: dict) -> tuple[list[str], list[dict]]:
    """Table I beside the paper: arrival % per scenario and method, then the scenario's best constant action and
    rule. `cells`: {(method, scenario): measured}. -> (Markdown lines, CSV rows)."""
    md, csv_rows = ["### Table I: test arrival rate (%)", "",
                    "| Scenario | Method | Ours: mean ± std [95% CI] (n = seeds) | Our budget | Paper | Ours − paper |",
                    "|---|---|---|---|---|---|"], []
    for sc in PAPER_SCENARIOS:
        for m in METHOD_ORDER:
            ours, paper = cells[(m, sc)], PAPER_TABLE1[m][sc]
            md.append(f"| {scenario_title(sc)} | {METHOD_LABEL[m]} | {ours['text']} | {ours['budget']} | "
                      f"{paper} | {difference(ours, paper)} |")
            csv_rows.append(paper_csv_row("I", f"{m}/{sc}", "arrival_rate", ours, paper))
        refs = references.get((sc, default_n(sc)), {})
        floor = best_constant(refs)
        for name in ([floor[0]] if floor else []) + (["rule"] if "rule" in refs else []):
            md.append(f"| {scenario_title(sc)} | {REFERENCE_LABEL[name]} | {refs[name]['arrival_rate']:.1f} | - | - | - |")
    md.append("")
    return md, csv_rows


def paper_table2(t2: dict) -> tuple[list[str], list[dict]]:
    """Table II beside the paper: collision % per CAV count, IntNet and IC3Net. `t2`: {(method, CAVs): measured}."""
    md, csv_rows = ["### Table II: test collision rate (%) vs CAV count (intersection)", "",
                    "| CAVs | Method | Ours: mean ± std [95% CI] (n) | Our budget | Paper | Ours − paper |",
                    "|---|---|---|---|---|---|"], []
    for n in TABLE2_CAVS:
        for m in ("intnet", "ic3net"):
            ours, paper = t2[(m, n)], PAPER_TABLE2[n][m]
            md.append(f"| {n} | {METHOD_LABEL[m]} | {ours['text']} | {ours['budget']} | {paper} | {difference(ours, paper)} |")
            csv_rows.append(paper_csv_row("II", f"{m}/n={n}", "collision_rate", ours, paper))
    md.append("")
    return md, csv_rows


def paper_table3(t3: dict) -> tuple[list[str], list[dict]]:
    """Table III beside the paper: graph density and success without and with the scheduler.
    `t3`: {scheduler: {metric: measured}}."""
    md, csv_rows = ["### Table III: the scheduler (IntNet, intersection)", "",
                    "| Setting | Metric | Ours: mean ± std [95% CI] (n) | Our budget | Paper | Ours − paper |",
                    "|---|---|---|---|---|---|"], []
    for sched, label in ((False, "No Scheduler"), (True, "Scheduler")):
        for metric, digits in (("graph_density", 2), ("arrival_rate", 1)):
            ours, paper = t3[sched][metric], PAPER_TABLE3[sched][metric]
            md.append(f"| {label} | {'graph density' if metric == 'graph_density' else 'success %'} | {ours['text']} | "
                      f"{ours['budget']} | {paper} | {difference(ours, paper, digits)} |")
            csv_rows.append(paper_csv_row("III", f"{'scheduler' if sched else 'no scheduler'}", metric, ours, paper))
    md.append("")
    return md, csv_rows


def paper_fig8(f8: dict) -> tuple[list[str], list[dict]]:
    """Fig. 8's success per horizon H (the paper prints no numbers: ours only). `f8`: {H: measured}."""
    md = ["### Fig. 8: success (%) vs horizon H (IntNet, lane merging; the paper prints no numbers)", "",
          "| H | Ours: mean ± std [95% CI] (n) | Our budget |", "|---|---|---|"]
    md += [f"| {h} | {f8[h]['text']} | {f8[h]['budget']} |" for h in FIG8_HORIZONS]
    csv_rows = [paper_csv_row("Fig8", f"H={h}", "arrival_rate", f8[h], None) for h in FIG8_HORIZONS]
    md.append("")
    return md, csv_rows


def paper_claims(cells: dict, t2: dict, t3: dict, f8: dict) -> list[str]:
    """The paper's five claims, each as a table row: the claim, the rule fixed here that judges it on our cells,
    our numbers and the verdict (supported / not supported / not measured, provisional below three seeds)."""
    # The claims, each with its rule
    md = ["### The paper's claims, checked", "", "| Claim | Rule applied to our cells | Our numbers | Verdict |",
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
    return md


# ----------------------------------------------------------------------------------------------
# 4. Plots
# ----------------------------------------------------------------------------------------------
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
    _, possible, _ = runfolder.link_counts(episode["adjacency"], episode["comm_mask"])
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
# 5. V2V channel robustness (channel.py; docs/channel.md): arrival and collision vs packet loss and delay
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

    start = time.time()
    losses = parse_sweep(args.sweep_losses, float, "sweep-losses")
    delays = parse_sweep(args.sweep_delays, int, "sweep-delays")
    rows = sweep_rows(runs, args, losses, delays)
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
    stem = os.path.join(args.results, "fig_channel_robustness")
    sweep_table(stem, rows, references, floors, losses, elapsed, args)
    plot_sweep(stem, rows, references, floors, delays, args)
    print(f"channel sweep: {len(rows)} evaluations in {elapsed:.0f} s")
    return [stem + ".png", stem + ".csv", stem + ".md"]


def sweep_rows(runs: list[dict], args: Args, losses: list[float], delays: list[int]) -> list[dict]:
    """channel_sweep's evaluations: one row (SWEEP_FIELDS, the arrival's 95% Wilson interval, scenario and CAVs)
    per run and grid point (p, d), each printed as it is done; runs without a checkpoint are skipped."""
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
    return rows


def sweep_table(stem: str, rows: list[dict], references: dict, floors: dict, losses: list[float], elapsed: float,
                args: Args) -> None:
    """fig_channel_robustness.md (arrival / collision % per run, delay d and loss p, with its notes) and .csv (the rows)."""
    half = [(r["arrival_high95"] - r["arrival_low95"]) / 2 for r in rows]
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


def plot_sweep(stem: str, rows: list[dict], references: dict, floors: dict, delays: list[int], args: Args) -> None:
    """fig_channel_robustness.png: arrival (top) and collision (bottom) against p, one column per delay d, one line
    per run, No-Comm and the best constant action as horizontal lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(r["run"] for r in rows))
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
