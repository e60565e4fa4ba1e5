"""Coupling ratios from recordings: least squares, errors-in-variables, per user and pooled.

For each relation ``dependent = ratio * independent (+ offset)`` of a coupling table the
ratio is fitted from the two joints' angles, relation by relation: one that the data
cannot determine (a joint that never moves, too few frames, joints a layout filled by a
rule, an exact rule-made relation) is reported as undetermined with its reason, and the
others are fitted.

Recordings are time series, so frames are not independent samples. The standard error of
a slope is ``sqrt(sum_t sum_s x_t x_s e_t e_s) / Sxx`` (``x`` the centred independent
joint, ``e`` the residual): a heteroscedasticity-and-autocorrelation-consistent (HAC)
estimate. It is computed as ``tau_u * sum(x_t^2 e_t^2) / Sxx^2`` with ``tau_u`` the
integrated autocorrelation time of the score ``u_t = x_t e_t`` (``score_autocorr_time``:
the larger of Sokal's windowed and an autoregressive spectral estimate).
For AR(1) deviations with coefficient ``phi`` along a slowly moving joint, ``tau_u`` is
``(1 + phi) / (1 - phi)`` (39 at 0.95): what the residuals' autocorrelation costs. Where
the joint moves fast it is near 1, which the residuals' own ``tau`` would not see. The
effective number of frames is ``n / tau`` with ``tau = var_HAC * Sxx / s^2`` (``tau_u``
when the residuals are homoscedastic); intervals use Student's t with that many degrees
of freedom, and ``sample_couplings`` tempers its likelihood with the same ``tau``, so
least squares and the posterior agree. Chained relations (errors in both joints) take
their variance from the curvature of the orthogonal profile likelihood tempered by
``tau_u``. ``tests/test_fitting.py`` checks coverage on AR(1) data, phi = 0.95.
"""

from __future__ import annotations

from typing import Literal

from dataclasses import dataclass, field

import numpy as np

from jaxhand import CouplingTable, coupling_table, joint_index, joint_limits
from jaxhand.io import looks_like_degrees

MIN_FRAMES = 20
MIN_SPREAD_RAD = np.radians(0.5)


class Undetermined(ValueError):
    """A relation the data cannot determine; the message says why."""


def integrated_autocorr_time(x: np.ndarray, c: float = 5.0, mean_corrected: bool = True) -> float:
    """Integrated autocorrelation time of a 1-D series (Sokal's adaptive window).

    Subtracting the sample mean (or, for a least-squares score, the normal equations)
    biases each estimated autocorrelation by about ``-tau / n``; summed over the ``M``
    lags of the window that lowers ``tau`` by the factor ``1 - 2 M / n``, which
    ``mean_corrected`` divides out (``M < n / 4``). At tau = 39 over 3000 frames the
    uncorrected estimate is 13 % low, and 95 % intervals cover 86-90 %.
    """
    x = np.asarray(x, float) - np.mean(x)
    n = len(x)
    if n < 4 or not np.any(x):
        return 1.0
    f = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[:n]
    acf /= acf[0]
    taus = 2.0 * np.cumsum(acf) - 1.0
    window = np.arange(len(taus)) < c * taus
    m = np.argmin(window) if not np.all(window) else len(taus) - 1
    tau = float(taus[m])
    if mean_corrected and 4 * m < n:
        tau /= 1.0 - 2.0 * m / n
    return float(max(tau, 1.0))


