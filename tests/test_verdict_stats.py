"""The statistics of a claim's verdict (:mod:`dpnlab.reporting.verdict_stats`) and the rules' error rates.

First hand-checkable values and agreement with scipy's own implementations (Holm on
[0.01, 0.04, 0.03], P(A>B) of [1, 2, 3] against [0, 0, 0], Welch's test and the t interval).
Then the rules on simulated seeds, through the functions the rules call
(:func:`dpnlab.reporting.claim_rules.judge`, :func:`~dpnlab.reporting.claim_rules.outcome`,
:func:`~dpnlab.reporting.claim_rules._scan_verdict`) on plain rows: how often pure noise reads as a
decided verdict at 5 seeds, and the power at a stated effect. The simulations use a fixed
generator, so the rates are the same numbers on every run; the bounds allow for the Monte-Carlo
error of a rate estimated from N draws (3 standard errors: 3·sqrt(0.05·0.95/N)).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from dpnlab.reporting import claim_rules
from dpnlab.reporting.claim_rules import MIN_SEEDS, judge, outcome
from dpnlab.reporting.verdict_stats import ALPHA, contrast, decide, difference, holm, mean_interval, poi


def test_holm_by_hand():
    # sorted 0.01, 0.03, 0.04 -> 3·0.01, max(2·0.03, 0.03), max(1·0.04, 0.06)
    assert holm([0.01, 0.04, 0.03]).tolist() == pytest.approx([0.03, 0.06, 0.06])
    assert holm([0.5, 0.9]).tolist() == pytest.approx([1.0, 1.0])          # capped at 1
    out = holm([0.01, math.nan, 0.02])                                      # untested pairs stay out
    assert out[0] == pytest.approx(0.02) and math.isnan(out[1]) and out[2] == pytest.approx(0.02)


def test_probability_of_improvement_is_mann_whitney_u_over_nm():
    assert poi([1, 2, 3], [0, 0, 0]) == 1.0
    assert poi([0, 0], [1, 2, 3]) == 0.0
    assert poi([1, 1], [1, 1]) == 0.5                                      # ties count ½
    assert poi([1, 2], [1, 3]) == pytest.approx((0.5 + 1 + 0) / 4)
    rng = np.random.default_rng(3)
    a, b = rng.integers(0, 4, 6).astype(float), rng.integers(0, 4, 5).astype(float)
    assert poi(a, b) == pytest.approx(stats.mannwhitneyu(a, b).statistic / 30)


def test_welch_interval_and_t_interval_are_scipys():
    rng = np.random.default_rng(1)
    for n, m in ((5, 5), (5, 4), (2, 2), (7, 5)):
        a, b = rng.normal(size=n), rng.normal(1.0, 2.0, size=m)
        est, lo, hi, p = contrast([a, b], [1.0, -1.0])
        ref = stats.ttest_ind(a, b, equal_var=False)
        ci = ref.confidence_interval()
        assert (est, lo, hi, p) == pytest.approx((a.mean() - b.mean(), ci.low, ci.high, ref.pvalue)), (n, m)
        assert mean_interval(a) == pytest.approx(tuple(stats.t.interval(0.95, n - 1, a.mean(), stats.sem(a))))
    # a contrast of three lines: Σ c·mean, variance Σ c²·s²/n, Welch–Satterthwaite degrees of freedom
    g = [[1.0, 2.0, 3.0], [2.0, 4.0], [0.0, 1.0, 1.0, 2.0]]
    v = [1.0 / 3, 2.0 / 2, 0.25 * (2 / 3) / 4]                               # c² s² / n with c = (1, 1, -0.5)
    df = sum(v) ** 2 / (v[0] ** 2 / 2 + v[1] ** 2 / 1 + v[2] ** 2 / 3)
    est, lo, hi, p = contrast(g, [1.0, 1.0, -0.5])
    assert est == pytest.approx(2.0 + 3.0 - 0.5)
    assert hi - est == pytest.approx(stats.t.ppf(0.975, df) * math.sqrt(sum(v)))
    assert p == pytest.approx(2 * stats.t.sf(4.5 / math.sqrt(sum(v)), df))
    assert mean_interval([2.0, 2.0]) == (2.0, 2.0) and all(map(math.isnan, mean_interval([1.0])))
    assert contrast([[1.0, 1.0], [0.0, 0.0]], [1.0, -1.0]) == (1.0, 1.0, 1.0, 0.0)   # constant lines
    d = difference([1, 2, 3, 4, 5], [6, 7, 8, 9, 10])
    assert (d.diff, d.poi, d.relation) == (-5.0, 0.0, "") and d.p == pytest.approx(stats.ttest_ind(
        [1, 2, 3, 4, 5], [6, 7, 8, 9, 10], equal_var=False).pvalue)
    assert [x.relation for x in decide([d, d], [True, False])] == ["below", ""]


def _row(algo: str, vals, u: float | None = None, per_step: bool = False) -> dict:
    """A plain summary row as the rules read one (a dict: they use ``r[...]`` and ``r.get``)."""
    return {"algo": algo, "init": "none", "eta": 1.0, "epochs": u, "per_step": per_step,
            "final_train_values": tuple(float(v) for v in vals), "seed_diverged": (False,) * len(vals)}


def _compare(rng, a_lines: int, b_lines: int, shift: float = 0.0, n: int = MIN_SEEDS,
             draw=lambda r, n: r.normal(0.0, 1.0, n)) -> str:
    """The compare rule's verdict on simulated lines: A's seeds ``draw`` + ``shift``, B's ``draw``."""
    a = [_row(f"a{i}", draw(rng, n) + shift) for i in range(a_lines)]
    b = [_row(f"b{i}", draw(rng, n)) for i in range(b_lines)]
    return outcome([p.rel for p in judge([(x, y) for x in a for y in b], "final_train")], "above")


