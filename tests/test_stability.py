"""The stability table of Algorithm 1's two readings and its stated rule, on hand-made runs."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from dpnlab.reporting import results_page, stability


def _updates(sizes: list[float]) -> pd.DataFrame:
    return pd.DataFrame({"out_min": [-s for s in sizes], "out_max": [s / 2 for s in sizes]})


def test_growth_is_the_geometric_mean_ratio_of_max_abs_p():
    # |P| 2 -> 4 -> 8: ratio 2 per target update; the sign of out_min does not matter
    assert stability.growth(_updates([2.0, 4.0, 8.0])) == pytest.approx(2.0)
    # 1 -> 100 over 4 steps: 100 ** (1/4)
    assert stability.growth(_updates([1.0, 3.0, 7.0, 50.0, 100.0])) == pytest.approx(100 ** 0.25)
    assert math.isnan(stability.growth(_updates([5.0])))
    assert math.isnan(stability.growth(_updates([0.0, 1.0])))


def test_late_growth_reads_the_second_half_only():
    # a fast start from |P| ~ 0 then flat: the whole run grows, its second half does not
    sizes = [0.5, 5.0, 20.0, 40.0, 40.0, 40.0, 40.0, 40.0]
    assert stability.growth(_updates(sizes)) > 1.8
    assert stability.late_growth(_updates(sizes)) == pytest.approx(1.0)


def _runs_and_metrics(spec: list[tuple[str, str, str, list[float]]]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """spec: (reading, algo, state, sizes per target update) per run; U=80 unless reading == 'u30'."""
    runs, metrics = [], []
    for i, (reading, algo, state, sizes) in enumerate(spec):
        rid = f"r{i}"
        epochs = "30" if reading == "u30" else "80"
        runs.append({"run_id": rid, "experiment": "x", "algo": algo, "state": state,
                     "params.learn.update_every": "episode" if reading == "u30" else reading,
                     "params.learn.epochs": epochs})
        for step, s in enumerate(sizes):
            metrics += [{"run_id": rid, "key": "update/out_min", "step": step, "value": -s},
                        {"run_id": rid, "key": "update/out_max", "step": step, "value": s / 4},
                        {"run_id": rid, "key": "update/loss_last", "step": step, "value": s / 100}]
    return pd.DataFrame(runs), pd.DataFrame(metrics)


def test_table_counts_endings_per_reading_and_line_at_u80_only():
    runs, metrics = _runs_and_metrics([
        ("episode", "dpn", "finished", [1.0, 2.0, 4.0, 4.0]),
        ("episode", "dpn", "diverged", [1.0, 2.0, 4.0, 8.0]),
        ("episode", "dpn", "killed", []),
        ("iteration", "dpn", "finished", [1.0, 1.0, 1.0, 1.0]),
        ("u30", "dpn", "diverged", [1.0, 9.0]),          # another U: not in the table
    ])
    t = stability.table(runs, metrics).set_index(["reading", "algo"])
    ep = t.loc[("episode", "dpn")]
    assert (ep["runs"], ep["finished"], ep["diverged"], ep["stopped"]) == (3, 1, 1, 1)
    # late growth: second halves [4, 4] -> 1 and [4, 8] -> 2; median 1.5; the killed run logged none
    assert ep["late_growth"] == pytest.approx(1.5)
    assert ep["last_size"] == pytest.approx(6.0)
    assert ep["max_loss"] == pytest.approx(0.08)
    assert t.loc[("iteration", "dpn")]["runs"] == 1
    assert len(t) == 2


def _t(rows: list[tuple]) -> pd.DataFrame:
    return pd.DataFrame([{"reading": r, "algo": a, "runs": f + d, "finished": f, "diverged": d, "stopped": 0,
                          "late_growth": g, "last_size": math.nan, "max_loss": math.nan} for r, a, f, d, g in rows])


def test_the_rule_waits_for_its_seeds_and_names_what_is_missing():
    t = _t([("episode", "dpn", 2, 2, 1.0), ("episode", "ddpn", 2, 1, 1.0),
            ("iteration", "dpn", 5, 0, 1.0), ("iteration", "ddpn", 3, 1, 1.0)])
    assert stability.choice(t) == "not decided: ended seeds ddpn per iteration 4 of 5"
    assert stability.chosen(t) is None
    assert stability.choice(stability.table(pd.DataFrame(), pd.DataFrame())).startswith("not decided: ended seeds dpn")


def test_the_rule_chooses_the_smaller_diverged_share():
    t = _t([("episode", "dpn", 2, 2, 1.0), ("episode", "ddpn", 2, 1, 1.0),      # 3 of 7 diverged
            ("iteration", "dpn", 4, 1, 1.2), ("iteration", "ddpn", 5, 0, 1.2)])  # 1 of 10
    assert stability.choice(t).startswith("per iteration (Table 1's N): diverged 43% per episode vs 10% per iteration")
    assert stability.chosen(t) == "iteration"
    t = _t([("episode", "dpn", 3, 0, 1.2), ("episode", "ddpn", 3, 0, 1.2),
            ("iteration", "dpn", 4, 1, 1.0), ("iteration", "ddpn", 5, 0, 1.0)])
    assert stability.choice(t).startswith("per episode (the text's): diverged 0% per episode vs 10%")
    assert stability.chosen(t) == "episode"


def test_ties_go_to_the_lower_growth_then_to_the_text():
    t = _t([("episode", "dpn", 3, 0, 1.05), ("episode", "ddpn", 3, 0, 1.03),
            ("iteration", "dpn", 5, 0, 1.01), ("iteration", "ddpn", 5, 0, 1.00)])
    assert stability.choice(t).startswith(
        "per iteration (Table 1's N): diverged shares equal, median late growth 1.040")
    t = _t([("episode", "dpn", 3, 0, 1.0), ("episode", "ddpn", 3, 0, 1.0),
            ("iteration", "dpn", 5, 0, 1.0), ("iteration", "ddpn", 5, 0, 1.0)])
    assert stability.choice(t) == "per episode (the text's): diverged shares and growth equal (the text's reading)"


def test_the_results_page_prints_the_table_the_rule_and_its_outcome():
    runs, metrics = _runs_and_metrics([("episode", "dpn", "diverged", [1.0, 2.0, 4.0, 8.0]),
                                       ("iteration", "ddpn", "finished", [1.0, 1.0])])
    built = {"fig5_u80_5dof": results_page.Rebuilt("fig5_u80_5dof", runs, metrics, pd.DataFrame())}
    text = "\n".join(results_page.stability_block(built))
    assert "| episode | dpn | 1 | 0 | 1 | 0 | 2.000 | 8.0 | 0.08 |" in text
    assert "| last max \\|P\\| |" in text          # a header's pipe would split the table
    assert stability.RULE in text
    assert "**Outcome: not decided: ended seeds dpn per episode 1 of 3, ddpn per episode 0 of 3" in text
    assert results_page.stability_block({}) == []


def test_table_1_names_both_readings_and_marks_the_stable_one():
    runs, metrics = _runs_and_metrics(
        [("episode", a, "diverged", [1.0, 2.0]) for a in ("dpn", "ddpn") for _ in range(3)]
        + [("iteration", a, "finished", [1.0, 1.0]) for a in ("dpn", "ddpn") for _ in range(5)])
    built = {"fig5_u80_5dof": results_page.Rebuilt("fig5_u80_5dof", runs, metrics, pd.DataFrame())}
    assert results_page._preset_cell("fig5_u80_5dof", stability.chosen(results_page._reading_table(built))) == (
        "`fig5_u80_5dof` (per episode), `fig5_u80_iteration` (per iteration, the stable reading)")
    assert results_page._preset_cell("fig5_u80_5dof", None).endswith("; the stable reading: not decided")
    assert results_page._preset_cell("fig9_handkerchief", "iteration") == "`fig9_handkerchief`"
    assert results_page._shown_preset("fig5_u80_5dof", "iteration") == "fig5_u80_iteration"   # its budget and lines
    assert results_page._shown_preset("fig5_u80_5dof", None) == "fig5_u80_5dof"
    assert results_page._shown_preset("fig9_handkerchief", "iteration") == "fig9_handkerchief"
