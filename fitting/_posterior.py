"""emcee posterior of coupling ratios, with honest uncertainty.

Model per relation k: ``y = r_k x (+ o_k) + e``, ``e ~ N(0, s_k^2)``, with ``s_k``
marginalised under a Jeffreys prior, which leaves
``log p(r_k | data) = -(n_k / (2 tau_k)) log RSS_k(r_k)``. ``RSS`` is a quadratic in the
parameters with sufficient statistics, so one evaluation costs O(1), not O(frames).
``tau_k`` is the integrated autocorrelation time of the relation's least-squares score
(``fitting.fit_couplings``): it tempers the likelihood to the effective number of frames,
so autocorrelated time series do not give overconfident intervals.

The relations share no parameter, so the posterior is a product: each relation is sampled
as its own small ensemble (1 or 2 parameters) with differential-evolution moves, which
mix in a few steps where one stretch-move ensemble over all relations needs hundreds.
The ensembles run in lockstep in one emcee sampler (``_lockstep``): one log-posterior
call for all relations per half-step. Relations the data cannot determine are listed
with their reasons, never sampled.
The prior on each ratio is uniform on bounds that follow the data (the least-squares
value +- max(10, 100 standard errors)) unless given; ``-inf`` outside, never NaN.

Each log-posterior is JAX, ``jit(vmap(...))``, for ``emcee.EnsembleSampler(vectorize=True)``;
one compiled program serves all relations (the statistics are arguments). The sampler
run in chunks until every chain is ``min_tau_multiple`` autocorrelation times long (or
``max_steps``); the chains are written to disk after every chunk.
"""

from __future__ import annotations

from typing import Hashable, Literal, Mapping, NamedTuple

from dataclasses import dataclass, field

import numpy as np

from jaxhand import CouplingTable, coupling_table, jit, joint_index

from ._couplings_fit import CouplingFit, _check_postures, fit_couplings
from ._lockstep import convergence, run_ensembles

DEFAULT_STEPS = 500  # about 100 autocorrelation times of a 1-parameter DE ensemble (tau 4-8)
DEFAULT_MAX_STEPS = 20000


