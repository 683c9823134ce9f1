"""The package's structure as docs/architecture.md states it, checked from the source."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "flatness"
MAX_LINES = 80
# functions allowed to be longer than MAX_LINES, with the reason (none today)
LONG_FUNCTIONS: dict[str, str] = {}


def modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """The flatness modules ``name`` imports: the module itself for ``from pkg import mod``,
    else the package or module named (every import, at any depth of the file)."""
    out = set()
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(
                    package.split(".")[: len(package.split(".")) - node.level + 1]
                    + ([base] if base else [])
                )
            targets = [
                f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names
            ]
        else:
            continue
        out.update(t for t in targets if t in known)
    out.discard(name)
    return out


def graph() -> dict[str, set[str]]:
    mods = modules()
    return {name: imports_of(name, path, set(mods)) for name, path in mods.items()}


def test_the_import_graph_sees_the_imports_it_should():
    g = graph()  # the checks below mean nothing if the graph missed the edges
    assert "flatness.objectives.sql" in g["flatness.objectives"]
    assert "flatness.runs" in g["flatness.training"]
    assert "flatness.pipeline" in g["flatness.cli.train"]


def test_no_import_cycle():
    g = graph()
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(g[node]):
            if state.get(nxt) == 1:
                cycle = path[path.index(nxt) :] + [nxt]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if nxt not in state:
                visit(nxt)
        path.pop()
        state[node] = 2

    for node in sorted(g):
        if node not in state:
            visit(node)


def test_no_module_imports_a_command():
    offenders = {
        name: sorted(t for t in targets if t.startswith("flatness.cli"))
        for name, targets in graph().items()
        if not name.startswith("flatness.cli")
    }
    assert not {k: v for k, v in offenders.items() if v}


def test_commands_do_not_import_each_other():
    commands = {f"flatness.cli.{c}" for c in ("data", "model", "train", "report", "export")}
    g = graph()
    for command in commands:
        assert not g[command] & commands, (command, g[command] & commands)


def test_hydra_and_config_files_only_in_cli():
    for name, path in modules().items():
        if name.startswith("flatness.cli"):
            continue
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in (
                "hydra",
                "omegaconf",
            ):
                # reading a config mapping's class (hydra.utils.get_class/instantiate) is the
                # one use below the commands: the losses are built from ``_target_``
                assert name == "flatness.objectives.recipes" and node.module in (
                    "hydra.utils",
                    "omegaconf",
                ), (name, node.module)
            if isinstance(node, ast.Import):
                assert not any(a.name.split(".")[0] in ("hydra",) for a in node.names) or (
                    name == "flatness.objectives.recipes"
                ), name
        assert "CONF_DIR" not in path.read_text(), name


def test_no_function_is_longer_than_80_lines():
    too_long = []
    for name, path in modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                length = node.end_lineno - node.lineno + 1
                where = f"{name}.{node.name}"
                if length > MAX_LINES and where not in LONG_FUNCTIONS:
                    too_long.append(f"{where} ({length} lines)")
    assert not too_long, too_long
