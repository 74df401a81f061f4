"""The statistics behind a claim's verdict: pure functions of per-seed values (numpy, scipy).

Why these and not each line's bootstrap interval: with 2 or 3 seeds a percentile bootstrap of
the mean is the interval [min, max], and "two intervals do not overlap" then reads a difference
into pure noise a third of the time (2 seeds) or a tenth (3 seeds). A comparison is made on the
*difference* of two lines instead:

- the decision: Welch's two-sided t-test of mean(A) − mean(B), the pairs of one claim corrected
  together by Holm's step-down method (so the chance that a claim with no true difference reads
  one anywhere is at most :data:`ALPHA`); the direction is the sign of the difference. Its
  error rate at 5 seeds is measured on simulated seeds (``tests/test_verdict_stats.py``). An
  exact permutation test was the other candidate, but at 5 against 5 seeds its smallest p-value
  is 2/252 = 0.0079, so Holm over more than 6 pairs (Fig. 5's U scan: 16) could never decide;
- shown with it: Welch's 95 % interval of the difference (the same t, so it excludes 0 exactly
  when the uncorrected test rejects) and the probability of improvement P(A > B), rliable's
  effect size: the Mann-Whitney U statistic / (n·m), ties ½. rliable itself does not install
  here (``dpnlab.reporting.aggregate``).

The t quantiles and tails come from ``scipy.special`` (``stdtrit``, ``stdtr``): ``scipy.stats.t``
gives the same numbers (the tests check it) at ten times the cost, and the rules' calibration
test runs thousands of claims.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy import special

ALPHA = 0.05            # the claim-wise error rate of a decided direction


def finite(values) -> np.ndarray:
    v = np.asarray(values, dtype=float).ravel()
    return v[np.isfinite(v)]


def mean_interval(values, level: float = 0.95) -> tuple[float, float]:
    """Student t interval of the mean (NaN with fewer than 2 values; [x, x] when all are x)."""
    v = finite(values)
    if len(v) < 2:
        return math.nan, math.nan
    sem = float(np.std(v, ddof=1)) / math.sqrt(len(v))
    if sem == 0.0:
        return float(v[0]), float(v[0])
    half = float(special.stdtrit(len(v) - 1, 0.5 + level / 2)) * sem
    return float(v.mean()) - half, float(v.mean()) + half


def poi(a, b) -> float:
    """Probability of improvement P(A > B): the share of (a, b) pairs with a > b, ties counted ½."""
    a, b = finite(a), finite(b)
    if not len(a) or not len(b):
        return math.nan
    gt = np.count_nonzero(a[:, None] > b[None, :])
    ties = np.count_nonzero(a[:, None] == b[None, :])
    return float((gt + 0.5 * ties) / (len(a) * len(b)))


def contrast(groups, coefs, level: float = 0.95) -> tuple[float, float, float, float]:
    """Σ cᵢ·mean(groupᵢ) with Welch–Satterthwaite's t: (estimate, low, high, two-sided p).

    With two groups and coefficients (1, −1) this is Welch's t-test of the difference; with more,
    the change of a gap between two lines from one DOF to the next. NaN where a group has fewer
    than 2 values; a contrast of constant groups has the interval [estimate, estimate]."""
    vals = [finite(g) for g in groups]
    est = float(sum(c * v.mean() for c, v in zip(coefs, vals))) if all(len(v) for v in vals) else math.nan
    if any(len(v) < 2 for v in vals):
        return est, math.nan, math.nan, math.nan
    var = [c * c * float(np.var(v, ddof=1)) / len(v) for c, v in zip(coefs, vals)]
    se = math.sqrt(sum(var))
    if se == 0.0:
        return est, est, est, (1.0 if est == 0.0 else 0.0)
    df = sum(var) ** 2 / sum(w * w / (len(v) - 1) for w, v in zip(var, vals) if w > 0)
    half = float(special.stdtrit(df, 0.5 + level / 2)) * se   # scipy.special's t quantile and cdf: the
    return est, est - half, est + half, float(2 * special.stdtr(df, -abs(est) / se))   # fast forms of stats.t


def holm(pvalues) -> np.ndarray:
    """Holm's step-down adjusted p-values (same order as given; NaN entries are left out)."""
    p = np.asarray(pvalues, dtype=float)
    out = np.full(len(p), math.nan)
    idx = np.flatnonzero(np.isfinite(p))
    if not len(idx):
        return out
    order = idx[np.argsort(p[idx], kind="stable")]
    steps = len(idx) - np.arange(len(idx))
    out[order] = np.minimum(1.0, np.maximum.accumulate(steps * p[order]))
    return out


@dataclass(frozen=True)
class Difference:
    """One pair of lines: mean(A) − mean(B), Welch's interval of it, P(A > B), Welch's p-value,
    and, once its claim's pairs are decided together (:func:`decide`), the Holm-adjusted
    p-value and the relation ("above", "below", "level"; "" where the pair is not tested)."""
    diff: float
    lo: float
    hi: float
    poi: float
    p: float
    p_holm: float = math.nan
    relation: str = ""


def difference(a, b) -> Difference:
    est, lo, hi, p = contrast([a, b], [1.0, -1.0])
    return Difference(est, lo, hi, poi(a, b), p)


def relation(diff: float, p_holm: float, alpha: float = ALPHA) -> str:
    if not p_holm < alpha:   # NaN included
        return "level"
    return "above" if diff > 0 else "below" if diff < 0 else "level"


def decide(pairs: list[Difference], tested: list[bool], alpha: float = ALPHA) -> list[Difference]:
    """The pairs of one claim decided together: Holm over the tested ones, each a relation."""
    adj = holm([d.p if t else math.nan for d, t in zip(pairs, tested)])
    return [replace(d, p_holm=float(q), relation=relation(d.diff, q, alpha)) if t else d
            for d, q, t in zip(pairs, adj, tested)]
