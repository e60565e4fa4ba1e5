"""Figures for fitted couplings: corner plots of the posterior and per-relation scatter plots."""

from __future__ import annotations

import numpy as np

from jaxhand import joint_index


def corner_plot(posterior, path, max_relations: int = 8):
    """Corner plot of up to ``max_relations`` ratios (the least certain first), paper values marked."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import corner
    import matplotlib.pyplot as plt

    sd = np.array([posterior.sd[p] / max(abs(posterior.mean[p]), 1e-9) for p in posterior.pairs])
    keep = np.argsort(-sd)[:max_relations]
    labels = [f"{posterior.pairs[i][0].replace('_flex', '').replace('_', ' ')}\n/ "
              f"{posterior.pairs[i][1].replace('_flex', '').replace('_', ' ')}" for i in keep]
    truths = [posterior.paper.get(posterior.pairs[i]) for i in keep]
    fig = corner.corner(posterior.samples[:, keep], labels=labels, truths=truths, truth_color="tab:red",
                        quantiles=[0.025, 0.5, 0.975], label_kwargs={"fontsize": 7})
    fig.suptitle("coupling ratios: posterior (paper's value in red)", fontsize=10)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def relation_scatter(q, fit, path, max_relations: int = 15):
    """Each relation's data (degrees) with the fitted line and its 95 % band."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    items = list(fit.fits.items())[:max_relations]
    cols = 5
    rows = int(np.ceil(len(items) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.0 * cols, 2.6 * rows), squeeze=False)
    for ax, ((dep, ind), f) in zip(axes.ravel(), items):
        x = np.degrees(q[:, joint_index(ind)])
        y = np.degrees(q[:, joint_index(dep)])
        step = max(1, len(x) // 2000)
        ax.plot(x[::step], y[::step], ".", ms=1.5, alpha=0.4, color="0.4")
        xs = np.linspace(np.nanmin(x), np.nanmax(x), 50)
        ax.plot(xs, f.ratio * xs + np.degrees(f.offset), color="tab:blue", lw=1.5, label=f"fit {f.ratio:.3f}")
        ax.fill_between(xs, f.interval[0] * xs + np.degrees(f.offset), f.interval[1] * xs + np.degrees(f.offset),
                        color="tab:blue", alpha=0.25)
        if f.paper is not None:
            ax.plot(xs, f.paper * xs, "--", color="tab:red", lw=1, label=f"paper {f.paper:.3f}")
        ax.set_xlabel(f"{ind} (deg)", fontsize=7)
        ax.set_ylabel(f"{dep} (deg)", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=6)
    for ax in axes.ravel()[len(items):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
