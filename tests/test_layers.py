"""The floors of the code: every import of `fltp_flower/` and `viz/` (read with `ast`, function-level and
`TYPE_CHECKING` imports included) goes down, never round in a circle, and no module grows past 500 lines.

Floors, from the bottom (a module imports only from its own floor or those below):
- `fltp_flower.data` (readers, scenes, features, complexity, partitions, the synthetic city, realism
  measures): nothing of fltp_flower outside `fltp_flower.data`;
- `fltp_flower.models`: data, models; never strategies, serverapp, clientapp, experiments, the CLI or viz;
- the rest of `fltp_flower` (training, corpus, central, strategies, server and client apps, experiments);
- `viz` (figures, tables, recordings, the viewer): any of fltp_flower but its CLI.
Nothing in fltp_flower imports `viz` except the CLI entry (`fltp_flower.cli`) and the study report
(`fltp_flower.experiments.results`, whose figures are viz's curves and selection plots).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("fltp_flower", "viz")
MAX_LINES = 500
VIZ_IMPORTERS = {"fltp_flower.cli", "fltp_flower.experiments.results"}
MODELS_MAY_NOT = ("fltp_flower.strategies", "fltp_flower.serverapp", "fltp_flower.clientapp",
                  "fltp_flower.experiments", "fltp_flower.cli", "viz")


def _modules() -> dict[str, tuple[Path, bool]]:
    """Dotted module name -> (file, is a package `__init__`), for every .py file of PACKAGES."""
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            is_package = parts[-1] == "__init__"
            out[".".join(parts[:-1] if is_package else parts)] = (path, is_package)
    return out


MODULES = _modules()


def _owner(name: str) -> str | None:
    """The module of MODULES that `name` (a module or a name in one) belongs to; None outside PACKAGES."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str) -> set[str]:
    """The modules of MODULES that `module` imports (itself excluded; a package's own submodules are not
    implied by importing one of them)."""
    path, is_package = MODULES[module]
    package = module if is_package else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(_owner(a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*parts, *([node.module] if node.module else [])])
            else:
                base = node.module or ""
            for alias in node.names:  # `from pkg import submodule` imports the submodule
                found.add(_owner(f"{base}.{alias.name}") if f"{base}.{alias.name}" in MODULES else _owner(base))
    found.discard(None)
    found.discard(module)
    return found  # type: ignore[return-value]


GRAPH = {m: _imports(m) for m in MODULES}


def _within(module: str, floor: str) -> bool:
    return module == floor or module.startswith(floor + ".")


def _cycle() -> list[str] | None:
    """One import cycle of GRAPH (its modules, the first repeated at the end), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for n in sorted(GRAPH[m]):
            if state.get(n) == 1:
                return path[path.index(n):] + [n]
            if n not in state:
                found = visit(n)
                if found:
                    return found
        path.pop()
        state[m] = 2
        return None

    for m in sorted(GRAPH):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def test_the_graph_is_read() -> None:
    assert "fltp_flower.cli" in GRAPH and "viz.cli" in GRAPH["fltp_flower.cli"]
    assert "fltp_flower.data.scene" in GRAPH["fltp_flower.data.argoverse_v1"]


def test_no_import_cycle() -> None:
    cycle = _cycle()
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


@pytest.mark.parametrize(("floor", "forbidden", "allowed"), [
    ("fltp_flower.data", ("fltp_flower",), ("fltp_flower.data",)),
    ("fltp_flower.models", MODELS_MAY_NOT, ()),
])
def test_floors_hold(floor: str, forbidden: tuple[str, ...], allowed: tuple[str, ...]) -> None:
    bad = sorted(f"{m} -> {n}" for m, deps in GRAPH.items() if _within(m, floor) for n in deps
                 if any(_within(n, f) for f in forbidden) and not any(_within(n, a) for a in allowed))
    assert not bad, f"{floor} imports from above its floor:\n" + "\n".join(bad)


def test_only_the_cli_and_the_report_import_viz() -> None:
    bad = sorted(f"{m} -> {n}" for m, deps in GRAPH.items() if _within(m, "fltp_flower") and m not in VIZ_IMPORTERS
                 for n in deps if _within(n, "viz"))
    assert not bad, "fltp_flower imports viz:\n" + "\n".join(bad)


def test_viz_does_not_import_the_cli() -> None:
    bad = sorted(f"{m} -> {n}" for m, deps in GRAPH.items() if _within(m, "viz") for n in deps
                 if n in ("fltp_flower.cli", "fltp_flower.experiments.cli"))
    assert not bad, "viz imports the CLI:\n" + "\n".join(bad)


def test_no_file_too_long() -> None:
    long = sorted(f"{p.relative_to(ROOT)}: {n} lines" for p, _ in MODULES.values()
                  if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_LINES)
    assert not long, f"files over {MAX_LINES} lines:\n" + "\n".join(long)
