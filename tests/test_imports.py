"""The package's import graph, read from the source (imports inside functions included): no
module cycle, and no import from a lower layer to a higher one."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "efficientfuser"

# The layers, lowest first: a module may import only from its own layer or a lower one. A
# module's layer is its top-level module's or subpackage's (efficientfuser.deploy.bench: deploy);
# the package's own __init__ sits with the lowest.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("", "errors", "atomic", "run_lock", "road_option", "interface", "machine", "safe_json", "cluster"),
    ("weights",),
    ("config",),
    ("model", "rig"),
    ("checkpoint",),
    ("deploy",),
    ("data",),
    ("control",),
    ("train", "eval"),
    ("agents",),
    ("sim",),
    ("demo", "sweep_records"),
    ("ablate_runs",),
    ("ablate",),
    ("cli", "cli_checks", "warm_bytecode"),
)
LAYER = {name: level for level, names in enumerate(LAYERS, 1) for name in names}


def modules(package: Path = PACKAGE) -> dict[str, Path]:
    """Every module of the package by dotted name (a package by its __init__'s)."""
    out = {}
    for path in sorted(package.rglob("*.py")):
        parts = path.relative_to(package.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _targets(module: str, node: ast.Import | ast.ImportFrom, known: dict[str, Path]) -> list[str]:
    """The modules of the package that an import statement in ``module`` names."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        base = node.module or ""
        if node.level:  # relative: from the module's own package up
            package = module if known[module].name == "__init__.py" else module.rpartition(".")[0]
            parts = package.split(".")[: len(package.split(".")) - node.level + 1]
            base = ".".join(parts + ([base] if base else []))
        # `from a.b import c`: the submodule a.b.c where there is one, else a.b itself
        names = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
    out = []
    for name in names:
        while name not in known and "." in name:  # `import a.b.c` of a name that is no module
            name = name.rpartition(".")[0]
        if name in known and name != module:
            out.append(name)
    return out


def import_graph(package: Path = PACKAGE) -> dict[str, dict[str, int]]:
    """module -> {imported module: the line of its first import}."""
    known = modules(package)
    graph: dict[str, dict[str, int]] = {}
    for module, path in known.items():
        edges = graph.setdefault(module, {})
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for target in _targets(module, node, known):
                    edges[target] = min(edges.get(target, node.lineno), node.lineno)
    return graph


def cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                component = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    component.append(w)
                    if w == v:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return sorted(found)


def layer_of(module: str) -> int:
    parts = module.split(".")
    return LAYER[parts[1] if len(parts) > 1 else ""]


def test_every_module_has_a_layer():
    unplaced = sorted(m for m in modules() if (m.split(".") + [""])[1] not in LAYER)
    assert unplaced == [], f"modules of no layer (add them to LAYERS): {unplaced}"


def test_no_module_imports_one_that_imports_it_back():
    graph = import_graph()
    found = cycles(graph)
    described = []
    for members in found:
        edges = [f"{a} -> {b} (line {graph[a][b]})" for a in members for b in sorted(graph[a]) if b in members]
        described.append(f"cycle {members}: " + "; ".join(edges))
    assert found == [], "\n".join(described)


def test_no_module_imports_from_a_higher_layer():
    graph = import_graph()
    upward = [
        f"{a} (layer {layer_of(a)}) imports {b} (layer {layer_of(b)}) at line {line}"
        for a, edges in sorted(graph.items())
        for b, line in sorted(edges.items())
        if layer_of(b) > layer_of(a)
    ]
    assert upward == [], "\n".join(upward)


def test_the_reading_resolves_relative_function_level_and_from_imports(tmp_path):
    """The reader itself, on a made-up package: each kind of import gives its edge."""
    package = tmp_path / "efficientfuser"
    (package / "sub").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "errors.py").write_text("")
    (package / "sub" / "__init__.py").write_text("from .leaf import x\n")
    (package / "sub" / "leaf.py").write_text("def f():\n    from .. import errors\n    import os\n")
    (package / "sub" / "other.py").write_text(
        "from efficientfuser.sub import leaf, other\nimport efficientfuser.sub.leaf.x\n"
    )
    graph = import_graph(package)
    assert {m: sorted(e) for m, e in graph.items()} == {
        "efficientfuser": [],
        "efficientfuser.errors": [],
        "efficientfuser.sub": ["efficientfuser.sub.leaf"],
        "efficientfuser.sub.leaf": ["efficientfuser.errors"],
        "efficientfuser.sub.other": ["efficientfuser.sub.leaf"],
    }
    assert cycles({"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1}, "d": {"a": 1}}) == [["a", "b", "c"]]