@dataclass
class CouplingPosterior:
    """emcee samples of the determined ratios; keys are ``(dependent, independent)`` pairs.

    ``undetermined`` maps the pairs the data cannot determine to the reason; they have no
    samples. ``least_squares`` is the ``CouplingFit`` the walkers started from.
    """

    pairs: list[tuple[str, str]]
    samples: np.ndarray  # (n_samples, n_relations) after burn-in and thinning
    chain: np.ndarray  # (steps, walkers, dim) full chains: per relation its ratio (then offset)
    tau: np.ndarray  # (dim,) integrated autocorrelation time of each parameter's chain, steps
    acceptance: float
    converged: bool
    ess: np.ndarray  # (dim,)
    paper: dict
    table_name: str
    steps: int
    walkers: int
    message: str
    undetermined: dict = field(default_factory=dict)
    least_squares: CouplingFit | None = None
    all_pairs: list = field(default_factory=list)  # every relation of the table, in order

    def _col(self, pair):
        return self.samples[:, self.pairs.index(pair)]

    @property
    def mean(self) -> dict:
        return {p: float(self._col(p).mean()) for p in self.pairs}

    @property
    def sd(self) -> dict:
        return {p: float(self._col(p).std(ddof=1)) for p in self.pairs}

    @property
    def interval(self) -> dict:
        """95 % central credible interval per relation."""
        return {p: tuple(float(v) for v in np.percentile(self._col(p), [2.5, 97.5])) for p in self.pairs}

    @property
    def ratio(self) -> dict:
        return self.mean

    def contradicts_paper(self) -> dict:
        return {p: (self.paper.get(p) is not None and not (self.interval[p][0] <= self.paper[p] <= self.interval[p][1]))
                for p in self.pairs}

    def table(self, base: CouplingTable | None = None) -> CouplingTable:
        """The table with the posterior means; undetermined relations keep ``base``'s ratios."""
        base = base or coupling_table(self.table_name)
        return base.with_ratios(self.mean, name=f"{self.table_name}-posterior")

    def summary(self) -> str:
        rows = [f"emcee: {len(self.pairs)} relations, each {self.walkers} walkers x {self.steps} steps, acceptance "
                f"{self.acceptance:.2f}, max tau {np.max(self.tau, initial=0):.1f} steps, "
                f"min ESS {np.min(self.ess, initial=np.inf):.0f}; {self.message}",
                f"{'relation':44s} {'mean':>7s} {'sd':>7s} {'95 % interval':>19s} {'paper':>7s}  data contradict it?"]
        iv, mean, sd, contra = self.interval, self.mean, self.sd, self.contradicts_paper()
        for p in self.all_pairs or self.pairs:
            paper = self.paper.get(p)
            ps = f"{paper:7.3f}" if paper is not None else "      -"
            if p in self.undetermined:
                rows.append(f"{p[0] + ' / ' + p[1]:44s} {'undetermined':>35s} {ps}  ({self.undetermined[p]})")
                continue
            rows.append(f"{p[0] + ' / ' + p[1]:44s} {mean[p]:7.3f} {sd[p]:7.3f} [{iv[p][0]:8.3f}, {iv[p][1]:8.3f}] {ps}  "
                        f"{'yes' if contra[p] else 'no'}")
        return "\n".join(rows)

    def to_dict(self) -> dict:
        iv, mean, sd, contra = self.interval, self.mean, self.sd, self.contradicts_paper()
        rels = []
        for p in self.all_pairs or self.pairs:
            if p in self.undetermined:
                rels.append({"dependent": p[0], "independent": p[1], "determined": False,
                             "reason": self.undetermined[p], "mean": None, "sd": None, "interval95": None,
                             "paper": self.paper.get(p), "contradicts_paper": None})
            else:
                rels.append({"dependent": p[0], "independent": p[1], "determined": True, "mean": mean[p], "sd": sd[p],
                             "interval95": list(iv[p]), "paper": self.paper.get(p), "contradicts_paper": contra[p]})
        return {"table": self.table_name, "walkers": self.walkers, "steps": self.steps,
                "acceptance_fraction": self.acceptance, "autocorr_time": self.tau.tolist(), "ess": self.ess.tolist(),
                "converged": self.converged, "message": self.message, "relations": rels,
                "undetermined": [{"dependent": p[0], "independent": p[1], "reason": r}
                                 for p, r in self.undetermined.items()]}


def _stats(x, y):
    return np.array([len(x), x.sum(), y.sum(), x @ x, y @ y, x @ y])


def _sufficient_stats(q, table, offset, method="auto", unmeasured=()):
    """Least-squares fits and, for the determined relations, their sufficient statistics
    ``(K, 6)`` and score autocorrelation times ``(K,)``."""
    ls = fit_couplings(q, table, offset=offset, method=method, unmeasured=unmeasured)
    stats, taus = [], []
    for rel in table:
        f = ls.fits[rel.pair]
        if not f.determined:
            continue
        x = q[:, joint_index(rel.independent)]
        y = q[:, joint_index(rel.dependent)]
        ok = np.isfinite(x) & np.isfinite(y)
        stats.append(_stats(x[ok], y[ok]))
        taus.append(f.tau)
    return np.array(stats).reshape(-1, 6), np.array(taus), ls


