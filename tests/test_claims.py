"""``dpnlab claims``: verdicts computed from the store, never written by hand.

The rules are pure functions on the claims' summary: the first tests build runs and metric
histories by hand (no MLflow), summarise them as the command does and check every verdict
(holds, does not hold, not shown, too few seeds, not measured, changes with U), the per-seed
numbers and the pairs' differences, diverged seeds scored and unstable lines, the DOF and η
trends. Then the command on a synthetic MLflow store (one row per claim and experiment, the
files, bad input), and on a real two-algorithm smoke sweep. The rules' error rates on
simulated seeds are ``tests/test_verdict_stats.py``.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
from conftest import error_lines, run_cli
from mlflow.entities import Metric, Param
from mlflow.tracking import MlflowClient

from dpnlab.commands import claims as claims_cmd
from dpnlab.commands import import_runs
from dpnlab.reporting import claims, results_page
from dpnlab.reporting.aggregate import GROUP, claim_summary, prepare

STEPS = (150, 300, 450)


def _frames(groups: list[dict]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """``groups``: dicts of algo, init, eta, n_dof, task, experiment, finals (one per seed: a run
    whose train curve is final-0.2, final-0.1, final, so its final (mean of the last 3) and its
    area under the curve are final-0.1), bellman (per seed), and counts of runs: diverged (a
    train reward of ``diverged_at``, -5 by default, at the first iteration, then nothing),
    blank (diverged before logging anything) and running."""
    runs, hist, k = [], [], 0
    for g in groups:
        base = {"task": g.get("task", "reacher"), "n_dof": g.get("n_dof", 5.0), "algo": g["algo"],
                "init": g.get("init", "none"), "eta": g.get("eta", 1.0), "experiment": g.get("experiment", "fig5_cpu"),
                "note": None, "params.learn.epochs": g.get("epochs", "3"), "params.iterations": "3",
                "params.learn.update_every": "step" if g["algo"] in ("dqn", "dueling_dqn") else "episode"}
        for s, final in enumerate(g.get("finals", [])):
            rid, k = f"r{k}", k + 1
            runs.append(base | {"run_id": rid, "seed": float(s), "state": "finished"})
            hist += [(rid, "train/avg_reward", st, final - 0.1 * (2 - i)) for i, st in enumerate(STEPS)]
            hist += [(rid, "eval/avg_reward", st, final + 0.5) for st in STEPS]
            if "bellman" in g:
                hist += [(rid, key, st, g["bellman"][s]) for st in STEPS   # Fig. 7 reads the fixed set's
                         for key in ("bellman_error", "bellman_error_fixed_norm")]
        for state, first_seed, key in (("diverged", 100, "diverged"), ("diverged", 150, "blank"),
                                       ("running", 200, "running")):   # counted, never averaged
            for s in range(g.get(key, 0)):
                rid, k = f"r{k}", k + 1
                runs.append(base | {"run_id": rid, "seed": float(first_seed + s), "state": state})
                if key != "blank":
                    value = g.get("diverged_at", -5.0) if key == "diverged" else -1.0
                    hist.append((rid, "train/avg_reward", 150, value))
    return pd.DataFrame(runs), pd.DataFrame(hist, columns=["run_id", "key", "step", "value"])


def _table(groups: list[dict], prepared: bool = False) -> pd.DataFrame:
    runs, metrics = _frames(groups)
    if prepared:
        runs, _ = prepare(runs, dedupe_keys=["experiment", *GROUP, "seed"])
    else:
        runs["variant"] = ""
    return claims.evaluate(claim_summary(runs, metrics, keys=["experiment", *GROUP]))


_verdicts = _table


def _one(table: pd.DataFrame, claim: str, **where) -> dict:
    sel = table[table["claim"] == claim]
    for k, v in where.items():
        sel = sel[sel[k] == v]
    assert len(sel) == 1, sel[["claim", "experiment", "n_dof", "verdict"]]
    return sel.iloc[0].to_dict()


def _shift(values: list[float], by: float) -> list[float]:
    return [round(v + by, 6) for v in values]


HIGH = [-0.30, -0.31, -0.29, -0.32, -0.28]   # 5 seeds (MIN_SEEDS), spread ±0.02
LOW = _shift(HIGH, -0.5)
MID = [-0.25, -0.40, -0.30, -0.20, -0.35]   # overlaps HIGH: no difference shown


def test_holds_with_budget_seeds_numbers_pairs_and_beside():
    t = _verdicts([{"algo": a, "finals": HIGH} for a in ("ddpn", "dpn")]
                  + [{"algo": a, "finals": LOW} for a in ("dqn", "dueling_dqn")])
    r = _one(t, "fig5_dpn_above_dqn")
    assert (r["verdict"], r["survivors"], r["agrees"], r["experiment"], r["n_dof"]) == (
        "holds", "holds", "yes", "fig5_cpu", 5)
    assert r["budget"] == "I=3, U=3, 450 samples"
    assert r["seeds"] == "ddpn 5 of 5, dpn 5 of 5, dqn 5 of 5, dueling_dqn 5 of 5"
    # final = mean of the last 3 iterations: final-0.1; t interval of the mean; the seeds by seed
    assert r["numbers"].startswith("ddpn -0.400 [-0.420, -0.380] (-0.400, -0.410, -0.390, -0.420, -0.380); dpn -0.400")
    # 4 pairs, each 50 standard errors apart
    assert r["pairs"].split("; ")[0] == ("ddpn − dqn +0.500 [+0.477, +0.523], P(A>B) 1.00, p < 0.001, Holm < 0.001: "
                                         "above")
    assert r["pairs"].count(": above") == 4
    assert "ddpn: last -0.3, auc -0.4, eval 0.2, train final_distance n/a, train success n/a" in r["beside"]
    ge = _one(t, "fig5_ddpn_ge_dpn")                                   # same finals: no difference shown
    assert (ge["verdict"], ge["agrees"]) == ("not shown", "undecided")
    assert ge["pairs"] == "ddpn − dpn +0.000 [-0.023, +0.023], P(A>B) 0.50, p 1.000, Holm 1.000: level"
    for missing in ("fig9_ddpn_above_ddqn", "fig11_only_ddpn_init_folds", "demo_speeds_learning"):
        row = _one(t, missing)
        assert (row["verdict"], row["experiment"], row["agrees"]) == ("not measured", "—", "—"), missing
    be = _one(t, "fig7_lower_bellman")                                 # no bellman_error logged
    assert (be["verdict"], be["note"]) == ("not measured", "no value of the statistic: ddpn, dpn, dqn, dueling_dqn")
    big = _one(t, "fig6_large_eta_diverges")                           # one η only: no η experiment
    assert (big["verdict"], big["experiment"]) == ("not measured", "—") and "two η" in big["note"]


def test_two_seeds_read_too_few_seeds_with_the_numbers_shown():
    t = _verdicts([{"algo": "ddpn", "finals": [-0.10, -0.11]}, {"algo": "dqn", "finals": [-0.90, -0.91]}])
    r = _one(t, "fig5_dpn_above_dqn")
    assert (r["verdict"], r["survivors"], r["agrees"]) == ("too few seeds", "too few seeds", "undecided")
    assert r["numbers"] == "ddpn -0.205 [-0.269, -0.141] (-0.200, -0.210); dqn -1.005 [-1.069, -0.941] (-1.000, -1.010)"
    assert r["pairs"] == "ddpn − dqn +0.800 [+0.770, +0.830], P(A>B) 1.00: too few seeds"
    assert r["note"] == "fewer than 5 seeds: ddpn 2 of 2, dqn 2 of 2"
    four = _verdicts([{"algo": "ddpn", "finals": HIGH[:4]}, {"algo": "dqn", "finals": LOW}])
    assert _one(four, "fig5_dpn_above_dqn")["verdict"] == "too few seeds"


def test_the_pairs_of_a_claim_are_corrected_together():
    """A difference of 0.15 (p 0.017) alone decides its pair; four such pairs in one claim are
    Holm-corrected together (×4: 0.068) and show nothing."""
    one = _one(_verdicts([{"algo": "ddpn", "finals": _shift(MID, 0.15)}, {"algo": "dqn", "finals": MID}]),
               "fig5_dpn_above_dqn")
    assert (one["verdict"], one["pairs"]) == (
        "holds", "ddpn − dqn +0.150 [+0.035, +0.265], P(A>B) 0.92, p 0.017, Holm 0.017: above")
    four = _one(_verdicts([{"algo": a, "finals": _shift(MID, 0.15)} for a in ("ddpn", "dpn")]
                          + [{"algo": b, "finals": MID} for b in ("dqn", "dueling_dqn")]), "fig5_dpn_above_dqn")
    assert four["verdict"] == "not shown"
    assert [p.split(", p ")[1] for p in four["pairs"].split("; ")] == ["0.017, Holm 0.068: level"] * 4


def test_does_not_hold_not_shown_and_the_u80_pattern():
    below = _one(_verdicts([{"algo": "ddpn", "finals": LOW}, {"algo": "dqn", "finals": HIGH}]), "fig5_dpn_above_dqn")
    assert (below["verdict"], below["agrees"], below["note"]) == ("does not hold", "no", "ddpn below dqn")
    level = _one(_verdicts([{"algo": "ddpn", "finals": MID}, {"algo": "dqn", "finals": HIGH}]), "fig5_dpn_above_dqn")
    assert (level["verdict"], level["agrees"]) == ("not shown", "undecided") and level["pairs"].endswith(": level")
    # Fig. 5 at U=80: DDPN below both DQNs, DPN level with them: the claim does not hold
    u80 = _one(_verdicts([{"algo": "ddpn", "finals": LOW}, {"algo": "dpn", "finals": MID},
                          {"algo": "dqn", "finals": HIGH}, {"algo": "dueling_dqn", "finals": _shift(HIGH, 0.01)}]),
               "fig5_dpn_above_dqn")
    assert (u80["verdict"], u80["agrees"]) == ("does not hold", "no")
    assert u80["note"] == "ddpn below dqn; ddpn below dueling_dqn"
    assert [p.rsplit(": ", 1)[1] for p in u80["pairs"].split("; ")] == ["below", "below", "level", "level"]
    part = _one(_verdicts([{"algo": "ddpn", "finals": HIGH}, {"algo": "dpn", "finals": _shift(MID, -0.5)},
                           {"algo": "dqn", "finals": LOW}]), "fig5_dpn_above_dqn")
    assert part["verdict"] == "not shown"          # one pair above, one level: the claim is not shown


def test_diverged_seeds_are_scored_and_unstable_lines_fail():
    # 5 finished seeds above the DQN and 2 diverged at -5: scored, the line is no longer shown above;
    # on the survivors alone it would be
    t = _verdicts([{"algo": "ddpn", "finals": HIGH, "diverged": 2}, {"algo": "dqn", "finals": LOW}])
    r = _one(t, "fig5_dpn_above_dqn")
    assert (r["verdict"], r["survivors"], r["seeds"]) == ("not shown", "holds", "ddpn 5 of 7, dqn 5 of 5")
    assert "(-0.400, -0.410, -0.390, -0.420, -0.380, -5.000†, -5.000†)" in r["numbers"]
    assert r["numbers"].startswith("ddpn -1.714 [")
    assert r["note"] == "ddpn: 2 of 7 runs diverged"
    # more than half of 5 diverged: unstable, and the claim needs ddpn above
    shaky = _one(_verdicts([{"algo": "ddpn", "finals": HIGH[:2], "diverged": 3, "diverged_at": -0.1},
                            {"algo": "dqn", "finals": LOW}]), "fig5_dpn_above_dqn")
    assert (shaky["verdict"], shaky["agrees"], shaky["survivors"]) == ("does not hold", "no", "too few seeds")
    assert shaky["note"] == "ddpn unstable: the claim needs it above · ddpn: 3 of 5 runs diverged (unstable)"
    # a diverged seed that logged nothing takes the line's worst value
    blank = _one(_verdicts([{"algo": "ddpn", "finals": HIGH, "blank": 1}, {"algo": "dqn", "finals": LOW}]),
                 "fig5_dpn_above_dqn")
    assert "(-0.400, -0.410, -0.390, -0.420, -0.380, -0.420†)" in blank["numbers"]
    assert blank["verdict"] == "holds" and blank["seeds"] == "ddpn 5 of 6, dqn 5 of 5"
    # a run still going is no seed yet, and not one that did not diverge
    going = _one(_verdicts([{"algo": "ddpn", "diverged": 1, "running": 1}, {"algo": "dqn", "finals": LOW}]),
                 "fig5_dpn_above_dqn")
    assert going["seeds"] == "ddpn 0 of 1, dqn 5 of 5" and going["verdict"] == "too few seeds"
    assert going["note"].endswith("ddpn: 1 of 1 runs diverged (1 still running)"), going["note"]


def _eta_lines(algo: str, finals_at: dict[float, list[float]], diverged_at: dict[float, int] | None = None):
    return ([{"algo": algo, "eta": e, "finals": f} for e, f in finals_at.items()]
            + [{"algo": algo, "eta": e, "diverged": n} for e, n in (diverged_at or {}).items()])


def test_eta_trend_on_the_papers_range_and_large_eta_diverges():
    """The paper: "in a suitable range, i.e., [0.01, 0.3], a larger η resulted in faster learning"
    (on its grid 0.01 and 0.1), and "an extremely large η caused divergent learning"."""
    grid = {0.01: _shift(HIGH, -1.2), 0.1: _shift(HIGH, -0.7), 0.5: _shift(HIGH, -0.9), 1.0: HIGH}
    t = _verdicts(_eta_lines("dpn", grid, {20.0: 5}) + [{"algo": "ddpn", "finals": HIGH}])
    eta = _one(t, "fig6_larger_eta_faster")                 # ddpn ran at one η: no row of its own
    assert (eta["verdict"], eta["agrees"], eta["seeds"]) == ("holds", "yes", "dpn η=0.01 5 of 5, dpn η=0.1 5 of 5")
    assert eta["numbers"].startswith("dpn η=0.01 -1.600 [-1.620, -1.580] (")
    assert "; dpn η=0.1 -1.100 [" in eta["numbers"]
    assert eta["pairs"] == ("dpn η=0.1 − dpn η=0.01 +0.500 [+0.477, +0.523], P(A>B) 1.00, p < 0.001, Holm < 0.001: "
                            "above")
    assert eta["note"] == "η outside [0.01, 0.3], not judged: 0.5, 1, 20"   # 0.5 is slower, and not judged
    big = _one(t, "fig6_large_eta_diverges")
    assert (big["verdict"], big["agrees"]) == ("holds", "yes")
    assert big["numbers"] == "η=20: 5 of 5 diverged; η ≤ 1: 0 of 20 diverged"
    assert big["pairs"] == "Fisher's exact p < 0.001"
    slower = _verdicts(_eta_lines("dpn", {0.01: HIGH, 0.1: LOW, 1.0: HIGH}, {20.0: 1}))
    assert _one(slower, "fig6_larger_eta_faster")["verdict"] == "does not hold"
    assert _one(slower, "fig6_large_eta_diverges")["verdict"] == "too few seeds"     # 1 run at η=20
    calm = _verdicts(_eta_lines("dpn", {0.1: HIGH, 1.0: HIGH, 20.0: HIGH}))
    assert _one(calm, "fig6_large_eta_diverges")["verdict"] == "does not hold"       # 0 of 5 diverged at η=20
    assert _one(calm, "fig6_larger_eta_faster")["verdict"] == "not measured"         # one η in [0.01, 0.3]
    no_big = _verdicts(_eta_lines("dpn", {0.1: HIGH, 1.0: HIGH}))
    assert (_one(no_big, "fig6_large_eta_diverges")["verdict"], _one(no_big, "fig6_large_eta_diverges")["note"]) == (
        "not measured", "no run at η ≥ 10")


def test_dof_trend_bellman_demo_and_cloth_claims():
    bell = {"bellman": [0.10, 0.12, 0.11, 0.09, 0.13]}
    t = _verdicts([{"algo": "ddpn", "finals": HIGH} | bell,
                   {"algo": "dqn", "finals": _shift(HIGH, -0.1), "bellman": _shift(bell["bellman"], 0.9)},
                   {"algo": "ddpn", "n_dof": 15.0, "experiment": "fig5_cpu_15dof", "finals": HIGH},
                   {"algo": "dqn", "n_dof": 15.0, "experiment": "fig5_cpu_15dof", "finals": _shift(HIGH, -0.4)},
                   {"algo": "ddpn", "init": "demo", "finals": _shift(HIGH, 0.2)},
                   {"algo": "ddpn", "task": "tshirt", "n_dof": None, "init": "demo", "experiment": "fig11_tshirt_cpu",
                    "finals": _shift(HIGH, 0.8)},
                   {"algo": "dueling_dqn", "task": "tshirt", "n_dof": None, "experiment": "fig11_tshirt_cpu",
                    "finals": HIGH},
                   {"algo": "random", "task": "tshirt", "n_dof": None, "experiment": "fig11_tshirt_cpu",
                    "finals": LOW}])
    dof = _one(t, "fig5_more_dof")
    assert (dof["verdict"], dof["agrees"]) == ("holds", "yes")
    assert dof["numbers"].startswith("5 DOF: gap +0.100 [+0.077, +0.123] (fig5_cpu: ddpn -0.400 [")
    assert "; 15 DOF: gap +0.400 [+0.377, +0.423] (fig5_cpu_15dof: ddpn" in dof["numbers"]
    assert dof["pairs"] == "5→15 DOF: change of the gap +0.300 [+0.270, +0.330], p < 0.001, Holm < 0.001: grows"
    assert dof["experiment"] == "fig5_cpu, fig5_cpu_15dof"
    be = _one(t, "fig7_lower_bellman", n_dof=5)
    assert (be["verdict"], be["agrees"]) == ("holds", "yes") and be["pairs"].endswith(": below")
    demo = _one(t, "demo_speeds_learning", n_dof=5)           # the area under the curve over samples
    assert (demo["verdict"], demo["seeds"]) == ("holds", "ddpn+demo 5 of 5, ddpn 5 of 5")
    assert demo["numbers"].startswith("ddpn+demo -0.200 [")
    shirt = _one(t, "fig11_only_ddpn_init_folds")             # against the learning baselines: not random
    assert (shirt["verdict"], shirt["experiment"]) == ("holds", "fig11_tshirt_cpu")
    assert shirt["seeds"] == "ddpn+demo 5 of 5, dueling_dqn 5 of 5"
    assert "train fold_stage n/a" in shirt["beside"]
    shrinks = _verdicts([{"algo": "ddpn", "finals": HIGH}, {"algo": "dqn", "finals": _shift(HIGH, -0.4)},
                         {"algo": "ddpn", "n_dof": 15.0, "finals": HIGH},
                         {"algo": "dqn", "n_dof": 15.0, "finals": _shift(HIGH, -0.1)}])
    assert (_one(shrinks, "fig5_more_dof")["verdict"], _one(shrinks, "fig5_more_dof")["agrees"]) == (
        "does not hold", "no")
    few = _verdicts([{"algo": "ddpn", "finals": HIGH}, {"algo": "dqn", "finals": LOW[:2]},
                     {"algo": "ddpn", "n_dof": 15.0, "finals": HIGH}, {"algo": "dqn", "n_dof": 15.0, "finals": LOW}])
    assert _one(few, "fig5_more_dof")["verdict"] == "too few seeds"
    only_random = _verdicts([{"algo": "ddpn", "task": "tshirt", "n_dof": None, "init": "demo", "finals": HIGH},
                             {"algo": "random", "task": "tshirt", "n_dof": None, "finals": LOW}])
    assert _one(only_random, "fig11_only_ddpn_init_folds")["verdict"] == "not measured"


def test_a_split_claim_names_the_half_it_lacks():
    """fig9's claim is "with and without demos": a verdict on the demo pair alone must not read
    as the claim's, so the half without demos gets its own "not measured" row."""
    cloth = {"task": "handkerchief", "n_dof": None, "experiment": "fig9_handkerchief"}
    t = _verdicts([cloth | {"algo": "ddpn", "init": "demo", "finals": HIGH},
                   cloth | {"algo": "dueling_dqn", "init": "demo", "finals": LOW},
                   cloth | {"algo": "dueling_dqn", "finals": MID}])
    rows = t[t["claim"] == "fig9_ddpn_above_ddqn"]
    assert len(rows) == 2
    demo = rows[rows["verdict"] != "not measured"].iloc[0]
    assert (demo["verdict"], demo["seeds"]) == ("holds", "ddpn+demo 5 of 5, dueling_dqn+demo 5 of 5")
    none = rows[rows["verdict"] == "not measured"].iloc[0]
    assert (none["experiment"], none["seeds"], none["agrees"]) == ("fig9_handkerchief", "dueling_dqn 5 of 5", "—")
    assert none["note"] == "no ddpn line (init=none): this half of the claim is not run"
    both = _verdicts([cloth | {"algo": a, "init": i, "finals": f} for a, f in (("ddpn", HIGH), ("dueling_dqn", LOW))
                      for i in ("demo", "none")])
    assert list(both[both["claim"] == "fig9_ddpn_above_ddqn"]["verdict"]) == ["holds", "holds"]
    only_demo = _verdicts([cloth | {"algo": "ddpn", "init": "demo", "finals": HIGH},
                           cloth | {"algo": "dueling_dqn", "init": "demo", "finals": LOW}])
    none = _one(only_demo, "fig9_ddpn_above_ddqn", verdict="not measured")
    assert (none["seeds"], none["note"]) == ("—", "no ddpn and no dueling_dqn line (init=none): this half of the "
                                                   "claim is not run")


