"""Coupling ratios from recordings: least squares, errors-in-variables, per user and pooled.

For each relation ``dependent = ratio * independent (+ offset)`` of a coupling table the
ratio is fitted from the two joints' angles. Recordings are time series: residuals are
autocorrelated, so standard errors use the effective number of frames
``n / tau`` (``tau`` the integrated autocorrelation time of the residuals), not ``n``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from jaxhand import CouplingTable, coupling_table, joint_index

MIN_FRAMES = 20
MIN_SPREAD_RAD = np.radians(0.5)


def integrated_autocorr_time(x: np.ndarray, c: float = 5.0) -> float:
    """Integrated autocorrelation time of a 1-D series (Sokal's adaptive window)."""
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
    return float(max(taus[m], 1.0))


@dataclass
class RelationFit:
    dependent: str
    independent: str
    ratio: float
    offset: float
    stderr: float
    interval: tuple[float, float]
    n: int
    n_eff: float
    residual_sd_deg: float
    tau: float
    paper: float | None


@dataclass
class CouplingFit:
    """Fitted ratios of a table. Keys are ``(dependent, independent)`` joint-name pairs."""

    fits: dict[tuple[str, str], RelationFit]
    table_name: str
    method: str
    warnings: list[str] = field(default_factory=list)

    @property
    def ratio(self) -> dict:
        return {k: v.ratio for k, v in self.fits.items()}

    @property
    def offset(self) -> dict:
        return {k: v.offset for k, v in self.fits.items()}

    @property
    def stderr(self) -> dict:
        return {k: v.stderr for k, v in self.fits.items()}

    @property
    def interval(self) -> dict:
        return {k: v.interval for k, v in self.fits.items()}

    def table(self, base: CouplingTable | None = None) -> CouplingTable:
        """A coupling table with the fitted ratios (usable by reduced descriptions)."""
        base = base or coupling_table(self.table_name)
        return base.with_ratios(self.ratio, self.offset, name=f"{self.table_name}-fitted")

    def summary(self) -> str:
        rows = [f"{'relation':44s} {'ratio':>8s} {'95 % interval':>19s} {'paper':>7s} {'n_eff':>7s}"]
        for (d, i), f in self.fits.items():
            lo, hi = f.interval
            paper = f"{f.paper:7.3f}" if f.paper is not None else "      -"
            flag = "  *" if f.paper is not None and not lo <= f.paper <= hi else ""
            rows.append(f"{d + ' / ' + i:44s} {f.ratio:8.3f} [{lo:8.3f}, {hi:8.3f}] {paper} {f.n_eff:7.0f}{flag}")
        rows.append("* the paper's ratio lies outside the 95 % interval")
        return "\n".join(rows)


def _clean_pairs(q, dep, ind, name):
    x, y = q[:, ind], q[:, dep]
    ok = np.isfinite(x) & np.isfinite(y)
    if not ok.any():
        raise ValueError(f"{name}: no frame has both joints (all NaN)")
    return x[ok], y[ok], int((~ok).sum())


def _fit_relation(x, y, name, offset, method, delta):
    n = len(x)
    if n < MIN_FRAMES:
        raise ValueError(f"{name}: {n} frames are too few to fit a ratio (need {MIN_FRAMES})")
    if np.ptp(x) < MIN_SPREAD_RAD:
        raise ValueError(f"{name}: the independent joint never moves (range {np.degrees(np.ptp(x)):.2f} deg); "
                         "the ratio is not determined")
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
        r = (syy - delta * sxx + np.sqrt((syy - delta * sxx) ** 2 + 4 * delta * sxy**2)) / (2 * sxy)
    else:
        raise ValueError(f"method must be 'ols', 'deming' or 'auto', got {method!r}")
    o = my - r * mx if offset else 0.0
    res = y - (r * x + o)
    tau = integrated_autocorr_time(res)
    dof = max(n - (2 if offset else 1), 1)
    s2 = res @ res / dof
    n_eff = n / tau
    if method == "ols":
        se = np.sqrt(s2 / sxx * tau)
    else:  # delta-method SE for Deming (approximate), inflated the same way
        se = np.sqrt(s2 * (1 + r * r / max(delta, 1e-12)) / sxx * tau)
    from scipy import stats  # noqa: PLC0415  (scipy ships with emcee's stack)

    t = stats.t.ppf(0.975, max(n_eff - (2 if offset else 1), 1))
    return r, o, se, (r - t * se, r + t * se), n_eff, np.sqrt(s2), tau


def fit_couplings(postures, table: CouplingTable | str = "circular", *, offset: bool = False, method: str = "auto",
                  delta: float = 1.0, groups=None) -> CouplingFit | dict:
    """Fit every relation of ``table`` to ``postures (N, 24)`` radians.

    Args:
        table: a coupling table (or a paper grasp name); its structure is kept.
        offset: also fit an offset per relation.
        method: ``"ols"`` (the independent joint is exact), ``"deming"`` (both angles
            noisy, ``delta`` = error variance of the dependent / of the independent), or
            ``"auto"`` (default): Deming for relations whose independent joint is itself
            driven by another relation (a chain: MCP = 4/3 PIP where PIP follows DIP), whose
            least-squares slope would be attenuated by the noise in that joint.
        groups: optional ``(N,)`` labels (user ids): returns ``{label: CouplingFit}``
            plus ``"pooled"``.

    Raises ``ValueError`` for too few frames, a joint that never moves, or all-NaN columns.
    """
    if isinstance(table, str):
        table = coupling_table(table)
    q = np.asarray(postures, dtype=float)
    if q.ndim != 2 or q.shape[1] != 24:
        raise ValueError(f"postures must be (N, 24) radians, got {q.shape}")
    if np.nanmax(np.abs(q)) > np.pi:
        raise ValueError("postures beyond pi: angles look like degrees; pass radians")
    if method not in ("ols", "deming", "auto"):
        raise ValueError(f"method must be 'ols', 'deming' or 'auto', got {method!r}")
    if groups is not None:
        groups = np.asarray(groups)
        if len(groups) != len(q):
            raise ValueError("groups must label every frame")
        out = {g: fit_couplings(q[groups == g], table, offset=offset, method=method, delta=delta)
               for g in np.unique(groups)}
        out["pooled"] = fit_couplings(q, table, offset=offset, method=method, delta=delta)
        return out
    fits, warnings = {}, []
    chained = set(table.dependents)
    for rel in table:
        name = f"{rel.dependent} = r * {rel.independent}"
        m = method
        if method == "auto":  # errors in variables where the 'independent' joint is itself a noisy dependent
            m = "deming" if rel.independent in chained else "ols"
        x, y, dropped = _clean_pairs(q, joint_index(rel.dependent), joint_index(rel.independent), name)
        if dropped:
            warnings.append(f"{name}: {dropped} frames with NaN left out")
        r, o, se, ci, n_eff, sd, tau = _fit_relation(x, y, name, offset, m, delta)
        paper = float(rel.fraction) if rel.fraction is not None else None
        fits[rel.pair] = RelationFit(rel.dependent, rel.independent, float(r), float(o), float(se),
                                     (float(ci[0]), float(ci[1])), len(x), float(n_eff), float(np.degrees(sd)),
                                     float(tau), paper)
    return CouplingFit(fits, table.name, method, warnings)
