"""``dpnlab report`` and the sweep as one MLflow unit.

The report tests fill a temporary sqlite store with synthetic runs whose metric values are
known, so every number of ``summary.csv`` is checked against one computed by hand here; the
figures are checked as matplotlib objects (panels, line labels, reference lines), not only as
files. The sweep tests run real ``experiment=smoke`` sweeps (a few seconds per job).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import error_lines, run_cli, run_count
from mlflow.entities import Metric, Param
from mlflow.tracking import MlflowClient

from dpnlab.commands import report
from dpnlab.reporting.aggregate import summarize
from dpnlab.reporting.plots import draw_bellman, draw_curves, draw_epochs, draw_eta

STEPS = [150, 300, 450]
NOTE = "CPU size: U=10 instead of 80, 3 seeds"


def _run(client: MlflowClient, exp_id: str, *, algo: str, seed: int, train: list[float] | None = None,
         evals: list[float] | None = None, bellman: list[float] | None = None, init: str = "none",
         eta: float = 1.0, task: str = "reacher", n_dof: int | None = 5, status: str = "FINISHED",
         tags: dict | None = None, demo: float | None = None, note: str | None = None) -> str:
    """One synthetic run shaped like a dpnlab training run (flattened-config params, tags)."""
    run = client.create_run(exp_id, run_name=f"{algo}-eta{eta:g}-s{seed}",
                            tags={"algo": algo, "task": task, "init": init, **(tags or {})})
    rid = run.info.run_id
    params = {"algo.name": algo, "task.name": task, "init.name": init, "eta": str(eta), "seed": str(seed)}
    if n_dof is not None:
        params["task.n_dof"] = str(n_dof)
    if note is not None:
        params["note"] = note
    metrics = [Metric("train/avg_reward", v, 0, s) for v, s in zip(train or [], STEPS)]
    metrics += [Metric("eval/avg_reward", v, 0, s) for v, s in zip(evals or [], STEPS)]
    metrics += [Metric("bellman_error", v, 0, 150 * (k + 1)) for k, v in enumerate(bellman or [])]
    if demo is not None:
        metrics.append(Metric("demo/avg_reward", demo, 0, 0))
    client.log_batch(rid, metrics=metrics, params=[Param(k, v) for k, v in params.items()])
    if status != "RUNNING":
        client.set_terminated(rid, status=status)
    return rid


def _bellman(seed: int) -> list[float]:
    """16 iterations: seed + k for k = 1..15, then 1000 (outside the first 15: never averaged)."""
    return [seed + k for k in range(1, 16)] + [1000.0]


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> dict:
    """The synthetic store: 3 seeds of ddpn, 2 of dqn (seed 2 missing) plus a FAILED, a
    diverged, a RUNNING and (ddpn) a KILLED run, ddpn+demo with demo/avg_reward, a random
    baseline, another η and another task (no n_dof)."""
    tmp = tmp_path_factory.mktemp("store")
    uri = f"sqlite:///{tmp / 'mlflow.db'}"
    client = MlflowClient(uri)
    exp = client.create_experiment("synth", artifact_location=(tmp / "artifacts").as_uri())
    train = {0: [-1.0, -0.6, -0.4], 1: [-0.9, -0.5, -0.3], 2: [-1.1, -0.7, -0.2]}
    evals = {0: [-0.9, -0.7, -0.5], 1: [-0.8, -0.6, -0.25], 2: [-0.9, -0.6, -0.3]}
    for s in range(3):
        _run(client, exp, algo="ddpn", seed=s, train=train[s], evals=evals[s], bellman=_bellman(s), note=NOTE)
    _run(client, exp, algo="ddpn", seed=9, train=[50.0], status="KILLED", tags={"status": "killed"})
    _run(client, exp, algo="dqn", seed=0, train=[-1.2, -1.0, -0.8], evals=[-1.0, -1.0, -0.9], bellman=[20.0] * 3)
    _run(client, exp, algo="dqn", seed=1, train=[-1.0, -0.9, -0.6], evals=[-1.0, -0.8, -0.7], bellman=[20.0] * 3)
    _run(client, exp, algo="dqn", seed=3, train=[100.0, 100.0], bellman=[99.0], status="FAILED",
         tags={"status": "failed"})
    _run(client, exp, algo="dqn", seed=4, train=[50.0], bellman=[1e9], status="FAILED",
         tags={"status": "diverged", "diverged": "loss is nan"})
    _run(client, exp, algo="dqn", seed=5, train=[70.0], status="RUNNING", tags={"status": "running"})
    _run(client, exp, algo="ddpn", init="demo", seed=0, train=[-0.8, -0.5, -0.35], evals=[-0.5] * 3, demo=-0.5)
    _run(client, exp, algo="ddpn", init="demo", seed=1, train=[-0.6, -0.45, -0.25], evals=[-0.4] * 3, demo=-0.7)
    _run(client, exp, algo="random", seed=0, train=[-1.5, -1.6, -1.4], evals=[-1.5] * 3)
    _run(client, exp, algo="ddpn", eta=0.1, seed=0, train=[-1.0, -0.8, -0.5], evals=[-0.6] * 3)
    _run(client, exp, algo="ddpn", eta=10.0, seed=0, train=[-1.0], status="FAILED",
         tags={"status": "diverged", "diverged": "P above 1e6"})
    _run(client, exp, algo="ddpn", task="handkerchief", n_dof=None, seed=0, train=[0.2, 0.3, 0.4], evals=[0.5] * 3)
    other = client.create_experiment("other", artifact_location=(tmp / "artifacts").as_uri())
    _run(client, other, algo="dpn", seed=0, train=[-9.0] * 3)
    return {"uri": uri, "client": client, "tmp": tmp}


def _row(summary: pd.DataFrame, **key) -> dict:
    sel = summary
    for k, v in key.items():
        sel = sel[sel[k].isna()] if v is None else sel[sel[k] == v]
    assert len(sel) == 1, (key, sel)
    return sel.iloc[0].to_dict()


@pytest.fixture(scope="module")
def written(store, tmp_path_factory) -> dict:
    """``dpnlab report`` run in-process on the synthetic store (cwd: a temporary folder)."""
    cwd = tmp_path_factory.mktemp("cwd")
    out = cwd / "rep"
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(cwd)
        code = report.main([f"tracking.uri={store['uri']}", "report.experiment=synth", f"report.out={out}",
                            "report.threshold=-0.65"])
    assert code == 0
    return {"out": out, "csv": pd.read_csv(out / "summary.csv"), "cwd": cwd}


def test_summary_csv_against_hand_computed_values(written):
    s = written["csv"]
    assert list(s.columns[:5]) == ["task", "n_dof", "algo", "init", "eta"]
    for col in ("seeds", "final_train_mean", "final_train_std", "final_eval_mean", "final_eval_std",
                "bellman_mean", "samples_to_threshold", "running", "failed", "diverged"):
        assert col in s.columns, col
    ddpn = _row(s, task="reacher", algo="ddpn", init="none", eta=1.0)
    assert ddpn["n_dof"] == 5 and ddpn["seeds"] == 3
    assert ddpn["final_train_mean"] == pytest.approx(-0.3)           # (-0.4 - 0.3 - 0.2) / 3
    assert ddpn["final_train_std"] == pytest.approx(0.1)             # ddof=1
    assert ddpn["final_eval_mean"] == pytest.approx(-0.35)           # (-0.5 - 0.25 - 0.3) / 3
    assert ddpn["final_eval_std"] == pytest.approx(math.sqrt(0.0175))
    assert ddpn["bellman_mean"] == pytest.approx(9.0)                # mean_s (s + 8): the 16th (1000) is left out
    assert ddpn["samples_to_threshold"] == 300                       # seed-mean curve -1.0, -0.6, -0.3
    assert (ddpn["running"], ddpn["failed"], ddpn["killed"], ddpn["diverged"]) == (0, 0, 1, 0)
    dqn = _row(s, task="reacher", algo="dqn", init="none", eta=1.0)
    assert dqn["seeds"] == 2                    # seed 2 missing; the failed, diverged, running ones not averaged
    assert dqn["final_train_mean"] == pytest.approx(-0.7)
    assert dqn["final_train_std"] == pytest.approx(math.sqrt(0.02))
    assert dqn["final_eval_mean"] == pytest.approx(-0.8)
    assert dqn["bellman_mean"] == pytest.approx(20.0)
    assert math.isnan(dqn["samples_to_threshold"])                   # mean curve -1.1, -0.95, -0.7: never >= -0.65
    assert (dqn["running"], dqn["failed"], dqn["killed"], dqn["diverged"], dqn["runs"]) == (1, 1, 0, 1, 5)
    demo = _row(s, algo="ddpn", init="demo")
    assert demo["seeds"] == 2 and demo["final_train_mean"] == pytest.approx(-0.3)
    assert demo["final_train_std"] == pytest.approx(math.sqrt(0.005))
    one = _row(s, algo="ddpn", eta=0.1)
    assert one["seeds"] == 1 and one["final_train_mean"] == pytest.approx(-0.5) and math.isnan(one["final_train_std"])
    assert math.isnan(one["final_train_ci_low"])                     # no interval from one seed
    div = _row(s, algo="ddpn", eta=10.0)
    assert div["seeds"] == 0 and div["diverged"] == 1 and math.isnan(div["final_train_mean"])
    cloth = _row(s, task="handkerchief")
    assert pd.isna(cloth["n_dof"]) and cloth["final_train_mean"] == pytest.approx(0.4)
    assert "dpn" not in set(s["algo"])                               # other experiment not selected
    assert len(s) == 7


def test_intervals_bracket_the_mean(written):
    s = written["csv"]
    multi = s[s["seeds"] >= 2]
    assert len(multi) == 3
    for _, r in multi.iterrows():
        for m in ("train", "eval"):
            assert r[f"final_{m}_ci_low"] <= r[f"final_{m}_mean"] <= r[f"final_{m}_ci_high"], (r["algo"], m)
        assert r["final_train_ci_low"] < r["final_train_ci_high"]
    ddpn = _row(s, algo="ddpn", init="none", eta=1.0, task="reacher")
    assert -0.4 - 1e-9 <= ddpn["final_train_ci_low"] and ddpn["final_train_ci_high"] <= -0.2 + 1e-9


def test_files_markdown_and_report_run(written, store):
    out = written["out"]
    for name in ("curves.png", "eta.png", "bellman.png", "epochs.png", "updates.png", "summary.csv", "summary.md"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    md = (out / "summary.md").read_text()
    assert "| task" in md and "final_train_mean" in md and NOTE in md
    client = store["client"]
    exp = client.get_experiment_by_name("reports")
    runs = client.search_runs([exp.experiment_id])
    assert len(runs) == 1 and runs[0].info.status == "FINISHED"
    assert runs[0].data.params["report.experiment"] == "synth"
    assert runs[0].data.params["report.threshold"] == "-0.65"
    logged = {f.path for f in client.list_artifacts(runs[0].info.run_id)}
    assert logged == {"curves.png", "eta.png", "bellman.png", "epochs.png", "updates.png", "summary.csv", "summary.md",
                      "runs.csv", "metrics.csv.gz"}


@pytest.fixture(scope="module")
def frames(store):
    opts = report.parse_args([f"tracking.uri={store['uri']}", "report.experiment=synth"])
    client = MlflowClient(store["uri"])
    return report.load(client, report.select(client, opts))


def _labels(ax) -> list[str]:
    return [ln.get_label() for ln in ax.get_lines()]


def test_curves_figure_panels_lines_and_reference_levels(frames):
    runs, metrics = frames
    fig = draw_curves(runs, metrics)
    axes = fig.get_axes()
    assert len(axes) == 4                                            # 2 rows (train, eval) x 2 panels
    titles = [ax.get_title() for ax in axes]
    assert sum("reacher 5-DOF" in t for t in titles) == 2 and sum("handkerchief" in t for t in titles) == 2
    reacher_train = next(ax for ax in axes if ax.get_title() == "reacher 5-DOF — train")
    labels = _labels(reacher_train)
    assert labels == ["ddpn+demo (n=2)", "ddpn η=0.1 (n=1)", "ddpn η=1 (n=3)", "dqn (n=2)",
                      "demo level", "random level"]
    lines = dict(zip(labels, reacher_train.get_lines()))
    assert list(lines["demo level"].get_ydata()) == pytest.approx([-0.6, -0.6])      # mean of -0.5, -0.7
    assert list(lines["random level"].get_ydata()) == pytest.approx([-1.4, -1.4])
    assert list(lines["ddpn η=1 (n=3)"].get_xdata()) == STEPS
    assert list(lines["ddpn η=1 (n=3)"].get_ydata()) == pytest.approx([-1.0, -0.6, -0.3])
    assert list(lines["dqn (n=2)"].get_ydata()) == pytest.approx([-1.1, -0.95, -0.7])  # failed etc. not averaged in
    assert len(reacher_train.collections) == 3                       # bands where n >= 2
    cloth = next(ax for ax in axes if ax.get_title() == "handkerchief — greedy eval")
    assert _labels(cloth) == ["ddpn (n=1)"]
    assert any(NOTE in t.get_text() for t in fig.texts)              # the preset's note as caption


def test_eta_figure_log_axis_and_divergent_runs(frames):
    runs, metrics = frames
    fig = draw_eta(runs, metrics)
    ax = next(a for a in fig.get_axes() if a.get_title() == "reacher 5-DOF")
    assert ax.get_xscale() == "log"
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    assert set(lines) == {"ddpn", "ddpn+demo", "dqn", "diverged (2)"}
    assert list(lines["ddpn"].get_xdata()) == [0.1, 1.0]
    assert list(lines["ddpn"].get_ydata()) == pytest.approx([-0.5, -0.3])
    assert sorted(lines["diverged (2)"].get_xdata()) == [1.0, 10.0]
    assert lines["diverged (2)"].get_color() == "red" and lines["diverged (2)"].get_marker() == "x"


def test_bellman_figure_per_iteration(frames):
    runs, metrics = frames
    fig = draw_bellman(runs, metrics)
    assert len(fig.get_axes()) == 1                                  # only reacher runs logged bellman_error
    ax = fig.get_axes()[0]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    assert set(lines) == {"ddpn", "dqn"}
    assert list(lines["ddpn"].get_xdata()) == list(range(1, 16))     # iterations 1..15, the 16th left out
    assert list(lines["ddpn"].get_ydata()) == pytest.approx([1.0 + k for k in range(1, 16)])
    assert list(lines["dqn"].get_ydata()) == pytest.approx([20.0] * 3)


def test_summary_from_hand_built_frames_needs_no_store():
    """The aggregation takes plain DataFrames: a state that is not finished is never averaged."""
    runs = pd.DataFrame({"run_id": ["a", "b", "c"], "task": "reacher", "n_dof": 5.0, "algo": "dpn",
                         "init": "none", "eta": 1.0, "state": ["finished", "finished", "failed"], "note": None})
    metrics = pd.DataFrame({"run_id": ["a", "a", "b", "b", "c"], "key": "train/avg_reward",
                            "step": [10, 20, 10, 20, 10], "value": [0.0, 1.0, 0.0, 3.0, 100.0]})
    s = summarize(runs, metrics, threshold=2.0)
    assert s.loc[0, "seeds"] == 2 and s.loc[0, "failed"] == 1
    assert s.loc[0, "final_train_mean"] == 2.0 and s.loc[0, "final_train_std"] == pytest.approx(np.sqrt(2))
    assert s.loc[0, "samples_to_threshold"] == 20
    assert s.loc[0, "final_train_ci_low"] <= 2.0 <= s.loc[0, "final_train_ci_high"]
    assert len(draw_curves(runs, metrics).get_axes()) == 2


def test_report_by_splits_groups_and_lines_share_colour_by_algo():
    """``report.by``: runs of one algorithm that differ in a param become separate groups; in
    the curves, an algorithm keeps one colour, solid with demos and dashed without."""
    from dpnlab.commands.report import split_by
    from dpnlab.errors import ConfigError
    runs = pd.DataFrame({"run_id": ["a", "b", "c", "d"], "task": "reacher", "n_dof": 5.0, "algo": "ddpn",
                         "init": ["none", "none", "none", "demo"], "eta": 1.0, "state": "finished",
                         "note": None, "params.learn.gamma": ["0.9", "0.99", "0.99", "0.99"]})
    metrics = pd.DataFrame({"run_id": list("abcd"), "key": "train/avg_reward", "step": 10,
                            "value": [-1.0, -0.5, -0.7, -0.2]})
    split = split_by(runs, ["learn.gamma"])
    s = summarize(split, metrics)
    got = {(r.algo, r.variant, r.init): (r.seeds, r.final_train_mean) for r in s.itertuples()}
    assert got == {("ddpn", "learn.gamma=0.9", "none"): (1, -1.0), ("ddpn", "learn.gamma=0.99", "none"): (2, -0.6),
                   ("ddpn", "learn.gamma=0.99", "demo"): (1, -0.2)}
    assert summarize(runs, metrics)["seeds"].tolist() == [1, 3]          # without by: one group per init
    with pytest.raises(ConfigError, match="report.by"):
        split_by(runs, ["learn.nothing"])
    ax = draw_curves(runs, metrics).get_axes()[0]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    assert lines["ddpn+demo (n=1)"].get_color() == lines["ddpn (n=3)"].get_color()
    assert (lines["ddpn+demo (n=1)"].get_linestyle(), lines["ddpn (n=3)"].get_linestyle()) == ("-", "--")


# ---------------------------------------------------------------------------------- groups and variants
def _frames(rows: list[dict], hist: dict[str, dict[str, list[tuple[int, float]]]]) -> tuple:
    """Hand-built (runs, metrics): ``hist[run_id][key] = [(step, value), ...]``."""
    base = {"task": "reacher", "n_dof": 5.0, "algo": "ddpn", "init": "none", "eta": 1.0, "state": "finished",
            "note": None, "seed": 0.0}
    runs = pd.DataFrame([base | r for r in rows])
    metrics = pd.DataFrame([(rid, key, step, value) for rid, keys in hist.items() for key, pts in keys.items()
                            for step, value in pts], columns=["run_id", "key", "step", "value"])
    return runs, metrics


def test_curves_align_on_the_iteration_and_flag_points_with_fewer_seeds():
    """(a) Runs whose samples per iteration differ (cloth episodes cut short) share one point
    per iteration; a seed resumed for a 4th iteration gives a point of 1 seed, flagged, and the
    final values stay at the common last iteration (3)."""
    from dpnlab.reporting.aggregate import seed_curve
    runs, metrics = _frames([{"run_id": r, "seed": float(k)} for k, r in enumerate("abc")],
                            {"a": {"train/avg_reward": [(150, -1.0), (300, -0.5), (450, -0.3)]},
                             "b": {"train/avg_reward": [(140, -0.8), (290, -0.7), (420, -0.1)]},
                             "c": {"train/avg_reward": [(150, -0.9), (300, -0.6), (450, -0.2), (600, 5.0)]}})
    curve = seed_curve(metrics, "train/avg_reward", ["a", "b", "c"])
    assert curve["iteration"].tolist() == [1, 2, 3, 4] and curve["n"].tolist() == [3, 3, 3, 1]
    assert curve["step"].tolist() == pytest.approx([440 / 3, 890 / 3, 440, 600])
    assert curve["mean"].tolist() == pytest.approx([-0.9, -0.6, -0.2, 5.0])
    assert curve["full"].tolist() == [True, True, True, False]
    s = summarize(runs, metrics, threshold=-0.25)
    assert (s.loc[0, "iterations"], s.loc[0, "iterations_max"]) == (3, 4)
    assert s.loc[0, "final_train_mean"] == pytest.approx(-0.2)        # iteration 3, not c's 5.0
    assert s.loc[0, "samples"] == pytest.approx(440)
    assert s.loc[0, "train_auc_mean"] == pytest.approx(np.mean([-1.8 / 3, -1.6 / 3, -1.7 / 3]))
    assert s.loc[0, "samples_to_threshold"] == pytest.approx(440)     # the 1-seed point (5.0) does not count
    ax = draw_curves(runs, metrics).get_axes()[0]
    assert _labels(ax)[0] == "ddpn (n=3), 1 point(s) with fewer seeds: ○"
    from matplotlib.collections import PathCollection
    hollow = [c for c in ax.collections if isinstance(c, PathCollection)]
    assert len(hollow) == 1 and list(hollow[0].get_offsets()[0]) == [600, 5.0]


def test_groups_split_on_every_param_that_differs_and_say_so():
    """(b) Runs of one algo × init × η with different budgets are separate groups (variant),
    with a warning naming the keys; seed/threads/tracking/keep_checkpoints params and a param an
    older run lacks do not split."""
    from dpnlab.reporting.aggregate import prepare
    p = lambda it, u, threads, zp: {"params.iterations": it, "params.learn.epochs": u, "params.threads": threads,
                                    "params.tracking.uri": f"sqlite:///{threads}", "params.task.zero_pose": zp,
                                    "params.keep_checkpoints": str(threads == "2")}
    rows = [{"run_id": "a", **p("16", "3", "1", "+y")}, {"run_id": "b", "seed": 1.0, **p("16", "3", "2", None)},
            {"run_id": "c", **p("6", "10", "1", "+y")}, {"run_id": "d", "algo": "dqn", **p("16", "3", "1", "+y")}]
    values = dict(zip("abcd", (-1.0, -0.5, 0.0, -2.0)))
    runs, metrics = _frames(rows, {r: {"train/avg_reward": [(150, v)]} for r, v in values.items()})
    prepared, warnings = prepare(runs)
    assert prepared["variant"].tolist() == ["iterations=16, learn.epochs=3", "iterations=16, learn.epochs=3",
                                            "iterations=6, learn.epochs=10", "iterations=16, learn.epochs=3"]
    assert len(warnings) == 1 and "iterations (16, 6)" in warnings[0] and "learn.epochs (10, 3)" in warnings[0]
    s = summarize(prepared, metrics)
    got = {(r.algo, r.variant): (r.seeds, r.final_train_mean, r.epochs) for r in s.itertuples()}
    assert got == {("ddpn", "iterations=16, learn.epochs=3"): (2, -0.75, 3.0),
                   ("ddpn", "iterations=6, learn.epochs=10"): (1, 0.0, 10.0),
                   ("dqn", "iterations=16, learn.epochs=3"): (1, -2.0, 3.0)}
    labels = _labels(draw_curves(prepared, metrics).get_axes()[0])
    assert labels == ["ddpn [iterations=16, learn.epochs=3] (n=2)", "ddpn [iterations=6, learn.epochs=10] (n=1)",
                      "dqn [iterations=16, learn.epochs=3] (n=1)"]
    same, none = prepare(runs[runs["run_id"].isin(["a", "b"])])
    assert set(same["variant"]) == {""} and none == []


def test_u_scan_figure_points_per_u_and_the_per_step_dqn_one_level():
    """epochs.png: a line per algorithm with a point per U (mean over seeds of the final train
    reward, and of the Bellman error over iterations 1-15); the per-step DQN, logged at two U by
    two presets with the same seeds, is one level of its 2 seeds, not a line of 4 runs."""
    from dpnlab.reporting.aggregate import prepare
    rows, hist = [], {}
    for u, ddpn, dpn in (("3", (-0.8, -0.6), (-0.7, -0.7)), ("30", (-0.4, -0.2), (-0.5, -0.3))):
        for algo, finals in (("ddpn", ddpn), ("dpn", dpn)):
            for seed, final in enumerate(finals):
                rid = f"{algo}{u}s{seed}"
                rows.append({"run_id": rid, "algo": algo, "seed": float(seed), "params.learn.epochs": u,
                             "params.learn.update_every": "episode"})
                hist[rid] = {"train/avg_reward": [(150, -1.0), (300, final)], "bellman_error": [(150, 0.5), (300, 0.1)]}
    for u in ("3", "80"):
        for seed, final in enumerate((-0.9, -0.5)):
            rid = f"dqn{u}s{seed}"
            rows.append({"run_id": rid, "algo": "dqn", "seed": float(seed), "params.learn.epochs": u,
                         "params.learn.update_every": "step"})
            hist[rid] = {"train/avg_reward": [(150, -1.0), (300, final)], "bellman_error": [(150, 2.0), (300, 1.0)]}
    runs, metrics = _frames(rows, hist)
    prepared, _ = prepare(runs)
    fig = draw_epochs(prepared, metrics)
    top, bottom = fig.get_axes()[:2]
    lines = {ln.get_label(): ln for ln in top.get_lines()}
    assert set(lines) == {"ddpn (n=2/2)", "dpn (n=2/2)", "dqn, per env step: no U (n=2)"}
    assert list(lines["ddpn (n=2/2)"].get_xdata()) == [3.0, 30.0]
    assert list(lines["ddpn (n=2/2)"].get_ydata()) == pytest.approx([-0.7, -0.3])
    assert list(lines["dqn, per env step: no U (n=2)"].get_ydata()) == pytest.approx([-0.7, -0.7])
    assert top.get_xscale() == "log" and [t.get_text() for t in top.get_xticklabels()] == ["3", "30", "80"]
    be = {ln.get_label(): ln for ln in bottom.get_lines()}
    assert list(be["dpn (n=2/2)"].get_ydata()) == pytest.approx([0.3, 0.3])           # mean of iterations 1-2
    assert list(be["dqn, per env step: no U (n=2)"].get_ydata()) == pytest.approx([1.5, 1.5])
    one_u = draw_epochs(*_frames(rows[:2], {r["run_id"]: hist[r["run_id"]] for r in rows[:2]}))
    assert "two U" in one_u.get_axes()[0].texts[0].get_text()


def test_two_finished_runs_of_one_seed_count_once_latest_kept():
    """(c) The latest finished run of a (config, seed) is kept, the older is a `duplicate`."""
    from dpnlab.reporting.aggregate import prepare
    runs, metrics = _frames([{"run_id": "old", "end_time": 100}, {"run_id": "new", "end_time": 200},
                             {"run_id": "s1", "seed": 1.0, "end_time": 50},
                             {"run_id": "bad", "state": "failed", "end_time": 300}],
                            {"old": {"train/avg_reward": [(150, -9.0)]}, "new": {"train/avg_reward": [(150, -1.0)]},
                             "s1": {"train/avg_reward": [(150, -0.5)]}, "bad": {"train/avg_reward": [(150, 7.0)]}})
    prepared, warnings = prepare(runs.iloc[[1, 0, 2, 3]])          # row order does not decide: end_time does
    assert dict(zip(prepared["run_id"], prepared["state"])) == {"old": "duplicate", "new": "finished",
                                                                 "s1": "finished", "bad": "failed"}
    assert len(warnings) == 1 and "ddpn seed 0" in warnings[0] and "latest" in warnings[0]
    s = summarize(prepared, metrics)
    assert (s.loc[0, "seeds"], s.loc[0, "duplicate"], s.loc[0, "failed"], s.loc[0, "runs"]) == (2, 1, 1, 4)
    assert s.loc[0, "final_train_mean"] == pytest.approx(-0.75)


def test_state_is_the_runs_end_a_resumed_divergence_that_finished_is_finished():
    """(d) The `diverged` tag stays on a run that was resumed to FINISHED; its state is finished."""
    from types import SimpleNamespace as NS
    state = lambda mlflow_status, **tags: report._state(NS(info=NS(status=mlflow_status), data=NS(tags=tags)))
    assert state("FINISHED", diverged="loss is nan", diverged_iteration="3", status="finished") == "finished"
    assert state("FAILED", diverged="loss is nan", status="diverged") == "diverged"
    assert state("FAILED", diverged="loss is nan") == "diverged"
    assert state("RUNNING", diverged="loss is nan", status="running") == "running"      # being resumed
    assert state("KILLED", diverged="loss is nan", status="killed") == "killed"        # resumed, then killed
    assert state("FAILED", status="failed") == "failed" and state("FINISHED") == "finished"


def test_bellman_iterations_numbered_by_iteration_not_by_count():
    """(e) An iteration that logged no Bellman error keeps its number (2 here is missing)."""
    runs, metrics = _frames([{"run_id": "a"}, {"run_id": "b", "seed": 1.0}],
                            {r: {"train/avg_reward": [(150, 0.0), (300, 0.0), (450, 0.0)],
                                 "bellman_error": [(150, 1.0 + k), (450, 3.0 + k)]} for k, r in enumerate("ab")})
    ax = draw_bellman(runs, metrics).get_axes()[0]
    line = ax.get_lines()[0]
    assert list(line.get_xdata()) == [1, 3] and list(line.get_ydata()) == pytest.approx([1.5, 3.5])
    assert summarize(runs, metrics).loc[0, "bellman_mean"] == pytest.approx(2.5)


# ---------------------------------------------------------------------------------- outcomes
def test_outcome_metrics_summarised_and_drawn_where_logged_nan_where_not():
    two = lambda a, b: [(150, a), (300, b)]
    hist = {r: {"train/avg_reward": two(-1.0, end), "train/final_distance": two(0.4 + k / 10, d),
                "eval/final_distance": two(0.5, ed), "train/success": two(0.0, ok), "eval/success": [(300, eok)]}
            for k, (r, end, d, ed, ok, eok) in enumerate([("a", -0.5, 0.1, 0.2, 0.6, 1.0),
                                                           ("b", -0.7, 0.3, 0.4, 0.2, 0.0)])}
    hist["h"] = {"train/avg_reward": [(150, 0.3)]}
    runs, metrics = _frames([{"run_id": "a"}, {"run_id": "b", "seed": 1.0},
                             {"run_id": "h", "task": "handkerchief", "n_dof": math.nan}], hist)
    s = summarize(runs, metrics)
    reacher, cloth = _row(s, task="reacher"), _row(s, task="handkerchief")
    assert reacher["outcome"] == "final_distance"
    assert reacher["outcome_train_mean"] == pytest.approx(0.2) and reacher["outcome_eval_mean"] == pytest.approx(0.3)
    assert reacher["success_train_mean"] == pytest.approx(0.4) and reacher["success_eval_mean"] == pytest.approx(0.5)
    assert reacher["outcome_train_ci_low"] <= 0.2 <= reacher["outcome_train_ci_high"]
    assert cloth["outcome"] == "flipped"
    assert math.isnan(cloth["outcome_train_mean"]) and math.isnan(cloth["success_eval_mean"])
    fig = draw_curves(runs, metrics)
    titles = [ax.get_title() for ax in fig.get_axes()]
    assert len(titles) == 8 and "reacher 5-DOF — train final_distance" in titles       # 4 rows x 2 panels
    ax = next(a for a in fig.get_axes() if a.get_title() == "reacher 5-DOF — greedy eval final_distance")
    assert list(ax.get_lines()[0].get_ydata()) == pytest.approx([0.5, 0.3])
    cloth_ax = next(a for a in fig.get_axes() if a.get_title() == "handkerchief — train final_distance")
    assert not cloth_ax.get_lines()                                    # not the handkerchief's measure


# ---------------------------------------------------------------------------------- CLI errors
BAD = [
    (["report.bogus=1"], "report.bogus"),
    (["report.threshold=abc"], "report.threshold"),
    (["report.threshold=inf"], "report.threshold"),
    (["experiment=smoke"], "experiment"),
    (["report.experiment"], "expected key=value"),
    (["report.experiment=nope"], "report.experiment"),
    (["report.filter=params.seed == 7"], "report.filter"),
    (["report.filter=params.seed = '77'"], "no runs selected"),
    (["report.experiment=other", "report.filter=params.algo.name = 'ddpn'"], "no runs selected"),
    (["report.sweep=no-such-sweep"], "no runs selected"),
    (["report.out=/proc/x"], "report.out"),
]


def test_report_out_an_existing_file_is_one_line_exit_2(store, tmp_path, monkeypatch, capsys):
    """report.out naming a file (not a folder) or a place no folder can be made."""
    monkeypatch.chdir(tmp_path)
    before = run_count(store["tmp"] / "mlflow.db")
    target = tmp_path / "taken"
    target.write_text("keep")
    for out in (target, target / "sub"):
        assert report.main([f"tracking.uri={store['uri']}", f"report.out={out}"]) == 2
        lines = error_lines(capsys.readouterr().err)
        assert len(lines) == 1 and lines[0].startswith("dpnlab: error: report.out: "), lines
    assert target.read_text() == "keep" and run_count(store["tmp"] / "mlflow.db") == before


@pytest.mark.parametrize("args, key", BAD)
def test_bad_input_is_one_line_exit_2_nothing_written(store, tmp_path, monkeypatch, capsys, args, key):
    monkeypatch.chdir(tmp_path)
    before = run_count(store["tmp"] / "mlflow.db")
    out = tmp_path / "rep"
    assert report.main([f"tracking.uri={store['uri']}", f"report.out={out}", *args]) == 2
    lines = error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and lines[0].startswith("dpnlab: error: ") and key in lines[0], lines
    assert not out.exists() and not (tmp_path / "runs").exists()
    assert run_count(store["tmp"] / "mlflow.db") == before           # no report run


def test_missing_store_is_an_error_and_creates_none(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert report.main([]) == 2                                      # default store: <cwd>/runs/mlflow.db
    lines = error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "tracking.uri: no MLflow store" in lines[0]
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("args, key", [BAD[0], BAD[7]])
def test_cli_bad_key_and_empty_selection_exit_2(store, tmp_path, args, key):
    """The same through the console script: `dpnlab report ...` as a user types it."""
    out = tmp_path / "rep"
    p = run_cli(["report", f"tracking.uri={store['uri']}", f"report.out={out}", *args], tmp_path, timeout=600)
    assert p.returncode == 2, p.stdout + p.stderr
    lines = error_lines(p.stderr)
    assert len(lines) == 1 and lines[0].startswith("dpnlab: error: ") and key in lines[0], lines
    assert not out.exists() and not (tmp_path / "runs").exists()


# ---------------------------------------------------------------------------------- sweeps
def _sweep_runs(cwd: Path, n: int) -> tuple:
    """The one parent and n children of the one sweep in ``cwd``'s store."""
    client = MlflowClient(f"sqlite:///{cwd / 'runs' / 'mlflow.db'}")
    exp = client.get_experiment_by_name("smoke")
    runs = client.search_runs([exp.experiment_id], max_results=100)
    parents = [r for r in runs if r.data.tags.get("dpnlab.kind") == "sweep"]
    assert len(parents) == 1, [r.info.run_name for r in runs]
    parent = parents[0]
    children = [r for r in runs if r.info.run_id != parent.info.run_id]
    assert len(children) == n
    assert {c.data.tags.get("mlflow.parentRunId") for c in children} == {parent.info.run_id}
    assert {c.data.tags["sweep_id"] for c in children} == {parent.data.tags["sweep_id"]}
    assert parent.info.run_name == f"sweep-{parent.data.tags['sweep_id']}"
    sweep_dir = next((cwd / "runs" / "sweeps").glob("*/*"))
    saved = json.loads((sweep_dir / "parent.json").read_text())
    assert saved["run_id"] == parent.info.run_id and saved["experiment"] == "smoke"
    assert saved["tracking_uri"] == f"sqlite:///{(cwd / 'runs' / 'mlflow.db').resolve()}"
    return client, parent, children


