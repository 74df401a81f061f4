"""``dpnlab claims`` (issue 15 item 5): verdicts computed from the store, never written by hand.

The rules are pure functions on the report's summary: the first tests build runs and metric
histories by hand (no MLflow), summarise them as the command does and check every verdict
(above, level, below, not measured, diverged, mixed, the DOF and η trends). Then the command on a
synthetic MLflow store (one row per claim and experiment, the files, bad input), and on a real
two-algorithm smoke sweep.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
from conftest import error_lines, run_cli
from mlflow.entities import Metric, Param
from mlflow.tracking import MlflowClient

from dpnlab import claim_rules, claims
from dpnlab.commands import claims as claims_cmd
from dpnlab.commands import import_runs
from dpnlab.report_data import GROUP, prepare, summarize

STEPS = (150, 300, 450)


def _frames(groups: list[dict]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """``groups``: dicts of algo, init, eta, n_dof, task, experiment, finals (one per seed: a
    run whose train curve is final-0.2, final-0.1, final), diverged and running (runs), bellman (per seed)."""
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
                hist += [(rid, "bellman_error", st, g["bellman"][s]) for st in STEPS]
        for state, first_seed, reward in (("diverged", 100, -5.0), ("running", 200, -1.0)):  # counted, never averaged
            for s in range(g.get(state, 0)):
                rid, k = f"r{k}", k + 1
                runs.append(base | {"run_id": rid, "seed": float(first_seed + s), "state": state})
                hist.append((rid, "train/avg_reward", 150, reward))
    return pd.DataFrame(runs), pd.DataFrame(hist, columns=["run_id", "key", "step", "value"])


def _verdicts(groups: list[dict]) -> pd.DataFrame:
    runs, metrics = _frames(groups)
    runs["variant"] = ""
    return claims.evaluate(summarize(runs, metrics, keys=["experiment", *GROUP]))


def _one(table: pd.DataFrame, claim: str, **where) -> dict:
    sel = table[table["claim"] == claim]
    for k, v in where.items():
        sel = sel[sel[k] == v]
    assert len(sel) == 1, sel[["claim", "experiment", "n_dof", "verdict"]]
    return sel.iloc[0].to_dict()


HIGH, LOW = [-0.30, -0.31, -0.29], [-0.80, -0.81, -0.79]


def test_above_with_budget_seeds_numbers_and_beside():
    t = _verdicts([{"algo": a, "finals": HIGH} for a in ("ddpn", "dpn")]
                  + [{"algo": a, "finals": LOW} for a in ("dqn", "dueling_dqn")])
    r = _one(t, "fig5_dpn_above_dqn")
    assert (r["verdict"], r["agrees"], r["experiment"], r["n_dof"]) == ("above", "yes", "fig5_cpu", 5)
    assert r["budget"] == "I=3, U=3, 450 samples"
    assert r["seeds"] == "ddpn 3, dpn 3, dqn 3, dueling_dqn 3"
    assert r["numbers"].startswith("ddpn -0.300 [") and "dqn -0.800 [" in r["numbers"]
    assert "ddpn: eval 0.2, train final_distance n/a, train success n/a" in r["beside"]   # eval shown, not judged
    assert _one(t, "fig5_ddpn_ge_dpn")["verdict"] == "level"                               # same finals
    assert _one(t, "fig5_ddpn_ge_dpn")["agrees"] == "undecided"
    for missing in ("fig9_ddpn_above_ddqn", "fig11_only_ddpn_init_folds", "demo_speeds_learning"):
        row = _one(t, missing)
        assert (row["verdict"], row["experiment"], row["agrees"]) == ("not measured", "—", "—"), missing
    assert _one(t, "fig7_lower_bellman")["verdict"] == "not measured"      # no bellman_error logged
    big = _one(t, "fig6_large_eta_diverges")                                 # one η only: no η experiment
    assert (big["verdict"], big["experiment"]) == ("not measured", "—") and "two η" in big["note"]


def test_below_level_and_mixed():
    below = _verdicts([{"algo": "ddpn", "finals": LOW}, {"algo": "dqn", "finals": HIGH}])
    r = _one(below, "fig5_dpn_above_dqn")
    assert (r["verdict"], r["agrees"], r["seeds"]) == ("below", "no", "ddpn 3, dqn 3")
    level = _verdicts([{"algo": "ddpn", "finals": [-0.5, -0.3, -0.4]}, {"algo": "dqn", "finals": [-0.45, -0.35, -0.6]}])
    assert _one(level, "fig5_dpn_above_dqn")["verdict"] == "level"
    mixed = _verdicts([{"algo": "ddpn", "finals": HIGH}, {"algo": "dpn", "finals": LOW},
                       {"algo": "dqn", "finals": [-0.55, -0.56, -0.54]}])
    r = _one(mixed, "fig5_dpn_above_dqn")
    assert r["verdict"] == "mixed" and "ddpn above dqn" in r["note"] and "dpn below dqn" in r["note"]
    one = _verdicts([{"algo": "ddpn", "finals": [-0.1]}, {"algo": "dqn", "finals": LOW}])
    assert _one(one, "fig5_dpn_above_dqn")["verdict"] == "too few seeds"


def test_diverged_groups_and_large_eta():
    t = _verdicts([{"algo": "ddpn", "diverged": 2}, {"algo": "dqn", "finals": LOW},
                   {"algo": "dpn", "eta": 0.01, "finals": [-1.5, -1.4]},
                   {"algo": "dpn", "eta": 0.1, "finals": [-1.0, -1.1]},
                   {"algo": "dpn", "eta": 0.3, "finals": [-0.8, -0.7]}, {"algo": "dpn", "eta": 1000.0, "diverged": 1},
                   {"algo": "dpn", "finals": [-0.7, -0.75]}])
    r = _one(t, "fig5_dpn_above_dqn")           # ddpn has no finished seed: its pairs are "diverged"
    assert "ddpn diverged dqn" in r["note"] and "ddpn: 2 of 2 runs diverged" in r["note"]
    only = _verdicts([{"algo": "ddpn", "diverged": 2}, {"algo": "dqn", "finals": LOW}])
    r = _one(only, "fig5_dpn_above_dqn")
    assert (r["verdict"], r["agrees"], r["note"]) == ("diverged", "undecided", "ddpn: 2 of 2 runs diverged")
    going = _verdicts([{"algo": "ddpn", "diverged": 1, "running": 1}, {"algo": "dqn", "finals": LOW}])
    r = _one(going, "fig5_dpn_above_dqn")      # a run still going is not one that did not diverge
    assert r["note"] == "ddpn: 1 of 1 runs diverged (1 still running)", r["note"]
    assert len(t[t["claim"] == "fig6_large_eta_diverges"]) == 1            # ddpn ran at one η: no row of its own
    no_big = _verdicts([{"algo": "dpn", "eta": e, "finals": [-1.0, -0.9]} for e in (0.1, 1.0)])
    assert (_one(no_big, "fig6_large_eta_diverges")["verdict"], _one(no_big, "fig6_large_eta_diverges")["note"]) == (
        "not measured", "no run at η ≥ 10")
    dpn = t[(t["claim"] == "fig6_large_eta_diverges") & t["seeds"].str.startswith("dpn")].iloc[0]
    assert (dpn["verdict"], dpn["agrees"]) == ("diverged", "yes")
    assert dpn["numbers"] == "η=1000: 1/1 diverged; η ≤ 1: 0/8 diverged"
    eta = t[(t["claim"] == "fig6_larger_eta_faster") & t["seeds"].str.startswith("dpn")].iloc[0]
    assert (eta["verdict"], eta["agrees"]) == ("increasing", "yes")   # AUC per η: -1.55, -1.15, -0.85
    assert eta["numbers"] == "η=0.01: -1.550 (2 seeds); η=0.1: -1.150 (2 seeds); η=0.3: -0.850 (2 seeds)"


def test_dof_trend_bellman_demo_and_cloth_claims():
    t = _verdicts([{"algo": "ddpn", "finals": [-0.5] * 2, "bellman": [0.1, 0.2]},
                   {"algo": "dqn", "finals": [-0.6] * 2, "bellman": [1.0, 1.1]},
                   {"algo": "ddpn", "n_dof": 15.0, "experiment": "fig5_cpu_15dof", "finals": [-0.5] * 2},
                   {"algo": "dqn", "n_dof": 15.0, "experiment": "fig5_cpu_15dof", "finals": [-0.9] * 2},
                   {"algo": "ddpn", "init": "demo", "finals": [-0.2, -0.21]},
                   {"algo": "ddpn", "task": "tshirt", "n_dof": None, "init": "demo", "experiment": "fig11_tshirt_cpu",
                    "finals": [0.5, 0.6, 0.55]},
                   {"algo": "random", "task": "tshirt", "n_dof": None, "experiment": "fig11_tshirt_cpu",
                    "finals": [-0.9, -0.8, -0.85]}])
    dof = _one(t, "fig5_more_dof")
    assert (dof["verdict"], dof["agrees"]) == ("grows", "yes")
    assert dof["numbers"] == "5 DOF: gap +0.100 (fig5_cpu); 15 DOF: gap +0.400 (fig5_cpu_15dof)"
    assert dof["experiment"] == "fig5_cpu, fig5_cpu_15dof"
    be = _one(t, "fig7_lower_bellman", n_dof=5)
    assert (be["verdict"], be["agrees"]) == ("below", "yes")
    demo = _one(t, "demo_speeds_learning", n_dof=5)
    assert (demo["verdict"], demo["seeds"]) == ("above", "ddpn+demo 2, ddpn 2")
    shirt = _one(t, "fig11_only_ddpn_init_folds")
    assert (shirt["verdict"], shirt["experiment"]) == ("above", "fig11_tshirt_cpu")
    assert shirt["seeds"] == "ddpn+demo 3, random 3"
    assert "train fold_stage n/a" in shirt["beside"]


def test_a_split_claim_names_the_half_it_lacks():
    """fig9's claim is "with and without demos": a verdict on the demo pair alone must not read
    as the claim's, so the half without demos gets its own "not measured" row."""
    cloth = {"task": "handkerchief", "n_dof": None, "experiment": "fig9_handkerchief"}
    t = _verdicts([cloth | {"algo": "ddpn", "init": "demo", "finals": HIGH},
                   cloth | {"algo": "dueling_dqn", "init": "demo", "finals": LOW},
                   cloth | {"algo": "dueling_dqn", "finals": [-0.5, -0.52, -0.51]}])
    rows = t[t["claim"] == "fig9_ddpn_above_ddqn"]
    assert len(rows) == 2
    demo = rows[rows["verdict"] != "not measured"].iloc[0]
    assert (demo["verdict"], demo["seeds"]) == ("above", "ddpn+demo 3, dueling_dqn+demo 3")
    none = rows[rows["verdict"] == "not measured"].iloc[0]
    assert (none["experiment"], none["seeds"], none["agrees"]) == ("fig9_handkerchief", "dueling_dqn 3", "—")
    assert none["note"] == "no ddpn line (init=none): this half of the claim is not run"
    both = _verdicts([cloth | {"algo": a, "init": i, "finals": f} for a, f in (("ddpn", HIGH), ("dueling_dqn", LOW))
                      for i in ("demo", "none")])
    assert list(both[both["claim"] == "fig9_ddpn_above_ddqn"]["verdict"]) == ["above", "above"]
    only_demo = _verdicts([cloth | {"algo": "ddpn", "init": "demo", "finals": HIGH},
                           cloth | {"algo": "dueling_dqn", "init": "demo", "finals": LOW}])
    none = _one(only_demo, "fig9_ddpn_above_ddqn", verdict="not measured")
    assert (none["seeds"], none["note"]) == ("—", "no ddpn and no dueling_dqn line (init=none): this half of the "
                                                   "claim is not run")


