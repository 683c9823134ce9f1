"""Killed cache writes and damaged cache entries: a later run never reads a partial or
altered dataset or PNN; it rebuilds it, and says so."""

from __future__ import annotations

import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from flatness.cache import TMP_PREFIX
from flatness.cli.compose import build, compose_config, evaluation_model_of
from flatness.data.dataset import is_complete, verify_dataset

SMALL = [
    "data.num_coils=12",
    "data.coil_length=120",
    "model.pnn.max_epochs=3",
    "model.quality.horizons=[1]",
    "model.quality.max_windows=100",
]


def cfg_for(cache: Path, *extra):
    return compose_config(*SMALL, *extra, cache_dir=cache)


def final_entries(cache: Path, kind: str) -> list[Path]:
    root = cache / kind
    return [p for p in root.iterdir() if not p.name.startswith(TMP_PREFIX)] if root.is_dir() else []


def kill_at_random(cmd: list[str], rng: random.Random, low: float, high: float) -> bool:
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(rng.uniform(low, high))
    killed = proc.poll() is None
    if killed:
        proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=120)
    return killed


def test_killed_dataset_and_pnn_writes_leave_nothing_a_later_run_reads(tmp_path):
    """Seeded SIGKILLs of flatness-model (which simulates, writes the dataset, fits and
    writes the PNN) until 5 hit a running job; after each, every final cache entry is
    complete and intact."""
    cache = tmp_path / "cache"
    cmd = [sys.executable, "-m", "flatness.cli.model", f"paths.cache_dir={cache}", *SMALL]
    # the kills fall inside a job's run, however fast this machine is today: its length
    # measured once, on a cache of its own
    t0 = time.perf_counter()
    whole = [*cmd[:3], f"paths.cache_dir={tmp_path / 'timed'}", *SMALL]
    subprocess.run(whole, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    seconds = time.perf_counter() - t0
    rng = random.Random(9)
    kills = attempts = 0
    while kills < 5 and attempts < 12:
        attempts += 1
        kills += kill_at_random(cmd, rng, 0.3 * seconds, 0.95 * seconds)
        for entry in final_entries(cache, "dataset"):
            assert is_complete(entry) and verify_dataset(entry) is None, entry
        for entry in final_entries(cache, "pnn"):
            assert (entry / "model.pt").is_file() and (entry / "model.pt.sha256").is_file()
        if final_entries(cache, "pnn") and kills < 5:  # finished before a kill: again
            shutil.rmtree(cache)
    print(f"flatness-model: {kills} SIGKILLs hit a running job in {attempts} attempts")
    assert kills == 5, (kills, attempts)
    model, metrics, info = evaluation_model_of(cfg_for(cache), verbose=False)
    assert verify_dataset(info["dataset"]) is None and metrics["quality"]


def test_a_damaged_dataset_entry_is_rebuilt_not_read(tmp_path, capsys):
    cfg = cfg_for(tmp_path / "cache")
    path, meta, cached = build(cfg)
    target = path / "td" / "next" / "reward.memmap"
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit: a plausible reward, silently wrong
    target.write_bytes(bytes(data))
    assert "hash to" in verify_dataset(path)
    again, meta2, cached2 = build(cfg)
    assert again == path and not cached2 and verify_dataset(again) is None
    assert meta2["content_hash"] == meta["content_hash"]  # the same data, rebuilt
    assert f"dataset cache entry {path} is damaged" in capsys.readouterr().err


def test_a_damaged_pnn_entry_is_refitted_not_read(tmp_path, capsys):
    cfg = cfg_for(tmp_path / "cache")
    _, _, info = evaluation_model_of(cfg, verbose=False)
    model_file = Path(info["entry"]) / "model.pt"
    model_file.write_bytes(model_file.read_bytes()[:-100])  # cut short
    _, _, info2 = evaluation_model_of(cfg, verbose=False)
    assert not info2["cached"] and Path(info2["entry"]) == Path(info["entry"])
    assert "pnn cache entry" in capsys.readouterr().err
    _, _, info3 = evaluation_model_of(cfg, verbose=False)
    assert info3["cached"]