def _check_finished_parent(client, parent, n: int) -> None:
    assert parent.info.status == "FINISHED" and parent.data.tags["status"] == "finished"
    assert parent.data.metrics["jobs"] == n and parent.data.metrics["jobs_finished"] == n
    assert {f.path for f in client.list_artifacts(parent.info.run_id)} == {"sweep_table.json", "sweep_table.md"}


def test_sweep_parent_and_children_basic_launcher_and_report_selects_it(tmp_path, monkeypatch):
    p = run_cli(["sweep", "experiment=smoke", "seed=0,1,2", "threads=1"], tmp_path, timeout=900)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    client, parent, children = _sweep_runs(tmp_path, 3)
    _check_finished_parent(client, parent, 3)
    assert parent.data.params["seed"] == "0,1,2" and parent.data.params["experiment"] == "smoke"
    got = client.download_artifacts(parent.info.run_id, "sweep_table.json", str(tmp_path))
    table = json.loads(Path(got).read_text())
    assert sorted(r["seed"] for r in table) == [0, 1, 2] and {r["status"] for r in table} == {"finished"}
    monkeypatch.chdir(tmp_path)                                   # the default store, as for training
    sweep_dir = next((tmp_path / "runs" / "sweeps").glob("*/*"))
    for selector in (parent.info.run_id, parent.data.tags["sweep_id"], str(sweep_dir)):
        out = tmp_path / f"rep-{len(selector)}"
        assert report.main([f"report.sweep={selector}", f"report.out={out}"]) == 0
        s = pd.read_csv(out / "summary.csv")
        assert len(s) == 1 and s.loc[0, "seeds"] == 3 and s.loc[0, "algo"] == "ddpn"