def test_u_scan_one_verdict_per_u_across_experiments():
    """A U scan split over three experiments (U=3 in fig5_cpu, 10 in fig5_uscan, 80 in fig5_u80):
    the by_u claims compare the lines at each U, the per-env-step DQNs (which never read U) at
    every U, and say whether the verdict changes with U; the per-experiment claims keep judging
    each budget alone."""
    cells = [("fig5_cpu", "3", LOW, HIGH), ("fig5_uscan", "10", HIGH, LOW), ("fig5_u80", "80", HIGH, LOW)]
    groups = []
    for exp, u, ddpn, dpn in cells:
        groups += [{"algo": "ddpn", "experiment": exp, "epochs": u, "finals": ddpn, "bellman": [0.1, 0.1, 0.1]},
                   {"algo": "dpn", "experiment": exp, "epochs": u, "finals": dpn, "bellman": [0.2, 0.2, 0.2]}]
    for exp, u in (("fig5_cpu", "3"), ("fig5_u80", "80")):   # the same DQN runs, logged at two U
        groups.append({"algo": "dqn", "experiment": exp, "epochs": u, "finals": [-0.55, -0.56, -0.54],
                       "bellman": [1.0, 1.0, 1.0]})
    runs, metrics = _frames(groups)
    runs, _ = prepare(runs, dedupe_keys=["experiment", *GROUP, "seed"])
    t = claims.evaluate(summarize(runs, metrics, keys=["experiment", *GROUP]))
    ge = _one(t, "u_ddpn_ge_dpn")
    assert (ge["verdict"], ge["agrees"]) == ("changes with U", "undecided")
    assert ge["numbers"].startswith("U=3: below (ddpn U=3 -0.800 [")
    assert "U=10: above (ddpn U=10 -0.300 [" in ge["numbers"] and "U=80: above (" in ge["numbers"]
    assert ge["experiment"] == "fig5_cpu, fig5_u80, fig5_uscan"
    assert ge["budget"] == "I=3, U=3/10/80, 450 samples"
    assert ge["seeds"] == "ddpn U=3 3, dpn U=3 3, ddpn U=10 3, dpn U=10 3, ddpn U=80 3, dpn U=80 3"
    be = _one(t, "u_fig7_lower_bellman")   # the DQN baseline serves U=10 too, once per U
    assert (be["verdict"], be["agrees"]) == ("below at every U", "yes")
    assert "U=10: below (ddpn U=10 +0.100 [" in be["numbers"]
    assert be["numbers"].endswith("per env step, every U: dqn +1.000 [+1.000, +1.000]")
    fig5 = _one(t, "u_dpn_above_dqn")      # U=3: ddpn below and dpn above the DQN → mixed there
    assert fig5["verdict"] == "changes with U"
    assert fig5["numbers"].startswith("U=3: mixed: ddpn below dqn, dpn above dqn (ddpn U=3 -0.800 [")
    assert "U=10: mixed: ddpn above dqn, dpn below dqn (" in fig5["numbers"]
    per_exp = t[t["claim"] == "fig5_ddpn_ge_dpn"].set_index("experiment")["verdict"].to_dict()
    assert per_exp == {"fig5_cpu": "below", "fig5_uscan": "above", "fig5_u80": "above"}
    # one U with one seed: left out, said so; one decided U is no scan verdict
    few = [g | {"finals": g["finals"][:1], "bellman": g["bellman"][:1]} if g["epochs"] == "10" else g for g in groups]
    runs, metrics = _frames(few)
    runs, _ = prepare(runs, dedupe_keys=["experiment", *GROUP, "seed"])
    t = claims.evaluate(summarize(runs, metrics, keys=["experiment", *GROUP]))
    be = _one(t, "u_fig7_lower_bellman")
    assert (be["verdict"], be["note"]) == ("below at every U", "U=10 too few seeds, left out")
    # one line of two with one seed at one U: its pairs are left out there, the other line's still
    # count, and no change with U is read into a U where nothing disagrees
    part = [g | {"finals": g["finals"][:1], "bellman": g["bellman"][:1]} if (g["epochs"], g["algo"]) == ("80", "ddpn")
            else g for g in groups]
    runs, metrics = _frames(part)
    runs, _ = prepare(runs, dedupe_keys=["experiment", *GROUP, "seed"])
    t = claims.evaluate(summarize(runs, metrics, keys=["experiment", *GROUP]))
    be = _one(t, "u_fig7_lower_bellman")
    assert (be["verdict"], be["agrees"]) == ("below at every U", "yes")
    assert be["note"] == "U=80 pairs left out: ddpn too few seeds dqn"
    assert "U=80: below; left out: ddpn too few seeds dqn (dpn U=80 +0.200 [" in be["numbers"]
    assert _one(t, "u_ddpn_ge_dpn")["note"] == "U=80 too few seeds, left out"
    one = [g for g in groups if g["epochs"] != "80"]
    runs, metrics = _frames([g | {"finals": g["finals"][:1], "bellman": g["bellman"][:1]} if g["epochs"] == "10" else g
                             for g in one])
    runs, _ = prepare(runs, dedupe_keys=["experiment", *GROUP, "seed"])
    t = claims.evaluate(summarize(runs, metrics, keys=["experiment", *GROUP]))
    assert _one(t, "u_fig7_lower_bellman")["verdict"] == "too few seeds"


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
        for s in range(3):
            _run(client, exp, "ddpn", s, [-1.0, -0.6, -0.3 + 0.01 * s], epochs)
            _run(client, exp, "dqn", s, [-1.0, -0.8, -0.3 - gap + 0.01 * s], epochs)
    return {"uri": uri, "tmp": tmp}


