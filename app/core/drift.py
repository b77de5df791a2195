"""Statistical process control for QA trends: a baseline, control limits and drift flags.

A QA metric (an RMSE, a lever arm) is a series of individual values, one per session.
The standard tools of the field for such a series are the Shewhart individuals chart and,
for the small persistent shifts that a slow drift produces, the EWMA and tabular CUSUM
charts (Montgomery, *Introduction to Statistical Quality Control*, 7th ed., Wiley 2013,
§6.4, §9.1, §9.2; Pawlicki, Whitaker and Boyer, "Statistical process control for
radiotherapy quality assurance", Med. Phys. 32 (2005) 2777-2786).

* The **baseline** (phase I) gives the centre ``mu0`` and the process sigma, estimated
  from the average moving range, ``sigma = MR-bar / d2`` with ``d2 = 1.128`` (the I-MR
  chart's estimate, which a slow trend inside the baseline inflates less than the
  sample standard deviation does).
* **Shewhart**: a point beyond ``mu0 ± 3 sigma``.
* **EWMA**: ``z_i = lam x_i + (1 - lam) z_{i-1}``, ``z_0 = mu0``, out of
  ``mu0 ± L sigma sqrt(lam / (2 - lam) (1 - (1 - lam)^(2 i)))`` (exact limits, i from 1).
* **CUSUM** (tabular, both sides): ``C+_i = max(0, x_i - (mu0 + k sigma) + C+_{i-1})``,
  ``C-_i = max(0, (mu0 - k sigma) - x_i + C-_{i-1})``, a signal when either exceeds
  ``h sigma``.

Defaults are Montgomery's: ``lam = 0.2, L = 3`` (``ewma_width``) and ``k = 0.5, h = 4``
(in-control average run lengths of several hundred points, a one-sigma shift caught in
about ten).
A point's ``drift`` flag is any of the three signals. numpy and scipy only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import lfilter

#: d2 for moving ranges of two consecutive points (Montgomery, Appendix VI)
D2_MR2 = 1.128


@dataclass(frozen=True)
class DriftSettings:
    """Chart parameters; the defaults are the textbook ones quoted in the module docstring."""

    ewma_lambda: float = 0.2
    ewma_width: float = 3.0
    cusum_k: float = 0.5
    cusum_h: float = 4.0
    shewhart_width: float = 3.0

    def __post_init__(self) -> None:
        if not 0.0 < self.ewma_lambda <= 1.0:
            raise ValueError("ewma_lambda must be in (0, 1]")
        for name in ("ewma_width", "cusum_h", "shewhart_width"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if not self.cusum_k >= 0:
            raise ValueError("cusum_k must be >= 0")


@dataclass(frozen=True)
class Baseline:
    """The in-control reference: centre, sigma and the number of points behind them."""

    mean: float
    sigma: float
    n: int


@dataclass
class DriftResult:
    """Per-point chart statistics; arrays have the series' length."""

    baseline: Baseline
    settings: DriftSettings
    ewma: np.ndarray
    ewma_ucl: np.ndarray
    ewma_lcl: np.ndarray
    cusum_pos: np.ndarray
    cusum_neg: np.ndarray
    shewhart: np.ndarray  # bool: beyond mu0 ± L sigma
    ewma_signal: np.ndarray  # bool
    cusum_signal: np.ndarray  # bool
    drift: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.drift = self.shewhart | self.ewma_signal | self.cusum_signal

    @property
    def first_drift(self) -> int | None:
        """Index of the first flagged point, or None."""
        idx = np.flatnonzero(self.drift)
        return int(idx[0]) if idx.size else None

    def control_limits(self) -> dict[str, float]:
        """The chart limits as plain numbers (EWMA's are its asymptotic ones)."""
        b, st = self.baseline, self.settings
        asym = st.ewma_width * b.sigma * float(np.sqrt(st.ewma_lambda / (2.0 - st.ewma_lambda)))
        return {
            "center": b.mean,
            "sigma": b.sigma,
            "ucl": b.mean + st.shewhart_width * b.sigma,
            "lcl": b.mean - st.shewhart_width * b.sigma,
            "ewma_ucl": b.mean + asym,
            "ewma_lcl": b.mean - asym,
            "cusum_h": st.cusum_h * b.sigma,
            "cusum_k": st.cusum_k * b.sigma,
        }


