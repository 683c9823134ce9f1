"""The dataset: TorchRL offline layout, coil-wise split, stats from train, atomic store."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from flatness.cache import TMP_PREFIX
from flatness.cli.compose import build, compose_config
from flatness.data.dataset import load_dataset, split_coils
from flatness.data.mdp import build_transitions
from flatness.plant.simulate import simulate_log
from flatness.schema import ConfigError
from flatness.stand import paper

PAPER = paper()


@pytest.fixture(scope="module")
def small_log():
    return simulate_log(num_coils=4, coil_length=30, seed=3)


@pytest.mark.parametrize("mdp", ["paper", "markov"])
def test_transition_layout(small_log, mdp):
    td, coils = build_transitions(small_log, mdp)
    n, d = 4 * 29, 4 if mdp == "paper" else 8
    assert td.batch_size == torch.Size([n]) and coils == [1, 2, 3, 4]
    spec = {
        "observation": ((n, d), torch.float32),
        "action": ((n, 4), torch.float32),
        ("next", "observation"): ((n, d), torch.float32),
        ("next", "reward"): ((n, 1), torch.float32),
        "coil_id": ((n,), torch.int64),
        "step": ((n,), torch.int64),
    }
    for flag in ("done", "terminated", "truncated"):
        spec[flag] = spec[("next", flag)] = ((n, 1), torch.bool)
    for key, (shape, dtype) in spec.items():
        assert td[key].shape == shape and td[key].dtype == dtype, key
    # coil ends are truncated, never terminated; done mirrors truncated
    last = td["step"] == 28
    assert torch.equal(td["next", "truncated"].squeeze(-1), last)
    assert torch.equal(td["next", "done"], td["next", "truncated"])
    assert not td["next", "terminated"].any() and not td["done"].any()
    # transitions chain within a coil and never cross a boundary
    inner = ~last
    assert torch.equal(td["next", "observation"][inner], td["observation"][1:][inner[:-1]])
    assert (td["coil_id"][1:][inner[:-1]] == td["coil_id"][:-1][inner[:-1]]).all()
    # reward: paper Eq. 9 on the next observation against mdp.target, physical units
    err_next = td["next", "observation"][:, :4] - torch.tensor(PAPER.target)
    assert torch.allclose(td["next", "reward"].squeeze(-1), -err_next.abs().mean(-1))
    # physical units, straight from the log
    first = small_log[(small_log.coil_id == 1) & (small_log.step == 0)]
    assert np.allclose(td["action"][0].numpy(), first[list(PAPER.action_names)].to_numpy()[0])


def test_the_reward_measures_against_mdp_target(small_log):

    target = [1.0, -0.5, 0.25, -2.0]
    td, _ = build_transitions(small_log, "paper", target=target)
    y = td["next", "observation"][:, :4]
    expected = -(y - torch.tensor(target)).abs().mean(-1, keepdim=True)
    assert torch.allclose(td["next", "reward"], expected)
    default, _ = build_transitions(small_log, "paper")
    y_target = y - torch.tensor(PAPER.target)
    assert torch.allclose(default["next", "reward"], -y_target.abs().mean(-1, keepdim=True))


@pytest.mark.parametrize(
    "target, message",
    [
        ([0.0, 0.0, 0.0], "mdp.target must be 4 finite values"),
        ([0.0, 0.0, 0.0, float("nan")], "mdp.target must be 4 finite values"),
        (["a", 0, 0, 0], "mdp.target must be 4 numbers"),
        ([0.0, 0.0, 0.0, 5.0], "mdp.target: 5.0 I for flatness_4 is outside its plausible range"),
    ],
)
def test_a_bad_target_is_refused_naming_the_key(target, message):
    from flatness.data.mdp import check_mdp

    with pytest.raises(ConfigError, match=message):
        check_mdp("paper", "absolute", target)


def test_markov_needs_actual_positions(small_log):
    with pytest.raises(ValueError, match="wr_bending_kN_actual"):
        build_transitions(small_log.drop(columns=["wr_bending_kN_actual"]), "markov")


def test_split_is_by_coil_deterministic_and_disjoint():
    ids = list(range(100, 200))
    fr = {"train": 0.8, "val": 0.1, "test": 0.1}
    a, b = split_coils(ids, fr, seed=0), split_coils(ids, fr, seed=0)
    assert a == b and split_coils(ids, fr, seed=1) != a
    sets = [set(a[k]) for k in ("train", "val", "test")]
    assert [len(s) for s in sets] == [80, 10, 10]
    assert set.union(*sets) == set(ids) and sum(len(s) for s in sets) == len(ids)
    with pytest.raises(ConfigError, match=r"data.split: train \+ val \+ test must be 1"):
        split_coils(ids, {"train": 0.8, "val": 0.3, "test": 0.1}, seed=0)


def test_flatness_data_writes_dataset_and_reuses_it(tmp_path):
    cfg = compose_config(
        "data.num_coils=10", "data.coil_length=40", "data.seed=4", cache_dir=tmp_path / "cache"
    )
    path, meta, cached = build(cfg)
    assert not cached and (path / "log.parquet").is_file() and (path / "report.json").is_file()
    td, meta2 = load_dataset(path)
    assert meta2 == json.loads(json.dumps(meta))
    assert td.batch_size[0] == meta["n_transitions"] == 10 * 39
    # split by coil, disjoint, recorded by original coil id; each split one slice
    split = meta["split"]
    assert sorted(split["train"] + split["val"] + split["test"]) == meta["coil_ids"]
    assert len(set(split["train"]) & set(split["val"] + split["test"])) == 0
    code_of = {c: i for i, c in enumerate(meta["coil_ids"])}
    for name, (a, b) in meta["split_ranges"].items():
        coils = {meta["coil_ids"][c] for c in td["coil_id"][a:b].tolist()}
        assert coils == set(split[name])
    # normalisation from train transitions only
    train = torch.isin(td["coil_id"], torch.tensor([code_of[c] for c in split["train"]]))
    obs = td["observation"][train].double()
    assert np.allclose(meta["normalisation"]["observation"]["mean"], obs.mean(0), atol=1e-6)
    assert np.allclose(meta["normalisation"]["observation"]["std"], obs.std(0, unbiased=False))
    everything = td["observation"].double().mean(0)
    assert not np.allclose(meta["normalisation"]["observation"]["mean"], everything, atol=1e-6)
    low, high = PAPER.action_bounds()
    assert meta["normalisation"]["action"]["low"] == low.tolist()
    assert meta["mdp"]["name"] == "paper" and meta["content_hash"].startswith("sha256:")
    # same configs: the cached entry is found, nothing rebuilt
    again = build(
        compose_config(
            "data.num_coils=10", "data.coil_length=40", "data.seed=4", cache_dir=tmp_path / "cache"
        )
    )
    assert again[0] == path and again[2]
    other = build(
        compose_config(
            "data.num_coils=10", "data.coil_length=40", "data.seed=5", cache_dir=tmp_path / "cache"
        )
    )
    assert other[0] != path and other[1]["content_hash"] != meta["content_hash"]


def test_interrupted_write_leaves_nothing_to_read(tmp_path, monkeypatch):
    import flatness.data.ingest as ingest

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ingest.TransitionWriter, "write", interrupted)
    cfg = compose_config("data.num_coils=2", "data.coil_length=30", cache_dir=tmp_path / "cache")
    with pytest.raises(KeyboardInterrupt):
        build(cfg)
    entries = list((tmp_path / "cache" / "dataset").iterdir())
    assert entries == []  # neither a final entry nor a temporary one
    monkeypatch.undo()
    path, _, cached = build(cfg)  # the next run builds it from scratch
    assert not cached and not any(p.name.startswith(TMP_PREFIX) for p in path.parent.iterdir())


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("data.num_coils=0", "data.num_coils must be >= 1"),
        ("data.coil_length=1", "data.coil_length must be >= 2"),
        ("data.mill.sensor_noise_sd=-0.2", "data.mill.sensor_noise_sd is a noise level"),
        ("stand.zones.flatness_4.position=1.5", "stand.zones.flatness_4.position must lie"),
        ("bounds.wr_bending_kN=[104,65]", "bounds.wr_bending_kN: low must be below high"),
        ("data.split.val=0.5", "data.split: train \\+ val \\+ test must be 1"),
        ("mdp.name=bellman", "mdp.name must be one of"),
        ("mdp.action=delta", "mdp.action must be one of"),
        ("data.validation.policy.gap=clip", "data.validation.policy.gap must be one of"),
        ("data.validation.min_coil_length=1", "data.validation.min_coil_length must be"),
    ],
)
def test_bad_config_stops_before_any_work(tmp_path, override, message):
    with pytest.raises(ConfigError, match=message):
        build(compose_config(override, cache_dir=tmp_path / "cache"))
    assert not (tmp_path / "cache").exists()


def test_cli_reports_config_errors_without_traceback(tmp_path):
    import subprocess
    import sys

    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "flatness.cli.data",
            "data.num_coils=0",
            f"paths.cache_dir={tmp_path}",
            f"hydra.run.dir={tmp_path}/run",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2
    assert "flatness-data: config error: data.num_coils must be >= 1" in out.stderr
    assert "Traceback" not in out.stderr


def test_synthetic_report_names_the_final_log(tmp_path):
    path, meta, _ = build(
        compose_config("data.num_coils=2", "data.coil_length=30", cache_dir=tmp_path / "cache")
    )
    report = json.loads((path / "report.json").read_text())
    assert report["files"] == [str(path / "log.parquet")] == meta["validation"]["files"]
    assert all(Path(f).is_file() for f in report["files"])


def test_a_run_keeps_the_validation_report_and_links_its_dataset(tmp_path):
    from flatness.cli.config import dataset_request_of
    from flatness.data.build import dataset_for_run
    from flatness.data.validate import report_lines

    cfg = compose_config("data.num_coils=3", "data.coil_length=30", cache_dir=tmp_path / "cache")
    first, second = tmp_path / "run1", tmp_path / "run2"
    request = dataset_request_of(cfg)
    path, meta, cached = dataset_for_run(request, cfg.paths.cache_dir, first)
    fresh = "\n".join(report_lines(meta["validation"], cached=cached))
    again, meta2, cached_again = dataset_for_run(request, cfg.paths.cache_dir, second)
    reused = "\n".join(report_lines(meta2["validation"], cached=cached_again))
    assert not cached and cached_again and again == path
    assert fresh.startswith("validation: ") and reused.startswith("validation (cached")
    assert reused.split(": ", 1)[1] == fresh.split(": ", 1)[1]  # the same summary
    for run in (first, second):
        assert json.loads((run / "validation_report.json").read_text()) == meta["validation"]
        link = json.loads((run / "dataset.json").read_text())
        assert link["path"] == str(path.resolve()) and link["content_hash"] == meta["content_hash"]
    assert json.loads((second / "dataset.json").read_text())["cached"]


def test_build_lock_is_a_filelock_that_excludes(tmp_path):
    import threading
    import time

    import flatness.cache as store

    assert "fcntl" not in vars(store)  # portable: filelock, also on Windows
    final = tmp_path / "cache" / "dataset" / "abc"
    order = []

    def other():
        with store.exclusive(final):
            order.append("other")

    with store.exclusive(final):
        thread = threading.Thread(target=other)
        thread.start()
        time.sleep(0.3)
        order.append("first")
    thread.join(10)
    assert order == ["first", "other"]
    assert (tmp_path / "cache" / "locks" / "dataset").is_dir()  # out of the entries' way
