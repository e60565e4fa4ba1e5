"""Layers that hold: no import cycles among the modules of jaxhand, fitting and data_synth
(imports inside functions count too), and jaxhand imports neither of the others outside
its CLI and demo."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("jaxhand", "fitting", "data_synth")


def _modules():
    mods = {}
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            parts = p.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            mods[name] = p
    return mods


def import_graph():
    """``{module: {modules it imports}}``: ``from X import a`` is an edge to ``X.a`` when that
    is a module, else to ``X``; an edge from a package to its own submodules (re-exports)
    is kept, one from a submodule to its parent package's ``__init__`` too."""
    mods = _modules()
    graph = {m: set() for m in mods}
    for m, p in mods.items():
        package = m if p.name == "__init__.py" else m.rpartition(".")[0]
        for node in ast.walk(ast.parse(p.read_text())):
            targets = []
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    src = ".".join(base + ([node.module] if node.module else []))
                else:
                    src = node.module or ""
                for a in node.names:
                    targets.append(f"{src}.{a.name}" if f"{src}.{a.name}" in mods else src)
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            graph[m] |= {t for t in targets if t in mods and t != m}
    return graph


def test_no_import_cycles():
    graph = import_graph()
    cycles = []

    def visit(u, stack, done):
        stack.append(u)
        for v in sorted(graph[u]):
            if v in stack:
                cycles.append(stack[stack.index(v):] + [v])
            elif v not in done:
                visit(v, stack, done)
        stack.pop()
        done.add(u)

    done = set()
    for m in sorted(graph):
        if m not in done:
            visit(m, [], done)
    # a package importing its submodules (to re-export them) and a submodule importing a
    # sibling through the package are the same edge seen twice; the rest are real cycles
    real = [c for c in cycles if not (len(c) == 3 and (c[1].startswith(c[0] + ".") or c[0].startswith(c[1] + ".")))]
    assert not real, "import cycles: " + "; ".join(" -> ".join(c) for c in real)


def test_jaxhand_imports_neither_fitting_nor_data_synth_outside_the_cli():
    graph = import_graph()
    bad = sorted((m, t) for m, ts in graph.items() if m.startswith("jaxhand") and m not in ("jaxhand.cli", "jaxhand._demo")
                 for t in ts if t.split(".")[0] in ("fitting", "data_synth"))
    assert not bad, bad


def test_packages_use_each_others_public_names_only():
    """fitting and data_synth reach jaxhand through its public API (no ``jaxhand._x`` or
    ``jaxhand.glove._x`` module), and jaxhand's CLI and demo reach fitting the same way."""
    bad = []
    for pkg, other in (("fitting", "jaxhand"), ("data_synth", "jaxhand"), ("jaxhand", "fitting"),
                       ("jaxhand", "data_synth")):
        for p in (ROOT / pkg).rglob("*.py"):
            for node in ast.walk(ast.parse(p.read_text())):
                names = ([node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else
                         [a.name for a in node.names] if isinstance(node, ast.Import) else [])
                for n in names:
                    parts = n.split(".")
                    if parts[0] == other and any(x.startswith("_") for x in parts[1:]):
                        bad.append(f"{p.relative_to(ROOT)}: {n}")
    assert not bad, bad


NAMESPACES = ("jaxhand", "jaxhand.io", "jaxhand.glove", "fitting", "data_synth")


def _documented_names():
    """``{namespace: {names}}`` from docs/api.md: the backticked names that open each
    ``- `` line (a line may list several before its colon), under ``## `namespace` ``."""
    import re

    out, current = {}, None
    for line in (ROOT / "docs" / "api.md").read_text().splitlines():
        m = re.match(r"## `([\w.]+)`", line)
        if m:
            current = out.setdefault(m.group(1), set())
        elif line.startswith("- `") and current is not None:
            head, sep, text = line[2:].partition(": ")
            assert sep and text.strip(), f"api.md: {line!r} has no description"
            current |= set(re.findall(r"`(\w+)`", head))
    return out


def test_every_exported_name_is_documented_in_api_md_and_nothing_else():
    import importlib

    documented = _documented_names()
    assert sorted(documented) == sorted(NAMESPACES)
    for ns in NAMESPACES:
        exported = set(importlib.import_module(ns).__all__)
        assert len(exported) == len(importlib.import_module(ns).__all__), f"{ns}.__all__ repeats a name"
        assert not exported - documented[ns], f"{ns}: exported, not in docs/api.md: {sorted(exported - documented[ns])}"
        assert not documented[ns] - exported, f"{ns}: in docs/api.md, not exported: {sorted(documented[ns] - exported)}"


def test_the_packages_are_marked_typed():
    import tomllib

    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    for pkg in PACKAGES:
        assert (ROOT / pkg / "py.typed").is_file(), pkg
        assert "py.typed" in data.get(pkg, []), f"py.typed of {pkg} is not shipped"


# parameters that choose a mode: each public function's must be typed as a Literal
MODE_PARAMETERS = {"side", "kind", "grasp", "method", "on_error", "format", "loss", "model", "population",
                   "errors_in_variables", "source", "target"}
NOT_MODES = {("jaxhand.io.KeypointSequence", "source"), ("jaxhand.io.MarkerSequence", "source"),
             ("jaxhand.io.ImportSummary", "source"), ("fitting.KeypointFileSummary", "source"), ("jaxhand.IKFileSummary", "source"), ("fitting.SessionCalibration", "source"),
             ("jaxhand.io.session_postures", "grasp"),
             ("jaxhand.io.read_angles", "source"), ("jaxhand.io.import_angles", "source"),
             ("jaxhand.io.read_cells", "source"), ("fitting.fit_keypoint_file", "source"),
             ("fitting.CouplingFit", "method"), ("fitting.DescriptionFit", "grasp"),
             ("data_synth.GraspRecording", "grasp"), ("data_synth.SyntheticUser", "side"),
             ("jaxhand.io.KeypointSequence", "side"), ("jaxhand.io.import_angles", "grasp"),
             ("data_synth.synthesize_recording", "grasp"),
             ("jaxhand.HandGeometry.tree_unflatten", "side"), ("jaxhand.io.remove_stale_parts", "target")}  # results' fields, paths, free text


def _public_callables():
    import importlib
    import inspect

    for ns in NAMESPACES:
        module = importlib.import_module(ns)
        for name in module.__all__:
            obj = getattr(module, name)
            if inspect.isfunction(obj):
                yield f"{ns}.{name}", obj
            elif inspect.isclass(obj) and obj.__module__.split(".")[0] in PACKAGES:
                for attr, member in vars(obj).items():
                    fn = getattr(member, "__func__", member)
                    if inspect.isfunction(fn) and (attr == "__init__" or not attr.startswith("_")):
                        yield f"{ns}.{name}" + ("" if attr == "__init__" else f".{attr}"), fn


def test_every_mode_argument_is_a_literal_type():
    import typing

    untyped = []
    for where, fn in _public_callables():
        hints = typing.get_type_hints(fn)
        for p in __import__("inspect").signature(fn).parameters:
            if p not in MODE_PARAMETERS or (where, p) in NOT_MODES or (where.rsplit(".", 1)[0], p) in NOT_MODES:
                continue
            hint = hints.get(p)
            options = [hint, *typing.get_args(hint)]
            if not any(typing.get_origin(h) is typing.Literal for h in options):
                untyped.append(f"{where}({p}: {hint})")
    assert not untyped, "mode arguments without a Literal type: " + ", ".join(sorted(set(untyped)))
