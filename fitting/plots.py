"""Figures for fitted couplings: corner plots of the posterior and per-relation scatter plots."""

from __future__ import annotations

import numpy as np

from jaxhand import joint_index
from jaxhand.io import save_figure


def corner_plot(posterior, path, max_relations: int = 8):
    """Corner plot of up to ``max_relations`` ratios (the least certain first), paper values marked."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import corner
    import matplotlib.pyplot as plt

    if not posterior.pairs:
        return None
    sd = np.array([posterior.sd[p] / max(abs(posterior.mean[p]), 1e-9) for p in posterior.pairs])
    keep = np.argsort(-sd)[:max_relations]
    labels = [f"{posterior.pairs[i][0].replace('_flex', '').replace('_', ' ')}\n/ "
              f"{posterior.pairs[i][1].replace('_flex', '').replace('_', ' ')}" for i in keep]
    truths = [posterior.paper.get(posterior.pairs[i]) for i in keep]
    fig = corner.corner(posterior.samples[:, keep], labels=labels, truths=truths, truth_color="tab:red",
                        quantiles=[0.025, 0.5, 0.975], label_kwargs={"fontsize": 7})
    fig.suptitle("coupling ratios: posterior (paper's value in red)", fontsize=10)
    save_figure(fig, path, dpi=90)
    plt.close(fig)
    return path


def relation_scatter(q, fit, path, max_relations: int = 15, groups=None, population=None):
    """Each relation's data (degrees) with the fitted line and its 95 % band; with
    ``groups`` (``(N,)`` labels) each group in its own colour with its own least-squares
    line, and with ``population`` (a ``HierarchicalPosterior``) the population line.
    Undetermined relations are drawn with their reason instead of a line."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from ._couplings_fit import fit_couplings

    items = list(fit.fits.items())[:max_relations]
    cols = 5
    rows = int(np.ceil(len(items) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.0 * cols, 2.6 * rows), squeeze=False)
    labels = list(dict.fromkeys(np.asarray(groups).tolist())) if groups is not None else []
    colours = plt.cm.tab10(np.linspace(0, 1, 10))
    per_group = {}
    if labels:
        from jaxhand import CouplingTable, Relation

        sub = CouplingTable([Relation(d, i, 1.0) for (d, i) in fit.fits], fit.table_name)
        for g in labels:
            try:
                per_group[g] = fit_couplings(q[np.asarray(groups) == g], sub, offset=False)
            except ValueError:
                per_group[g] = None
    for ax, ((dep, ind), f) in zip(axes.ravel(), items):
        x = np.degrees(q[:, joint_index(ind)])
        y = np.degrees(q[:, joint_index(dep)])
        step = max(1, len(x) // 3000)
        xs = np.linspace(np.nanmin(x), np.nanmax(x), 50)
        if labels:
            g_arr = np.asarray(groups)
            for c, g in enumerate(labels):
                m = (g_arr == g)
                ax.plot(x[m][::step], y[m][::step], ".", ms=1.2, alpha=0.3, color=colours[c % 10])
                gf = per_group.get(g)
                if gf is not None and gf.fits[(dep, ind)].determined:
                    ax.plot(xs, gf.fits[(dep, ind)].ratio * xs, lw=0.9, color=colours[c % 10])
        else:
            ax.plot(x[::step], y[::step], ".", ms=1.5, alpha=0.4, color="0.4")
        if not f.determined:
            ax.set_title(f"undetermined: {f.reason[:40]}", fontsize=6)
        elif population is not None and (dep, ind) in population:
            mu, (lo, hi) = population[(dep, ind)]["mu"]
            ax.plot(xs, mu * xs, color="k", lw=1.8, label=f"population {mu:.3f}")
            ax.fill_between(xs, lo * xs, hi * xs, color="k", alpha=0.15)
        else:
            ax.plot(xs, f.ratio * xs + np.degrees(f.offset), color="tab:blue", lw=1.5, label=f"fit {f.ratio:.3f}")
            ax.fill_between(xs, f.interval[0] * xs + np.degrees(f.offset), f.interval[1] * xs + np.degrees(f.offset),
                            color="tab:blue", alpha=0.25)
        if f.paper is not None:
            ax.plot(xs, f.paper * xs, "--", color="tab:red", lw=1, label=f"paper {f.paper:.3f}")
        ax.set_xlabel(f"{ind} (deg)", fontsize=7)
        ax.set_ylabel(f"{dep} (deg)", fontsize=7)
        lo, hi = np.nanpercentile(y, [0.5, 99.5])
        pad = 0.25 * max(hi - lo, 1.0)
        ax.set_ylim(lo - pad, hi + pad)  # the data set the scale, not lines extrapolated past it
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=6)
    for ax in axes.ravel()[len(items):]:
        ax.axis("off")
    if labels:
        fig.suptitle("coloured: one group each, with its own least-squares line; black: population; "
                     "red dashed: paper", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=90)
    plt.close(fig)
    return path


def error_versus_k_plot(fit, path):
    """Held-out Table VI index of fitted descriptions versus k (a ``DescriptionFit``), with
    the paper's 9- and 6-DoF descriptions on the same data and its published values."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ks = [c["k"] for c in fit.curve]
    ax.plot(ks, [c["error_percent"] for c in fit.curve], "o-", color="tab:blue",
            label=f"fitted maps, held out by {fit.cross_validated_by}")
    for name, pt in fit.paper_points.items():
        ax.plot(pt["k"], pt["percent"], "s", color="tab:red", ms=7)
        ax.annotate(f"paper {name}\n(reading joints) {pt['percent']:.0f} %", (pt["k"], pt["percent"]), fontsize=7,
                    xytext=(6, 0), textcoords="offset points")
        ax.plot(pt["k"], pt["lstsq_percent"], "D", color="tab:orange", ms=6)
        ax.plot(pt["k"], pt["paper_table_vi_percent"], "*", color="k", ms=10)
    ax.plot([], [], "s", color="tab:red", label="paper's description on these data, reading the joints")
    ax.plot([], [], "D", color="tab:orange", label="paper's description, least-squares projection")
    ax.plot([], [], "*", color="k", label="paper's Table VI (its own data)")
    ax.axvline(fit.k, color="0.6", lw=0.8, ls=":")
    ax.set_yscale("log")
    ax.set_xlabel("independent joints k")
    ax.set_ylabel("fingertip error index (% of finger length)")
    ax.set_title(f"reconstruction error versus k ({fit.frames} frames)", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)
    plt.close(fig)
    return path
