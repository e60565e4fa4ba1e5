"""Tables in the shape of the paper's, for a researcher to put in a paper.

``coupling_tables`` gives Tables IV/V in kind: each relation, the paper's ratio, the
data's (posterior mean), its 95 % interval, and whether the data contradict the paper.
``DescriptionFit.report`` gives Table VI in kind.
"""

from __future__ import annotations

TABLE_NUMBER = {"circular": "IV", "prismatic": "V"}


def _name(joint: str) -> str:
    return joint.replace("_flex", "").replace("_", " ")


def coupling_tables(posterior, least_squares, grasp: str, by: str | None = None) -> str:
    """Markdown: Table IV (circular) or V (prismatic) with the data's ratios beside the paper's.

    ``posterior`` is a ``CouplingPosterior`` or, pooled across groups, a
    ``HierarchicalPosterior``; ``least_squares`` the ``CouplingFit`` of all frames.
    """
    d = posterior.to_dict()
    pooled = d.get("pooling") == "hierarchical"
    what = (f"population mean over {len(d['groups'])} {by or 'group'}s (hierarchical), 95 % interval"
            if pooled else "posterior mean, 95 % credible interval (autocorrelation-aware)")
    rows = [f"# Table {TABLE_NUMBER.get(grasp, '')} ({grasp} grasp): coupling ratios, paper against data",
            "", f"dependent = ratio x independent; data: {what}. {d['message']}.", "",
            "| dependent | independent | paper | data | 95 % interval | " + ("between-group sd | " if pooled else "")
            + "n_eff | data contradict the paper? |",
            "|---|---|---|---|---|" + ("---|" if pooled else "") + "---|---|"]
    for r in d["relations"]:
        paper = f"{r['paper']:.3f}" if r["paper"] is not None else "-"
        ls = least_squares.fits.get((r["dependent"], r["independent"]))
        n_eff = f"{ls.n_eff:.0f}" if ls is not None and ls.determined else "-"
        if not r["determined"]:
            rows.append(f"| {_name(r['dependent'])} | {_name(r['independent'])} | {paper} | undetermined | "
                        f"{r['reason']} | " + ("- | " if pooled else "") + f"{n_eff} | - |")
            continue
        lo, hi = r["interval95"]
        verdict = "-" if r["contradicts_paper"] is None else ("**yes**" if r["contradicts_paper"] else "no")
        rows.append(f"| {_name(r['dependent'])} | {_name(r['independent'])} | {paper} | {r['mean']:.3f} | "
                    f"[{lo:.3f}, {hi:.3f}] | " + (f"{r['between_groups_sd']:.3f} | " if pooled else "")
                    + f"{n_eff} | {verdict} |")
    if least_squares.out_of_range:
        rows += ["", f"Frames outside the active Table III range (of {least_squares.frames}): "
                 + ", ".join(f"{j} {n}" for j, n in least_squares.out_of_range.items()) + "."]
    return "\n".join(rows) + "\n"
