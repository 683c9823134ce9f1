"""The package's structure as docs/architecture.md states it, checked from the source."""

from __future__ import annotations

import ast
import importlib
import inspect
import io
import re
import subprocess
import sys
import tokenize
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "flatness"
MAX_LINES = 80
# functions allowed to be longer than MAX_LINES, with the reason (none today)
LONG_FUNCTIONS: dict[str, str] = {}
MAX_MODULE_LINES = 600
MAX_CLASS_CODE = 300  # lines of code: docstrings, comments and blank lines not counted
# classes allowed more, with the reason
LONG_CLASSES = {
    "flatness.objectives.sql.SQLLoss": "a TorchRL loss in TorchRL's own layout (its docstring "
    "with examples, _AcceptedKeys, the value estimator, the two loss methods), every method "
    "short",
}
# The floors, from the ground up (docs/architecture.md, "Floors"): a module may import its
# own floor and those below, never one above.
FLOORS = {
    "flatness.schema": 0,
    "flatness.stand": 0,  # reads the shipped descriptions, package data of flatness.conf
    "flatness.params": 0,
    "flatness.cache": 0,
    "flatness.runs": 0,
    "flatness.plant": 1,
    # the controllers' room stands on two floors: those the plant's log needs on the plant's
    "flatness.controllers.pi": 1,
    "flatness.controllers.spray": 1,
    "flatness.controllers.integral": 1,
    "flatness.controllers.oracle": 1,
    "flatness.controllers.protocol": 1,
    "flatness.controllers": 3,  # the rest: built on the dynamics models and networks
    "flatness.data": 2,
    "flatness.models": 3,
    "flatness.envs": 3,
    "flatness.objectives": 4,
    "flatness.evaluation": 5,
    "flatness.training": 6,
    "flatness.report": 7,
    "flatness.export": 7,
    "flatness.cli": 8,
    "flatness.conf": 8,  # no code: the YAML the commands compose
}
GROUND = {"schema", "stand", "params", "cache", "runs"}  # the only modules loose at the top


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
    assert "flatness.runs" in g["flatness.training.loop"]
    assert "flatness.training" in g["flatness.cli.train"]
    assert "flatness.envs.mill_env" in g["flatness.envs"]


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


def floor_of(name: str) -> int:
    """The floor of a module: that of the longest prefix in :data:`FLOORS`."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        if ".".join(parts[:n]) in FLOORS:
            return FLOORS[".".join(parts[:n])]
    raise KeyError(f"{name}: on no floor; add its package to FLOORS (and docs/architecture.md)")


def upward_imports(g: dict[str, set[str]]) -> list[str]:
    return sorted(
        f"{name} (floor {floor_of(name)}) imports {target} (floor {floor_of(target)})"
        for name, targets in g.items()
        if name != "flatness"
        for target in targets
        if target != "flatness" and floor_of(target) > floor_of(name)
    )


def test_no_floor_imports_a_higher_one():
    assert not upward_imports(graph()), upward_imports(graph())


def test_the_floor_check_catches_an_upward_import(tmp_path):
    # a data module that imports the training code: the check must see it
    planted = tmp_path / "planted.py"
    planted.write_text("def f():\n    from flatness.training import train\n")
    known = set(modules())
    g = {"flatness.data.planted": imports_of("flatness.data.planted", planted, known)}
    assert upward_imports(g) == [
        "flatness.data.planted (floor 2) imports flatness.training (floor 6)"
    ]


def test_only_the_ground_floor_lies_loose_at_the_top():
    loose = {p.stem for p in PACKAGE.glob("*.py")} - {"__init__"}
    assert loose == GROUND, loose


def test_every_package_says_what_it_holds():
    for init in sorted(PACKAGE.rglob("__init__.py")):
        doc = ast.get_docstring(ast.parse(init.read_text()))
        assert doc and len(doc.split()) > 8, f"{init}: no docstring saying what it holds"


def _code_lines(source: str, tree: ast.AST) -> set[int]:
    """Lines holding code: a token other than a comment, outside every docstring."""
    docs: set[int] = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            first = body[0] if body else None
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                if isinstance(first.value.value, str):
                    docs.update(range(first.lineno, first.end_lineno + 1))
    skip = {tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT}
    lines: set[int] = set()
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type not in skip and tok.type != tokenize.ENDMARKER:
            lines.update(range(tok.start[0], tok.end[0] + 1))
    return lines - docs


def test_no_module_over_600_lines_and_no_class_over_300_lines_of_code():
    too_big = []
    for name, path in modules().items():
        source = path.read_text()
        if len(source.splitlines()) > MAX_MODULE_LINES:
            too_big.append(f"{name}: {len(source.splitlines())} lines")
        tree = ast.parse(source)
        code = _code_lines(source, tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef) and f"{name}.{node.name}" not in LONG_CLASSES:
                n = sum(node.lineno <= line <= node.end_lineno for line in code)
                if n > MAX_CLASS_CODE:
                    too_big.append(f"{name}.{node.name}: {n} lines of code")
    assert not too_big, too_big


def test_the_class_size_counts_code_not_docstrings():
    source = 'class A:\n    """Doc.\n\n    More.\n    """\n\n    # a comment\n    x = 1\n'
    code = _code_lines(source, ast.parse(source))
    assert code == {1, 8}


def test_an_old_module_path_does_not_import():
    # no import hook keeps old paths alive: docs/architecture.md lists where things live
    for old in ("flatness.pipeline", "flatness.evaluate", "flatness.policy"):
        with pytest.raises(ModuleNotFoundError):
            importlib.import_module(old)
    assert not hasattr(importlib.import_module("flatness"), "MOVED")


def test_a_designed_and_a_trained_agent_offer_the_job_the_same_methods():
    # the main job never asks which kind it holds: whatever it calls, both kinds have
    from flatness.controllers.mpc import DesignedMPC
    from flatness.controllers.protocol import Controller
    from flatness.training.agent import Agent, MPCAgent

    job = (PACKAGE / "training" / "job.py").read_text()
    called = set(re.findall(r"(?<!training\.)\bagent\.(\w+)", job))
    assert {"fit", "policy", "save_policy", "made", "steps"} <= called, called
    for name in called:
        assert hasattr(Agent, name) or name in Agent.__dataclass_fields__, name
        assert hasattr(MPCAgent, name) or name in MPCAgent.__dataclass_fields__, name
    for cls in (Agent, MPCAgent, DesignedMPC):  # the controllers' protocol, on the class
        assert "max_rate" in inspect.signature(cls.policy).parameters, cls
    assert issubclass(DesignedMPC, Controller)


def test_the_launcher_plugin_stays_light_to_import():
    # Hydra imports every module of hydra_plugins when any Hydra app starts: neither the
    # launcher nor its job set-up may pull in torch or the package at import
    code = (
        "import sys, hydra_plugins.flatness_population.population_launcher, "
        "hydra_plugins.flatness_population.jobs; "
        "print('torch' in sys.modules, 'flatness' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_every_name_of_the_lazy_training_package_resolves_to_its_module():
    import flatness.training as training

    for name in training.__all__:
        value = getattr(training, name)
        module = getattr(value, "__module__", None)
        if module is not None and module.startswith("flatness.training"):  # a class or function
            assert module == f"flatness.training.{training._NAMES[name]}", name