def _log_post_one(theta, stats, w, bounds, eiv, delta):
    """Log-posterior of one relation: ``theta`` = (ratio,) or (ratio, offset)."""
    import jax.numpy as jnp

    n, sx, sy, sxx, syy, sxy = (stats[i] for i in range(6))
    r = theta[0]
    o = theta[1] if theta.shape[0] > 1 else jnp.zeros_like(r)
    rss = syy - 2 * r * sxy - 2 * o * sy + r * r * sxx + 2 * r * o * sx + n * o * o
    inside = jnp.all((theta > bounds[:, 0]) & (theta < bounds[:, 1])) & (rss > 0)
    scale = jnp.where(eiv, delta + r * r, 1.0)
    lp = -w * jnp.log(jnp.maximum(rss / scale, 1e-300))
    return jnp.where(inside, lp, -jnp.inf)


_BATCHED = {}


def _batched_log_post():
    """``jit(vmap(vmap(log_post)))`` over relations and walkers: ``(n, K, d)`` parameters
    and per-relation constants -> ``(K, n)``; one program per relation count."""
    if "f" not in _BATCHED:
        import jax

        over_walkers = jax.vmap(_log_post_one, in_axes=(0, None, None, None, None, None))
        _BATCHED["f"] = jit(jax.vmap(over_walkers, in_axes=(1, 0, 0, 0, 0, None)))
    return _BATCHED["f"]


def block_log_posterior(stats, taus, offset: bool, ratio_bounds=(-5.0, 5.0), offset_bounds=(-1.0, 1.0), eiv=None,
                        delta: float = 1.0):
    """Per-relation log-posteriors of K relations, for ``run_ensembles``:
    ``coords (n, K d) -> (n, K)``, each relation's ``d`` parameters (its ratio, then its
    offset if fitted) consecutive. ``ratio_bounds``, ``offset_bounds``: a pair or
    ``(K, 2)``; ``eiv`` (K,) bool marks relations with noise in the independent joint
    too (orthogonal likelihood, ``RSS / (delta + r^2)``). All relations are one call."""
    import jax.numpy as jnp

    K = stats.shape[0]
    d = 2 if offset else 1
    rb = np.broadcast_to(np.asarray(ratio_bounds, float), (K, 2))
    ob = np.broadcast_to(np.asarray(offset_bounds, float), (K, 2))
    eiv = np.zeros(K, bool) if eiv is None else np.asarray(eiv, bool)
    f = _batched_log_post()
    w = stats[:, 0] / (2.0 * taus)
    bounds = np.stack([rb, ob], 1) if offset else rb[:, None]  # (K, d, 2)
    # the constants on the device once: emcee calls this every step, and converting them
    # per call cost more than the evaluation itself
    consts = tuple(jnp.asarray(v) for v in (np.asarray(stats, float), w, bounds, eiv)) + (float(delta),)

    def block_log_prob(coords):
        coords = np.atleast_2d(np.asarray(coords, float))
        return np.asarray(f(coords.reshape(len(coords), K, d), *consts)).T

    return block_log_prob


def make_log_posterior(stats, taus, offset: bool, ratio_bounds=(-5.0, 5.0), offset_bounds=(-1.0, 1.0), eiv=None,
                       delta: float = 1.0):
    """The joint log-posterior of the parameter vector (the K ratios, then the K offsets
    if fitted): the sum of ``block_log_posterior``'s terms (same arguments)."""
    K = stats.shape[0]
    blocks = block_log_posterior(stats, taus, offset, ratio_bounds, offset_bounds, eiv, delta)
    order = np.ravel([[k, K + k] if offset else [k] for k in range(K)])

    def log_prob(thetas):
        thetas = np.atleast_2d(np.asarray(thetas, float))
        return blocks(thetas[:, order]).sum(1)

    return log_prob


def _bounds(centre, se, given, what, name):
    """Prior bounds for one parameter: data-following by default; given ones must hold
    the least-squares value."""
    if given is None:
        half = max(10.0, 100.0 * se) if what == "ratio" else max(1.0, 100.0 * se)
        return (centre - half, centre + half)
    lo, hi = float(given[0]), float(given[1])
    if not lo < centre < hi:
        raise ValueError(f"{name}: its least-squares {what} {centre:.4g} lies outside the prior bounds "
                         f"({lo:g}, {hi:g}); widen them (or leave them to follow the data)")
    return (lo, hi)


