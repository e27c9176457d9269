"""The package layout's rules, read from the source: no import circle, the layers respected.

Imports inside functions count: a lazy import still ties two modules together.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# Source folder of each installed top-level package (training and registration install under d3dmm).
FOLDERS = {"d3dmm": ROOT / "d3dmm", "d3dmm.training": ROOT / "training", "d3dmm.registration": ROOT / "registration"}


def _modules():
    """Dotted module name -> (path, is_package) for every module of the three folders."""
    out = {}
    for prefix, folder in FOLDERS.items():
        for path in folder.rglob("*.py"):
            parts = list(path.relative_to(folder).with_suffix("").parts)
            is_package = parts[-1] == "__init__"
            if is_package:
                parts = parts[:-1]
            out[".".join([prefix, *parts])] = (path, is_package)
    return out


def _imports(name, path, is_package, known):
    """The project modules ``name`` imports anywhere in its file."""
    package = name if is_package else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module
            # "from pkg import mod" imports pkg.mod when that is a module.
            targets = [module] + [f"{module}.{a.name}" for a in node.names]
        else:
            continue
        for target in targets:
            while target and target not in known:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


# The one import across the layers' rules, made lazily inside a function: ``Fitter.default()``
# builds the default fitter through training when the cache has none (issue 22); the graph
# leaves it out, and the test below checks that it stays inside a function.
LAZY_BUILD = ("d3dmm.fit.fitter", "d3dmm.training.default_fitter")


def _graph():
    modules = _modules()
    graph = {name: _imports(name, path, pkg, modules) for name, (path, pkg) in modules.items()}
    graph[LAZY_BUILD[0]].discard(LAZY_BUILD[1])
    return graph


def test_the_default_fitter_build_is_imported_lazily():
    path, _ = _modules()[LAZY_BUILD[0]]
    tree = ast.parse(path.read_text())
    top = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
    assert not any((n.module if isinstance(n, ast.ImportFrom) else n.names[0].name).startswith("d3dmm.training")
                   for n in top)
    # It is there, in a function: the graph leaves out a real import, not a stale name.
    assert LAZY_BUILD[1] in _imports(LAZY_BUILD[0], path, False, _modules())


def _cycle(graph, nodes):
    """One import circle among ``nodes`` as a list of modules, or None."""
    state = {}

    def visit(node, stack):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph[node]):
            if nxt not in nodes:
                continue
            if state.get(nxt) == "open":
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt, stack)
                if found:
                    return found
        stack.pop()
        state[node] = "done"
        return None

    for node in sorted(nodes):
        if node not in state:
            found = visit(node, [])
            if found:
                return found
    return None


def _layer(name):
    if name == "d3dmm.__main__":  # ``python -m d3dmm`` is the command line
        return "d3dmm.cli"
    for layer in ("d3dmm.training", "d3dmm.registration", "d3dmm.cli"):
        if name == layer or name.startswith(layer + "."):
            return layer
    return "d3dmm"


def test_the_graph_sees_lazy_imports():
    graph = _graph()
    # cli.main imports the training package only inside its subcommands.
    assert any(_layer(m) == "d3dmm.training" for m in graph["d3dmm.cli.main"])
    assert "d3dmm.io.fileio" in graph["d3dmm.io.sample"]


def test_a_circle_is_found():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycle(graph, set(graph)) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}, {"a", "b"}) is None


def test_no_import_circle_in_d3dmm():
    graph = _graph()
    # Package __init__ files re-export their modules; a circle through one is no real dependency.
    nodes = {m for m in graph if not m.endswith(("__init__",)) and m not in FOLDERS and not _is_package(m)}
    assert _cycle(graph, nodes) is None


def _is_package(name):
    return _modules()[name][1]


@pytest.mark.parametrize("layer, forbidden", [
    ("d3dmm", ("d3dmm.training", "d3dmm.registration", "d3dmm.cli")),
    ("d3dmm.registration", ("d3dmm.training", "d3dmm.cli")),
    ("d3dmm.training", ("d3dmm.cli",)),
])
def test_layers(layer, forbidden):
    graph = _graph()
    wrong = sorted((m, t) for m, targets in graph.items() if _layer(m) == layer
                   for t in targets if _layer(t) in forbidden)
    assert wrong == []