def test_u_scan_one_verdict_per_u_across_experiments():
    """A U scan split over three experiments (U=3 in fig5_cpu, 10 in fig5_uscan, 80 in fig5_u80):
    the by_u claims test the lines at each U, the per-env-step DQNs (which never read U) at every
    U, all pairs of the scan corrected together, and say whether the relation changes with U; the
    per-experiment claims keep judging each budget alone."""
    cells = [("fig5_cpu", "3", LOW, HIGH), ("fig5_uscan", "10", HIGH, LOW), ("fig5_u80", "80", HIGH, LOW)]
    b1 = [0.10, 0.12, 0.11, 0.09, 0.13]
    groups = []
    for exp, u, ddpn, dpn in cells:
        groups += [{"algo": "ddpn", "experiment": exp, "epochs": u, "finals": ddpn, "bellman": b1},
                   {"algo": "dpn", "experiment": exp, "epochs": u, "finals": dpn, "bellman": _shift(b1, 0.1)}]
    for exp, u in (("fig5_cpu", "3"), ("fig5_u80", "80")):   # the same DQN runs, logged at two U
        groups.append({"algo": "dqn", "experiment": exp, "epochs": u, "finals": _shift(HIGH, -0.25),
                       "bellman": _shift(b1, 0.9)})
    t = _table(groups, prepared=True)
    ge = _one(t, "u_ddpn_ge_dpn")
    assert (ge["verdict"], ge["agrees"], ge["note"]) == ("changes with U", "no", "ddpn below dpn at U=3")
    assert ge["numbers"].startswith("U=3: ddpn U=3 -0.900 [")
    assert ge["pairs"].startswith("U=3: ddpn − dpn -0.500 [-0.523, -0.477], P(A>B) 0.00, p < 0.001, Holm < 0.001: "
                                  "below; U=10: ddpn − dpn +0.500 [")
    assert ge["experiment"] == "fig5_cpu, fig5_u80, fig5_uscan"
    assert ge["budget"] == "I=3, U=3/10/80, 450 samples"
    assert ge["seeds"] == ("ddpn U=3 5 of 5, dpn U=3 5 of 5, ddpn U=10 5 of 5, dpn U=10 5 of 5, ddpn U=80 5 of 5, "
                           "dpn U=80 5 of 5")
    be = _one(t, "u_fig7_lower_bellman")   # the DQN baseline serves U=10 too: 6 pairs, Holm ×6
    assert (be["verdict"], be["agrees"]) == ("holds", "yes")
    assert be["pairs"].count(": below") == 6 and "U=10: ddpn − dqn -0.900 [" in be["pairs"]
    assert be["numbers"].endswith("per env step, every U: dqn +1.010 [+0.990, +1.030] (+1.000, +1.020, +1.010, "
                                  "+0.990, +1.030)")
    fig5 = _one(t, "u_dpn_above_dqn")      # U=3: ddpn below the DQN, above it at U=10 and 80
    assert fig5["verdict"] == "changes with U"
    per_exp = t[t["claim"] == "fig5_ddpn_ge_dpn"].set_index("experiment")["verdict"].to_dict()
    assert per_exp == {"fig5_cpu": "does not hold", "fig5_uscan": "holds", "fig5_u80": "holds"}
    # one U with two seeds a line: its pairs are left out, said so; the other two U decide
    few = [g | {"finals": g["finals"][:2], "bellman": g["bellman"][:2]} if g["epochs"] == "10" else g for g in groups]
    be = _one(_table(few, prepared=True), "u_fig7_lower_bellman")
    assert (be["verdict"], be["note"]) == ("holds", "left out (too few seeds): U=10 ddpn − dqn, U=10 dpn − dqn")
    # one line of two with two seeds at one U: its pairs are left out there, the other line's still
    # count, and no change with U is read into a U where nothing disagrees
    part = [g | {"finals": g["finals"][:2], "bellman": g["bellman"][:2]} if (g["epochs"], g["algo"]) == ("80", "ddpn")
            else g for g in groups]
    t = _table(part, prepared=True)
    be = _one(t, "u_fig7_lower_bellman")
    assert (be["verdict"], be["agrees"]) == ("holds", "yes")
    assert be["note"] == "left out (too few seeds): U=80 ddpn − dqn"
    assert "U=80: ddpn − dqn -0.900 [" in be["pairs"] and be["pairs"].endswith("too few seeds; U=80: dpn − dqn "
                                                                                "-0.800 [-0.823, -0.777], P(A>B) 0.00,"
                                                                                " p < 0.001, Holm < 0.001: below")
    assert _one(t, "u_ddpn_ge_dpn")["note"] == "ddpn below dpn at U=3 · left out (too few seeds): U=80 ddpn − dpn"
    one = [g | {"finals": g["finals"][:2], "bellman": g["bellman"][:2]} if g["epochs"] == "10" else g
           for g in groups if g["epochs"] != "80"]
    assert _one(_table(one, prepared=True), "u_fig7_lower_bellman")["verdict"] == "too few seeds"


