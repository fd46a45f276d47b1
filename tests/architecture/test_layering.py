"""The shape of the code (DESIGN): import layering, no circles, functions a reader can hold.

Parses every module of the five packages (no import is executed) and checks:

- the dependency direction: ``fullsim.mission`` ← the stages and ``fullsim.batch`` ← ``fastsim``
  ← ``calibrate``; ``gridfit`` reads only ``fullsim.mission``; ``studies`` may import everything
  and nothing imports ``studies``; ``fastsim`` never imports the 1 kHz loop (``fullsim.run``);
- no circle among modules (imports under ``if TYPE_CHECKING:`` are annotations only and do not
  count);
- no function outside the tests longer than :data:`MAX_FUNCTION_LINES` lines, docstring
  excluded.

Each rule is also checked against a planted violation, so a broken checker cannot pass.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("fullsim", "fastsim", "calibrate", "gridfit", "studies")
MAX_FUNCTION_LINES = 100

#: For each layer (a module prefix), the prefixes it may import.  The most specific prefix of a
#: module decides its layer.
ALLOWED: dict[str, tuple[str, ...]] = {
    "fullsim.mission": ("fullsim.mission",),
    "fullsim": ("fullsim",),
    "fastsim": ("fastsim", "fullsim"),
    "calibrate": ("calibrate", "fastsim", "fullsim"),
    "gridfit": ("gridfit", "fullsim.mission"),
    "studies": PACKAGES,
}
#: Imports refused even where the prefix rule allows them.
FORBIDDEN: dict[str, tuple[str, ...]] = {
    "fastsim": ("fullsim.run",),
    "calibrate": ("studies",),
}


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def imports_of(source: str, module: str) -> set[str]:
    """Project modules imported by ``source`` (relative imports resolved; TYPE_CHECKING out)."""
    tree = ast.parse(source)
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and _is_type_checking(node):
            skip.update(id(n) for b in node.body for n in ast.walk(b))
    out: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = module.split(".")[: -node.level]
                base = ".".join([*pkg, base] if base else pkg)
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        out.update(n for n in names if n.split(".")[0] in PACKAGES)
    return out


def project_modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            mods[module_name(p)] = p
    return mods


def _layer(module: str, table: dict) -> str | None:
    best = None
    for prefix in table:
        if (module == prefix or module.startswith(prefix + ".")) and (
            best is None or len(prefix) > len(best)
        ):
            best = prefix
    return best


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def layering_violations(graph: dict[str, set[str]]) -> list[str]:
    bad = []
    for mod, deps in graph.items():
        layer = _layer(mod, ALLOWED)
        for dep in sorted(deps):
            if not any(_under(dep, a) for a in ALLOWED[layer]):
                bad.append(f"{mod} imports {dep} (layer {layer} may import {ALLOWED[layer]})")
            for f in FORBIDDEN.get(_layer(mod, FORBIDDEN) or "", ()):
                if _under(dep, f):
                    bad.append(f"{mod} imports {dep}, which its layer must never import")
    return bad


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle among the modules of ``graph`` (edges to known modules), or None."""
    known = set(graph)

    def targets(mod: str) -> set[str]:
        # ``from a.b import c`` names a.b and, if it is a module, a.b.c.
        return {d for d in graph[mod] if d in known and d != mod}

    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for d in sorted(targets(m)):
            if state.get(d) == 1:
                return stack[stack.index(d) :] + [d]
            if d not in state:
                found = visit(d)
                if found:
                    return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def _graph() -> dict[str, set[str]]:
    g = {}
    for mod, path in project_modules().items():
        deps = imports_of(path.read_text(encoding="utf-8"), mod)
        # A package's own __init__ re-exporting its modules is not a dependency of them.
        g[mod] = {d for d in deps if not (mod.count(".") == 0 and _under(d, mod) and d != mod)}
    return g


def test_import_layering():
    bad = layering_violations(_graph())
    assert not bad, "imports against the layering of DESIGN:\n" + "\n".join(bad)


def test_no_import_circles():
    cycle = find_cycle(_graph())
    assert cycle is None, "import circle: " + " -> ".join(cycle)


def test_checkers_catch_planted_violations():
    assert layering_violations({"gridfit.solver": {"fullsim.run"}})
    assert layering_violations({"fullsim.mission.sky": {"fullsim.gen"}})
    assert layering_violations({"fastsim.run": {"fullsim.run"}})
    assert layering_violations({"calibrate.core": {"studies.cli"}})
    assert not layering_violations({"studies.cli": {"gridfit.app", "calibrate.core"}})
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None
    src = "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from fullsim.run import X\n"
    assert imports_of(src, "fullsim.dp") == set()
    assert imports_of("from .sky import a\n", "fullsim.mission.io") >= {"fullsim.mission.sky"}


def function_lengths(source: str) -> list[tuple[int, str, int]]:
    """(length, name, line) of every function, its docstring excluded."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            n = node.end_lineno - node.lineno + 1
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                if isinstance(body[0].value.value, str):
                    n -= body[0].end_lineno - body[0].lineno + 1
            out.append((n, node.name, node.lineno))
    return out


def test_function_length():
    paths = [p for p in project_modules().values()]
    paths += sorted((ROOT / "benchmarks").glob("*.py")) + sorted((ROOT / "examples").glob("*.py"))
    long = [
        f"{p.relative_to(ROOT)}:{line} {name} ({n} lines)"
        for p in paths
        for n, name, line in function_lengths(p.read_text(encoding="utf-8"))
        if n > MAX_FUNCTION_LINES
    ]
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines:\n" + "\n".join(long)


@pytest.mark.parametrize("n", [MAX_FUNCTION_LINES - 3, MAX_FUNCTION_LINES + 3])
def test_function_length_checker(n):
    src = "def f():\n    '''doc\n\n    more'''\n" + "    x = 1\n" * n
    ((length, name, _),) = function_lengths(src)
    assert (name, length) == ("f", n + 1)