class _GroupStart(NamedTuple):
    """One recording's determined relations, ready to sample."""

    rels: list
    stats: np.ndarray
    taus: np.ndarray
    ls: CouplingFit
    ratio_bounds: np.ndarray  # (K, 2)
    offset_bounds: np.ndarray  # (K, 2)
    eiv: list
    centre: np.ndarray  # (K d,)
    scale: np.ndarray
    names: list


def _group_start(q, table, offset, method, unmeasured, errors_in_variables, ratio_bounds, offset_bounds):
    stats, taus, ls = _sufficient_stats(q, table, offset, method, unmeasured)
    chained = set(table.dependents)
    rels = [r for r in table if ls.fits[r.pair].determined]
    names, rb, ob, eivs, centres, scales = [], [], [], [], [], []
    for rel in rels:
        fit = ls.fits[rel.pair]
        name = f"{rel.dependent} = r * {rel.independent}"
        names.append(name)
        eivs.append(errors_in_variables is True or (errors_in_variables == "auto" and rel.independent in chained))
        rb.append(_bounds(fit.ratio, fit.stderr, ratio_bounds, "ratio", name))
        centre, scale = [fit.ratio], [max(fit.stderr, 1e-6)]
        ob.append(_bounds(fit.offset, fit.offset_stderr, offset_bounds, "offset", name) if offset else (-1.0, 1.0))
        if offset:
            centre.append(fit.offset)
            scale.append(max(fit.offset_stderr, 1e-6))
        centres.append(centre)
        scales.append(scale)
    K = len(rels)
    return _GroupStart(rels, stats, taus, ls, np.reshape(rb, (K, 2)), np.reshape(ob, (K, 2)), eivs,
                       np.ravel(centres), np.ravel(scales), names)


def sample_couplings(postures, table: CouplingTable | str = "circular", *, walkers: int = 32,
                     steps: int = DEFAULT_STEPS, max_steps: int | None = DEFAULT_MAX_STEPS, seed: int = 0,
                     offset: bool = False, chain_path=None, progress: bool = False, min_tau_multiple: float = 50.0,
                     chunk: int = 1000, ratio_bounds=None, offset_bounds=None, errors_in_variables: Literal["auto"] | bool = "auto",
                     unmeasured=()) -> CouplingPosterior:
    """emcee posterior of every determinable ratio of ``table`` given ``postures (N, 24)`` radians.

    Each relation is its own ensemble of ``walkers`` (differential-evolution moves). Runs
    ``steps`` steps, then continues in chunks up to ``max_steps`` while a chain is shorter
    than ``min_tau_multiple`` autocorrelation times; reports whether it got there. Walkers
    start in a small ball around the least-squares optimum. ``ratio_bounds`` (a pair for
    every relation) replaces the data-following prior bounds; a relation whose
    least-squares value falls outside them is named in the error. With ``chain_path`` the
    chains so far are saved (``.npz``, no pickle) after every chunk. ``errors_in_variables``:
    ``"auto"`` uses the orthogonal likelihood for relations whose independent joint is
    itself driven by another relation (noisy), ``True`` for all. ``unmeasured``: joints
    filled by a rule (see ``fit_couplings``).

    Several recordings, each with its own posterior: ``sample_grouped_couplings``.
    """
    if isinstance(postures, Mapping):
        raise TypeError("sample_couplings takes one (N, 24) array; for {group: postures} (one posterior per group) "
                        "use sample_grouped_couplings")
    return _sample(postures, False, table, walkers, steps, max_steps, seed, offset, chain_path, progress,
                   min_tau_multiple, chunk, ratio_bounds, offset_bounds, errors_in_variables, unmeasured)[None]