# ---------------------------------------------------------------------------------- the command
def _run(client, exp, algo, seed, finals, epochs="3", status="FINISHED", tags=None):
    rid = client.create_run(exp, tags={"status": status.lower(), **(tags or {})}).info.run_id
    params = {"algo.name": algo, "task.name": "reacher", "init.name": "none", "eta": "1.0", "seed": str(seed),
              "task.n_dof": "5", "learn.epochs": epochs, "iterations": "3"}
    metrics = [Metric("train/avg_reward", v, 0, s) for v, s in zip(finals, STEPS)]
    client.log_batch(rid, metrics=metrics, params=[Param(k, v) for k, v in params.items()])
    client.set_terminated(rid, status=status)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("claims")
    uri = f"sqlite:///{tmp / 'mlflow.db'}"
    client = MlflowClient(uri)
    for name, epochs, gap in (("fig5_cpu", "3", 0.5), ("fig5", "80", 0.0)):
        exp = client.create_experiment(name, artifact_location=(tmp / "a").as_uri())
        for s in range(5):
            _run(client, exp, "ddpn", s, [-1.0, -0.6, -0.3 + 0.01 * s], epochs)
            _run(client, exp, "dqn", s, [-1.0, -0.6 - gap, -0.3 - gap + 0.01 * s], epochs)
        if gap:   # a diverged seed, as training leaves it: FAILED, tagged, its history up to the divergence
            _run(client, exp, "ddpn", 5, [-1.0], epochs, status="FAILED",
                 tags={"status": "diverged", "diverged": "non-finite loss (nan) in UpdatePNetwork"})
    return {"uri": uri, "tmp": tmp}


