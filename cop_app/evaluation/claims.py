r"""Claims "measure > threshold" and their verdicts: percentile bootstrap intervals over targets.

Each measure gets a :data:`CONFIDENCE` = 95 % percentile bootstrap interval over targets
(``scipy.stats.bootstrap``, :data:`N_RESAMPLES` resamples of the targets with replacement, seed
:data:`BOOTSTRAP_SEED`). A claim **holds** if the interval lies above the threshold, **fails** if it lies
at or below it, and is **inconclusive** if it contains the threshold (or is undefined). A finding is
*reproduced* if all its claims hold, *not reproduced* if any fails, *not measurable* if a measure has
no value on the whole campaign, and *inconclusive* otherwise (:func:`combine_outcomes`).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy import stats as sps

if TYPE_CHECKING:
    pass

__all__ = [
    "BOOTSTRAP_SEED",
    "CONFIDENCE",
    "N_RESAMPLES",
    "VERDICT_RULE",
    "Claim",
    "Finding",
    "bootstrap_interval",
    "combine_outcomes",
    "decide",
    "make_claim",
]

CONFIDENCE = 0.95
"""Confidence level of the bootstrap intervals."""
N_RESAMPLES = 2000
"""Bootstrap resamples of the targets."""
BOOTSTRAP_SEED = 0
"""Seed of the bootstrap's resampling (the intervals are reproducible)."""

VERDICT_RULE = (
    f"each claim 'measure > threshold' holds if its {CONFIDENCE:.0%} bootstrap interval over targets lies above "
    "the threshold, fails if at or below it, inconclusive otherwise; a finding is reproduced if all its claims "
    "hold, not reproduced if any fails"
)


@dataclass(frozen=True)
class Claim:
    """One claim "measure > threshold" of a finding, with its bootstrap interval."""

    name: str
    estimate: float
    """The measure on all targets."""
    low: float
    high: float
    """Bounds of the bootstrap interval (NaN: undefined)."""
    threshold: float
    outcome: str
    """``"holds"``, ``"fails"``, ``"inconclusive"`` or ``"not measurable"``."""
    undefined_fraction: float = 0.0
    """Fraction of bootstrap resamples in which the measure had no value."""

    def to_dict(self) -> dict:
        return asdict(self)

    def describe(self, fmt: Callable[[float], str] = lambda v: f"{v:.3g}") -> str:
        if self.outcome == "not measurable":
            return f"{self.name}: not measurable"
        ci = (
            f"[{fmt(self.low)}, {fmt(self.high)}]"
            if math.isfinite(self.low) and math.isfinite(self.high)
            else f"undefined ({self.undefined_fraction:.0%} of resamples without data)"
        )
        return f"{self.name} = {fmt(self.estimate)}, {CONFIDENCE:.0%} CI {ci} vs {fmt(self.threshold)}: {self.outcome}"


@dataclass(frozen=True)
class Finding:
    """One of the paper's findings, measured."""

    id: str
    claim: str
    reproduced: bool
    statement: str
    """One line with the measured numbers."""
    numbers: dict = field(default_factory=dict)
    verdict: str = ""
    """``"reproduced"``, ``"not reproduced"``, ``"inconclusive"`` or ``"not measurable"``."""
    rule: str = ""
    """The verdict rule (:data:`RULES`)."""
    claims: tuple[Claim, ...] = ()

    def to_dict(self) -> dict:
        d = asdict(self)
        d["claims"] = [c.to_dict() for c in self.claims]
        return d


def bootstrap_interval(
    n: int,
    statistic: Callable[[np.ndarray], float],
    *,
    confidence: float = CONFIDENCE,
    n_resamples: int = N_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float, float]:
    """Percentile bootstrap interval of ``statistic(indices)`` over ``n`` units (targets).

    ``statistic`` receives an integer array of ``n`` unit indices drawn with replacement and returns
    a float (NaN where undefined, e.g. a resample without any accepted a_COP). Returns ``(low, high,
    undefined_fraction)`` (``scipy.stats.bootstrap``, ``method="percentile"``). Resamples where the
    statistic is undefined are left out of the percentiles as long as they are at most (1 −
    confidence)/2 of all (2.5 %: however they would have fallen, they could move a bound by at most
    that tail); beyond that, or for ``n < 2``, the bounds are NaN.
    """
    if n < 2:
        return math.nan, math.nan, 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a degenerate distribution (all resamples equal) is fine here
        res = sps.bootstrap(
            (np.arange(n),),
            lambda idx: float(statistic(np.asarray(idx, dtype=int))),
            vectorized=False,
            method="percentile",
            confidence_level=confidence,
            n_resamples=n_resamples,
            random_state=seed,
        )
    dist = np.asarray(res.bootstrap_distribution, float)
    undefined = float(np.mean(~np.isfinite(dist))) if dist.size else 1.0
    if undefined == 0:
        return float(res.confidence_interval.low), float(res.confidence_interval.high), 0.0
    alpha = 1.0 - confidence
    if undefined > alpha / 2:
        return math.nan, math.nan, undefined
    low, high = np.percentile(dist[np.isfinite(dist)], [100 * alpha / 2, 100 * (1 - alpha / 2)])
    return float(low), float(high), undefined


def decide(estimate: float, low: float, high: float, threshold: float) -> str:
    """Outcome of the claim "measure > threshold" from its estimate and interval (module docstring)."""
    if not math.isfinite(estimate):
        return "not measurable"
    if not (math.isfinite(low) and math.isfinite(high)):
        return "inconclusive"
    if low > threshold:
        return "holds"
    if high <= threshold:
        return "fails"
    return "inconclusive"


def combine_outcomes(outcomes: Sequence[str]) -> str:
    """Verdict of a finding from its claims' outcomes: any fails -> not reproduced; else any not
    measurable -> not measurable; else any inconclusive -> inconclusive; else reproduced."""
    if not outcomes:
        return "not measurable"
    if "fails" in outcomes:
        return "not reproduced"
    if "not measurable" in outcomes:
        return "not measurable"
    if "inconclusive" in outcomes:
        return "inconclusive"
    return "reproduced"


def make_claim(name: str, n: int, statistic: Callable[[np.ndarray], float], threshold: float) -> Claim:
    estimate = float(statistic(np.arange(n))) if n else math.nan
    low, high, undefined = bootstrap_interval(n, statistic) if math.isfinite(estimate) else (math.nan, math.nan, 1.0)
    return Claim(name, estimate, low, high, float(threshold), decide(estimate, low, high, threshold), undefined)
