"""Each default once: the parameter dataclasses hold the defaults, and a group's default
option (the one ``flatness/conf/config.yaml`` selects) sets a key to another value only with
a comment saying why, on that line or on a comment line above it. ``shipped_algo`` gives
what ``algo=<name>`` composes."""

from __future__ import annotations

import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import yaml
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, ListConfig, OmegaConf

from flatness.cli.compose import compose_config, shipped_algo
from flatness.cli.config import CONF_DIR, plain, register_configs

register_configs()
CONF = Path(CONF_DIR)


@dataclass(frozen=True)
class Change:
    """A key a YAML file sets to a value other than its schema's default."""

    key: str
    value: Any
    default: Any
    explained: bool  # a comment on its line, or a comment line right above it


def _comment_after(line: str, column: int) -> bool:
    rest = line[column:].lstrip()
    return rest.startswith("#") or (rest.startswith(":") and rest[1:].lstrip().startswith("#"))


def changes(path: Path, schema: DictConfig | type) -> list[Change]:
    """The keys ``path`` sets (its ``defaults`` list aside) to a value other than the
    default of ``schema`` (a dataclass, or a structured config of one). Keys the schema gives
    no default (inside a mapping of any keys, a mandatory ``???``) are no change."""
    text = path.read_text()
    lines = text.splitlines()
    defaults = schema if isinstance(schema, DictConfig) else OmegaConf.structured(schema)
    found: list[Change] = []

    def walk(node: yaml.MappingNode, default: DictConfig, prefix: str) -> None:
        for key_node, value_node in node.value:
            key = key_node.value
            if (not prefix and key == "defaults") or key not in default:
                continue
            if OmegaConf.is_missing(default, key):
                continue
            was = default[key]
            if isinstance(value_node, yaml.MappingNode) and isinstance(was, DictConfig):
                walk(value_node, was, f"{prefix}{key}.")
                continue
            value = yaml.safe_load(yaml.serialize(value_node))
            if isinstance(was, DictConfig | ListConfig):
                was = OmegaConf.to_container(was)
            if value == was:
                continue
            row = key_node.start_mark.line
            above = lines[row - 1].strip() if row > 0 else ""
            explained = (
                _comment_after(lines[value_node.end_mark.line], value_node.end_mark.column)
                or _comment_after(lines[row], key_node.end_mark.column)
                or above.startswith("#")
            )
            found.append(Change(f"{prefix}{key}", value, was, explained))

    root = yaml.compose(text)
    if root is not None:
        walk(root, defaults, "")
    return found


def _schema_of(group: str, option: str) -> DictConfig:
    """The schema a group's file composes on: its ``/schema/<name>@_here_`` entry, or that of
    the file of its group it builds on."""
    doc = yaml.safe_load((CONF / group / f"{option}.yaml").read_text()) or {}
    for entry in doc.get("defaults", []):
        if isinstance(entry, str) and entry.startswith("/schema/"):
            name = entry.removeprefix("/schema/").split("@")[0]
            return ConfigStore.instance().load(f"schema/{name}.yaml").node
        if isinstance(entry, str) and entry != "_self_":
            return _schema_of(group, entry)
    raise AssertionError(f"{group}/{option}.yaml names no schema")


def default_options() -> dict[str, tuple[str, str]]:
    """``{package: (group, option)}`` of ``flatness/conf/config.yaml``'s defaults list."""
    doc = yaml.safe_load((CONF / "config.yaml").read_text())
    out = {}
    for entry in doc["defaults"]:
        if not isinstance(entry, dict):
            continue  # the root schema, _self_
        ((name, option),) = entry.items()
        if option is None or name.startswith("optional "):
            continue  # experiment: none by default; experiment_data: optional
        group, _, package = name.partition("@")
        out[package or group] = (group, option)
    return out


def test_the_default_options_change_a_default_only_with_a_reason():
    options = default_options()
    assert set(options) == {"stand", "data", "mdp", "model", "algo", "clone", "eval", "logger"}
    # a stand's description is data (flatness.stand.Stand.from_dict checks it), no code default
    options.pop("stand")
    found = {
        f"{group}/{option}.yaml": changes(
            CONF / group / f"{option}.yaml", _schema_of(group, option)
        )
        for group, option in options.values()
    }
    found["config.yaml"] = changes(
        CONF / "config.yaml", ConfigStore.instance().load("root_schema.yaml").node
    )
    unexplained = sorted(
        f"{file}: {c.key}: {c.value!r} (default {c.default!r})"
        for file, found_there in found.items()
        for c in found_there
        if not c.explained
    )
    assert not unexplained, (
        "a default option changes a default without a comment saying why (on the line or "
        f"on a comment line above it): give the reason, or change the code's default: {unexplained}"
    )
    assert any(found.values())  # the files were read: they do change defaults, with reasons