def estimate_baseline(values: Sequence[float] | np.ndarray) -> Baseline:
    """Mean and moving-range sigma of baseline values (at least two, all finite)."""
    x = np.asarray(values, dtype=float)
    if x.ndim != 1 or x.size < 2:
        raise ValueError("a baseline needs at least two values")
    if not np.all(np.isfinite(x)):
        raise ValueError("baseline values must be finite")
    mr_bar = float(np.mean(np.abs(np.diff(x))))
    return Baseline(mean=float(np.mean(x)), sigma=mr_bar / D2_MR2, n=int(x.size))


def ewma(x: np.ndarray, start: float, lam: float) -> np.ndarray:
    """The EWMA statistic ``z_i`` with ``z_0 = start``.

    The recursion is a first-order linear filter, ``b = [lam], a = [1, -(1 - lam)]``:
    ``lfilter`` evaluates ``lam x_i + (1 - lam) z_{i-1}`` with the same two products and
    one sum per point, so it gives the loop's numbers bit for bit, without the loop.
    """
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return np.empty(0)
    z, _ = lfilter([lam], [1.0, -(1.0 - lam)], x, zi=[(1.0 - lam) * start])
    return z


def cusum(x: np.ndarray, target: float, k_abs: float) -> tuple[np.ndarray, np.ndarray]:
    """Tabular CUSUM ``(C+, C-)`` around ``target`` with slack ``k_abs`` (in x's units).

    The clamp at zero makes it non-linear, so it stays a loop, over Python floats (numpy
    scalars are several times slower per operation); a cumulative-sum rewrite would round
    differently.
    """
    hi = target + k_abs
    lo = target - k_abs
    pos: list[float] = []
    neg: list[float] = []
    cp = cn = 0.0
    for v in np.asarray(x, dtype=float).tolist():
        cp = v - hi + cp
        if cp <= 0.0:  # as max(0.0, cp): a -0.0 becomes 0.0
            cp = 0.0
        cn = lo - v + cn
        if cn <= 0.0:
            cn = 0.0
        pos.append(cp)
        neg.append(cn)
    return np.array(pos, dtype=float), np.array(neg, dtype=float)


#: Units in the last place, at the series' magnitude, below which no departure is real.
ROUNDING_ULPS = 16


def rounding_sigma(centre: float, values: np.ndarray) -> float:
    """The smallest sigma the charts use: ``ROUNDING_ULPS`` units in the last place of the
    largest magnitude among ``centre`` and ``values`` (0.0 for an all-zero series).

    A mean of twenty 0.1s is 0.10000000000000002, and an EWMA of a constant drifts by an
    ulp or two; against a zero sigma those would be infinite departures. Sixteen ulps is
    about 3.6e-15 of the value: far below any tracker's resolution, far above rounding.
    """
    scale = max(abs(centre), float(np.max(np.abs(values))) if values.size else 0.0)
    return ROUNDING_ULPS * float(np.finfo(float).eps) * scale


def detect_drift(
    values: Sequence[float] | np.ndarray,
    baseline: Baseline,
    settings: DriftSettings | None = None,
) -> DriftResult:
    """Shewhart, EWMA and CUSUM of ``values`` (finite, in order) against ``baseline``.

    With ``sigma == 0`` (a constant baseline) any departure from the centre signals, but
    not one within the arithmetic's own rounding: the charts use ``sigma`` no smaller than
    :func:`rounding_sigma` of the values, so a constant series is never flagged because
    its float mean or EWMA differs from its values in the last bits.
    """
    st = settings or DriftSettings()
    x = np.asarray(values, dtype=float)
    if x.ndim != 1 or not np.all(np.isfinite(x)):
        raise ValueError("values must be a finite 1-D series")
    mu = baseline.mean
    sigma = max(baseline.sigma, rounding_sigma(mu, x))
    lam = st.ewma_lambda
    z = ewma(x, mu, lam)
    i = np.arange(1, x.size + 1)
    half = st.ewma_width * sigma * np.sqrt(lam / (2.0 - lam) * (1.0 - (1.0 - lam) ** (2 * i)))
    pos, neg = cusum(x, mu, st.cusum_k * sigma)
    h = st.cusum_h * sigma
    return DriftResult(
        baseline=baseline,
        settings=st,
        ewma=z,
        ewma_ucl=mu + half,
        ewma_lcl=mu - half,
        cusum_pos=pos,
        cusum_neg=neg,
        shewhart=np.abs(x - mu) > st.shewhart_width * sigma,
        ewma_signal=(z > mu + half) | (z < mu - half),
        cusum_signal=(pos > h) | (neg > h),
    )
