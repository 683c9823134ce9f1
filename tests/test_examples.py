"""Examples that cannot rot: every ``flatness-train``, ``flatness-data`` and
``flatness-model`` command line shown in the README and the manual composes against
``conf/`` (a renamed key, group or option fails, naming the page, the line and the key), and
``flatness-train``'s are checked as a run would check them; ``flatness-export`` and
``flatness-report`` lines use only their commands' flags."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import open_dict

from flatness.cli.config import CONF_DIR, register_configs, run_settings

ROOT = Path(__file__).parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
HYDRA_APPS = ("flatness-train", "flatness-data", "flatness-model")
PLACEHOLDER_VALUES = {
    "S": "0", "D": "1", "N": "4", "K": "12", "FILE": "mill_log.parquet", "PLACEHOLDER": "outputs/x",
}  # fmt: skip


def command_lines(page: Path) -> list[tuple[int, str, list[str]]]:
    """``(line number, command, arguments)`` of the flatness-* command lines in the page's
    ```bash blocks (continuations joined, comments and ``.venv/bin/`` dropped; a chain of
    commands split at ``&&``)."""
    out, in_block, pending, start = [], False, "", 0
    for number, line in enumerate(page.read_text().splitlines(), 1):
        if line.startswith("```"):
            in_block = line.strip() in ("```bash", "```sh", "```console") and not in_block
            continue
        if not in_block:
            continue
        if not pending:
            start = number
        pending += line.rstrip("\\").strip() + " "
        if line.rstrip().endswith("\\"):
            continue
        text, pending = re.sub(r"<[^>]*>", "PLACEHOLDER", pending), ""  # <a run dir>
        for part in text.split("&&"):
            words = shlex.split(part, comments=True)
            if words and words[0].startswith(".venv/bin/"):
                words[0] = words[0][len(".venv/bin/") :]
            if words and re.fullmatch(r"flatness-[a-z]+", words[0]):
                out.append((start, words[0], words[1:]))
    return out


def _overrides(args: list[str]) -> list[str]:
    """A command line's Hydra overrides as one job of it: ``-m`` dropped, the first value of a
    sweep, placeholders (``seed=S``, ``data.path=FILE``, ``<a run dir>``) given a value."""
    out = []
    for arg in args:
        if arg in ("-m", "--multirun") or arg.startswith("--"):
            continue
        key, _, value = arg.partition("=")
        value = PLACEHOLDER_VALUES.get(value, value)
        if "," in value and not value.startswith(("[", "'", '"')):  # a sweep: its first job
            value = value.split(",")[0]
        out.append(f"{key}={value}")
    return out


EXAMPLES = [
    pytest.param(page, number, command, args, id=f"{page.name}:{number}")
    for page in PAGES
    for number, command, args in command_lines(page)
]


def test_the_pages_show_commands():
    shown = {command for _, _, command, _ in (e.values for e in EXAMPLES)}
    assert {"flatness-train", "flatness-data", "flatness-export", "flatness-report"} <= shown
    assert len(EXAMPLES) > 50


@pytest.mark.parametrize("page, number, command, args", EXAMPLES)
def test_a_documented_command_line_composes(page, number, command, args, tmp_path):
    where = f"{page.relative_to(ROOT)} line {number}: {command} {' '.join(args)}"
    if command in HYDRA_APPS:
        if "--cfg" in args or "--help" in args:
            return
        overrides = _overrides(args)
        register_configs()
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            try:
                cfg = compose(
                    "config",
                    overrides=[f"paths.cache_dir={tmp_path}", *overrides],
                    return_hydra_config=True,
                )
            except Exception as err:
                pytest.fail(f"{where}: does not compose: {err}")
        if command == "flatness-train":
            with open_dict(cfg):
                del cfg["hydra"]  # the launcher's own; composed above, resolved at run time
            try:
                run_settings(cfg)
            except Exception as err:
                pytest.fail(f"{where}: {err}")
        return
    from flatness.cli import export, report

    parser = {"flatness-export": export.parser, "flatness-report": report.parser}.get(command)
    if parser is None:
        pytest.fail(f"{where}: no check for {command}")
    try:
        parser().parse_args(args)
    except SystemExit:
        pytest.fail(f"{where}: the command's flags do not parse")


def test_an_experiment_that_is_not_there_is_an_error(tmp_path):
    """A misspelt experiment stops the run, listing the experiments, instead of running the
    default configuration."""
    from hydra.errors import MissingConfigException

    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        with pytest.raises(MissingConfigException, match="recommended_sql"):
            compose("config", overrides=[f"paths.cache_dir={tmp_path}", "experiment=recomended"])