def _planted(tmp_path: Path) -> Path:
    path = tmp_path / "planted.yaml"
    path.write_text(
        "defaults:\n"
        "  - /schema/planted@_here_\n"
        "  - _self_\n"
        "\n"
        "size: 4            # the default: no change\n"
        "rate: 0.2\n"
        "name: 'b #c'\n"
        "# a reason on the line above\n"
        "sizes: [32, 32]\n"
        "ratio: 0.5  # a reason on the line\n"
        "inner:\n"
        "  depth: 5\n"
        "  width: 2\n"
        "anything:\n"
        "  free: 1\n"
        "flag: true  # the default, commented\n"
    )
    return path


@dataclass
class _Inner:
    depth: int = 3
    width: int = 2


@dataclass
class _Planted:
    size: int = 4
    rate: float = 0.1
    name: str = "a"
    sizes: list[int] = field(default_factory=lambda: [64, 64])
    ratio: float = 0.25
    inner: _Inner = field(default_factory=_Inner)
    anything: dict[str, Any] = field(default_factory=dict)
    flag: bool = True


def test_the_check_reports_a_planted_change_without_a_reason(tmp_path):
    found = {c.key: c for c in changes(_planted(tmp_path), _Planted)}
    assert set(found) == {"rate", "name", "sizes", "ratio", "inner.depth"}
    unexplained = sorted(k for k, c in found.items() if not c.explained)
    # a comment on another key's line explains nothing; nor does '#' inside a string
    assert unexplained == ["inner.depth", "name", "rate"]
    assert (found["rate"].value, found["rate"].default) == (0.2, 0.1)
    assert (found["sizes"].value, found["sizes"].default) == ([32, 32], [64, 64])


@pytest.mark.parametrize("name", sorted(p.stem for p in (CONF / "algo").glob("*.yaml")))
def test_shipped_algo_is_what_the_option_composes(name):
    assert shipped_algo(name) == plain(compose_config(f"algo={name}").algo)


def test_a_schema_block_is_the_parameter_dataclass_itself():
    """``algo.residual`` and ``algo.teacher`` are ResidualParams and TeacherParams in the
    schema, ``eval.verdict`` is VerdictParams: no hand copy of their fields."""
    from flatness.cli.config import AlgoConfig
    from flatness.controllers.residual import ResidualParams
    from flatness.controllers.teacher import TeacherParams
    from flatness.evaluation import EvalParams
    from flatness.evaluation.verdict import VerdictParams

    algo = typing.get_type_hints(AlgoConfig)
    assert typing.get_args(algo["residual"]) == (ResidualParams, type(None))
    assert typing.get_args(algo["teacher"]) == (TeacherParams, type(None))
    assert ConfigStore.instance().load("schema/eval.yaml").node._metadata.object_type is EvalParams
    assert typing.get_type_hints(EvalParams)["verdict"] is VerdictParams


def test_a_librarys_info_lines_stay_out_of_a_runs_output():
    """The job's logging as Hydra configures it: matplotlib's font-cache INFO line (written
    the first time a report draws) is not printed; a warning of it, and the package's own
    INFO lines, still are."""
    import io
    import logging
    import logging.config

    cfg = compose_config(hydra_config=True)
    logging_cfg = OmegaConf.to_container(cfg.hydra.job_logging, resolve=False)
    logging_cfg["handlers"] = {
        "capture": {"class": "logging.StreamHandler", "stream": "ext://sys.stderr"}
    }
    logging_cfg["root"]["handlers"] = ["capture"]
    before = {name: logging.getLogger(name).level for name in ("matplotlib", "flatness")}
    try:
        logging.config.dictConfig(logging_cfg)
        out = io.StringIO()
        logging.getLogger().handlers[0].setStream(out)
        logging.getLogger("matplotlib.font_manager").info("generated new fontManager")
        logging.getLogger("matplotlib.font_manager").warning("a font is missing")
        logging.getLogger("flatness.cli").info("the run's own line")
        text = out.getvalue()
    finally:
        logging.config.dictConfig({"version": 1, "disable_existing_loggers": False})
        for name, level in before.items():
            logging.getLogger(name).setLevel(level)
    assert "fontManager" not in text and "a font is missing" in text, text
    assert "the run's own line" in text, text