def test_command_one_row_per_claim_and_experiment(store, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "c"
    assert claims_cmd.main([f"tracking.uri={store['uri']}", f"report.out={out}"]) == 0
    csv = pd.read_csv(out / "claims.csv", keep_default_na=False)
    rows = csv[csv["claim"] == "fig5_dpn_above_dqn"].set_index("experiment")
    assert rows.loc["fig5_cpu", "verdict"] == "holds" and rows.loc["fig5", "verdict"] == "not shown"
    # the diverged run is a seed: counted, scored at its last finite value (-1.0 held), marked †
    assert rows.loc["fig5_cpu", "seeds"] == "ddpn 5 of 6, dqn 5 of 5"
    assert "-1.000†)" in rows.loc["fig5_cpu", "numbers"] and rows.loc["fig5_cpu", "survivors"] == "holds"
    assert rows.loc["fig5_cpu", "note"] == "ddpn: 1 of 6 runs diverged"
    assert rows.loc["fig5_cpu", "budget"] == "I=3, U=3, 450 samples"
    assert rows.loc["fig5", "budget"] == "I=3, U=80, 450 samples"
    assert rows.loc["fig5", "variant"] == ""   # one U in its experiment: the budget column says which
    assert set(csv["claim"]) == {c.id for c in claims.CLAIMS}
    md = (out / "claims.md").read_text()
    for text in claims.RULES_TEXT.values():
        assert text in md                                        # every rule stated in the file
    verdicts = [ln for ln in md.splitlines() if ln.startswith("| fig5_dpn_above_dqn ") and "fig5_cpu" in ln]
    assert len(verdicts) == 1 and "| holds " in verdicts[0] and "| yes " in verdicts[0]
    assert "mean of the last 3 iterations per seed" in md and "scored by its last finite values" in md
    err = capsys.readouterr().err
    assert "learn.epochs" not in err   # two budgets in two experiments: apart by experiment, no warning needed
    # the runs behind the verdicts are in the folder: imported into an empty store, the same claims
    assert import_runs.main([str(out), f"tracking.uri=sqlite:///{tmp_path / 'again.db'}"]) == 0
    again = tmp_path / "again"
    assert claims_cmd.main([f"tracking.uri=sqlite:///{tmp_path / 'again.db'}", f"report.out={again}"]) == 0
    assert (again / "claims.csv").read_text() == (out / "claims.csv").read_text()
    assert (again / "claims_readme.md").read_text() == (out / "claims_readme.md").read_text()


@pytest.mark.parametrize("args", [["report.bogus=1"], ["report.experiment=nope"]])
def test_command_bad_input_one_line_exit_2(store, tmp_path, monkeypatch, capsys, args):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "c"
    assert claims_cmd.main([f"tracking.uri={store['uri']}", f"report.out={out}", *args]) == 2
    lines = error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and lines[0].startswith("dpnlab: error: report."), lines
    assert not out.exists()


@pytest.mark.slow
def test_real_two_algorithm_smoke_sweep(tmp_path):
    """A real sweep (ddpn, dqn × 2 seeds, smoke size), then `dpnlab claims` as a user types it."""
    p = run_cli(["sweep", "experiment=smoke", "algo=ddpn,dqn", "seeds=[0,1]", "threads=1"], tmp_path, timeout=900)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    p = run_cli(["claims", "report.out=cl"], tmp_path, timeout=600)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    csv = pd.read_csv(tmp_path / "cl" / "claims.csv", keep_default_na=False)
    r = csv[csv["claim"] == "fig5_dpn_above_dqn"].iloc[0]
    assert (r["experiment"], r["seeds"], r["budget"]) == ("smoke", "ddpn 2 of 2, dqn 2 of 2", "I=2, U=2, 20 samples")
    assert (r["verdict"], r["agrees"]) == ("too few seeds", "undecided")
    assert _one(csv, "fig11_only_ddpn_init_folds")["verdict"] == "not measured"


def test_readme_table_rows():
    """claims_readme.md: one row per verdict, the claim's text, the runs, the numbers and the pairs,
    the verdict in bold, the survivors' verdict and whether it agrees with the paper."""
    table = _verdicts([{"algo": "ddpn", "finals": HIGH}, {"algo": "dqn", "finals": LOW}])
    text = claims_cmd.readme_table(table)
    lines = text.splitlines()
    assert len(lines) == 2 + len(table)
    row = next(ln for ln in lines if "`fig5_dpn_above_dqn`" in ln)
    assert row.startswith("| DPN/DDPN above DQN/DDQN") and "| fig5_cpu |" in row
    assert row.endswith("| **holds** | holds | yes |")
    assert "| ddpn 5 of 5, dqn 5 of 5 | ddpn -0.400 [-0.420, -0.380] (" in row
    assert "| ddpn − dqn +0.500 [+0.477, +0.523], P(A>B) 1.00, p < 0.001, Holm < 0.001: above |" in row


def test_the_readme_holds_the_committed_output():
    """The README's results block is the committed claims table (docs/results/claims/claims.csv)
    as ``dpnlab results`` writes it, verbatim: one line per verdict row."""
    root = Path(__file__).resolve().parents[1]
    committed = pd.read_csv(root / "docs" / "results" / "claims" / "claims.csv", dtype=str, keep_default_na=False)
    block = results_page.readme_block(committed, "docs/results/README.md")
    assert block.count("\n- **") == len(committed) > 0
    assert block in (root / "README.md").read_text()