def ar_spectral_autocorr_time(x: np.ndarray, max_order: int = 20) -> float:
    """``tau`` from an autoregressive fit (Yule-Walker, order by AIC): the spectral density
    at frequency zero over the variance, ``sigma_p^2 / (gamma_0 (1 - sum phi)^2)``, the
    estimator of R's coda::effectiveSize."""
    x = np.asarray(x, float) - np.mean(x)
    n = len(x)
    pmax = int(min(max_order, max(n // 10, 1)))
    if n < 8 or not np.any(x):
        return 1.0
    f = np.fft.rfft(x, 2 * n)
    g = np.fft.irfft(f * np.conj(f))[: pmax + 1] / n
    phi, v = np.zeros(0), g[0]
    best = (n * np.log(v), phi, v)
    for p in range(1, pmax + 1):  # Levinson-Durbin recursion
        k = (g[p] - phi @ g[1:p][::-1]) / v
        phi = np.concatenate([phi - k * phi[::-1], [k]])
        v = v * (1 - k * k)
        if v <= 0:
            break
        aic = n * np.log(v) + 2 * p
        if aic < best[0]:
            best = (aic, phi.copy(), v)
    _, phi, v = best
    denom = g[0] * (1 - phi.sum()) ** 2
    return float(np.clip(v / denom, 1.0, n)) if denom > 0 else float(n)


def score_autocorr_time(u: np.ndarray) -> float:
    """The autocorrelation time of a least-squares score: the larger of Sokal's windowed
    estimate (mean-corrected) and the AR spectral estimate. On short, strongly
    correlated series each is 5-10 % low, on different data sets; the larger keeps 95 %
    intervals at 93-95 % coverage on AR(1) deviations with phi = 0.95 (92 % for either)."""
    return max(integrated_autocorr_time(u), ar_spectral_autocorr_time(u))


@dataclass
class RelationFit:
    """One relation's least-squares fit, or why it could not be fitted (``determined``)."""

    dependent: str
    independent: str
    ratio: float
    offset: float
    stderr: float
    interval: tuple[float, float]
    n: int
    n_eff: float
    residual_sd_deg: float
    tau: float  # effective autocorrelation time (frames): n / tau frames carry the information
    paper: float | None
    determined: bool = True
    reason: str = ""
    offset_stderr: float = 0.0

    @property
    def pair(self) -> tuple[str, str]:
        return (self.dependent, self.independent)

    @property
    def contradicts_paper(self) -> bool | None:
        if not self.determined or self.paper is None:
            return None
        return not (self.interval[0] <= self.paper <= self.interval[1])


@dataclass
class CouplingFit:
    """Fitted ratios of a table. Keys are ``(dependent, independent)`` joint-name pairs.

    ``fits`` holds every relation; ``ratio``, ``stderr``, ``interval`` only the
    determined ones, and ``undetermined`` the others with their reasons.
    ``out_of_range`` counts, per joint, frames outside the active Table III range.
    """

    fits: dict[tuple[str, str], RelationFit]
    table_name: str
    method: str
    warnings: list[str] = field(default_factory=list)
    out_of_range: dict = field(default_factory=dict)
    frames: int = 0

    def _of_determined(self, field_name: str) -> dict:
        return {k: getattr(v, field_name) for k, v in self.fits.items() if v.determined}

    ratio = property(lambda self: self._of_determined("ratio"), doc="Fitted ratio of each determined relation.")
    offset = property(lambda self: self._of_determined("offset"), doc="Fitted offset (rad) of each determined relation.")
    stderr = property(lambda self: self._of_determined("stderr"), doc="Standard error of each determined ratio.")
    interval = property(lambda self: self._of_determined("interval"), doc="95 % interval of each determined ratio.")

    @property
    def undetermined(self) -> dict:
        return {k: v.reason for k, v in self.fits.items() if not v.determined}

    def table(self, base: CouplingTable | None = None) -> CouplingTable:
        """A coupling table with the fitted ratios (undetermined relations keep ``base``'s)."""
        base = base or coupling_table(self.table_name)
        return base.with_ratios(self.ratio, self.offset, name=f"{self.table_name}-fitted")

    def summary(self) -> str:
        rows = [f"{'relation':44s} {'ratio':>8s} {'95 % interval':>19s} {'paper':>7s} {'n_eff':>7s}"]
        for (d, i), f in self.fits.items():
            paper = f"{f.paper:7.3f}" if f.paper is not None else "      -"
            if not f.determined:
                rows.append(f"{d + ' / ' + i:44s} {'undetermined':>28s} {paper}   ({f.reason})")
                continue
            lo, hi = f.interval
            flag = "  *" if f.contradicts_paper else ""
            rows.append(f"{d + ' / ' + i:44s} {f.ratio:8.3f} [{lo:8.3f}, {hi:8.3f}] {paper} {f.n_eff:7.0f}{flag}")
        rows.append("* the paper's ratio lies outside the 95 % interval")
        if self.out_of_range:
            rows.append(f"frames outside the active Table III range (of {self.frames}): "
                        + ", ".join(f"{j} {n}" for j, n in self.out_of_range.items()))
        return "\n".join(rows)


def _check_postures(postures) -> np.ndarray:
    q = np.asarray(postures, dtype=float)
    if q.ndim != 2 or q.shape[1] != 24:
        raise ValueError(f"postures must be (N, 24) radians, got {q.shape}")
    if looks_like_degrees(q):
        raise ValueError("postures beyond 2 pi: angles look like degrees; pass radians")
    return q


def _clean_pairs(q, dep, ind):
    x, y = q[:, ind], q[:, dep]
    ok = np.isfinite(x) & np.isfinite(y)
    return x[ok], y[ok], int((~ok).sum())


def slope_fit(x, y, offset: bool, method: str, delta: float = 1.0):
    """One relation's slope with a HAC standard error (module docstring).

    Returns ``(ratio, offset, stderr, interval95, n_eff, residual_sd, tau, offset_stderr)``;
    raises ``Undetermined`` when the data cannot fix the slope.
    """
    from scipy import stats

    n = len(x)
    if n < MIN_FRAMES:
        raise Undetermined(f"{n} frames are too few to fit a ratio (need {MIN_FRAMES})")
    if np.ptp(x) < MIN_SPREAD_RAD:
        raise Undetermined(f"the independent joint never moves (range {np.degrees(np.ptp(x)):.2f} deg)")
    if offset:
        mx, my = x.mean(), y.mean()
        xc, yc = x - mx, y - my
    else:
        mx = my = 0.0
        xc, yc = x, y
    sxx, syy, sxy = xc @ xc, yc @ yc, xc @ yc
    if method == "ols":
        r = sxy / sxx
    elif method == "deming":  # errors in both variables, variance ratio delta = var(y err)/var(x err)
        if abs(sxy) < 1e-300:
            raise Undetermined("the two joints are uncorrelated; an errors-in-variables slope is not defined")
        r = (syy - delta * sxx + np.sqrt((syy - delta * sxx) ** 2 + 4 * delta * sxy**2)) / (2 * sxy)
    else:
        raise ValueError(f"method must be 'ols', 'deming' or 'auto', got {method!r}")
    o = my - r * mx if offset else 0.0
    res = y - (r * x + o)
    dof = max(n - (2 if offset else 1), 1)
    s2 = res @ res / dof
    if s2 <= (1e-9 * max(np.sqrt(syy / n), 1e-12)) ** 2:
        raise Undetermined("the data follow it exactly (zero residual): fixed by construction, e.g. a glove rule, "
                           "not measured")
    score = xc * res
    tau_u = score_autocorr_time(score)
    if method == "ols":
        # HAC variance: tau_u * sum(x^2 e^2) / Sxx^2 (heteroscedasticity and autocorrelation)
        var = tau_u * float(score @ score) / sxx**2 * n / dof
        tau = max(var * sxx / s2, 1.0)  # the effective autocorrelation time this variance implies
    else:
        # the orthogonal (Deming) profile likelihood, tempered by tau_u: its curvature at the
        # optimum gives the variance, so intervals agree with sample_couplings' posterior.
        # g(v) = log A(v) - log B(v), A = syy - 2 v sxy + v^2 sxx, B = delta + v^2; g'' in
        # closed form (a central difference of g lost half the digits: 1e-8 of the
        # curvature, rounding that changed with the machine's vector width)
        A, dA = syy - 2 * r * sxy + r * r * sxx, 2 * (r * sxx - sxy)
        B, dB = delta + r * r, 2 * r
        curv = (2 * sxx * A - dA * dA) / (A * A) - (2 * B - dB * dB) / (B * B)
        tau = tau_u
        var = 2 * tau / (n * curv) if curv > 0 else np.inf
        if not np.isfinite(var):
            raise Undetermined("the errors-in-variables likelihood has no optimum (the joints are uncorrelated)")
    se = float(np.sqrt(var))
    se_o = float(np.sqrt(s2 * tau / n + (mx * se) ** 2)) if offset else 0.0
    n_eff = n / tau
    t = stats.t.ppf(0.975, max(n_eff - (2 if offset else 1), 1))
    return r, o, se, (r - t * se, r + t * se), n_eff, np.sqrt(s2), tau, se_o


def fit_grouped_couplings(postures, groups, table: CouplingTable | str = "circular", **options) -> dict:
    """``fit_couplings`` per group of frames: ``groups (N,)`` labels (user ids) ->
    ``{label: CouplingFit}`` plus ``"pooled"``, all frames as one data set
    (``sample_hierarchical`` gives the population ratio across people). ``options``:
    those of ``fit_couplings``."""
    q = _check_postures(postures)
    groups = np.asarray(groups)
    if groups.shape != (len(q),):
        raise ValueError(f"groups must label every frame: shape ({len(q)},), got {groups.shape}")
    out = {g: fit_couplings(q[groups == g], table, **options) for g in np.unique(groups)}
    out["pooled"] = fit_couplings(q, table, **options)
    return out


def fit_couplings(postures, table: CouplingTable | str = "circular", *, offset: bool = False,
                  method: Literal["auto", "ols", "deming"] = "auto", delta: float = 1.0, unmeasured=(),
                  limits=None) -> CouplingFit:
    """Fit every relation of ``table`` to ``postures (N, 24)`` radians, one by one.

    Args:
        table: a coupling table (or a paper grasp name); its structure is kept.
        offset: also fit an offset per relation.
        method: ``"ols"`` (the independent joint is exact), ``"deming"`` (both angles
            noisy, ``delta`` = error variance of the dependent / of the independent), or
            ``"auto"`` (default): Deming for relations whose independent joint is itself
            driven by another relation (a chain: MCP = 4/3 PIP where PIP follows DIP), whose
            least-squares slope would be attenuated by the noise in that joint.
        unmeasured: joint names the data do not measure (filled by a layout's or glove's
            rule): relations that use one are reported undetermined, not fitted to the rule.
        limits: the ``JointLimits`` whose out-of-range frames are counted (active Table III).

    A relation that cannot be determined is kept with ``determined=False`` and its reason.
    Raises ``ValueError`` only for input that is wrong as a whole (shape, degrees) or
    when no relation at all can be determined.
    """
    if isinstance(table, str):
        table = coupling_table(table)
    q = _check_postures(postures)
    if method not in ("ols", "deming", "auto"):
        raise ValueError(f"method must be 'ols', 'deming' or 'auto', got {method!r}")
    unmeasured = set(unmeasured or ())
    for j in unmeasured:
        joint_index(j)
    out_of_range = (limits or joint_limits("active")).outside_counts(q)
    fits, warnings = {}, []
    chained = set(table.dependents)
    for rel in table:
        m = method
        if method == "auto":  # errors in variables where the 'independent' joint is itself a noisy dependent
            m = "deming" if rel.independent in chained else "ols"
        paper = float(rel.fraction) if rel.fraction is not None else None
        x, y, dropped = _clean_pairs(q, joint_index(rel.dependent), joint_index(rel.independent))
        if dropped:
            warnings.append(f"{rel.dependent} = r * {rel.independent}: {dropped} frames with NaN left out")
        try:
            filled = [j for j in (rel.dependent, rel.independent) if j in unmeasured]
            if filled:
                raise Undetermined(f"{' and '.join(filled)} not measured (filled by a rule)")
            if not len(x):
                raise Undetermined("no frame has both joints (all NaN)")
            r, o, se, ci, n_eff, sd, tau, se_o = slope_fit(x, y, offset, m, delta)
        except Undetermined as e:
            nan = float("nan")
            fits[rel.pair] = RelationFit(rel.dependent, rel.independent, nan, nan, nan, (nan, nan), len(x), 0.0, nan,
                                         nan, paper, False, str(e))
            continue
        fits[rel.pair] = RelationFit(rel.dependent, rel.independent, float(r), float(o), float(se),
                                     (float(ci[0]), float(ci[1])), len(x), float(n_eff), float(np.degrees(sd)),
                                     float(tau), paper, True, "", se_o)
    fit = CouplingFit(fits, table.name, method, warnings, out_of_range, len(q))
    if not fit.ratio:
        reasons = "; ".join(f"{d} = r * {i}: {why}" for (d, i), why in fit.undetermined.items())
        raise ValueError(f"no relation of {table.name} can be determined from these data ({reasons})")
    return fit