def test_command_one_row_per_claim_and_experiment(store, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "c"
    assert claims_cmd.main([f"tracking.uri={store['uri']}", f"report.out={out}"]) == 0
    csv = pd.read_csv(out / "claims.csv", keep_default_na=False)
    rows = csv[csv["claim"] == "fig5_dpn_above_dqn"].set_index("experiment")
    assert rows.loc["fig5_cpu", "verdict"] == "above" and rows.loc["fig5", "verdict"] == "level"
    assert rows.loc["fig5_cpu", "budget"] == "I=3, U=3, 450 samples"
    assert rows.loc["fig5", "budget"] == "I=3, U=80, 450 samples"
    assert rows.loc["fig5", "variant"] == "learn.epochs=80"
    assert set(csv["claim"]) == {c.id for c in claims.CLAIMS}
    md = (out / "claims.md").read_text()
    for text in claim_rules.RULES_TEXT.values():
        assert text in md                                        # every rule stated in the file
    verdicts = [ln for ln in md.splitlines() if ln.startswith("| fig5_dpn_above_dqn ") and "fig5_cpu" in ln]
    assert len(verdicts) == 1 and "| above " in verdicts[0] and "| yes " in verdicts[0]
    err = capsys.readouterr().err
    assert "learn.epochs (3, 80)" in err                         # the budgets kept apart, said so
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
    assert (r["experiment"], r["seeds"], r["budget"]) == ("smoke", "ddpn 2, dqn 2", "I=2, U=2, 20 samples")
    assert r["verdict"] in ("above", "level", "below")
    assert _one(csv, "fig11_only_ddpn_init_folds")["verdict"] == "not measured"


def test_readme_table_rows_and_the_readme_holds_the_committed_output():
    """claims_readme.md: one row per verdict, the claim's text, the runs, the verdict in bold; the
    README's claims table is the committed docs/results/claims/claims_readme.md verbatim."""
    table = _verdicts([{"algo": "ddpn", "finals": HIGH}, {"algo": "dqn", "finals": LOW}])
    text = claims_cmd.readme_table(table)
    lines = text.splitlines()
    assert len(lines) == 2 + len(table)
    row = next(ln for ln in lines if "`fig5_dpn_above_dqn`" in ln)
    assert row.startswith("| DPN/DDPN above DQN/DDQN") and "| fig5_cpu |" in row and "| **above** | yes |" in row
    assert "ddpn 3, dqn 3" in row
    root = Path(__file__).resolve().parents[1]
    committed = (root / "docs" / "results" / "claims" / "claims_readme.md").read_text()
    assert committed.startswith("| claim (paper) |")
    assert committed in (root / "README.md").read_text()
