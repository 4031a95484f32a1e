"""The posterior-sample scaling law ``y = (a / K)^b + c`` (paper Fig. "collision rate scaling").

The paper fits ``Collision Rate = (3.65 / K)^1.65 + 0.25`` to the collision rate of models trained with K
posterior samples. :func:`fit_k_scaling` fits the same form by least squares (``a, b > 0``, ``c`` free) with
variable projection (:func:`fit_law`): for a fixed ``b`` the law is linear in ``A = (a / min K)^b`` and ``c``, so
those are closed form and only ``b`` is searched, on a fixed grid over a range the K values set
(:func:`b_range`) and then by a bounded 1-D search. The reported parameters and every flag are therefore a
function of the data, not of a starting guess or of where a 3-D optimiser happens to stop, and no BLAS call is
made (the thread count and the OpenBLAS kernel do not enter).

Confidence intervals: when at least one K has several y values (e.g. one per training seed), the fit is
repeated on stratified bootstrap resamples — y values are resampled with replacement **within each K**
(``scipy.stats.bootstrap`` with one sample per K, ``paired=False``, percentile method) — and the percentile
interval of each parameter is reported. K values with a single y contribute that value unchanged to every
resample. Without repeats no interval is computed (``ci`` is empty) because there is nothing to resample.

Degenerate fits: a fit is returned whenever y is not constant, but :attr:`ScalingFit.degenerate` lists every
reason not to trust it (the CLI exits 1 when it is non-empty). Each flag is decided from the data or from the
deterministic fit, with the tolerance stated:

* ``zero_variance``: every y is equal: the fit is refused (parameters and R2 NaN, ``null`` in JSON), since any
  ``b`` with ``a -> 0`` "fits" a constant;
* ``few_k``: fewer than :data:`MIN_RELIABLE_K` (4) distinct K; three parameters interpolate three points
  exactly, so R2 = 1 says nothing;
* ``not_decreasing``: the per-K mean of y does not decrease with K: the least-squares line of the per-K means
  against log K drops by less than 1e-9 of the means' spread over the K range (a data quantity; the law with
  ``a, b > 0`` is strictly decreasing);
* ``flat_fit``: the fitted curve's spread over the K range, ``A (1 - (max K / min K)^-b)``, is < 1e-6 of y's
  spread. When no exponent gives y a positive covariance with ``K^-b`` (y rises, or is highest at the
  largest K) the least-squares law is exactly the constant ``mean(y)``: ``a = 0``, ``b`` not identified (NaN,
  ``null`` in JSON), R2 = 0;
* ``at_bound``: the parameters are not identified: the least-squares law is that constant (``a = 0``), or the
  best exponent is an end of :func:`b_range` (the ``b -> 0, a -> inf`` logarithmic limit ``c - A' ln K``, or the
  ``b -> inf`` step that only moves the smallest K). The grid is fixed by the K values, so which end (if any)
  wins is decided by the data;
* ``no_convergence``: the fit produced no finite result (:func:`unfitted`; parameters NaN).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

PARAMS = ("a", "b", "c")
MIN_RELIABLE_K = 4
_FLAT = 1e-6  # flat_fit: curve spread below this fraction of y's spread
_SLOPE_TOL = 1e-9  # not_decreasing: the log-K line's drop below this fraction of the per-K means' spread
_B_LOG = 1e-3  # b_range low end: b * ln(max K / min K)
_B_STEP = 1e-12  # b_range high end: (K_2 / min K)^-b
_GRID_PER_DECADE = 48


def scaling_law(k: np.ndarray | float, a: float, b: float, c: float) -> np.ndarray:
    """``(a / k)^b + c`` elementwise; ``k`` must be positive. ``a = 0`` (a flat fit, ``b`` not identified) is ``c``."""
    k = np.asarray(k, dtype=np.float64)
    if a == 0.0:
        return np.full(k.shape, c, dtype=np.float64)
    return np.power(a / k, b) + c


@dataclass(frozen=True)
class ScalingFit:
    """A fitted ``y = (a / K)^b + c``.

    Attributes:
        a, b, c: Fitted parameters (``a > 0``, ``b > 0``); a flat fit has ``a = 0`` and ``b`` NaN (not identified),
            the logarithmic limit ``a = inf`` (module docstring).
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
        curves = np.stack([scaling_law(k, *p) for p in self.boot_params])
        curves = curves[np.isfinite(curves).all(axis=1)]
        alpha = (1.0 - self.ci_level) / 2.0
        return np.quantile(curves, alpha, axis=0), np.quantile(curves, 1.0 - alpha, axis=0)

    def formula(self, digits: int = 3) -> str:
        """The fit as text, e.g. ``y = (3.65/K)^1.65 + 0.25`` (``y = 2.5 (a = 0)`` for a flat fit)."""
        if self.a == 0.0:
            return f"y = {self.c:.{digits}g} (a = 0)"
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