def sample_grouped_couplings(postures_by_group: Mapping, table: CouplingTable | str = "circular", *, walkers: int = 32,
                             steps: int = DEFAULT_STEPS, max_steps: int | None = DEFAULT_MAX_STEPS, seed: int = 0,
                             offset: bool = False, chain_path=None, progress: bool = False,
                             min_tau_multiple: float = 50.0, chunk: int = 1000, ratio_bounds=None, offset_bounds=None,
                             errors_in_variables: Literal["auto"] | bool = "auto",
                             unmeasured=()) -> dict[Hashable, CouplingPosterior]:
    """``sample_couplings`` for each group of ``postures_by_group`` (``{group: (N_g, 24)}``
    radians: sessions, people): ``{group: CouplingPosterior}``, each converged or not on
    its own, all sampled in lockstep in one run, which costs about what one recording
    does. Nothing is pooled across groups (``sample_hierarchical`` does that)."""
    if not isinstance(postures_by_group, Mapping):
        raise TypeError("sample_grouped_couplings takes {group: (N_g, 24) postures}; for one array use "
                        "sample_couplings")
    return _sample(postures_by_group, True, table, walkers, steps, max_steps, seed, offset, chain_path, progress,
                   min_tau_multiple, chunk, ratio_bounds, offset_bounds, errors_in_variables, unmeasured)


def _sample(postures, grouped, table, walkers, steps, max_steps, seed, offset, chain_path, progress, min_tau_multiple,
            chunk, ratio_bounds, offset_bounds, errors_in_variables, unmeasured) -> dict:
    """The lockstep run of every relation of every group: ``{group: CouplingPosterior}``
    (the one group ``None`` when not ``grouped``)."""
    if isinstance(table, str):
        table = coupling_table(table)
    recordings = {g: _check_postures(v) for g, v in postures.items()} if grouped else {None: _check_postures(postures)}
    if not recordings:
        raise ValueError("postures is an empty mapping: give at least one group's recording")
    if errors_in_variables not in ("auto", True, False):
        raise ValueError("errors_in_variables must be 'auto', True or False")
    if walkers < 4:
        raise ValueError(f"{walkers} walkers are too few for an ensemble; use at least 4")
    method = {"auto": "auto", True: "deming", False: "ols"}[errors_in_variables]
    starts = {g: _group_start(q, table, offset, method, unmeasured, errors_in_variables, ratio_bounds, offset_bounds)
              for g, q in recordings.items()}
    empty = [g for g, st in starts.items() if not st.rels]
    if empty:
        where = "" if not grouped else f" of group {empty[0]!r}"
        raise ValueError(f"the data{where} determine no relation of the table: "
                         + "; ".join(f"{a} / {b}: {r}" for (a, b), r in starts[empty[0]].ls.undetermined.items())[:400])
    d = 2 if offset else 1
    st = list(starts.values())
    K = sum(len(s.rels) for s in st)
    block_log_prob = block_log_posterior(np.concatenate([s.stats for s in st]), np.concatenate([s.taus for s in st]),
                                         offset, ratio_bounds=np.concatenate([s.ratio_bounds for s in st]),
                                         offset_bounds=np.concatenate([s.offset_bounds for s in st]),
                                         eiv=sum((s.eiv for s in st), []))
    names = sum((s.names for s in st), [])
    centre, scale = np.concatenate([s.centre for s in st]), np.concatenate([s.scale for s in st])
    rng = np.random.default_rng(seed)
    p0 = centre + scale * rng.standard_normal((walkers, K * d))
    for _ in range(100):  # every walker starts inside the support
        bad = np.repeat(~np.isfinite(block_log_prob(p0)), d, axis=1)  # per walker and parameter
        if not bad.any():
            break
        redraw = centre + 0.1 * scale * rng.standard_normal((walkers, K * d))
        p0 = np.where(bad, redraw, p0)
    else:  # pragma: no cover - the bounds hold the optimum, so this cannot happen
        stuck = np.flatnonzero(bad.reshape(walkers, K, d).any((0, 2)))
        raise ValueError(f"{names[stuck[0]]}: could not start the walkers inside the prior support")
    meta = {"pairs": [list(r.pair) for s in st for r in s.rels], "table": table.name, "walkers": walkers, "seed": seed,
            "layout": "steps x walkers x parameters: per relation its ratio (then its offset, if fitted)"}
    if grouped:
        meta["groups"] = [str(g) for g, s in starts.items() for _ in s.rels]
    sampler, done, tau, _conv, flats, ess, acceptance, _msg = run_ensembles(
        block_log_prob, [p0[:, k * d:(k + 1) * d] for k in range(K)], seed, steps, max_steps, chunk, chain_path,
        meta, progress, min_tau_multiple)
    chain = sampler.get_chain()
    paper = {r.pair: (float(r.fraction) if r.fraction is not None else None) for r in table}
    out, k0 = {}, 0
    for g, s in starts.items():
        k1 = k0 + len(s.rels)
        cols = slice(k0 * d, k1 * d)
        m = min(len(fl) for fl in flats[k0:k1])
        ratios = np.column_stack([fl[:m, 0] for fl in flats[k0:k1]])
        converged, msg = convergence(done, tau[cols], min_tau_multiple)
        out[g] = CouplingPosterior([r.pair for r in s.rels], ratios, chain[:, :, cols], tau[cols],
                                   float(np.mean(acceptance[k0:k1])), converged, ess[cols], paper, table.name, done,
                                   walkers, msg, dict(s.ls.undetermined), s.ls, [r.pair for r in table])
        k0 = k1
    return out


