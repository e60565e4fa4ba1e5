"""Independent posteriors sampled in lockstep by one emcee sampler.

The coupling relations share no parameter (and the hierarchical fits none across
relations), so their posterior is a product of small blocks (1-2 parameters each). One
ensemble per block, each stepped by its own ``emcee.EnsembleSampler``, costs a sampler's
Python step and a log-posterior call per block and step: 15 relations took 15 times
one. ``BlockDEMove`` steps all blocks at once: per block, emcee's differential-evolution
proposal (``emcee.moves.DEMove``: red-blue halves, ``gamma0 = 2.38 / sqrt(2 d)`` for the
block's ``d``, the pair of complementary walkers drawn per walker and block) and a
Metropolis acceptance of its own. Blocks that are independent in the posterior are then
exactly K ensembles of the same walkers run side by side; the log-posterior of all of
them is one vectorised call per half-step.

``run_ensembles`` runs it in chunks until every chain is ``min_tau_multiple``
autocorrelation times long, saving the chains after each chunk.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable, Sequence

import numpy as np


class BlockDEMove:
    """An emcee move: differential evolution within each block of parameters, accepted
    per block (module docstring). ``block_log_prob(coords (n, D)) -> (n, K)`` gives each
    block's log-posterior; ``blocks``: the K blocks' column indices (a partition of the
    D columns). ``acceptance``: per block, the fraction of proposals accepted so far."""

    def __init__(self, block_log_prob: Callable, blocks: Sequence[Sequence[int]], sigma: float = 1e-5):
        self.block_log_prob = block_log_prob
        cols = np.concatenate([np.asarray(b, int) for b in blocks])
        if np.sort(cols).tolist() != list(range(len(cols))):
            raise ValueError("blocks must partition the parameter columns")
        self.block_of = np.empty(len(cols), int)
        for k, b in enumerate(blocks):
            self.block_of[np.asarray(b, int)] = k
        self.g0 = np.array([2.38 / np.sqrt(2 * len(b)) for b in blocks])
        self.sigma = sigma
        self.n_blocks = len(blocks)
        self._cached = None  # (coords, per-block log-posterior) of the last state returned
        self.proposed = 0
        self.accepted = np.zeros(self.n_blocks)

    @property
    def acceptance(self) -> np.ndarray:
        return self.accepted / max(self.proposed, 1)

    def tune(self, state, accepted):
        pass

    def _block_lp(self, coords):
        if self._cached is not None and np.array_equal(self._cached[0], coords):
            return self._cached[1].copy()
        return np.array(self.block_log_prob(coords), float).reshape(len(coords), self.n_blocks)

    def propose(self, model, state):
        from emcee.state import State

        coords = np.array(state.coords, float)
        nwalkers = len(coords)
        lp = self._block_lp(coords)
        accepted = np.zeros(nwalkers, bool)
        inds = np.arange(nwalkers) % 2
        model.random.shuffle(inds)
        rand = model.random
        for split in (0, 1):
            mine = inds == split
            s, c = coords[mine], coords[~mine]
            ns = len(s)
            # per walker and block: an ordered pair of distinct complementary walkers (uniform
            # over the pairs, as DEMove) and a stretch factor
            first = rand.randint(len(c), size=(ns, self.n_blocks))
            second = rand.randint(len(c) - 1, size=(ns, self.n_blocks))
            second += second >= first
            gamma = self.g0[None] * (1.0 + self.sigma * rand.randn(ns, self.n_blocks))
            b = self.block_of
            d = np.arange(coords.shape[1])[None]
            diff = c[second[:, b], d] - c[first[:, b], d]
            prop = s + gamma[:, b] * diff
            new_lp = np.asarray(self.block_log_prob(prop), float).reshape(ns, self.n_blocks)
            # a proposal outside the support (-inf) is never taken; the current values are finite
            take = new_lp - lp[mine] > np.log(rand.rand(ns, self.n_blocks))
            coords[mine] = np.where(take[:, b], prop, s)
            lp[mine] = np.where(take, new_lp, lp[mine])
            accepted[mine] = take.any(1)
            self.accepted += take.sum(0)
        self.proposed += nwalkers
        self._cached = (coords.copy(), lp.copy())
        return State(coords, log_prob=lp.sum(1), blobs=None, random_state=state.random_state), accepted


def convergence(done, tau, min_tau_multiple):
    """``(converged, message)`` for chains of ``done`` steps with autocorrelation times ``tau``."""
    converged = bool(np.all(done >= min_tau_multiple * tau))
    long = done / np.max(tau)
    msg = (f"converged: every chain is at least {long:.0f} autocorrelation times long" if converged else
           f"NOT converged: a chain is only {long:.0f} autocorrelation times long "
           f"(want {min_tau_multiple:.0f}); run longer")
    return converged, msg


def _save_chain(path, chain, meta):
    from jaxhand.io import atomic_output

    with atomic_output(Path(path), "wb") as fh:
        np.savez(fh, chain=chain, meta=np.array(json.dumps(meta)))


def run_ensembles(block_log_prob, p0s, seed, steps, max_steps, chunk, chain_path, meta, progress, min_tau_multiple):
    """Sample K independent blocks in lockstep (one ``emcee.EnsembleSampler``, moved by
    ``BlockDEMove``) until every chain is ``min_tau_multiple`` autocorrelation times long
    or ``max_steps`` is reached, saving the chains after each chunk.

    ``block_log_prob(coords (n, D)) -> (n, K)``; ``p0s``: per block its walkers' start
    ``(walkers, d_k)``, every block the same number of walkers, the blocks' columns
    consecutive in this order.

    Returns ``(sampler, steps done, tau (D,), converged, flat samples per block, ESS (D,),
    acceptance per block (K,), message)``.
    """
    import emcee

    walkers = p0s[0].shape[0]
    if any(p.shape[0] != walkers for p in p0s):
        raise ValueError("every block needs the same number of walkers")
    sizes = [p.shape[1] for p in p0s]
    edges = np.cumsum([0] + sizes)
    blocks = [list(range(edges[k], edges[k + 1])) for k in range(len(sizes))]
    move = BlockDEMove(block_log_prob, blocks)

    def total(coords):
        return np.asarray(block_log_prob(coords), float).reshape(len(coords), len(blocks)).sum(1)

    sampler = emcee.EnsembleSampler(walkers, int(edges[-1]), total, vectorize=True, moves=[(move, 1.0)])
    sampler.random_state = np.random.RandomState(seed).get_state()  # reproducible moves
    state = np.concatenate(p0s, axis=1)
    max_steps = max(max_steps or steps, steps)
    done = 0
    tau = np.full(int(edges[-1]), np.inf)
    while True:
        n = min(chunk, (steps if done < steps else max_steps) - done)
        if n <= 0:
            break
        # emcee's check that the walkers span all D dimensions does not apply: each block
        # is its own ensemble (each has more walkers than twice its size)
        state = sampler.run_mcmc(state, n, progress=progress, skip_initial_state_check=True)
        done += n
        if chain_path is not None:
            _save_chain(chain_path, sampler.get_chain(), {**meta, "steps": done})
        tau = sampler.get_autocorr_time(tol=0)
        if done >= steps and (np.all(done >= min_tau_multiple * tau) or done >= max_steps):
            break
    converged, msg = convergence(done, tau, min_tau_multiple)
    flats, ess = [], []
    for cols in blocks:
        t = tau[cols]
        burn = int(min(2 * np.max(t), done // 2))
        thin = max(1, int(np.min(t) / 2))
        flats.append(sampler.get_chain(discard=burn, thin=thin)[:, :, cols].reshape(-1, len(cols)))
        ess.append((done - burn) * walkers / t)
    return sampler, done, tau, converged, flats, np.concatenate(ess), move.acceptance, msg
