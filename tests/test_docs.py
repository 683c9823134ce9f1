"""The manual builds without a warning, and the README stays a front page whose commands
are the ones CI runs."""

import os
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