def test_sweep_of_only_bad_input_leaves_no_parent_run(tmp_path):
    """Every job invalid: like a bad `dpnlab train`, no MLflow run at all (the parent is removed)."""
    p = run_cli(["sweep", "experiment=smoke", "eta=-1,-2", "threads=1"], tmp_path, timeout=900)
    assert "invalid" in p.stdout
    assert run_count(tmp_path / "runs" / "mlflow.db") == 0
    assert not list((tmp_path / "runs" / "sweeps").glob("*/*/parent.json"))


@pytest.mark.slow
def test_sweep_with_an_invalid_job_ends_its_parent_failed(tmp_path):
    p = run_cli(["sweep", "experiment=smoke", "eta=1,-1", "threads=1"], tmp_path, timeout=900)
    assert p.returncode != 0
    client, parent, children = _sweep_runs(tmp_path, 1)          # the invalid job made no run
    assert parent.info.status == "FAILED" and parent.data.tags["status"] == "failed"
    assert parent.data.metrics["jobs"] == 2 and parent.data.metrics["jobs_invalid"] == 1


@pytest.mark.slow
def test_sweep_parent_and_children_joblib(tmp_path):
    p = run_cli(["sweep", "experiment=smoke", "seed=0,1,2", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2",
                 "threads=1"], tmp_path, timeout=900)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    client, parent, _ = _sweep_runs(tmp_path, 3)
    _check_finished_parent(client, parent, 3)


@pytest.mark.slow
def test_sweep_parent_and_children_submitit_local(tmp_path):
    p = run_cli(["sweep", "experiment=smoke", "seed=0,1", "hydra/launcher=submitit_local",
                 "hydra.launcher.timeout_min=10", "hydra.launcher.cpus_per_task=1", "threads=1"], tmp_path, timeout=900)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    client, parent, _ = _sweep_runs(tmp_path, 2)
    _check_finished_parent(client, parent, 2)
