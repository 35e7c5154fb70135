"""The code's shape (issue 40): no function over 60 lines, no import loop, the CLI layers kept on top.

Read from the source with `ast` (nothing is imported), over synthtraj/, predictor/, bench/ and tests/.
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("synthtraj", "predictor")
MAX_LINES = 60

# Modules that build command lines: the only ones that may import the click types (synthtraj.options).
CLI_MODULES = {"synthtraj.cli", "predictor.cli", "predictor.train", "predictor.evaluate",
               "predictor.experiments"}


def _sources(*folders: str) -> list[Path]:
    return sorted(p for f in folders for p in (ROOT / f).rglob("*.py"))


def _functions(tree: ast.AST, prefix: str = ""):
    """(qualified name, lines from `def` to the last line) of every function, nested ones included."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield prefix + node.name, node.end_lineno - node.lineno + 1
            yield from _functions(node, f"{prefix}{node.name}.")
        elif isinstance(node, ast.ClassDef):
            yield from _functions(node, f"{prefix}{node.name}.")
        else:
            yield from _functions(node, prefix)


def test_no_function_over_60_lines():
    long = []
    for path in _sources("synthtraj", "predictor", "bench", "tests"):
        rel = path.relative_to(ROOT).as_posix()
        long += [f"{rel}: {name} ({n} lines)" for name, n in _functions(ast.parse(path.read_text()))
                 if n > MAX_LINES]
    assert not long, "functions over 60 lines (def to last line): " + "; ".join(long)


def _modules() -> dict[str, Path]:
    out = {}
    for path in _sources(*PACKAGES):
        parts = path.relative_to(ROOT).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """The project's modules `path` imports, at module level or inside a function (a function-level import
    still closes a loop, only later). A package's __init__ counts only for its module-level imports: its
    lazy `__getattr__` imports on attribute access, never on `from package import __version__`."""
    tree = ast.parse(path.read_text())
    nodes = tree.body if path.name == "__init__.py" else ast.walk(tree)
    found = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found |= {f"{node.module}.{a.name}" for a in node.names}
    return {m for m in found if m in modules}


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(path, modules) - {name} for name, path in modules.items()}


def _loops(graph: dict[str, set[str]]) -> list[list[str]]:
    """One path round each loop a depth-first walk meets (none means the graph has no loop)."""
    state, loops = {}, []

    def walk(node, stack):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                loops.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                walk(nxt, stack)
        stack.pop()
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            walk(node, [])
    return loops


def test_no_import_loop():
    loops = _loops(_graph())
    assert not loops, "import loops: " + "; ".join(" -> ".join(loop) for loop in loops)


def test_the_loop_check_sees_a_loop():
    assert _loops({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]
    assert _loops({"a": {"b"}, "b": set(), "c": {"a", "b"}}) == []


def test_the_cli_layers_sit_on_top():
    """No library module imports a command line: the click types (synthtraj.options) and the commands
    (synthtraj.cli) are imported by command modules only; both packages share synthtraj.clierrors."""
    graph = _graph()
    for name, deps in graph.items():
        if name not in CLI_MODULES:
            assert "synthtraj.options" not in deps, f"{name} imports the click types (synthtraj.options)"
        assert "synthtraj.cli" not in deps, f"{name} imports synthtraj.cli"
    assert "synthtraj.clierrors" in graph["synthtraj.cli"] and "synthtraj.clierrors" in graph["predictor.cli"]
