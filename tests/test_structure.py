"""The package's shape: no import cycles between jdvs's modules, and short
functions (a long one must be named below, with the reason)."""

import ast
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE = os.path.join(ROOT, "jdvs")
MAX_LINES = 80  # a function's lines, docstring included

# Longer by nature, each with its reason. Shorten the function or name it here.
LONG_FUNCTIONS = {
}


def _modules() -> dict:
    """{module name: parsed tree} for every .py under jdvs/ (subpackages too:
    jdvs.tune.job; a package's __init__ is the package's name)."""
    out = {}
    for folder, _, names in sorted(os.walk(PACKAGE)):
        rel = os.path.relpath(folder, os.path.dirname(PACKAGE)).replace(os.sep, ".")
        for name in sorted(names):
            if name.endswith(".py"):
                with open(os.path.join(folder, name), encoding="utf-8") as fh:
                    out[rel if name == "__init__.py" else f"{rel}.{name[:-3]}"] = ast.parse(fh.read())
    return out


def import_graph(modules: dict) -> dict:
    """{module: set of jdvs modules it imports}, function-level (lazy) imports
    included: a lazy import still ties the two modules together. The package
    ``jdvs`` itself (its __init__, which re-exports) is left out."""
    graph = {m: set() for m in modules if m != "jdvs"}
    for mod in graph:
        for node in ast.walk(modules[mod]):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                # from jdvs import a, b / from jdvs.tune import lm: the modules a, b, lm
                names = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules
                         else node.module for a in node.names]
            graph[mod] |= {n for n in names if n in graph and n != mod}
    return graph


def find_cycle(graph: dict):
    """One import cycle as a list of modules, or None (depth-first search)."""
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == "open":
                return stack[stack.index(d):] + [d]
            if d not in state:
                found = visit(d)
                if found:
                    return found
        stack.pop()
        state[m] = "done"
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def test_no_import_cycles():
    cycle = find_cycle(import_graph(_modules()))
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_cycle_finder_finds_a_cycle():
    """The check above can fail: a planted lazy import back from config to the
    runner (the cycle this package once had) is found."""
    modules = _modules()
    modules["jdvs.config"].body.append(ast.parse("def f():\n    from jdvs.runner import run\n").body[0])
    cycle = find_cycle(import_graph(modules))
    assert cycle is not None and "jdvs.config" in cycle and "jdvs.runner" in cycle


def long_functions(modules: dict) -> dict:
    """{"module.function": lines} for every function (methods and nested ones
    included) longer than MAX_LINES."""
    out = {}
    for mod, tree in modules.items():
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_LINES:
                    out[f"{mod}.{node.name}"] = lines
    return out


def test_functions_are_short_or_named_with_a_reason():
    found = long_functions(_modules())
    unexplained = {k: v for k, v in found.items() if k not in LONG_FUNCTIONS}
    assert not unexplained, (f"functions over {MAX_LINES} lines: {unexplained}; split them or "
                             "add them to LONG_FUNCTIONS with the reason")
    stale = sorted(set(LONG_FUNCTIONS) - set(found))
    assert not stale, f"LONG_FUNCTIONS names functions that are short now or gone: {stale}"
    assert all(reason.strip() for reason in LONG_FUNCTIONS.values())
