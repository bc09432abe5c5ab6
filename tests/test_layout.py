"""The package layout: no import circle among the project's modules (function-level imports included), the
simulator imports nothing from the data path, ``modules/`` imports nothing from ``envs/``, ``envs/`` keeps at
most a dozen modules at its top, and no module of ``agents/``, ``modules/`` or ``envs/`` is over 600 lines."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"envs": "nsactor.envs", "modules": "nsactor.modules", "agents": "nsactor.agents"}
MAX_LINES = 600  # a file longer than this holds more than one concern: split it by concern


def project_modules() -> dict[str, Path]:
    mods = {}
    for folder, package in PACKAGES.items():
        for path in (ROOT / folder).rglob("*.py"):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join([package, *parts])] = path
    return mods


def import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports anywhere in its file (module level, functions, methods).

    ``from P import name`` is an edge to ``P.name`` where that is a module, else to ``P``; an import of a module
    is an edge to it (the packages above it run their ``__init__`` first, which is how Python packages work and not
    a circle of this code)."""
    mods = project_modules()
    graph = {}
    for name, path in mods.items():
        is_package = path.name == "__init__.py"
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = name.split(".") if is_package else name.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    module = ".".join(base + ([node.module] if node.module else []))
                else:
                    module = node.module or ""
                for alias in node.names:
                    sub = f"{module}.{alias.name}"
                    targets.append(sub if sub in mods else module)
            deps |= {t for t in targets if t in mods and t != name}
        graph[name] = deps
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_checker_finds_a_circle():
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": set()}) == []


def test_no_import_circle():
    assert circles(import_graph()) == []


def test_simulator_imports_nothing_from_the_data_path_and_modules_nothing_from_envs():
    graph = import_graph()
    for name, deps in graph.items():
        if name.startswith("nsactor.envs.sim"):
            assert not {d for d in deps if d.startswith("nsactor.envs.data")}, name
            assert not {d for d in deps if d.startswith("nsactor.agents")}, name
        if name.startswith("nsactor.modules"):
            assert not {d for d in deps if d.startswith(("nsactor.envs", "nsactor.agents"))}, name


def test_envs_keeps_at_most_a_dozen_modules_at_its_top():
    top = sorted(p.name for p in (ROOT / "envs").glob("*.py"))
    assert len(top) <= 12, top


def test_no_module_is_over_600_lines():
    long = {str(p.relative_to(ROOT)): n for p in project_modules().values()
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"over {MAX_LINES} lines: {long}"
