"""emcee posterior of coupling ratios, with honest uncertainty.

Model per relation k: ``y = r_k x (+ o_k) + e``, ``e ~ N(0, s_k^2)``, with ``s_k``
marginalised under a Jeffreys prior, which leaves
``log p(r_k | data) = -(n_k / (2 tau_k)) log RSS_k(r_k)``. ``RSS`` is a quadratic in the
parameters with sufficient statistics, so one evaluation costs O(relations), not O(frames).
``tau_k``, the integrated autocorrelation time of the least-squares residuals, tempers the
likelihood so that autocorrelated time series do not give overconfident intervals.
Uniform prior on each ratio in ``ratio_bounds``; ``-inf`` outside (never NaN).

The log-posterior is JAX, ``jit(vmap(...))``, for ``emcee.EnsembleSampler(vectorize=True)``.
The sampler runs in chunks until the chain is ``min_tau_multiple`` autocorrelation
times long (or ``max_steps``); the chain is written to disk after every chunk.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxhand import CouplingTable, coupling_table, joint_index

from ._couplings_fit import fit_couplings


@dataclass
class CouplingPosterior:
    """emcee samples of the ratios; keys are ``(dependent, independent)`` pairs."""

    pairs: list[tuple[str, str]]
    samples: np.ndarray  # (n_samples, n_relations) after burn-in and thinning
    chain: np.ndarray  # (steps, walkers, dim) full chain
    tau: np.ndarray  # (dim,) integrated autocorrelation time of the chain, steps
    acceptance: float
    converged: bool
    ess: np.ndarray  # (dim,)
    paper: dict
    table_name: str
    steps: int
    walkers: int
    message: str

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
        base = base or coupling_table(self.table_name)
        return base.with_ratios(self.mean, name=f"{self.table_name}-posterior")

    def summary(self) -> str:
        rows = [f"emcee: {self.walkers} walkers x {self.steps} steps, acceptance {self.acceptance:.2f}, "
                f"max tau {np.max(self.tau):.1f} steps, min ESS {np.min(self.ess):.0f}; {self.message}",
                f"{'relation':44s} {'mean':>7s} {'sd':>7s} {'95 % interval':>19s} {'paper':>7s}  data contradict it?"]
        iv, mean, sd, contra = self.interval, self.mean, self.sd, self.contradicts_paper()
        for p in self.pairs:
            paper = self.paper.get(p)
            ps = f"{paper:7.3f}" if paper is not None else "      -"
            rows.append(f"{p[0] + ' / ' + p[1]:44s} {mean[p]:7.3f} {sd[p]:7.3f} [{iv[p][0]:8.3f}, {iv[p][1]:8.3f}] {ps}  "
                        f"{'yes' if contra[p] else 'no'}")
        return "\n".join(rows)

    def to_dict(self) -> dict:
        iv, mean, sd, contra = self.interval, self.mean, self.sd, self.contradicts_paper()
        return {"table": self.table_name, "walkers": self.walkers, "steps": self.steps,
                "acceptance_fraction": self.acceptance, "autocorr_time": self.tau.tolist(), "ess": self.ess.tolist(),
                "converged": self.converged, "message": self.message,
                "relations": [{"dependent": p[0], "independent": p[1], "mean": mean[p], "sd": sd[p],
                               "interval95": list(iv[p]), "paper": self.paper.get(p), "contradicts_paper": contra[p]}
                              for p in self.pairs]}


def _sufficient_stats(q, table, offset, method="auto"):
    stats, taus = [], []
    ls = fit_couplings(q, table, offset=offset, method=method)
    for rel in table:
        x = q[:, joint_index(rel.independent)]
        y = q[:, joint_index(rel.dependent)]
        ok = np.isfinite(x) & np.isfinite(y)
        x, y = x[ok], y[ok]
        f = ls.fits[rel.pair]
        taus.append(f.tau)  # of the least-squares residuals, computed by fit_couplings
        stats.append([len(x), x.sum(), y.sum(), x @ x, y @ y, x @ y])
    return np.array(stats), np.array(taus), ls


def make_log_posterior(stats, taus, offset: bool, ratio_bounds=(-5.0, 5.0), offset_bounds=(-1.0, 1.0), eiv=None,
                       delta: float = 1.0):
    """JAX log-posterior of the parameter vector (ratios, then offsets if fitted).

    ``eiv`` (K,) bool marks relations with noise in the independent joint too: their
    likelihood is the orthogonal (Deming) profile, ``RSS / (delta + r^2)``.
    """
    import jax
    import jax.numpy as jnp

    n, sx, sy, sxx, syy, sxy = (jnp.asarray(stats[:, i]) for i in range(6))
    w = jnp.asarray(n / (2.0 * taus))
    K = stats.shape[0]
    eiv = jnp.zeros(K, bool) if eiv is None else jnp.asarray(eiv, bool)

    def log_post(theta):
        r = theta[:K]
        o = theta[K:] if offset else jnp.zeros_like(r)
        rss = syy - 2 * r * sxy - 2 * o * sy + r * r * sxx + 2 * r * o * sx + n * o * o
        inside = jnp.all((r > ratio_bounds[0]) & (r < ratio_bounds[1]))
        if offset:
            inside = inside & jnp.all((o > offset_bounds[0]) & (o < offset_bounds[1]))
        scale = jnp.where(eiv, delta + r * r, 1.0)
        lp = -jnp.sum(w * jnp.log(jnp.maximum(rss / scale, 1e-300)))
        return jnp.where(inside & jnp.all(rss > 0), lp, -jnp.inf)

    batched = jax.jit(jax.vmap(log_post))
    return lambda thetas: np.asarray(batched(jnp.asarray(thetas)))


def _save_chain(path, chain, meta):
    path = Path(path)
    tmp = path.with_name(path.name + ".part.npz")
    np.savez(tmp, chain=chain, meta=np.array(json.dumps(meta)))
    os.replace(tmp, path)


def run_ensemble(log_prob, p0, moves, seed, steps, max_steps, chunk, chain_path, meta, progress, min_tau_multiple):
    """Run emcee (``vectorize=True``) in chunks until the chain is ``min_tau_multiple``
    autocorrelation times long or ``max_steps`` is reached, saving the chain after each
    chunk. Returns ``(sampler, steps done, tau, converged, flat samples, ESS, message)``."""
    import emcee

    walkers, dim = p0.shape
    sampler = emcee.EnsembleSampler(walkers, dim, log_prob, vectorize=True, moves=moves)
    sampler.random_state = np.random.RandomState(seed).get_state()  # reproducible moves
    max_steps = max(max_steps or steps, steps)
    state = p0
    done = 0
    tau = np.full(dim, np.inf)
    while True:
        n = min(chunk, (steps if done < steps else max_steps) - done)
        if n <= 0:
            break
        state = sampler.run_mcmc(state, n, progress=progress, skip_initial_state_check=done > 0)
        done += n
        if chain_path is not None:
            _save_chain(chain_path, sampler.get_chain(), {**meta, "steps": done})
        tau = sampler.get_autocorr_time(tol=0)
        if done >= steps and (np.all(done >= min_tau_multiple * tau) or done >= max_steps):
            break
    converged = bool(np.all(done >= min_tau_multiple * tau))
    burn = int(min(2 * np.max(tau), done // 2))
    thin = max(1, int(np.min(tau) / 2))
    flat = sampler.get_chain(discard=burn, thin=thin, flat=True)
    ess = (done - burn) * walkers / tau
    msg = (f"converged: chain is {done / np.max(tau):.0f} autocorrelation times long" if converged else
           f"NOT converged: chain is only {done / np.max(tau):.0f} autocorrelation times long "
           f"(want {min_tau_multiple:.0f}); run longer")
    return sampler, done, tau, converged, flat, ess, msg


def sample_couplings(postures, table: CouplingTable | str = "circular", *, walkers: int = 32, steps: int = 5000,
                     max_steps: int | None = None, seed: int = 0, offset: bool = False, chain_path=None,
                     progress: bool = False, min_tau_multiple: float = 50.0, chunk: int = 1000,
                     ratio_bounds=(-5.0, 5.0), errors_in_variables="auto") -> CouplingPosterior:
    """emcee posterior of every ratio of ``table`` given ``postures (N, 24)`` radians.

    Runs ``steps`` steps, then continues in chunks up to ``max_steps`` (default ``steps``)
    while the chain is shorter than ``min_tau_multiple`` autocorrelation times; reports
    whether it got there. Walkers start in a small ball around the least-squares optimum.
    With ``chain_path`` the chain so far is saved (``.npz``, no pickle) after every chunk.
    ``errors_in_variables``: ``"auto"`` uses the orthogonal likelihood for relations whose
    independent joint is itself driven by another relation (noisy), ``True`` for all.
    """
    import emcee

    if isinstance(table, str):
        table = coupling_table(table)
    q = np.asarray(postures, float)
    if errors_in_variables not in ("auto", True, False):
        raise ValueError("errors_in_variables must be 'auto', True or False")
    stats, taus, ls = _sufficient_stats(q, table, offset,
                                        {"auto": "auto", True: "deming", False: "ols"}[errors_in_variables])
    K = len(table)
    chained = set(table.dependents)
    eiv = np.array([errors_in_variables is True or (errors_in_variables == "auto" and r.independent in chained)
                    for r in table])
    dim = K * (2 if offset else 1)
    if walkers < dim + 1:
        raise ValueError(f"{walkers} walkers cannot span {dim} parameters; use at least {dim + 2}")
    for k, rel in enumerate(table):
        f = ls.fits[rel.pair]
        if f.residual_sd_deg < 1e-9:
            raise ValueError(f"{rel.dependent} = r * {rel.independent}: the data follow it exactly (zero residual), "
                             "so it is fixed by construction (e.g. a glove rule), not measured; leave it out")
    log_prob = make_log_posterior(stats, taus, offset, ratio_bounds, eiv=eiv)
    rng = np.random.default_rng(seed)
    centre = np.array([ls.fits[r.pair].ratio for r in table] + ([ls.fits[r.pair].offset for r in table] if offset else []))
    scale = np.array([max(ls.fits[r.pair].stderr, 1e-6) for r in table] * (2 if offset else 1))
    p0 = centre + scale * rng.standard_normal((walkers, dim))
    for _ in range(100):  # every walker starts inside the support
        bad = ~np.isfinite(log_prob(p0))
        if not bad.any():
            break
        p0[bad] = centre + 0.1 * scale * rng.standard_normal((int(bad.sum()), dim))
    else:
        raise ValueError("could not start the walkers inside the prior support; check ratio_bounds")
    moves = None
    move_note = ""
    if walkers < 2 * dim:
        # emcee's ensemble moves need 2 x dim walkers; with fewer, a Gaussian Metropolis move
        # scaled from the least-squares errors (the relations are independent given the data,
        # so the posterior is close to Gaussian with a diagonal covariance)
        moves = emcee.moves.GaussianMove(np.diag((2.38**2 / dim) * scale**2))
        move_note = f"; {walkers} walkers < 2 x {dim} parameters: Gaussian Metropolis moves"
    meta = {"pairs": [list(r.pair) for r in table], "table": table.name, "walkers": walkers, "seed": seed}
    run = run_ensemble(log_prob, p0, moves, seed, steps, max_steps, chunk, chain_path, meta, progress,
                       min_tau_multiple)
    sampler, done, tau, converged, flat, ess, msg = run
    msg += move_note
    paper = {r.pair: (float(r.fraction) if r.fraction is not None else None) for r in table}
    return CouplingPosterior([r.pair for r in table], flat[:, :K], sampler.get_chain(), tau,
                             float(np.mean(sampler.acceptance_fraction)), converged, ess, paper, table.name, done,
                             walkers, msg)


def sample_hierarchical(postures_by_user: dict, table: CouplingTable | str, pairs=None, *, walkers=64, steps=4000,
                        seed=0) -> dict:
    """Population ratio with per-user ratios around it, for chosen relations.

    For each relation: ``r_u ~ N(mu, tau^2)``, the per-user likelihoods as in
    ``sample_couplings``; parameters ``(mu, log tau, r_1..r_U)``. Returns per relation the
    posterior of ``mu`` and ``tau`` and of each user's ratio.
    """
    import emcee
    import jax
    import jax.numpy as jnp

    if isinstance(table, str):
        table = coupling_table(table)
    users = list(postures_by_user)
    rels = [r for r in table if pairs is None or r.pair in pairs]
    out = {}
    rng = np.random.default_rng(seed)
    for rel in rels:
        sub = CouplingTable([rel], table.name)
        st, ta = [], []
        for u in users:
            s, t, _ = _sufficient_stats(np.asarray(postures_by_user[u], float), sub, False)
            st.append(s[0])
            ta.append(t[0])
        st, ta = np.array(st), np.array(ta)
        n, sx, sy, sxx, syy, sxy = (jnp.asarray(st[:, i]) for i in range(6))
        w = jnp.asarray(st[:, 0] / (2 * ta))
        U = len(users)

        def log_post(theta):
            mu, log_tau, r = theta[0], theta[1], theta[2:]
            tau = jnp.exp(log_tau)
            rss = syy - 2 * r * sxy + r * r * sxx
            ll = -jnp.sum(w * jnp.log(jnp.maximum(rss, 1e-300)))
            lp_r = -0.5 * jnp.sum(((r - mu) / tau) ** 2) - U * log_tau
            inside = (jnp.abs(mu) < 5) & (log_tau > -8) & (log_tau < 2) & jnp.all(rss > 0)
            return jnp.where(inside, ll + lp_r, -jnp.inf)

        f = jax.jit(jax.vmap(log_post))
        r0 = st[:, 5] / st[:, 3]
        centre = np.concatenate([[r0.mean(), np.log(max(r0.std(), 0.02))], r0])
        p0 = centre + 0.01 * rng.standard_normal((walkers, U + 2))
        sampler = emcee.EnsembleSampler(walkers, U + 2, lambda t: np.asarray(f(jnp.asarray(t))), vectorize=True)
        sampler.random_state = np.random.RandomState(seed).get_state()
        sampler.run_mcmc(p0, steps)
        tau_c = sampler.get_autocorr_time(tol=0)
        flat = sampler.get_chain(discard=int(min(2 * tau_c.max(), steps // 2)), flat=True)
        out[rel.pair] = {"mu": (float(flat[:, 0].mean()), tuple(np.percentile(flat[:, 0], [2.5, 97.5]))),
                         "tau": (float(np.exp(flat[:, 1]).mean()), tuple(np.exp(np.percentile(flat[:, 1], [2.5, 97.5])))),
                         "users": {u: float(flat[:, 2 + k].mean()) for k, u in enumerate(users)},
                         "converged": bool(np.all(steps >= 50 * tau_c))}
    return out
