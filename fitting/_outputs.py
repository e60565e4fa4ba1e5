"""The files a fit writes beside its main output, and the output policy for all of them."""

from __future__ import annotations

from pathlib import Path

from jaxhand.io import check_output


def beside(output, suffix: str) -> Path:
    """The file written beside ``output`` with ``suffix`` (``c.json`` -> ``c.tables.md``)."""
    base = Path(output).with_suffix("")
    return base.with_name(base.name + suffix)


def check_outputs(paths, force: bool, inputs=()) -> None:
    """The output policy (``jaxhand.io.check_output``) for every path given (``None``: no
    such output), before any work starts."""
    for p in paths:
        if p is not None:
            check_output(p, force=force, inputs=[i for i in inputs if i is not None])
