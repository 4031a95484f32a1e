"""The posterior-sample scaling law ``y = (a / K)^b + c`` (paper Fig. "collision rate scaling").

The paper fits ``Collision Rate = (3.65 / K)^1.65 + 0.25`` to the collision rate of models trained with K
posterior samples. :func:`fit_k_scaling` fits the same form by bounded non-linear least squares
(:func:`scipy.optimize.curve_fit`, ``a > 0``, ``b > 0``, ``c`` free) from a log-linear initial guess.

Confidence intervals: when at least one K has several y values (e.g. one per training seed), the fit is
repeated on stratified bootstrap resamples — y values are resampled with replacement **within each K**
(``scipy.stats.bootstrap`` with one sample per K, ``paired=False``, percentile method) — and the percentile
interval of each parameter is reported. K values with a single y contribute that value unchanged to every
resample. Without repeats no interval is computed (``ci`` is empty) because there is nothing to resample.

Degenerate fits: a fit is returned whenever the optimiser converges (and y is not constant), but :attr:`ScalingFit.degenerate` lists
every reason not to trust it (the CLI exits 1 when it is non-empty):

* ``zero_variance``: every y is equal: the fit is refused (parameters and R2 NaN, ``null`` in JSON), since any
  ``b`` with ``a -> 0`` "fits" a constant;
* ``few_k``: fewer than :data:`MIN_RELIABLE_K` (4) distinct K; three parameters interpolate three points
  exactly, so R2 = 1 says nothing;
* ``not_decreasing``: the per-K mean of y does not decrease with K (least-squares slope against log K >= 0),
  while the law with ``a, b > 0`` is strictly decreasing;
* ``flat_fit``: the fitted curve is constant over the data's K range (its spread is < 1e-6 of y's), i.e. the
  law could not follow the data at all (R2 ~ 0);
* ``at_bound``: ``a`` or ``b`` sits at its lower bound (<= 1e-9), or ``a`` ran off beyond 1e6 x max K (the
  ``a -> inf, b -> 0`` logarithmic limit of the law), so the parameters are not identified;
* ``no_convergence``: the optimiser failed from every initial guess (:func:`unfitted`; parameters NaN).
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

PARAMS = ("a", "b", "c")
MIN_RELIABLE_K = 4
_EPS = 1e-12
_AT_BOUND = 1e-9
_A_RUNAWAY = 1e6
_FLAT = 1e-6


def scaling_law(k: np.ndarray | float, a: float, b: float, c: float) -> np.ndarray:
    """``(a / k)^b + c`` elementwise; ``k`` must be positive."""
    return np.power(a / np.asarray(k, dtype=np.float64), b) + c


@dataclass(frozen=True)
class ScalingFit:
    """A fitted ``y = (a / K)^b + c``.

    Attributes:
        a, b, c: Fitted parameters (``a > 0``, ``b > 0``).
        r2: Coefficient of determination over all points (NaN when every y is equal and the fit is not exact).
        n_points: Number of (K, y) points used.
        n_k: Number of distinct K values.
        ci: ``{"a": (lo, hi), "b": ..., "c": ...}`` at level ``ci_level``; empty without repeats.
        ci_level: Confidence level of ``ci``.
        ci_method: How ``ci`` was obtained (or why it is empty).
        boot_params: (n_boot, 3) bootstrap parameter draws (a, b, c) or None; not serialised.
        degenerate: Why the fit should not be trusted (module docstring); empty for a sound fit.
    """

    a: float
    b: float
    c: float
    r2: float
    n_points: int
    n_k: int
    ci: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    ci_level: float = 0.95
    ci_method: str = "none: no repeated K"
    boot_params: np.ndarray | None = field(default=None, repr=False, compare=False)
    degenerate: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """True when no degeneracy flag is set (the fit may be reported)."""
        return not self.degenerate

    def predict(self, k: np.ndarray | float) -> np.ndarray:
        """Fitted y at ``k`` (> 0); same shape as ``k``."""
        k = np.asarray(k, dtype=np.float64)
        if (k <= 0).any() or not np.isfinite(k).all():
            raise ValueError("K must be finite and > 0")
        return scaling_law(k, self.a, self.b, self.c)

    def predict_band(self, k: np.ndarray | float) -> tuple[np.ndarray, np.ndarray] | None:
        """Pointwise percentile band of the bootstrap curves at ``k``, or None without bootstrap draws."""
        if self.boot_params is None:
            return None
        k = np.asarray(k, dtype=np.float64)
        curves = np.stack([scaling_law(k, *p) for p in self.boot_params if np.isfinite(p).all()])
        alpha = (1.0 - self.ci_level) / 2.0
        return np.quantile(curves, alpha, axis=0), np.quantile(curves, 1.0 - alpha, axis=0)

    def formula(self, digits: int = 3) -> str:
        """The fit as text, e.g. ``y = (3.65/K)^1.65 + 0.25``."""
        return f"y = ({self.a:.{digits}g}/K)^{self.b:.{digits}g} + {self.c:.{digits}g}"

    def to_dict(self) -> dict[str, Any]:
        """Strict-JSON-ready dict: non-finite numbers (undefined R2, failed fits, failed CIs) are None."""
        return {"form": "y = (a/K)^b + c", "a": _num(self.a), "b": _num(self.b), "c": _num(self.c),
                "r2": _num(self.r2), "n_points": self.n_points, "n_k": self.n_k,
                "ci": {k: [_num(v[0]), _num(v[1])] for k, v in self.ci.items()}, "ci_level": self.ci_level,
                "ci_method": self.ci_method, "degenerate": list(self.degenerate), "ok": self.ok}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ScalingFit:
        """Inverse of :meth:`to_dict` (None back to NaN)."""
        return cls(a=_float(d["a"]), b=_float(d["b"]), c=_float(d["c"]), r2=_float(d["r2"]),
                   n_points=int(d["n_points"]), n_k=int(d["n_k"]),
                   ci={k: (_float(v[0]), _float(v[1])) for k, v in dict(d.get("ci", {})).items()},
                   ci_level=float(d.get("ci_level", 0.95)), ci_method=str(d.get("ci_method", "")),
                   degenerate=tuple(str(x) for x in d.get("degenerate", ())))


def _num(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def _float(v: float | None) -> float:
    return float("nan") if v is None else float(v)


def _validate(k: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    k = np.asarray(k, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if k.ndim != 1 or y.ndim != 1 or k.shape != y.shape:
        raise ValueError(f"k and y must be 1-D of equal length, got shapes {k.shape} and {y.shape}")
    bad = ~(np.isfinite(k) & np.isfinite(y))
    if bad.any():
        raise ValueError(f"k and y must be finite; non-finite at rows {np.flatnonzero(bad)[:5].tolist()}")
    if (k <= 0).any():
        raise ValueError(f"K must be > 0; got {k[k <= 0][:5].tolist()}")
    n_k = np.unique(k).size
    if n_k < len(PARAMS):
        raise ValueError(f"need at least {len(PARAMS)} distinct K values to fit {len(PARAMS)} parameters, got {n_k}")
    return k, y


def _initial_guesses(k: np.ndarray, y: np.ndarray) -> list[tuple[float, float, float]]:
    """Log-linear guesses: for a few offsets c0 below min(y), regress log(y - c0) on log K."""
    ks = np.unique(k)
    means = np.array([y[k == v].mean() for v in ks])
    span = max(float(means.max() - means.min()), 1e-6)
    out = []
    for frac in (0.01, 0.1, 0.5):
        c0 = float(means.min() - frac * span)
        slope, intercept = np.polyfit(np.log(ks), np.log(means - c0), 1)
        b0 = float(-slope) if slope < -1e-3 else 1.0
        a0 = float(np.exp(intercept / b0))
        out.append((max(a0, 1e-6), b0, c0))
    return out


def _curve_fit(k: np.ndarray, y: np.ndarray, p0: tuple[float, float, float]) -> tuple[np.ndarray, float]:
    from scipy.optimize import curve_fit

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        popt, _ = curve_fit(scaling_law, k, y, p0=p0, bounds=([_EPS, _EPS, -np.inf], [np.inf, np.inf, np.inf]),
                            method="trf", ftol=1e-15, xtol=1e-15, gtol=1e-15, max_nfev=20000)
    sse = float(np.sum((scaling_law(k, *popt) - y) ** 2))
    return popt, sse


def _best_fit(k: np.ndarray, y: np.ndarray, guesses: Sequence[tuple[float, float, float]]) -> np.ndarray:
    best: tuple[np.ndarray, float] | None = None
    errors = []
    for p0 in guesses:
        try:
            popt, sse = _curve_fit(k, y, p0)
        except (RuntimeError, ValueError) as exc:
            errors.append(str(exc))
            continue
        if best is None or sse < best[1]:
            best = (popt, sse)
    if best is None:
        raise RuntimeError(f"scaling fit did not converge: {errors}")
    return best[0]


def _bootstrap(k: np.ndarray, y: np.ndarray, popt: np.ndarray, n_boot: int, seed: int, ci: float
               ) -> tuple[dict[str, tuple[float, float]], np.ndarray]:
    from scipy.stats import bootstrap

    ks = np.unique(k)
    samples = tuple(y[k == v] for v in ks)
    k_rep = np.concatenate([np.full(len(s), v) for s, v in zip(samples, ks, strict=True)])

    def statistic(*groups: np.ndarray) -> np.ndarray:
        try:
            return _best_fit(k_rep, np.concatenate(groups), [tuple(popt)])
        except RuntimeError:
            return np.full(3, np.nan)

    res = bootstrap(samples, statistic, n_resamples=n_boot, vectorized=False, paired=False,
                    confidence_level=ci, method="percentile", rng=np.random.default_rng(seed))
    lo, hi = np.asarray(res.confidence_interval.low), np.asarray(res.confidence_interval.high)
    draws = np.asarray(res.bootstrap_distribution).T
    n_failed = int((~np.isfinite(draws).all(axis=1)).sum())
    if n_failed:
        logger.warning("scaling bootstrap: %d of %d resamples did not converge (CI is NaN)", n_failed, n_boot)
    return {p: (float(lo[i]), float(hi[i])) for i, p in enumerate(PARAMS)}, draws


def fit_k_scaling(k: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray, *, n_boot: int = 2000,
                  seed: int = 0, ci: float = 0.95) -> ScalingFit:
    """Fit ``y = (a / K)^b + c`` with bounded least squares, plus a bootstrap CI when K values repeat.

    Args:
        k: (n,) number of posterior samples per point (> 0); repeats allowed (one per seed).
        y: (n,) the metric (e.g. collision rate in %) per point.
        n_boot: Bootstrap resamples for the CI (ignored without repeats; 0 disables the CI).
        seed: Seed of the bootstrap generator (same seed + data -> identical CI).
        ci: Confidence level in (0, 1).

    Returns:
        The :class:`ScalingFit`.

    Raises:
        ValueError: Fewer than 3 distinct K, K <= 0, non-finite values, mismatched shapes, bad ``ci``.
        RuntimeError: The optimiser did not converge from any initial guess.
    """
    if not 0.0 < ci < 1.0:
        raise ValueError(f"ci must be in (0, 1), got {ci}")
    k, y = _validate(k, y)
    if float(np.ptp(y)) == 0.0:  # nothing to fit: refused, never a curve on a 1e-16 scale
        logger.debug("scaling fit refused: every y equals %g", float(y[0]))
        nan = float("nan")
        flags = ("zero_variance", "few_k") if np.unique(k).size < MIN_RELIABLE_K else ("zero_variance",)
        return ScalingFit(a=nan, b=nan, c=nan, r2=nan, n_points=int(k.size), n_k=int(np.unique(k).size),
                          ci_method="none: refused (zero variance)", degenerate=flags)
    popt = _best_fit(k, y, _initial_guesses(k, y))
    resid = float(np.sum((scaling_law(k, *popt) - y) ** 2))
    total = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - resid / total if total > 0 else (1.0 if resid == 0 else float("nan"))
    n_k = int(np.unique(k).size)
    repeats = n_k < k.size
    intervals: dict[str, tuple[float, float]] = {}
    draws = None
    method = "none: no repeated K" if not repeats else "none: n_boot=0"
    if repeats and n_boot > 0:
        intervals, draws = _bootstrap(k, y, popt, n_boot, seed, ci)
        method = f"stratified bootstrap within K (scipy.stats.bootstrap, percentile, n={n_boot}, seed={seed})"
    return ScalingFit(a=float(popt[0]), b=float(popt[1]), c=float(popt[2]), r2=r2, n_points=int(k.size), n_k=n_k,
                      ci=intervals, ci_level=ci, ci_method=method, boot_params=draws,
                      degenerate=degeneracies(k, y, popt))


def degeneracies(k: np.ndarray, y: np.ndarray, popt: Sequence[float]) -> tuple[str, ...]:
    """The reasons (module docstring) not to trust the fit ``popt = (a, b, c)`` of the points ``(k, y)``."""
    a, b, _ = (float(v) for v in popt)
    ks = np.unique(k)
    out = []
    y_span = float(np.ptp(y))
    if y_span == 0.0:
        out.append("zero_variance")
    if ks.size < MIN_RELIABLE_K:
        out.append("few_k")
    if y_span > 0.0:
        means = np.array([y[k == v].mean() for v in ks])
        if np.polyfit(np.log(ks), means, 1)[0] >= 0.0:
            out.append("not_decreasing")
        if float(np.ptp(scaling_law(ks, *popt))) < _FLAT * y_span:
            out.append("flat_fit")
    if a <= _AT_BOUND or b <= _AT_BOUND or a > _A_RUNAWAY * float(ks.max()):
        out.append("at_bound")
    return tuple(out)


#: What each degeneracy flag means, for messages.
FLAG_MEANING = {
    "zero_variance": "every y is equal: nothing to fit (refused)",
    "few_k": f"fewer than {MIN_RELIABLE_K} distinct K: three parameters interpolate three points",
    "not_decreasing": "y does not decrease with K, the law (a, b > 0) always does",
    "flat_fit": "the fitted curve is constant over the data",
    "at_bound": "a or b at its bound (or a ran off): parameters not identified",
    "no_convergence": "the optimiser did not converge",
    "invalid_values": "some points have no value",
}


def unfitted(k: Sequence[float] | np.ndarray, reason: str = "no_convergence") -> ScalingFit:
    """A placeholder :class:`ScalingFit` (NaN parameters) for points the optimiser could not fit."""
    k = np.asarray(k, dtype=np.float64)
    nan = float("nan")
    return ScalingFit(a=nan, b=nan, c=nan, r2=nan, n_points=int(k.size), n_k=int(np.unique(k).size),
                      ci_method="none: no fit", degenerate=(reason,))
