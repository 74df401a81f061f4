"""``dpnlab results``: every published result rebuilt from the committed archives, deterministically.

The fast tests write a docs/results-like tree by hand (two presets' archives, a report folder
without one, a bench folder, an earlier claims table, a README with the results markers), run
the command in-process and read what it wrote: the page's sections and per-seed rows, the
README's block, the change-log, and that a second run changes no byte. A corrupt archive is one
line, exit 2, and nothing touched. The slow test rebuilds a copy of the real docs/results and
compares it byte for byte with the committed files.
"""

from __future__ import annotations

import gzip
import shutil
import subprocess
from pathlib import Path

import pandas as pd
import pytest

from dpnlab.commands import results
from dpnlab.reporting import results_page

REPO = Path(__file__).resolve().parents[1]
STEPS = (150, 300)
#: (experiment, task, n_dof, algo, init, seed, status, final train reward)
RUNS = [("fig5_u80_5dof", "reacher", "5", "ddpn", "none", 0, "finished", -0.5),
        ("fig5_u80_5dof", "reacher", "5", "ddpn", "none", 1, "finished", -0.3),
        ("fig5_u80_5dof", "reacher", "5", "ddpn", "none", 2, "diverged", -9.0),
        ("fig5_u80_5dof", "reacher", "5", "dqn", "none", 0, "finished", -0.8),
        ("fig5_u80_5dof", "reacher", "5", "dqn", "none", 1, "finished", -0.6),
        ("fig9_handkerchief", "handkerchief", "", "ddpn", "demo", 0, "finished", 0.15),
        ("fig9_handkerchief", "handkerchief", "", "ddpn", "demo", 1, "finished", 0.25),
        ("fig9_handkerchief", "handkerchief", "", "dueling_dqn", "demo", 0, "finished", 0.10),
        ("fig9_handkerchief", "handkerchief", "", "dueling_dqn", "demo", 1, "finished", 0.12)]
OLD_CLAIMS = [  # the claims table the rebuild replaces: one row it rebuilds, one it cannot
    {"claim": "fig9_ddpn_above_ddqn", "experiment": "fig9_handkerchief", "budget": "I=2, U=5, 300 samples",
     "seeds": "ddpn+demo 2, dueling_dqn+demo 2", "verdict": "hand-written"},
    {"claim": "fig11_only_ddpn_init_folds", "experiment": "fig11_tshirt", "budget": "I=3, U=30, 120 samples",
     "seeds": "ddpn+demo 5, random 5", "verdict": "mixed"}]
README = "# project\n\nintro\n\n## Results\n\n<!-- results:begin -->\nold block\n<!-- results:end -->\n\n## Next\n"


def _archive(folder: Path, rows: list[tuple]) -> None:
    """runs.csv and metrics.csv.gz as ``dpnlab report`` writes them, for ``rows`` (see RUNS)."""
    runs, metrics = [], []
    for i, (exp, task, n_dof, algo, init, seed, state, final) in enumerate(rows):
        rid = f"{exp[:4]}{i:028d}"
        t0 = 1_700_000_000_000 + 1000 * i
        runs.append({"run_id": rid, "experiment": exp, "run_name": f"{algo}-eta1-s{seed}",
                     "mlflow_status": "FAILED" if state == "diverged" else "FINISHED",
                     "start_time": t0, "end_time": t0 + 500, "params.seed": str(seed), "params.eta": "1.0",
                     "params.iterations": "2", "params.task.name": task, "params.task.n_dof": n_dof,
                     "params.algo.name": algo, "params.init.name": init, "params.learn.epochs": "5",
                     "params.learn.update_every": "step" if algo == "dqn" else "episode",
                     "params.note": f"{exp}: a hand-made fixture", "tags.status": state,
                     "tags.diverged": "1" if state == "diverged" else ""})
        for k, step in enumerate(STEPS):
            metrics.append((rid, "train/avg_reward", step, final - 0.1 * (len(STEPS) - 1 - k), t0 + k))
            metrics += [(rid, key, step, 0.1 * (seed + 1), t0 + k)
                        for key in ("bellman_error", "bellman_error_fixed_norm")]
    folder.mkdir(parents=True)
    pd.DataFrame(runs).to_csv(folder / "runs.csv", index=False)
    table = pd.DataFrame(metrics, columns=["run_id", "key", "step", "value", "timestamp"])
    table.to_csv(folder / "metrics.csv.gz", index=False, compression={"method": "gzip", "mtime": 0})