@dataclass(frozen=True)
class LawFit:
    """The least-squares ``y = A (K / min K)^-b + c`` (``A >= 0``), i.e. ``(a / K)^b + c`` with ``a^b = A min K^b``.

    Attributes:
        a, b, c: The law's parameters; ``a = 0`` and ``b = NaN`` (not identified) when ``amp == 0``; ``a`` is
            ``inf`` when ``A^(1/b)`` overflows (at the logarithmic limit).
        amp: ``A``, the amplitude of the decreasing term (``A >= 0``).
        sse: Sum of squared residuals.
        edge: ``""`` for an interior optimum, ``"b_low"`` / ``"b_high"`` when the best exponent is the end of the
            searched range (:func:`b_range`), ``"flat"`` when no exponent gives a decreasing term (``A = 0``).
    """

    a: float
    b: float
    c: float
    amp: float
    sse: float
    edge: str = ""


def b_range(k: np.ndarray) -> tuple[float, float]:
    """The exponents ``b`` the fit searches, set by the distinct K values (module docstring).

    ``b_low = 1e-3 / ln(max K / min K)``: below it the curve differs from the logarithmic limit
    ``c' - A' ln K`` by less than 0.1 % over the data; ``b_high = ln(1e12) / ln(K_2 / min K)`` (``K_2`` the
    second-smallest K): beyond it every K but the smallest sees less than 1e-12 of the decreasing term (a step).
    """
    ks = np.unique(np.asarray(k, dtype=np.float64))
    return _B_LOG / math.log(ks[-1] / ks[0]), math.log(1.0 / _B_STEP) / math.log(ks[1] / ks[0])