# --- pooling across people --------------------------------------------------------------------

@dataclass
class HierarchicalPosterior:
    """Population ratios across groups (people), per relation.

    ``relations[pair]`` holds ``mu`` (population mean: value and 95 % interval), ``mu_sd``,
    ``tau`` (spread between people: value and interval), per-group ``users`` (shrunken
    posterior means, averaged over the conditional means given ``mu`` and ``tau``),
    ``users_interval``, ``users_least_squares`` (each group's own fit) and
    ``converged``; ``undetermined`` maps relations no group determines to the reason.
    """

    relations: dict
    undetermined: dict
    table_name: str
    groups: list
    paper: dict
    converged: bool
    message: str
    all_pairs: list = field(default_factory=list)

    def __getitem__(self, pair):
        return self.relations[pair]

    def __contains__(self, pair):
        return pair in self.relations

    @property
    def mean(self) -> dict:
        return {p: r["mu"][0] for p, r in self.relations.items()}

    def table(self, base: CouplingTable | None = None) -> CouplingTable:
        base = base or coupling_table(self.table_name)
        return base.with_ratios(self.mean, name=f"{self.table_name}-population")

    def to_dict(self) -> dict:
        rels = []
        for p in self.all_pairs or list(self.relations):
            paper = self.paper.get(p)
            if p in self.undetermined:
                rels.append({"dependent": p[0], "independent": p[1], "determined": False,
                             "reason": self.undetermined[p], "mean": None, "sd": None, "interval95": None,
                             "paper": paper, "contradicts_paper": None})
                continue
            r = self.relations[p]
            lo, hi = r["mu"][1]
            rels.append({"dependent": p[0], "independent": p[1], "determined": True, "mean": r["mu"][0],
                         "sd": r["mu_sd"], "interval95": [lo, hi], "paper": paper,
                         "contradicts_paper": None if paper is None else not lo <= paper <= hi,
                         "between_groups_sd": r["tau"][0], "between_groups_sd_interval95": list(r["tau"][1]),
                         "groups": {str(g): {"mean": r["users"][g], "interval95": list(r["users_interval"][g]),
                                             "least_squares": r["users_least_squares"][g]}
                                    for g in r["users"]},
                         "undetermined_groups": {str(g): why for g, why in r["undetermined_users"].items()}})
        return {"table": self.table_name, "pooling": "hierarchical", "groups": [str(g) for g in self.groups],
                "converged": self.converged, "message": self.message, "relations": rels,
                "undetermined": [{"dependent": p[0], "independent": p[1], "reason": r}
                                 for p, r in self.undetermined.items()]}

    def summary(self) -> str:
        rows = [f"population ratios over {len(self.groups)} groups (hierarchical: r_g ~ N(mu, sd^2)); {self.message}",
                f"{'relation':44s} {'mu':>7s} {'95 % interval':>19s} {'sd between':>10s} {'paper':>7s}  contradicts?"]
        for p in self.all_pairs or list(self.relations):
            paper = self.paper.get(p)
            ps = f"{paper:7.3f}" if paper is not None else "      -"
            if p in self.undetermined:
                rows.append(f"{p[0] + ' / ' + p[1]:44s} {'undetermined':>38s} {ps}  ({self.undetermined[p]})")
                continue
            r = self.relations[p]
            lo, hi = r["mu"][1]
            contra = "-" if paper is None else ("yes" if not lo <= paper <= hi else "no")
            rows.append(f"{p[0] + ' / ' + p[1]:44s} {r['mu'][0]:7.3f} [{lo:8.3f}, {hi:8.3f}] {r['tau'][0]:10.3f} "
                        f"{ps}  {contra}")
        return "\n".join(rows)


