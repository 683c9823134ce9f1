"""Examples that cannot rot: every ``flatness-train``, ``flatness-data`` and
``flatness-model`` command line shown in the README and the manual composes against
``flatness/conf/`` (a renamed key, group or option fails, naming the page, the line and the
key), and ``flatness-train``'s are checked as a run would check them; ``flatness-export`` and
``flatness-report`` lines use only their commands' flags. The short ones run end to end: the
ingestion lines on a generated log, the export lines on a short run, the ``--zoo`` example
file through the ranking benchmark."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import open_dict

from flatness.cli.compose import compose_config
from flatness.cli.config import run_settings
from flatness.stand import paper

PAPER = paper()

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


def _user_config_dir(page: Path, args: list[str], tmp_path: Path) -> list[str]:
    """``--config-dir DIR``: the page's YAML files of ``DIR`` (a ```yaml block whose first line
    is ``# DIR/<file>.yaml``) written under ``tmp_path``, as the search-path override that
    ``--config-dir`` makes; none without the flag."""
    if "--config-dir" not in args:
        return []
    name = args[args.index("--config-dir") + 1]
    blocks = re.findall(r"```yaml\n# (\S+\.yaml)\n(.*?)```", page.read_text(), re.S)
    own = [(rel, text) for rel, text in blocks if rel.startswith(name.rstrip("/") + "/")]
    assert own, f"{page.name}: --config-dir {name} but no ```yaml block of a file under it"
    for rel, text in own:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    return [f"hydra.searchpath=[file://{tmp_path / name}]"]


def _overrides(args: list[str]) -> list[str]:
    """A command line's Hydra overrides as one job of it: ``-m`` dropped, the first value of a
    sweep, placeholders (``seed=S``, ``data.path=FILE``, ``<a run dir>``) given a value."""
    out = []
    args = list(args)
    if "--config-dir" in args:  # a flag with a value (see _user_config_dir)
        del args[args.index("--config-dir") : args.index("--config-dir") + 2]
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
        overrides = [*_user_config_dir(page, args, tmp_path), *_overrides(args)]
        try:
            cfg = compose_config(*overrides, cache_dir=tmp_path, hydra_config=True)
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

    with pytest.raises(MissingConfigException, match="recommended_sql"):
        compose_config("experiment=recomended", cache_dir=tmp_path)


# ----------------------------------------------------------------- the short ones, run
def _run(module: str, args: list[str], cwd: Path, timeout: int = 600):
    """``python -m module args`` (or ``python module args`` for a script) in ``cwd`` (its
    outputs/ and cache land there)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    head = [module] if module.endswith(".py") else ["-m", module]
    return subprocess.run(
        [sys.executable, *head, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
        env=env,
    )


def _examples(command: str, needle: str = "") -> list:
    return [e for e in EXAMPLES if e.values[2] == command and needle in " ".join(e.values[3])]


@pytest.fixture(scope="module")
def mill_log(tmp_path_factory):
    """A generated historian log in the three forms the pages show: ``mill_log.parquet``
    with the stand's column names, ``export/`` as a plant's CSV export (';' separated, ','
    decimals, its own column names, the force in MN and the tilt in µm), two files, and
    ``shapemeter_long.csv``, one row per zone and sample under the shapemeter's labels."""
    from flatness.plant.simulate import simulate_log

    d = tmp_path_factory.mktemp("mill")
    log = simulate_log(num_coils=12, coil_length=300, seed=5)[list(PAPER.log_columns)]
    log.to_parquet(d / "mill_log.parquet", index=False)
    names = {"coil_id": "COIL_NO", "time_s": "TIMESTAMP", "rolling_force_kN": "RF_MN"}
    export = log.rename(columns={**names, "roll_tilt_mm": "TILT_UM"})
    export["RF_MN"] /= 1000
    export["TILT_UM"] *= 1000
    (d / "export").mkdir()
    coils = sorted(export["COIL_NO"].unique())
    for name, part in (("a.csv", coils[:6]), ("b.csv", coils[6:])):
        rows = export[export["COIL_NO"].isin(part)]
        rows.to_csv(d / "export" / name, sep=";", decimal=",", index=False)
    tags = ("DS_EDGE", "DS_QUARTER", "OS_QUARTER", "OS_EDGE")
    labels = dict(zip(PAPER.flatness_names, tags, strict=True))
    rest = [c for c in log.columns if c not in labels]
    long = log.melt(id_vars=rest, value_vars=list(labels), var_name="ZONE", value_name="FLAT_I")
    long["ZONE"] = long["ZONE"].map(labels)
    long.sort_values(["coil_id", "step"], kind="stable").to_csv(
        d / "shapemeter_long.csv", index=False
    )
    plain = _run("flatness.cli.data", ["data=historian", "data.path=mill_log.parquet"], d)
    assert plain.returncode == 0, plain.stderr[-2000:]
    return d, len(log), _signal_table(plain.stdout)


def _signal_table(stdout: str) -> list[str]:
    """The rows of the signal summary ``flatness-data`` prints (one per signal)."""
    return [
        line for line in stdout.splitlines() if line.split()[:1] in ([n] for n in PAPER.signals)
    ]


@pytest.mark.parametrize("page, number, command, args", _examples("flatness-data", "historian"))
def test_an_ingestion_example_runs_on_a_generated_file(mill_log, page, number, command, args):
    """Each documented ``flatness-data data=historian`` line, as written, on the generated
    log: every row read and kept, and the same signal ranges as the schema-named file (the
    column map and unit factors of the export example undo its MN and µm)."""
    d, rows, table = mill_log
    done = _run("flatness.cli.data", args, d)
    where = f"{page.name} line {number}"
    assert done.returncode == 0, f"{where}: {done.stderr[-2000:]}"
    assert f"{rows} rows read" in done.stdout and f"{rows} kept" in done.stdout, where
    assert len(table) == 8 and _signal_table(done.stdout) == table, where


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A short run (the smoke settings, BC, 100 updates) whose directory the export lines
    are run on."""
    d = tmp_path_factory.mktemp("export")
    args = ["experiment=smoke", "algo=bc", "train.steps=100", "report=false"]
    args += ["data.num_coils=12", "data.coil_length=200", "hydra.run.dir=outputs/run"]
    done = _run("flatness.cli.train", args, d)
    assert done.returncode == 0, done.stderr[-2000:]
    return d


def _unique_lines(command: str) -> list:
    """The documented lines of ``command`` with the same arguments once, named by every
    page and line that shows them."""
    seen: dict[tuple[str, ...], list[str]] = {}
    for e in _examples(command):
        page, number, _, args = e.values
        seen.setdefault(tuple(args), []).append(f"{page.name}:{number}")
    return [pytest.param(list(args), id="+".join(where)) for args, where in seen.items()]


@pytest.mark.parametrize("args", _unique_lines("flatness-export"))
def test_an_export_example_runs(trained_run, args):
    """Each documented ``flatness-export`` line on a run directory: it writes the file the
    line names (the command checks the exported file against the policy before it ends)."""
    args = [a.replace("outputs/PLACEHOLDER", "outputs/run") for a in args]
    done = _run("flatness.cli.export", args, trained_run)
    assert done.returncode == 0, f"{' '.join(args)}: {done.stderr[-2000:]}"
    fmt = args[args.index("--format") + 1] if "--format" in args else "onnx"
    written = {"onnx": "policy.onnx", "torchscript": "policy.torchscript.pt"}[fmt]
    assert (trained_run / "outputs" / "run" / written).is_file()


def _zoo_file() -> str:
    """The ``mine.py`` of docs/evaluation.md ("Your own candidates"), as the page shows it."""
    text = (ROOT / "docs" / "evaluation.md").read_text()
    block = re.search(r"```python\n(# mine\.py.*?)```", text, re.S)
    assert block, "docs/evaluation.md shows no mine.py"
    return block.group(1)


@pytest.mark.slow  # about two minutes: the ranking benchmark on a small dataset
def test_the_zoo_example_file_is_ranked(tmp_path):
    """The page's ``mine.py`` through ``bench_ranking.py --zoo`` (small settings): its
    candidate is scored beside the zoo on the plant and in the models."""
    (tmp_path / "mine.py").write_text(_zoo_file())
    args = ["--zoo", "mine.py", "--episodes", "4", "--steps", "20", "--overrides"]
    args += ["data.num_coils=20", "data.coil_length=400", "model.pnn.max_epochs=2"]
    script = ROOT / "benchmarks" / "studies" / "bench_ranking.py"  # its outputs/ in tmp_path
    done = _run(str(script), args, tmp_path, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "user:integral_0.1" in done.stdout
    assert done.stdout.strip().splitlines()[-1].startswith("rho ")


def test_the_zoo_example_file_loads_and_acts(tmp_path):
    """The page's ``mine.py`` loads as ``--zoo`` loads it, and its candidate acts within
    the bounds on the plant from a handover (the quick half of the check above)."""
    from flatness.controllers.handover import Handover
    from flatness.envs import MillEnv
    from flatness.evaluation.ranking import load_user_zoo
    from flatness.evaluation.rollout import closed_loop, factory_pi

    (tmp_path / "mine.py").write_text(_zoo_file())
    zoo = load_user_zoo(tmp_path / "mine.py", 0.2, None)
    assert list(zoo) == ["user:integral_0.1"]
    env = MillEnv(batch_size=2, coil_length=80, seed=0)
    ctrl = Handover(factory_pi(env, 0), zoo["user:integral_0.1"](env), 30)
    action = closed_loop(env, ctrl, 60)["action"]
    low, high = PAPER.action_bounds()
    assert torch.isfinite(action).all() and (action >= low).all() and (action <= high).all()
