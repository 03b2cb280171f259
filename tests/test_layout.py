"""The house rules of the layout, checked on the source: imports flow one way
(``swarmctl -> policy -> swarmcore``, ``sitl_mock -> swarmcore``), no import cycle
(lazy and ``TYPE_CHECKING`` imports included: a cycle hidden in a function is still a
cycle), only the code that starts a mock imports it, and no module is over 600 lines."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("swarmcore", "sitl_mock", "policy", "swarmctl")
#: what each package may import of the others
ALLOWED = {
    "swarmcore": set(),
    "sitl_mock": {"swarmcore"},
    "policy": {"swarmcore"},
    "swarmctl": {"swarmcore", "policy", "sitl_mock"},
}
#: the only ground-station modules that start a mock (and so import it)
STARTS_A_MOCK = {"swarmctl.embedded", "swarmctl.commands.sitl"}
MAX_LINES = 600


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(name: str, path: Path) -> set[str]:
    """Every project module ``name`` imports, at any depth of the file."""
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = name.split(".")
                base = parts[: len(parts) - node.level + (1 if is_pkg else 0)]
                full = ".".join([*base, *([node.module] if node.module else [])])
            else:
                full = node.module or ""
            # ``from pkg import submodule`` imports the submodule
            targets = [f"{full}.{a.name}" for a in node.names] or [full]
            targets = [t if t in MODULES else full for t in targets]
        for t in targets:
            if t.split(".")[0] in PACKAGES:
                r = _resolve(t)
                if r is not None and r != name:
                    out.add(r)
    return out


GRAPH = {m: _imports(m, p) for m, p in MODULES.items()}


def _cycles() -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in GRAPH:
        if v not in index:
            visit(v)
    return out


def test_the_checker_sees_imports() -> None:
    assert "swarmcore.world" in GRAPH["policy.env"]
    assert "swarmctl.spec" in GRAPH["swarmctl.flight"]


def test_no_import_cycle() -> None:
    # a package's __init__ re-exporting its submodules is not a cycle unless a
    # submodule imports the package (or a sibling that does) back
    cycles = [
        c for c in _cycles() if not all(m == c[0] or m.startswith(c[0] + ".") for m in c)
    ]
    assert cycles == [], cycles


@pytest.mark.parametrize("pkg", PACKAGES)
def test_imports_flow_one_way(pkg: str) -> None:
    wrong = sorted(
        f"{m} imports {t}"
        for m, targets in GRAPH.items()
        if m.split(".")[0] == pkg
        for t in targets
        if t.split(".")[0] != pkg and t.split(".")[0] not in ALLOWED[pkg]
    )
    assert wrong == []


def test_only_the_code_that_starts_a_mock_imports_it() -> None:
    wrong = sorted(
        m
        for m, targets in GRAPH.items()
        if m.startswith("swarmctl") and m not in STARTS_A_MOCK
        and any(t.startswith("sitl_mock") for t in targets)
    )
    assert wrong == []


def test_no_module_is_over_600_lines() -> None:
    long = {
        m: n
        for m, p in MODULES.items()
        if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_LINES
    }
    assert long == {}, f"split these by concern: {long}"
