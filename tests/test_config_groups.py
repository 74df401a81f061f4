"""The config's layout: each alias composes what its new form composes, ``budget=cpu`` changes only
the budget, the archived twins' runs are what their new form would run, each entry point's primary
config holds only its own keys, and each default is stated in one place (conf/).

An alias kept for old command lines (``experiment=smoke``, ``experiment=tune_eta``,
``experiment=fig6_eta_cpu``) that drifted from its new form would make the same command line
mean two things; a CPU budget that changed a key besides the budget would make a twin's verdict
answer another question than the paper preset's.
"""

from __future__ import annotations

import ast
import csv
from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

from dpnlab import cli
from dpnlab.commands import report
from dpnlab.config import ReportConfig, to_flat_params, validate
from dpnlab.config import compose as compose_validated
from dpnlab.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"

#: (alias, its new form)
ALIASES = [("experiment=smoke", "debug=smoke"),
           ("experiment=tune_eta", "hparams_search=tune_eta"),
           ("experiment=fig6_eta_cpu", "experiment=fig6_eta budget=cpu"),
           ("experiment=fig11_tshirt_cpu", "experiment=fig11_tshirt budget=cpu")]
#: what a CPU budget may change: the budget (U, seeds, iterations), the torch threads its jobs
#: run with, and the names its runs are filed and shown under
BUDGET_KEYS = {"learn.epochs", "seeds", "iterations", "threads", "note", "tracking.experiment"}


def _compose(overrides: str, config: str = "config"):
    GlobalHydra.instance().clear()
    try:
        with initialize_config_module(config_module="dpnlab_conf", version_base=None):
            return compose(config, overrides=overrides.split(), return_hydra_config=True)
    finally:
        GlobalHydra.instance().clear()