def _tree(base: Path) -> tuple[Path, Path]:
    root = base / "docs" / "results"
    for exp in ("fig5_u80_5dof", "fig9_handkerchief"):
        _archive(root / exp, [r for r in RUNS if r[0] == exp])
    (root / "fig6_eta_cpu").mkdir()
    (root / "fig6_eta_cpu" / "summary.md").write_text("# a report whose store was not kept\n")
    (root / "bench").mkdir()
    (root / "bench" / "loop.json").write_text('{"s": 1}\n')
    (root / "claims").mkdir()
    pd.DataFrame(OLD_CLAIMS).to_csv(root / "claims" / "claims.csv", index=False)
    (base / "README.md").write_text(README)
    return root, base / "README.md"


def _files(base: Path) -> dict[str, bytes]:
    return {str(p.relative_to(base)): p.read_bytes() for p in sorted(base.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The tree after one rebuild, its files, and the files after a second one."""
    base = tmp_path_factory.mktemp("results")
    root, readme = _tree(base)
    before = _files(base)
    assert results.main([f"root={root}", f"readme={readme}"]) == 0
    first = _files(base)
    assert results.main([f"root={root}", f"readme={readme}"]) == 0
    return base, before, first, _files(base)


def test_the_page_has_one_section_per_figure_with_per_seed_rows(built):
    base, _, files, _ = built
    page = files["docs/results/README.md"].decode()
    heads = [ln for ln in page.splitlines() if ln.startswith("## ")]
    assert heads[:5] == ["## Fig. 5: reacher, DPN/DDPN against DQN/DDQN", "## Fig. 6: the learning rate η",
                         "## Fig. 7: Bellman error", "## Fig. 9: flipping a handkerchief",
                         "## Fig. 11: folding a t-shirt"]
    assert heads[-2:] == ["## Tables 1–3: the paper's budgets", "## What this rebuild changed"]
    fig5 = page.split("## Fig. 5")[1].split("## Fig. 6")[0]
    assert "### `fig5_u80_5dof`" in fig5 and "fig5_u80_5dof: a hand-made fixture" in fig5
    assert "- rerun: `dpnlab sweep experiment=fig5_u80_5dof`; publish: `dpnlab report report.experiment=" \
           "fig5_u80_5dof report.out=docs/results/fig5_u80_5dof`, then `make results`" in fig5
    assert "- budget: I=2, U=5, 300 samples; runs: 5;" in fig5
    # the claims' scores: the mean of the last 3 iterations (here both: final − 0.05), a diverged
    # seed scored by its last value (†), the mean and its t interval (3 seeds: t = 4.303; 2: 12.706)
    assert ("| ddpn | 2 finished of 3 (1 diverged) | s0 -0.550, s1 -0.350, s2 -9.050† | -3.317 [-15.653, +9.020] |"
            in fig5)
    assert "| dqn | 2 finished of 2 | s0 -0.850, s1 -0.650 | -0.750 [-2.021, +0.521] |" in fig5
    assert "![fig5_u80_5dof curves.png](fig5_u80_5dof/curves.png)" in fig5
    assert ("\nNot yet rebuilt (no archive): rerun with `dpnlab sweep experiment=fig5_u80_iteration`, "
            "`dpnlab sweep experiment=fig5_u80_control`, `dpnlab sweep experiment=fig5_uscan`, `dpnlab sweep "
            "experiment=fig5`, `dpnlab sweep experiment=fig5_cpu`, `dpnlab sweep experiment=fig5_cpu_15dof`, `dpnlab "
            "sweep experiment=fig5_cpu_25dof`.\n") in fig5
    fig7 = page.split("## Fig. 7")[1].split("## Fig. 9")[0]
    # Fig. 7 reads Eq. 18 on the fixed evaluation set over mean |V| (the fixture logs it as 0.1·(seed + 1))
    assert ("| ddpn | 2 finished of 3 (1 diverged) | s0 +0.100, s1 +0.200, s2 +0.300† | +0.200 [-0.048, +0.448] |"
            in fig7)
    assert "![fig5_u80_5dof bellman.png](fig5_u80_5dof/bellman.png)" in fig7
    fig9 = page.split("## Fig. 9")[1].split("## Fig. 11")[0]
    assert "| ddpn+demo | 2 finished of 2 | s0 +0.100, s1 +0.200 | +0.150 [-0.485, +0.785] |" in fig9
    fig11 = page.split("## Fig. 11")[1].split("## ")[0]
    assert "### " not in fig11 and "rerun with `dpnlab sweep experiment=fig11_tshirt`" in fig11
    assert "- rebuilt from archives: `fig5_u80_5dof` (5 runs), `fig9_handkerchief` (4 runs)" in page
    assert "- reports without an archive (not rebuilt, not linked): `fig6_eta_cpu`" in page
    assert "| Table 2 | handkerchief (Fig. 9) | `fig9_handkerchief` | I=2, U=5, 300 samples | 2 |" in page
    assert "| Table 3 | t-shirt (Fig. 11) | `fig11_tshirt` | not yet rebuilt | — |" in page
    for name in ("curves.png", "bellman.png", "summary.md", "summary.csv", "runs.csv", "metrics.csv.gz"):
        assert f"docs/results/fig9_handkerchief/{name}" in files


def test_every_verdict_row_is_on_the_page_and_in_the_readme_block(built):
    base, _, files, _ = built
    claims = pd.read_csv(base / "docs/results/claims/claims.csv", dtype=str, keep_default_na=False)
    assert sorted(p for p in files if p.startswith("docs/results/claims/")) == [
        "docs/results/claims/claims.csv", "docs/results/claims/claims.md"]
    page, readme = files["docs/results/README.md"].decode(), files["README.md"].decode()
    fig9 = page.split("## Fig. 9")[1].split("## Fig. 11")[0]
    for r in claims[claims["experiment"] == "fig9_handkerchief"].to_dict("records"):
        assert f"| `{r['claim']}` | fig9_handkerchief | {r['variant'] or '—'} | {r['seeds']} |" in fig9
    block = readme.split(results_page.BEGIN)[1].split(results_page.END)[0]
    lines = [ln for ln in block.splitlines() if ln.startswith("- **")]
    where = lambda r: r["experiment"] + (f" [{r['variant']}]" if r["variant"] else "")
    assert lines == [f"- **{r['verdict']}** `{r['claim']}` ({r['text']}): {where(r)}; "
                     f"seeds {results_page.seed_range(r['seeds'])}" for r in claims.to_dict("records")]
    assert results_page.seed_range("ddpn 2 of 3, dpn η=0.1 5 of 5, dqn 4 of 5") == "2–5"
    assert results_page.seed_range("ddpn 5 of 5, dpn 5 of 5") == "5" and results_page.seed_range("—") == "—"
    assert "[docs/results/README.md](docs/results/README.md)" in block
    head, tail = readme.split(results_page.BEGIN)[0], readme.split(results_page.END)[1]
    assert head == README.split(results_page.BEGIN)[0] and tail == README.split(results_page.END)[1]


def test_the_change_log_lists_old_to_new_and_a_second_run_changes_no_byte(built):
    base, before, first, second = built
    claims = pd.read_csv(base / "docs/results/claims/claims.csv", dtype=str, keep_default_na=False)
    new = claims[(claims["claim"] == "fig9_ddpn_above_ddqn") & claims["seeds"].str.startswith("ddpn+demo")]
    log = first["docs/results/README.md"].decode().split(results_page.CHANGES_BEGIN)[1]
    assert (f"| `fig9_ddpn_above_ddqn` | fig9_handkerchief | I=2, U=5, 300 samples | ddpn+demo, dueling_dqn+demo | "
            f"hand-written → {new['verdict'].iloc[0]} |") in log
    assert ("| `fig11_only_ddpn_init_folds` | fig11_tshirt | I=3, U=30, 120 samples | ddpn+demo, random | "
            "mixed → — |") in log
    assert second == first                                     # byte for byte, every file
    for kept in ("docs/results/bench/loop.json", "docs/results/fig6_eta_cpu/summary.md"):
        assert first[kept] == before[kept]
    assert set(first) - set(before) >= {"docs/results/README.md", "docs/results/fig5_u80_5dof/curves.png"}


def test_a_corrupt_archive_is_one_line_exit_2_and_nothing_touched(tmp_path, capsys):
    root, readme = _tree(tmp_path)
    (root / "fig9_handkerchief" / "metrics.csv.gz").write_bytes(gzip.compress(b"run_id,key\nx")[:20])
    before = _files(tmp_path)
    capsys.readouterr()
    assert results.main([f"root={root}", f"readme={readme}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dpnlab: error: ") and "fig9_handkerchief" in err[0], err
    assert _files(tmp_path) == before


@pytest.mark.parametrize(("args", "line"), [
    (["where=x"], "dpnlab: error: results: unknown argument 'where=x' (usage: " + results.USAGE + ")"),
    (["root=nowhere"], "dpnlab: error: root: no folder nowhere"),
    (["readme=none", "root="], "dpnlab: error: root: empty"),
])
def test_bad_arguments(args, line, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert results.main(args) == 2
    assert capsys.readouterr().err.strip() == line


def test_a_readme_without_the_markers_is_refused_before_anything_is_written(tmp_path, capsys):
    root, readme = _tree(tmp_path)
    readme.write_text("# no markers\n")
    before = _files(tmp_path)
    assert results.main([f"root={root}", f"readme={readme}"]) == 2
    assert capsys.readouterr().err.strip() == (f"dpnlab: error: readme: {readme} has no {results_page.BEGIN} ... "
                                               f"{results_page.END} block (readme=none leaves it)")
    assert _files(tmp_path) == before


def test_changes_matches_rows_by_claim_experiment_budget_and_lines():
    old = pd.DataFrame([{"claim": "c", "experiment": "e", "budget": "b", "seeds": "ddpn 2, dqn 2", "verdict": "above"},
                        {"claim": "c", "experiment": "gone", "budget": "b", "seeds": "x 1", "verdict": "level"}])
    new = pd.DataFrame([{"claim": "c", "experiment": "e", "budget": "b", "seeds": "dqn 5 of 5, ddpn 4 of 5",
                         "verdict": "below"},
                        {"claim": "d", "experiment": "e", "budget": "b", "seeds": "—", "verdict": "not measured"}])
    assert results_page.changes(old, new) == (
        "3 row(s) changed, 0 kept their verdict.\n\n| claim | experiment | budget | lines | verdict old → new |\n"
        "|---|---|---|---|---|\n| `c` | e | b | ddpn, dqn | above → below |\n| `d` | e | b | — | — → not measured |\n"
        "| `c` | gone | b | x | level → — |")
    assert results_page.changes(new, new) == "0 row(s) changed, 2 kept their verdict."


def test_the_change_log_compares_with_the_committed_claims_where_there_is_a_checkout(tmp_path):
    """Rebuilt twice before a commit, the log still says what the commit changes (HEAD → new)."""
    root = tmp_path / "docs" / "results"
    (root / "claims").mkdir(parents=True)
    (root / "claims" / "claims.csv").write_text("claim,verdict\nc,committed\n")
    assert results.old_claims(root) == b"claim,verdict\nc,committed\n"     # no checkout: the file on disk
    git = lambda *a: subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *a], cwd=tmp_path,
                                    check=True, capture_output=True)
    git("init", "-q")
    git("add", "docs")
    git("commit", "-q", "-m", "claims")
    (root / "claims" / "claims.csv").write_text("claim,verdict\nc,rebuilt once\n")
    assert results.old_claims(root) == b"claim,verdict\nc,committed\n"


@pytest.mark.slow
def test_a_rebuild_of_the_committed_results_gives_the_committed_bytes(tmp_path):
    """``make results`` on a fresh clone: the committed docs/results and README come out unchanged."""
    tracked = subprocess.run(["git", "ls-files", "docs/results", "README.md"], cwd=REPO, capture_output=True,
                             text=True, check=True).stdout.split()
    for rel in tracked:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(REPO / rel, tmp_path / rel)
    assert results.main([f"root={tmp_path / 'docs/results'}", f"readme={tmp_path / 'README.md'}"]) == 0
    after = _files(tmp_path)
    assert sorted(after) == sorted(tracked)
    assert [rel for rel in tracked if after[rel] != (REPO / rel).read_bytes()] == []
