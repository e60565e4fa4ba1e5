"""emcee posterior over a calibrated hand (and glove), beside the Jacobian's standard errors.

The likelihood is the one ``calibrate_geometry`` minimised: its standardised residuals
(markers, pinch contacts, hand length, priors), ``log p = -0.5 * sum(r^2) / s2``, with
``s2`` the same reduced chi-square inflation the standard errors use (never below 1).
Lengths are uniform on ``(0.25, 4)`` times their starting value; ``-inf`` outside and
wherever the model gives a non-finite residual (never NaN). Only parameters the data
determine are sampled; the rest stay where the fit left them (their starting values).

With a near-Gaussian posterior, emcee's differential-evolution move (``DEMove``) mixes
about three times faster than the default stretch move in 19+ correlated dimensions.
Mixing in ``DESnookerMove`` (as emcee's docs suggest) gave spreads 10 % too narrow on a
19-dimensional Gaussian here (emcee 3.1.6), so it is left out; the test checks the
spread against a known Gaussian. Convergence is judged by the autocorrelation time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxhand import jit

from ._geometry_fit import GeometryFit
from ._lockstep import run_ensembles


@dataclass
class GeometryPosterior:
    """emcee samples of a calibration's parameters, in the fit's units (mm, %, counts)."""

    names: list[str]
    samples: np.ndarray  # (n_samples, dim) after burn-in and thinning
    chain: np.ndarray  # (steps, walkers, dim)
    tau: np.ndarray
    acceptance: float
    converged: bool
    ess: np.ndarray
    laplace_sd: dict  # the Jacobian's standard errors, for comparison
    optimum: dict  # the least-squares values
    steps: int
    walkers: int
    message: str

    @property
    def mean(self) -> dict:
        return dict(zip(self.names, self.samples.mean(0).tolist()))

    @property
    def sd(self) -> dict:
        return dict(zip(self.names, self.samples.std(0, ddof=1).tolist()))

    @property
    def interval(self) -> dict:
        """95 % central credible interval per parameter."""
        lo, hi = np.percentile(self.samples, [2.5, 97.5], axis=0)
        return {n: (float(a), float(b)) for n, a, b in zip(self.names, lo, hi)}

    def summary(self) -> str:
        rows = [f"emcee: {self.walkers} walkers x {self.steps} steps, acceptance {self.acceptance:.2f}, "
                f"max tau {np.max(self.tau):.1f} steps, min ESS {np.min(self.ess):.0f}; {self.message}",
                f"{'parameter':28s} {'optimum':>9s} {'mean':>9s} {'sd':>7s} {'Jacobian SE':>12s} {'95 % interval':>21s}"]
        iv, mean, sd = self.interval, self.mean, self.sd
        for n in self.names:
            rows.append(f"{n:28s} {self.optimum[n]:9.3f} {mean[n]:9.3f} {sd[n]:7.3f} {self.laplace_sd[n]:12.3f} "
                        f"[{iv[n][0]:9.3f}, {iv[n][1]:9.3f}]")
        return "\n".join(rows)

    def to_dict(self) -> dict:
        iv, mean, sd = self.interval, self.mean, self.sd
        return {"walkers": self.walkers, "steps": self.steps, "acceptance_fraction": self.acceptance,
                "autocorr_time": self.tau.tolist(), "ess": self.ess.tolist(), "converged": self.converged,
                "message": self.message,
                "parameters": [{"name": n, "optimum": self.optimum[n], "mean": mean[n], "sd": sd[n],
                                "jacobian_se": self.laplace_sd[n], "interval95": list(iv[n])} for n in self.names]}


def sample_geometry(fit: GeometryFit, *, walkers: int | None = None, steps: int = 2000, max_steps: int | None = None,
                    seed: int = 0, chain_path=None, progress: bool = False, min_tau_multiple: float = 50.0,
                    chunk: int = 500) -> GeometryPosterior:
    """emcee posterior of every determined parameter of ``fit`` (from ``calibrate_geometry``).

    ``walkers`` defaults to twice the dimension plus two. The chain runs ``steps``, then on
    in chunks up to ``max_steps`` while it is shorter than ``min_tau_multiple``
    autocorrelation times; with ``chain_path`` it is saved (``.npz``, no pickle) after
    every chunk. Seeded and reproducible.
    """
    import jax
    import jax.numpy as jnp

    prob = fit._problem
    if prob is None:
        raise ValueError("this GeometryFit carries no model to sample (it was not made by calibrate_geometry)")
    names = prob["names"]
    free = np.array([n not in fit.undetermined for n in names])
    if not free.any():
        raise ValueError("no parameter is determined by the data: nothing to sample")
    theta_hat = np.where(free, prob["theta"], prob["theta0"])
    dim = int(free.sum())
    walkers = walkers or 2 * dim + 2
    if walkers < 2 * dim:
        raise ValueError(f"{walkers} walkers are too few for {dim} parameters (emcee's ensemble moves need at "
                         f"least {2 * dim})")
    residuals, args = prob["residuals"], prob["args"]
    s2 = max(float(prob["chi2_red"]), 1.0)
    L0 = jnp.asarray(prob["theta0"][: prob["n_lengths"]])
    free_idx = jnp.asarray(np.flatnonzero(free))
    base = jnp.asarray(theta_hat)

    def log_post(x, data):
        theta = base.at[free_idx].set(x, unique_indices=True)
        r = residuals(theta, data)
        lp = -0.5 * jnp.sum(r * r) / s2
        ratio = theta[: L0.shape[0]] / L0
        inside = jnp.all((ratio > 0.25) & (ratio < 4.0))
        return jnp.where(inside & jnp.isfinite(lp), lp, -jnp.inf)

    # the data go in as an argument, not as constants baked into the compiled program
    batched = jit(jax.vmap(log_post, in_axes=(0, None)))

    def log_prob(xs):
        return np.asarray(batched(jnp.asarray(xs), args))

    cov = np.asarray(prob["cov"])[np.ix_(free, free)]
    rng = np.random.default_rng(seed)
    w, V = np.linalg.eigh((cov + cov.T) / 2)
    root = V * np.sqrt(np.maximum(w, 0.0))
    centre = theta_hat[free]
    p0 = centre + rng.standard_normal((walkers, dim)) @ root.T  # drawn from the Laplace approximation
    for _ in range(100):
        bad = ~np.isfinite(log_prob(p0))
        if not bad.any():
            break
        p0[bad] = centre + 0.05 * rng.standard_normal((int(bad.sum()), dim)) @ root.T
    else:
        raise ValueError("could not start the walkers where the posterior is finite")
    sampled = [n for n, f in zip(names, free) if f]
    meta = {"names": sampled, "walkers": walkers, "seed": seed}
    # the lengths are one block: differential evolution over all of them jointly
    sampler, done, tau, converged, (flat,), ess, acceptance, msg = run_ensembles(
        lambda xs: log_prob(xs)[:, None], [p0], seed, steps, max_steps, chunk, chain_path, meta, progress,
        min_tau_multiple)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return GeometryPosterior(sampled, flat, sampler.get_chain(), tau, float(np.mean(acceptance)),
                             converged, ess, dict(zip(sampled, se.tolist())), dict(zip(sampled, centre.tolist())),
                             done, walkers, msg)