N = 2000
SLACK = 3 * math.sqrt(0.05 * 0.95 / N)   # ≈ 0.0146


def test_null_rate_of_a_decision_is_at_most_alpha_at_5_seeds():
    """One pair, 5 seeds against 5 from one normal distribution: "holds" or "does not hold" (the
    pair above or below) in 4.4 % of these 2000 draws (4.33 % of 20,000 others); from a skewed
    lognormal one, 2.05 % (1.8 % of 20,000): Welch's test errs on the safe side there. A claim of 2 × 2 lines,
    every pair tested and Holm-corrected: a decided verdict in 1.95 %."""
    rng = np.random.default_rng(20)
    one = [_compare(rng, 1, 1) for _ in range(N)]
    rate = sum(v in ("holds", "does not hold") for v in one) / N
    assert 0.02 <= rate <= ALPHA + SLACK, rate          # at the level, and not far below it
    four = [_compare(rng, 2, 2) for _ in range(N)]
    assert sum(v != "not shown" for v in four) / N <= ALPHA + SLACK
    skewed = [_compare(rng, 1, 1, draw=lambda r, n: r.lognormal(0.0, 1.0, n)) for _ in range(N)]
    assert sum(v != "not shown" for v in skewed) / N <= ALPHA + SLACK


def test_power_at_two_standard_deviations_at_5_seeds():
    """A above B by 2 standard deviations, 5 seeds each: "holds" in 77.0 % of these 2000 draws
    (76.3 % of 20,000 others; at 1 SD 27 %, at 3 SD 98 %); the opposite verdict never. Below 5
    seeds the rule does not decide at all."""
    rng = np.random.default_rng(21)
    got = [_compare(rng, 1, 1, shift=2.0) for _ in range(N)]
    assert sum(v == "holds" for v in got) / N >= 0.72
    assert sum(v == "does not hold" for v in got) == 0
    assert {_compare(rng, 1, 1, shift=5.0, n=4) for _ in range(20)} == {"too few seeds"}


def test_u_scan_under_pure_noise_rarely_reads_changes_with_u():
    """A U scan as Fig. 5's: two A lines at each of 4 U against two per-env-step B lines (the same
    runs at every U), 5 seeds each, all from one distribution: 16 pairs, one Holm family. The old
    rule (each line's interval, no correction) said "changes with U" 95 % of the time; this one
    never in these 1000 draws (nor in 5000 others) and any decided verdict in 1.3 %. The price:
    with every A line 2 SD above, the scan "holds" in 3 % of draws (3 SD: 64 %)."""
    rng = np.random.default_rng(22)
    draws, changes, decided = 1000, 0, 0
    for _ in range(draws):
        b = [_row(f"b{i}", rng.normal(size=MIN_SEEDS), per_step=True) for i in range(2)]
        pairs = [(_row(f"a{i}", rng.normal(size=MIN_SEEDS), u), y, f"U={u:g}") for u in (3, 10, 30, 80)
                 for i in range(2) for y in b]
        verdict = claim_rules._scan_verdict(judge(pairs, "final_train"), "above", False)
        changes += verdict == "changes with U"
        decided += verdict in ("holds", "does not hold", "changes with U")
    assert changes / draws <= 0.01, changes
    assert decided / draws <= ALPHA + 3 * math.sqrt(0.05 * 0.95 / draws), decided
