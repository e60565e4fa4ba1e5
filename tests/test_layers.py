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