def _log_post_population(theta, r_hat, se2, bounds):
    """(mu, log sd) given group estimates: ``r_hat_g ~ N(mu, sd^2 + se_g^2)``; a uniform
    prior on mu and on sd (the Jacobian of log sd included)."""
    import jax.numpy as jnp

    mu, log_sd = theta[0], theta[1]
    v = jnp.exp(2 * log_sd) + se2
    ll = -0.5 * jnp.sum(jnp.log(v) + (r_hat - mu) ** 2 / v)
    inside = (mu > bounds[0]) & (mu < bounds[1]) & (log_sd > bounds[2]) & (log_sd < bounds[3])
    return jnp.where(inside, ll + log_sd, -jnp.inf)


def sample_hierarchical(postures_by_user: dict, table: CouplingTable | str, pairs=None, *, walkers=32, steps=2000,
                        max_steps: int | None = 20000, seed=0, offset: bool = False, unmeasured=(),
                        min_tau_multiple: float = 50.0) -> HierarchicalPosterior:
    """Population ratio with per-group ratios around it, for the relations of ``table``.

    Per relation: ``r_g ~ N(mu, sd^2)`` over groups ``g`` (people). Each group's own fit
    gives ``r_hat_g`` with its autocorrelation-aware standard error ``se_g`` (the
    likelihood of ``fit_couplings`` / ``sample_couplings`` is Gaussian in ``r_g`` to that
    order), so the ``r_g`` integrate out: ``r_hat_g ~ N(mu, sd^2 + se_g^2)``. emcee samples
    ``(mu, log sd)`` (uniform priors on ``mu`` and ``sd``), and each group's shrunken ratio
    is drawn from its Gaussian conditional. Groups in which a relation is undetermined
    are left out of that relation (and listed).
    """
    import jax
    import jax.numpy as jnp

    if isinstance(table, str):
        table = coupling_table(table)
    users = list(postures_by_user)
    if len(users) < 2:
        raise ValueError(f"pooling across groups needs at least 2 groups, got {len(users)}")
    rels = [r for r in table if pairs is None or r.pair in pairs]
    sub = CouplingTable(rels, table.name)
    fits = {u: fit_couplings(_check_postures(postures_by_user[u]), sub, offset=offset, unmeasured=unmeasured)
            for u in users}
    f = jit(jax.vmap(_log_post_population, in_axes=(0, None, None, None)))
    rng = np.random.default_rng(seed)
    args, p0s, keep, undetermined, per_rel = [], [], [], {}, {}
    for rel in rels:
        ok = [u for u in users if fits[u].fits[rel.pair].determined]
        why = {u: fits[u].fits[rel.pair].reason for u in users if u not in ok}
        if len(ok) < 2:
            undetermined[rel.pair] = (f"determined in {len(ok)} of {len(users)} groups: "
                                      + "; ".join(sorted({w for w in why.values()}))[:200])
            continue
        r_hat = np.array([fits[u].fits[rel.pair].ratio for u in ok])
        se = np.array([fits[u].fits[rel.pair].stderr for u in ok])
        spread = max(float(np.std(r_hat)), float(np.max(se)), 1e-3)
        bounds = np.array([r_hat.mean() - 100 * spread, r_hat.mean() + 100 * spread, np.log(spread) - 12,
                           np.log(spread) + np.log(100.0)])
        args.append((jnp.asarray(r_hat), jnp.asarray(se**2), jnp.asarray(bounds)))
        centre = np.array([r_hat.mean(), np.log(spread)])
        p0s.append(centre + np.array([spread / np.sqrt(len(ok)), 0.3]) * rng.standard_normal((walkers, 2)))
        keep.append(rel)
        per_rel[rel.pair] = (ok, r_hat, se, why)
    paper = {r.pair: (float(r.fraction) if r.fraction is not None else None) for r in rels}
    if not p0s:
        return HierarchicalPosterior({}, undetermined, table.name, users, paper, False,
                                     "no relation is determined in two groups", [r.pair for r in rels])

    def block_log_prob(coords):  # (n, 2 K): each relation's (mu, log sd)
        coords = np.asarray(coords, float)
        return np.column_stack([np.asarray(f(coords[:, 2 * k:2 * k + 2], *a)) for k, a in enumerate(args)])

    _sampler, done, tau, converged, flats, ess, _acc, msg = run_ensembles(
        block_log_prob, p0s, seed, steps, max_steps, 1000, None, {}, False, min_tau_multiple)
    out = {}
    for rel, flat in zip(keep, flats):
        ok, r_hat, se, why = per_rel[rel.pair]
        mu, sd = flat[:, 0], np.exp(flat[:, 1])
        # each group's ratio given (mu, sd): Gaussian, precision 1/sd^2 + 1/se^2
        prec = 1 / sd[:, None] ** 2 + 1 / se[None, :] ** 2
        mean = (mu[:, None] / sd[:, None] ** 2 + r_hat[None, :] / se[None, :] ** 2) / prec
        draws = mean + rng.standard_normal(mean.shape) / np.sqrt(prec)
        out[rel.pair] = {
            "mu": (float(mu.mean()), tuple(float(v) for v in np.percentile(mu, [2.5, 97.5]))),
            "mu_sd": float(mu.std(ddof=1)),
            "tau": (float(sd.mean()), tuple(float(v) for v in np.percentile(sd, [2.5, 97.5]))),
            # the posterior mean as the mean of the conditional means (Rao-Blackwell): the
            # draws' own noise would add Monte Carlo error of the size of the shrinkage itself
            "users": {u: float(mean[:, i].mean()) for i, u in enumerate(ok)},
            "users_interval": {u: tuple(float(v) for v in np.percentile(draws[:, i], [2.5, 97.5]))
                               for i, u in enumerate(ok)},
            "users_least_squares": {u: {"ratio": float(r_hat[i]), "stderr": float(se[i]),
                                        "interval95": list(fits[u].fits[rel.pair].interval)} for i, u in enumerate(ok)},
            "undetermined_users": why,
            "converged": converged,
        }
    return HierarchicalPosterior(out, undetermined, table.name, users, paper, converged, msg, [r.pair for r in rels])
