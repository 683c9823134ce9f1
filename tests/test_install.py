"""The package as a user installs it: a wheel, installed without ``-e``, run from a directory
outside the clone. Its configs ship inside it (``pkg://flatness.conf``), and a user's own
config directory adds experiments without copying the shipped ones (``--config-dir``).

The wheel is installed with ``--no-deps`` into a directory of its own, this environment's
packages serving as its dependencies (no torch is downloaded); the commands run with that
directory first on ``PYTHONPATH``, so they import the installed copy, not the checkout.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]


def _run(args, cwd, env, timeout=600):
    done = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f"{args}: rc {done.returncode}\n{done.stdout}\n{done.stderr}"
    return done


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """``(site, env, wheel)``: the wheel of this checkout installed into ``site``."""
    tmp = tmp_path_factory.mktemp("install")
    wheels, site, src = tmp / "wheels", tmp / "site", tmp / "src"
    # the checkout's files as git sees them (tracked, and untracked but not ignored), copied,
    # so that the build leaves nothing in the checkout; no build isolation: the build
    # backend (setuptools) is this environment's, nothing is downloaded
    listed = (
        subprocess.run(
            [
                "git",
                "-C",
                str(ROOT),
                "ls-files",
                "-z",
                "--cached",
                "--others",
                "--exclude-standard",
            ],
            capture_output=True,
            check=True,
        )
        .stdout.decode()
        .split("\0")
    )
    for name in filter(None, listed):
        if (ROOT / name).is_file():  # a file deleted but not yet committed is left out
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, src / name)
    _run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(wheels),
            str(src),
        ],
        tmp,
        None,
    )
    (wheel,) = wheels.glob("flatness-*.whl")
    _run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--no-deps",
            "-q",
            "--target",
            str(site),
            str(wheel),
        ],
        tmp,
        None,
    )
    env = {**os.environ, "PYTHONPATH": str(site), "OMP_NUM_THREADS": "1"}
    return site, env, wheel


def test_the_wheel_holds_the_configs(installed):
    _, _, wheel = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = {
        f"flatness/conf/{p.relative_to(ROOT / 'flatness' / 'conf').as_posix()}"
        for p in (ROOT / "flatness" / "conf").rglob("*.yaml")
    }
    assert "flatness/conf/config.yaml" in shipped
    assert shipped <= names, sorted(shipped - names)


def test_the_installed_package_is_not_the_checkout(installed, tmp_path):
    site, env, _ = installed
    done = _run([sys.executable, "-c", "import flatness; print(flatness.__file__)"], tmp_path, env)
    assert Path(done.stdout.strip()).is_relative_to(site), done.stdout


def test_installed_commands_run_outside_the_clone(installed, tmp_path):
    """``flatness-data experiment=smoke`` and ``flatness-train`` of the installed wheel, from
    a working directory with no ``conf/`` in sight; the run is the user's own experiment in a
    config directory of their own (``--config-dir``), composed on the shipped ``smoke``."""
    site, env, _ = installed
    bin_dir = site / "bin"
    cache = tmp_path / "cache"
    data = _run(
        [
            sys.executable,
            str(bin_dir / "flatness-data"),
            "experiment=smoke",
            f"paths.cache_dir={cache}",
            f"hydra.run.dir={tmp_path / 'data_run'}",
        ],
        tmp_path,
        env,
    )
    assert "coils" in data.stdout, data.stdout
    own = tmp_path / "my_conf" / "experiment"
    own.mkdir(parents=True)
    (own / "my_smoke.yaml").write_text(
        "# @package _global_\n"
        "defaults:\n  - smoke\n  - override /algo: bc\n  - _self_\n"
        "seed: 7\n"
        "data:\n  num_coils: 20\n  coil_length: 200\n"  # the smoke mill: flatness-data's cache
        "train:\n  steps: 100\n  eval_every: 50\n  checkpoint_every: 100\n"
        "eval:\n  episodes: 4\n  final_episodes: 8\n"
    )
    run = tmp_path / "run"
    _run(
        [
            sys.executable,
            str(bin_dir / "flatness-train"),
            "--config-dir",
            str(tmp_path / "my_conf"),
            "experiment=my_smoke",
            "report=false",
            f"paths.cache_dir={cache}",
            f"hydra.run.dir={run}",
        ],
        tmp_path,
        env,
    )
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    assert (cfg["seed"], cfg["algo"]["name"], cfg["train"]["steps"]) == (7, "bc", 100)
    assert cfg["model"]["pnn"]["max_epochs"] == 5  # the shipped smoke, found in the package
    assert (run / "summary.json").is_file() and (run / "policy.pt").is_file()
