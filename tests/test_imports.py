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
    assert "jaxflock.dynamics" in graph["jaxflock.env"]
    assert "jaxflock.learning.networks" in graph["jaxflock.learning.network_policy"]
    assert "jaxflock.learning.shipped" in graph["jaxflock.evaluation"]  # a lazy import counts too
    broken = {k: set(v) for k, v in graph.items()}
    broken["jaxflock.scene"].add("jaxflock.env")
    assert find_cycle(broken) is not None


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