def _job(cfg) -> dict:
    """The job's config (what the run logs) and the sweep's launcher and grid."""
    hydra = cfg.hydra
    job = OmegaConf.to_container(OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"]), resolve=True)
    return {"job": job, "launcher": OmegaConf.to_container(hydra.launcher),
            "sweeper": OmegaConf.to_container(hydra.sweeper)}


@pytest.mark.parametrize(("alias", "new"), ALIASES)
def test_each_alias_composes_what_its_new_form_composes(alias: str, new: str):
    assert _job(_compose(alias)) == _job(_compose(new))


@pytest.mark.parametrize(("twin", "experiment"), [("fig6_eta_cpu", "fig6_eta"), ("fig11_tshirt_cpu", "fig11_tshirt")])
def test_a_twin_is_filed_under_its_own_name_in_both_forms(twin: str, experiment: str):
    for form in (f"experiment={twin}", f"experiment={experiment} budget=cpu"):
        assert compose_validated(form.split()).tracking.experiment == twin
    assert compose_validated([f"experiment={experiment}"]).tracking.experiment == experiment


@pytest.mark.parametrize("experiment", sorted(p.name for p in (CONF / "budget").iterdir() if p.is_dir()))
def test_budget_cpu_changes_only_the_budget(experiment: str):
    paper, cpu = (_job(_compose(f"experiment={experiment} budget={b}")) for b in ("paper", "cpu"))
    flat = {b: to_flat_params(validate(OmegaConf.create(c["job"]))) for b, c in (("paper", paper), ("cpu", cpu))}
    changed = {k for k in flat["paper"] if flat["paper"][k] != flat["cpu"][k]}
    assert changed <= BUDGET_KEYS and "learn.epochs" in changed, changed
    assert paper["sweeper"] == cpu["sweeper"]   # the same grid, in the same order
    assert paper["launcher"]["_target_"] == cpu["launcher"]["_target_"]


def test_the_archived_fig6_eta_cpu_runs_are_what_both_forms_run():
    """Every config param of the committed archive's runs (docs/results/fig6_eta_cpu) is what
    either form composes today for that run's algo, η and seed; only keys newer than the runs,
    the other commands' keys train once carried (report.*, demo.*), the store's path and a
    group seed's ``seeds`` may differ."""
    rows = list(csv.DictReader((ROOT / "docs" / "results" / "fig6_eta_cpu" / "runs.csv").open()))
    assert len(rows) >= 14
    skip = ("report.", "demo.", "tracking.uri", "tracking.artifacts")
    for form in ("experiment=fig6_eta_cpu", "experiment=fig6_eta budget=cpu"):
        for row in rows[:: max(1, len(rows) // 3)][:3]:   # three of its runs
            run = [f"algo={row['params.algo.name']}", f"eta={row['params.eta']}", f"seed={row['params.seed']}"]
            now = to_flat_params(compose_validated(form.split() + run))
            old = {k[len("params."):]: v for k, v in row.items() if k.startswith("params.") and v != ""}
            differ = {k: (v, now.get(k)) for k, v in old.items()
                      if k in now and not k.startswith(skip) and k != "seeds" and now[k] != v}
            assert differ == {}, (form, row["run_id"] if "run_id" in row else row, differ)


@pytest.mark.parametrize(("overrides", "line"), [
    ("experiment=fig5 budget=cpu",
     "budget: experiment=fig5 has no cpu budget (conf/budget/<preset>/cpu.yaml exists for: fig11_tshirt, fig6_eta); "
     "its own cpu-sized preset is experiment=fig5_cpu"),
    ("budget=cpu", "budget: budget=cpu scales a preset: give experiment=<preset> "
                   "(presets with a cpu budget: conf/budget/<preset>/)"),
])
def test_a_budget_the_preset_lacks_is_refused(overrides: str, line: str):
    with pytest.raises(ConfigError) as err:
        compose_validated(overrides.split())
    assert str(err.value) == line
    assert cli.check_overrides(overrides.split()) == line


@pytest.mark.parametrize(("overrides", "line"), [
    ("experiment=fig6_eta_cpu budget=paper",
     "budget: experiment=fig6_eta_cpu is experiment=fig6_eta budget=cpu (an alias): budget=paper contradicts it; "
     "give experiment=fig6_eta budget=paper"),
    ("experiment=fig11_tshirt_cpu budget=paper",
     "budget: experiment=fig11_tshirt_cpu is experiment=fig11_tshirt budget=cpu (an alias): budget=paper "
     "contradicts it; give experiment=fig11_tshirt budget=paper"),
])
def test_an_alias_refuses_a_budget_that_contradicts_it(overrides: str, line: str):
    with pytest.raises(ConfigError) as err:
        compose_validated(overrides.split())
    assert str(err.value) == line
    assert cli.check_overrides(overrides.split()) == line
    # the alias alone, or with the budget it already is, composes as before
    alias = overrides.split()[0]
    assert cli.check_overrides([alias]) is None and cli.check_overrides([alias, "budget=cpu"]) is None


def test_a_sweep_is_refused_when_one_of_its_presets_lacks_the_budget():
    line = cli.check_overrides(["experiment=fig6_eta,fig5", "budget=cpu"], multirun=True)
    assert line is not None and line.startswith("budget: experiment=fig5 has no cpu budget")
    assert cli.check_overrides(["experiment=fig6_eta,fig11_tshirt", "budget=cpu"], multirun=True) is None


def test_each_entry_point_has_its_own_primary_config():
    train = _compose("")
    assert "report" not in train and "demo" not in train
    assert set(train.tracking) == {"uri", "artifacts", "experiment", "checkpoint"}
    rep = _compose("", "report")
    assert set(rep) - {"hydra"} == {"report", "tracking"} and set(rep.tracking) == {"uri", "artifacts"}
    demo = _compose("", "demo")
    assert OmegaConf.to_container(demo.demo) == {"mode": "scripted", "out": None}
    assert "-demo-${task.name}-${demo.mode}" in OmegaConf.to_container(demo.hydra.run)["dir"]
    assert cli.check_overrides(["report.out=x"]).startswith("Could not override 'report.out'")
    assert (cli.check_overrides(["demo.mode=typed"], config="demo")
            == "demo.mode: must be scripted or human, got 'typed'")
    assert report.parse_args(["report.experiment=fig6_eta_cpu,fig5_cpu"]).report == ReportConfig(
        experiment=["fig6_eta_cpu", "fig5_cpu"])


def test_a_checkpoint_config_with_the_old_report_and_demo_sections_still_validates():
    saved = OmegaConf.to_container(OmegaConf.structured(compose_validated([])))
    saved |= {"report": {"out": None}, "demo": {"mode": "scripted", "out": None}}
    saved["task"] = {k: saved["task"][k] for k in ("name", "env_id", "experiment")} | saved["task"]["kwargs"]
    assert validate(saved) == compose_validated([])


# ---------------------------------------------------------------------------------- one place
def _flat(node, prefix: str = "") -> set[str]:
    out = set()
    for k, v in (node or {}).items():
        if k in ("defaults", "hydra"):
            continue
        out |= _flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}"}
    return out


def _keys(path: Path) -> set[str]:
    text = yaml.safe_load(path.read_text()) or {}
    rel = path.relative_to(CONF)
    package = text if "@package _global_" in path.read_text() or rel.parts[0] not in ("init", "tracking") \
        else {rel.parts[0]: text}
    return _flat(package)


def test_no_default_is_stated_in_two_files_a_run_composes_together():
    """config.yaml states no key a task, algo, tracking or init file states (those win, so a
    copy in config.yaml would be a dead second default); report.yaml none of train's."""
    top = _keys(CONF / "config.yaml")
    for group in ("task", "algo", "init", "tracking"):
        for path in sorted((CONF / group).glob("*.yaml")):
            assert top & _keys(path) == set(), f"{path.relative_to(ROOT)} restates {sorted(top & _keys(path))}"
    assert _keys(CONF / "report.yaml") == {f"report.{k}" for k in ReportConfig.__dataclass_fields__}
    assert _keys(CONF / "demo.yaml") == {"demo.mode", "demo.out"}


def test_the_dataclasses_state_no_default_of_their_own():
    """Every dataclass default in dpnlab/config.py is read from conf/ (``_d("key")``) or is a
    factory: a literal would be a second copy of a yaml default."""
    tree = ast.parse((ROOT / "dpnlab" / "config.py").read_text())
    literal = []
    for cls in (n for n in tree.body if isinstance(n, ast.ClassDef)):
        for stmt in cls.body:
            if isinstance(stmt, ast.AnnAssign) and stmt.value is not None:
                call = stmt.value
                name = getattr(getattr(call, "func", None), "id", None)
                if name not in ("_d", "field"):
                    literal.append(f"{cls.name}.{stmt.target.id}")
    assert literal == []


def test_the_dataclass_defaults_are_the_default_run():
    """``Config()`` is the plain ``dpnlab train`` (before validate resolves M·T and E)."""
    cfg = _compose("")
    composed = validate(OmegaConf.create(_job(cfg)["job"]))
    from dpnlab.config import Config
    default = Config()
    default.algo.target_every = composed.algo.target_every
    default.learn.eval_set = composed.learn.eval_set
    default.task.kwargs = composed.task.kwargs
    assert default == composed
