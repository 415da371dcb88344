"""Import hygiene: the package's import graph has no cycle (lazy imports
included), and importing it starts no XLA backend and changes no
environment variable."""

import ast
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent / "jaxflock"


def module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    modules = {module_name(p): p for p in ROOT.rglob("*.py")}
    graph = {m: set() for m in modules}
    for mod, path in modules.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text())):  # every import, at any depth
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            for t in targets:
                if t in modules and t != mod:
                    graph[mod].add(t)
    return graph


def find_cycle(graph):
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == "open":
                return stack[stack.index(n) :] + [n]
            if n not in state:
                found = visit(n)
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


def test_the_walker_sees_real_edges_and_would_see_a_cycle():
    graph = import_graph()
    assert "jaxflock.sim.dynamics" in graph["jaxflock.task.env"]
    assert "jaxflock.learning.networks" in graph["jaxflock.learning.network_policy"]
    assert "jaxflock.learning.shipped" in graph["jaxflock.results.policy_specs"]  # a lazy import counts too
    broken = {k: set(v) for k, v in graph.items()}
    broken["jaxflock.sim.scene"].add("jaxflock.task.env")
    assert find_cycle(broken) is not None


#: The layers, bottom up. A module may import its own layer and those below;
#: the package's own ``__init__`` (the public API's lazy names) is above all.
LAYERS = (
    ("base", {"jaxflock.checks", "jaxflock.runtime", "jaxflock.outputs", "jaxflock.viz"}),
    ("native", "jaxflock.native"),
    ("sim", "jaxflock.sim"),
    ("task", "jaxflock.task"),
    ("learning", "jaxflock.learning"),
    ("results", "jaxflock.results"),
    ("parity", "jaxflock.parity"),
    ("interop", "jaxflock.interop"),
    ("cli", "jaxflock.cli"),
    ("entry", {"jaxflock._console", "jaxflock.__main__", "jaxflock.cli.__main__", "jaxflock"}),
)
#: modules at the package's top, beside the subpackages (issue: at most about 12)
TOP_LEVEL_LIMIT = 12
#: lines a module may have (about 450)
MODULE_LINE_LIMIT = 460


def layer_of(module: str) -> int:
    for index, (_, where) in enumerate(LAYERS):  # a named module first, then a subpackage
        if isinstance(where, set) and module in where:
            return index
    for index, (_, where) in enumerate(LAYERS):
        if isinstance(where, str) and (module == where or module.startswith(where + ".")):
            return index
    raise AssertionError(f"{module} belongs to no layer: add it to LAYERS")


def climbs(graph) -> list[str]:
    """Every import that reaches a layer above its own, lazy ones included.
    ``parity`` and ``interop`` are siblings: neither may import the other."""
    found = []
    siblings = {layer_of("jaxflock.parity"), layer_of("jaxflock.interop")}
    for mod, targets in graph.items():
        for target in targets:
            a, b = layer_of(mod), layer_of(target)
            if b > a or (a != b and {a, b} == siblings):
                found.append(f"{mod} ({LAYERS[a][0]}) -> {target} ({LAYERS[b][0]})")
    return sorted(found)


def test_imports_flow_down_the_layers():
    assert climbs(import_graph()) == []


def test_the_layer_check_sees_a_climb_even_a_lazy_one():
    graph = {k: set(v) for k, v in import_graph().items()}
    assert "jaxflock.native.kernels" in graph["jaxflock.sim.dynamics"]  # a real edge downwards
    graph["jaxflock.native.kernels"].add("jaxflock.learning.networks")  # the old lazy climb
    graph["jaxflock.results.evaluation"].add("jaxflock.cli.common")
    graph["jaxflock.parity.compare"].add("jaxflock.interop.gymnasium_env")
    assert len(climbs(graph)) == 3


def test_the_top_level_is_small_and_no_module_is_long():
    top = sorted(p.name for p in ROOT.glob("*.py"))
    assert len(top) <= TOP_LEVEL_LIMIT, top
    long = {
        str(p.relative_to(ROOT)): n
        for p in ROOT.rglob("*.py")
        if (n := len(p.read_text().splitlines())) > MODULE_LINE_LIMIT
    }
    assert long == {}


def test_the_package_has_no_import_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, " -> ".join(cycle)


def test_import_starts_no_backend_and_changes_no_environment_variable():
    code = """
import os, json
before = dict(os.environ)
import jaxflock
untouched = dict(os.environ) == before
import jax  # jax itself sets TF_CPP_MIN_LOG_LEVEL; from here on only jaxflock is watched
after_jax = dict(os.environ)
import importlib, pkgutil
for m in pkgutil.walk_packages(jaxflock.__path__, "jaxflock."):
    # __main__ runs the command line; jaxflock.interop.* import optional packages (tested by their own tests)
    if m.name != "jaxflock.__main__" and not m.name.startswith("jaxflock.interop."):
        importlib.import_module(m.name)
from jax._src import xla_bridge
print(json.dumps({"untouched": untouched, "same_after_all_modules": dict(os.environ) == after_jax,
                  "backends": list(xla_bridge._backends)}))
"""
    env = {k: v for k, v in os.environ.items() if k not in ("TF_CPP_MIN_LOG_LEVEL", "XLA_FLAGS")}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    import json

    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out == {"untouched": True, "same_after_all_modules": True, "backends": []}