def _profile(x: np.ndarray, y: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each exponent ``b`` (m,), the least-squares ``A >= 0``, ``c`` of ``y ~ A x^-b + c`` and the SSE.

    Closed form (a linear fit in ``A`` and ``c`` for a fixed ``b``): ``A = cov(y, g) / var(g)`` when the
    covariance is positive, else ``A = 0`` and ``c = mean(y)``. Elementwise operations and sums only (no BLAS
    call), so the BLAS kernel and the thread count do not enter.
    """
    g = np.power(x[None, :], -b[:, None])
    g_mean = g.mean(axis=1)
    gc = g - g_mean[:, None]
    yc = y - y.mean()
    cov = np.sum(gc * yc[None, :], axis=1)
    var = np.sum(gc * gc, axis=1)
    amp = np.where(cov > 0.0, cov / np.where(var > 0.0, var, 1.0), 0.0)
    c = y.mean() - amp * g_mean
    sse = np.sum((y[None, :] - c[:, None] - amp[:, None] * g) ** 2, axis=1)
    return amp, c, sse


def fit_law(k: np.ndarray, y: np.ndarray) -> LawFit:
    """Least-squares ``y = (a / K)^b + c`` (``a, b > 0``) by variable projection: a deterministic function of the data.

    For every ``b`` the best ``A = a^b / min K^b >= 0`` and ``c`` are closed form (:func:`_profile`), so only
    ``b`` is searched: a fixed log-spaced grid over :func:`b_range` (48 points a decade), then a bounded Brent
    search (``scipy.optimize.minimize_scalar``) between the best grid point's neighbours. No starting guess, no
    multi-start, no BLAS: the result (and every flag derived from it) depends on the data alone, up to rounding.

    Args:
        k: (n,) K values (> 0, at least 3 distinct; validated by the caller).
        y: (n,) the metric.

    Returns:
        The :class:`LawFit`; ``edge`` says whether the optimum is interior.
    """
    from scipy.optimize import minimize_scalar

    x = k / float(k.min())
    b_lo, b_hi = b_range(k)
    grid = np.geomspace(b_lo, b_hi, max(int(math.ceil(_GRID_PER_DECADE * math.log10(b_hi / b_lo))), 3))
    amp, c, sse = _profile(x, y, grid)
    if not (amp > 0.0).any():  # no exponent gives a decreasing term: the best law is the constant mean
        return LawFit(a=0.0, b=float("nan"), c=float(c[0]), amp=0.0, sse=float(sse[0]), edge="flat")
    i = int(np.argmin(np.where(amp > 0.0, sse, np.inf)))
    b_best = float(grid[i])
    edge = "b_low" if i == 0 else "b_high" if i == grid.size - 1 else ""
    if not edge:
        def sse_at(log_b: float) -> float:
            return float(_profile(x, y, np.array([math.exp(log_b)]))[2][0])

        res = minimize_scalar(sse_at, bounds=(math.log(grid[i - 1]), math.log(grid[i + 1])), method="bounded",
                              options={"xatol": 1e-12, "maxiter": 500})
        if float(res.fun) < float(sse[i]):
            b_best = math.exp(float(res.x))
    amp_b, c_b, sse_b = (float(v[0]) for v in _profile(x, y, np.array([b_best])))
    if amp_b <= 0.0:  # cannot happen for the grid's best point; kept so the law's a >= 0 invariant is explicit
        return LawFit(a=0.0, b=float("nan"), c=float(np.mean(y)), amp=0.0, sse=float(sse[0]), edge="flat")
    log_a = math.log(float(k.min())) + math.log(amp_b) / b_best
    a = math.exp(log_a) if log_a < 709.0 else float("inf")
    return LawFit(a=a, b=b_best, c=c_b, amp=amp_b, sse=sse_b, edge=edge)


def _bootstrap(k: np.ndarray, y: np.ndarray, n_boot: int, seed: int, ci: float
               ) -> tuple[dict[str, tuple[float, float]], np.ndarray]:
    from scipy.stats import bootstrap

    ks = np.unique(k)
    samples = tuple(y[k == v] for v in ks)
    k_rep = np.concatenate([np.full(len(s), v) for s, v in zip(samples, ks, strict=True)])

    def statistic(*groups: np.ndarray) -> np.ndarray:
        law = fit_law(k_rep, np.concatenate(groups))
        return np.array([law.a, law.b, law.c])

    with np.errstate(invalid="ignore"):  # flat resamples have b = NaN (counted and logged below)
        res = bootstrap(samples, statistic, n_resamples=n_boot, vectorized=False, paired=False,
                        confidence_level=ci, method="percentile", rng=np.random.default_rng(seed))
    lo, hi = np.asarray(res.confidence_interval.low), np.asarray(res.confidence_interval.high)
    draws = np.asarray(res.bootstrap_distribution).T
    n_flat = int((draws[:, 0] == 0.0).sum())
    if n_flat:
        logger.warning("scaling bootstrap: %d of %d resamples fit a constant (b not identified: its CI is NaN)",
                       n_flat, n_boot)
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
        RuntimeError: The fit produced no finite ``c`` (not expected for finite input; callers flag it).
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
    law = fit_law(k, y)
    if not math.isfinite(law.c) or not math.isfinite(law.sse):
        raise RuntimeError(f"scaling fit did not converge: c = {law.c}, SSE = {law.sse}")
    resid = law.sse
    total = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - resid / total if total > 0 else (1.0 if resid == 0 else float("nan"))
    n_k = int(np.unique(k).size)
    repeats = n_k < k.size
    intervals: dict[str, tuple[float, float]] = {}
    draws = None
    method = "none: no repeated K" if not repeats else "none: n_boot=0"
    if repeats and n_boot > 0:
        intervals, draws = _bootstrap(k, y, n_boot, seed, ci)
        method = f"stratified bootstrap within K (scipy.stats.bootstrap, percentile, n={n_boot}, seed={seed})"
    return ScalingFit(a=law.a, b=law.b, c=law.c, r2=r2, n_points=int(k.size), n_k=n_k,
                      ci=intervals, ci_level=ci, ci_method=method, boot_params=draws,
                      degenerate=degeneracies(k, y, law))


def decreasing_trend(k: np.ndarray, y: np.ndarray) -> bool:
    """Whether the per-K means of y fall with log K by more than the ``not_decreasing`` tolerance (module doc).

    Plain sums (no ``polyfit``/BLAS): the slope's sign is a property of the data.
    """
    ks = np.unique(k)
    means = np.array([y[k == v].mean() for v in ks])
    lx = np.log(ks)
    lc = lx - lx.mean()
    slope = float(np.sum(lc * (means - means.mean())) / np.sum(lc * lc))
    return slope * float(np.ptp(lx)) < -_SLOPE_TOL * float(np.ptp(means))


def degeneracies(k: np.ndarray, y: np.ndarray, law: LawFit) -> tuple[str, ...]:
    """The reasons (module docstring) not to trust the least-squares law ``law`` of the points ``(k, y)``."""
    ks = np.unique(k)
    out = []
    y_span = float(np.ptp(y))
    if y_span == 0.0:
        out.append("zero_variance")
    if ks.size < MIN_RELIABLE_K:
        out.append("few_k")
    if y_span > 0.0:
        if not decreasing_trend(k, y):
            out.append("not_decreasing")
        spread = 0.0 if law.amp == 0.0 else law.amp * (1.0 - float(ks.max() / ks.min()) ** -law.b)
        if spread < _FLAT * y_span:
            out.append("flat_fit")
    if law.edge:
        out.append("at_bound")
    return tuple(out)


#: What each degeneracy flag means, for messages.
FLAG_MEANING = {
    "zero_variance": "every y is equal: nothing to fit (refused)",
    "few_k": f"fewer than {MIN_RELIABLE_K} distinct K: three parameters interpolate three points",
    "not_decreasing": "y does not decrease with K, the law (a, b > 0) always does",
    "flat_fit": "the fitted curve is constant over the data",
    "at_bound": "the best law is a constant, or b at an end of its range: parameters not identified",
    "no_convergence": "the fit produced no finite result",
    "invalid_values": "some points have no value",
}


def unfitted(k: Sequence[float] | np.ndarray, reason: str = "no_convergence") -> ScalingFit:
    """A placeholder :class:`ScalingFit` (NaN parameters) for points the optimiser could not fit."""
    k = np.asarray(k, dtype=np.float64)
    nan = float("nan")
    return ScalingFit(a=nan, b=nan, c=nan, r2=nan, n_points=int(k.size), n_k=int(np.unique(k).size),
                      ci_method="none: no fit", degenerate=(reason,))
