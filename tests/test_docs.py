"""The manual builds without a warning, the README stays a front page whose commands are
the ones CI runs, and the benchmarks the pages name are there."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
README = ROOT / "README.md"


def test_the_docs_build_strict(tmp_path):
    """`mkdocs build --strict`: every page in the nav, every relative link and anchor
    resolving, every API entry found in the package."""
    for module in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python"):
        pytest.importorskip(module, reason=f'{module} is not installed: pip install -e ".[docs]"')
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},  # no banner in the output
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert (tmp_path / "reference" / "index.html").is_file()


def test_readme_is_a_front_page_of_at_most_200_lines():
    assert README.read_text().count("\n") <= 200


def test_readme_commands_are_the_ones_ci_runs():
    """The first ```bash block is the two commands: the second is `.ci/run`'s last line
    exactly, and the first installs the same environment, then trains."""
    block = README.read_text().split("```bash\n", 1)[1].split("```", 1)[0]
    commands = block.splitlines()
    assert len(commands) == 2, commands
    ci = [line for line in (ROOT / ".ci" / "run").read_text().splitlines() if line.strip()][-1]
    assert commands[1] == ci
    install = ci.rsplit(" && ", 1)[0]  # venv and pip install, before the tests
    assert commands[0].startswith(install + " && .venv/bin/flatness-train experiment=recommended")


def _is_module(dotted: str) -> bool:
    """Whether ``benchmarks.<...>`` names a module or package of the repository (an attribute
    after the module allowed: ``benchmarks.speed.bench_losses.algo``)."""
    parts = dotted.split(".")
    if (ROOT.joinpath(*parts) / "__init__.py").is_file():
        return True
    return any(
        ROOT.joinpath(*parts[:n]).with_suffix(".py").is_file() for n in range(2, len(parts) + 1)
    )


def test_every_benchmark_a_page_names_is_there_and_every_one_is_listed():
    """A benchmark that the README, the manual, a docstring or a test names
    (``python -m benchmarks.<kind>.<script>``, ``benchmarks/<kind>/<script>.py``) exists, so
    a moved script leaves no dead command behind; and every script is in a table of
    docs/benchmarks.md and in its kind's list (``benchmarks/<kind>/__init__.py``)."""
    pages = [README, *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "tests").glob("*.py"))]
    pages += sorted((ROOT / "flatness").rglob("*.py")) + sorted((ROOT / "benchmarks").rglob("*.py"))
    dead = []
    for page in pages:
        text = page.read_text()
        for dotted in re.findall(r"\bbenchmarks(?:\.\w+)+", text):
            if not dotted.endswith(".md") and not _is_module(dotted):
                dead.append(f"{page.relative_to(ROOT)}: {dotted}")
        for path in re.findall(r"\bbenchmarks/[\w/]+\.py\b", text):
            if not (ROOT / path).is_file():
                dead.append(f"{page.relative_to(ROOT)}: {path}")
    assert not dead, dead
    table = (ROOT / "docs" / "benchmarks.md").read_text()
    scripts = sorted((ROOT / "benchmarks").glob("*/bench_*.py"))
    assert {p.parent.name for p in scripts} == {"speed", "studies"}, scripts
    for script in scripts:
        kind = script.parent.name
        assert f"| `{kind}/{script.name}` |" in table, script
        assert f"``{script.stem}``" in (script.parent / "__init__.py").read_text(), script


def _config_keys():
    """Every key of the config each option of a group composes, as ``(option, dotted key)``:
    the keys its file sets and those its schema supplies with the code's defaults (a file
    holds only what differs), under the group's name; ``flatness/conf/config.yaml``'s own at
    the top. Experiments (which only set keys that exist elsewhere), the ``clone`` (an
    ``algo`` option) and Hydra's own keys are left out."""
    from omegaconf import OmegaConf

    from flatness.cli.compose import compose_config
    from flatness.cli.config import CONF_DIR

    conf = Path(CONF_DIR)
    assert (conf / "config.yaml").is_file(), conf  # an empty walk would check nothing
    groups = ("data", "mdp", "model", "algo", "eval", "logger")
    root = OmegaConf.to_container(compose_config())
    stack = [("config.yaml", "", {k: v for k, v in root.items() if k not in (*groups, "clone")})]
    for group in groups:
        options = sorted((conf / group).glob("*.yaml"))
        assert options, group
        for path in options:
            extra = ["data.path=x.csv"] if path.stem == "historian" else []
            cfg = OmegaConf.to_container(compose_config(f"{group}={path.stem}", *extra))
            stack.append((f"{group}={path.stem}", group, cfg[group]))
    while stack:
        option, prefix, node = stack.pop()
        for key, value in node.items():
            name = f"{prefix}.{key}" if prefix else str(key)
            if isinstance(value, dict) and value:
                stack.append((option, name, value))
            else:
                yield option, name


def _documented(key: str, page: str) -> bool:
    """A key has an entry on the configuration page: its dotted name, a wildcard over one
    of its parents (``data.mill.*``, ``data.columns.<signal>``), or its own name in
    backticks in the section of its group (``## `algo```; keys of groups without one in
    the top-level section)."""
    parts = key.split(".")
    if re.search(rf"(?<![\w.]){re.escape(key)}(?![\w])", page):  # the whole name
        return True
    for i in range(1, len(parts)):
        parent = ".".join(parts[:i])
        if f"{parent}.*" in page or f"{parent}.<" in page:
            return True
    sections = dict(re.findall(r"^## `?([^`\n]+)`?\n(.*?)(?=^## |\Z)", page, re.M | re.S))
    section = sections.get(parts[0], sections.get("Top-level keys", ""))
    return f"`{parts[-1]}`" in section


def test_every_config_key_has_an_entry_on_the_configuration_page():
    page = (ROOT / "docs" / "configuration.md").read_text()
    keys = set(_config_keys())
    # the walk sees the keys a schema supplies, which no file sets
    assert {("eval=default", "eval.verdict.plan_dither_frac"), ("algo=sql", "algo.tau")} <= keys
    missing = sorted(f"{key} ({option})" for option, key in keys if not _documented(key, page))
    assert not missing, f"docs/configuration.md has no entry for: {missing}"


def test_the_configuration_check_names_a_renamed_key(tmp_path):
    """A key renamed in flatness/conf/ (here on a copy of the page's check) is reported by name."""
    page = (ROOT / "docs" / "configuration.md").read_text()
    assert _documented("eval.steady_horizon", page)
    assert not _documented("eval.steady_horizon_samples", page)
    assert not _documented("algo.loss.min_q_weights", page)
    assert not _documented("eval.fqe_step", page)  # a prefix of eval.fqe_steps is not it
    assert _documented("data.mill.sensor_noise_sd", page)  # under data.mill.*
    assert _documented("eval.verdict.plan_dither_frac", page)  # a nested block
    assert not _documented("eval.plan_dither_frac", page)  # its name before it moved there
