"""A sweep group trained as one population (flatness/training/population/,
hydra/launcher=population): the same numbers as its lone runs."""

from __future__ import annotations

import json
import os

import pandas as pd
import pytest
import torch
from helpers import cli
from omegaconf import OmegaConf
from tensordict import TensorDict

from flatness.cli.compose import compose_config
from flatness.objectives import NonFiniteError, build_algorithm
from flatness.training import HALT_ENV
from flatness.training.population import (
    MemberRandom,
    Population,
    group_key,
    groups_of,
    population_blocker,
)

STATS = {"mean": [0.0] * 4, "std": [1.0] * 4}
STEPS, BATCH = 200, 64


def algo(alpha=20.0, policy_noise=0.2, on=None, lr=3e-4, **extra):
    loss = {"_target_": "flatness.objectives.SQLLoss", "num_qvalue_nets": 4, "alpha": alpha}
    loss.update(policy_noise=policy_noise, loss_function="l2", **extra)
    optim = {"actor_lr": lr, "critic_lr": lr}
    return {"name": "sql", "networks": {"hidden_sizes": [32, 32]}, "loss": loss, "optim": optim}


def batches(seed: int, nan_at: int | None = None) -> list[TensorDict]:
    g = torch.Generator().manual_seed(100 + seed)
    out = []
    for i in range(STEPS):
        reward = -torch.rand(BATCH, 1, generator=g)
        if i == nan_at:
            reward[3] = float("nan")
        out.append(
            TensorDict(
                {
                    "observation": torch.randn(BATCH, 4, generator=g),
                    "action": torch.rand(BATCH, 4, generator=g) * 2 - 1,
                    ("next", "observation"): torch.randn(BATCH, 4, generator=g),
                    ("next", "reward"): reward,
                    ("next", "done"): torch.zeros(BATCH, 1, dtype=torch.bool),
                    ("next", "terminated"): torch.rand(BATCH, 1, generator=g) < 0.05,
                },
                [BATCH],
            )
        )
    return out


def member(seed: int, cfg: dict, on_nonfinite="stop"):
    torch.manual_seed(seed)
    loss, updater = build_algorithm(cfg, STATS, 4, on_nonfinite=on_nonfinite)
    return loss, updater, MemberRandom.capture("cpu")


def lone(seed: int, cfg: dict, data, on_nonfinite="stop", stop_at=None):
    """The lone run: its loss and the terms of each update (None: skipped)."""
    loss, updater, state = member(seed, cfg, on_nonfinite)
    torch.set_rng_state(state["cpu"])
    rows = []
    for i, batch in enumerate(b.clone() for b in data):  # it writes td_error into them
        if i == stop_at:
            with pytest.raises(NonFiniteError):
                updater.update(batch)
            break
        rows.append(updater.update(batch))
    return loss, rows


def params_diff(a, b) -> float:
    sa, sb = a.state_dict(), b.state_dict()
    return max(float((sa[k] - sb[k]).abs().max()) for k in sa)


def close(row_a: dict, row_b: dict) -> bool:
    return row_a.keys() == row_b.keys() and all(
        abs(float(row_a[k]) - float(row_b[k])) <= 1e-4 * (1 + abs(float(row_b[k]))) for k in row_a
    )


CFGS = [algo(20.0, 0.2), algo(2.5, 0.1), algo(0.5, 0.3)]
LRS = [1e-3, 3e-4, 5e-5]


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"num_qvalue_nets": 2, "actor_q_aggregation": "first"},
        {"actor_q_aggregation": "min"},
        {"lr": True},
    ],
    ids=["sql", "td3bc-as-sql", "min", "own-lr"],
)
def test_a_population_gives_its_lone_runs_numbers(options):
    """K = 3 members of different seeds, α and policy noise, 200 updates on their own
    batches: every update's terms and the final weights are those of the lone runs (SQL;
    TD3+BC as SQLLoss computes it; the ensemble minimum; each member with its own learning
    rates)."""
    options = dict(options)
    lrs = LRS if options.pop("lr", False) else [3e-4] * 3
    cfgs = [
        {**c, "loss": {**c["loss"], **options}, "optim": {"actor_lr": lr, "critic_lr": lr}}
        for c, lr in zip(CFGS, lrs, strict=True)
    ]
    data = [batches(s) for s in range(3)]
    lone_runs = [lone(s, cfgs[s], data[s]) for s in range(3)]
    members = [member(s, cfgs[s]) for s in range(3)]
    pop = Population([m[0] for m in members], [m[1] for m in members], [m[2] for m in members])
    for i in range(STEPS):
        step = pop.update(torch.stack([data[s][i] for s in range(3)]))
        for s, terms in pop.member_terms(step).items():
            assert close(terms, lone_runs[s][1][i]), (s, i, terms, lone_runs[s][1][i])
    for s in range(3):
        assert params_diff(members[s][0], lone_runs[s][0]) < 1e-5
        assert members[s][1].steps == STEPS
    assert params_diff(members[0][0], members[1][0]) > 1e-2  # they did differ


def test_the_optimiser_state_written_back_is_the_lone_runs():
    data = [batches(s) for s in range(2)]
    lone_runs = []
    for s in range(2):
        loss, updater, state = member(s, CFGS[s])
        torch.set_rng_state(state["cpu"])
        for batch in data[s][:50]:
            updater.update(batch)
        lone_runs.append(updater.state_dict())
    members = [member(s, CFGS[s]) for s in range(2)]
    pop = Population([m[0] for m in members], [m[1] for m in members], [m[2] for m in members])
    for i in range(50):
        pop.update(torch.stack([data[s][i] for s in range(2)]))
    pop.sync()
    for s in range(2):
        mine, theirs = members[s][1].state_dict(), lone_runs[s]
        assert mine["steps"] == theirs["steps"] == 50
        for group in ("critic", "actor"):
            for j, st in theirs[group]["state"].items():
                got = mine[group]["state"][j]
                assert float(got["step"]) == float(st["step"])
                assert torch.allclose(got["exp_avg"], st["exp_avg"], atol=1e-6)
                assert got["exp_avg"].untyped_storage().nbytes() == got["exp_avg"].nbytes


def test_a_failing_member_stops_alone_and_the_others_go_on():
    """A NaN reward in member 1's batch 60: it stops there with the lone run's error and its
    weights from before that batch; members 0 and 2 go on as their lone runs."""
    data = [batches(s, nan_at=60 if s == 1 else None) for s in range(3)]
    lone_runs = [lone(s, CFGS[s], data[s], stop_at=60 if s == 1 else None) for s in range(3)]
    members = [member(s, CFGS[s]) for s in range(3)]
    pop = Population([m[0] for m in members], [m[1] for m in members], [m[2] for m in members])
    failed = {}
    for i in range(STEPS):
        batch = torch.stack([data[s][i] for s in pop.active])
        step = pop.update(batch)
        failed.update({k: (i, err) for k, err in step.failed.items()})
    assert list(failed) == [1] and failed[1][0] == 60
    assert "loss_qvalue" in str(failed[1][1]) and "update 61" in str(failed[1][1])
    assert pop.active == [0, 2]
    for s in range(3):
        assert params_diff(members[s][0], lone_runs[s][0]) < 1e-5, s


def test_a_skipped_batch_leaves_that_member_as_it_was():
    data = [batches(s, nan_at=60 if s == 1 else None) for s in range(2)]
    members = [member(s, CFGS[s], on_nonfinite="skip") for s in range(2)]
    pop = Population([m[0] for m in members], [m[1] for m in members], [m[2] for m in members])
    lone0 = lone(0, CFGS[0], data[0], on_nonfinite="skip")
    for i in range(STEPS):
        if i == 60:
            before = {k: v.clone() for k, v in members[1][0].state_dict().items()}
        step = pop.update(torch.stack([data[s][i] for s in range(2)]))
        if i == 60:
            assert step.updated.tolist() == [True, False] and not step.failed
            after = members[1][0].state_dict()
            assert all(torch.equal(before[k], after[k]) for k in before)
    assert members[1][1].skipped == 1 and members[0][1].skipped == 0
    assert pop.active == [0, 1]
    assert params_diff(members[0][0], lone0[0]) < 1e-5


def test_what_cannot_join_a_population_says_why():
    loss, updater, _ = member(0, algo())
    assert population_blocker(loss, updater) is None
    td3bc = {
        "name": "td3bc",
        "networks": {"hidden_sizes": [8]},
        "loss": {"_target_": "torchrl.objectives.TD3BCLoss"},
    }
    loss, updater = build_algorithm(td3bc, STATS, 4)
    assert "not SQLLoss" in population_blocker(loss, updater)
    clipped = {**algo(), "optim": {"max_grad_norm": 1.0}}
    loss, updater = build_algorithm(clipped, STATS, 4)
    assert "max_grad_norm" in population_blocker(loss, updater)
    a, b = member(0, algo()), member(1, {**algo(), "networks": {"hidden_sizes": [16, 16]}})
    with pytest.raises(ValueError, match="shapes"):
        Population([a[0], b[0]], [a[1], b[1]])
    decayed = {**algo(), "optim": {"weight_decay": 1e-4}}
    a, b = member(0, algo(lr=1e-3)), member(1, decayed)
    with pytest.raises(ValueError, match=r"critic optimisers differ in \['weight_decay'\]"):
        Population([a[0], b[0]], [a[1], b[1]])


def test_jobs_group_by_everything_but_the_seed_and_the_loss_scalars(tmp_path):
    base = ["experiment=smoke"]
    configs = [
        compose_config(*base, *extra, cache_dir=tmp_path)
        for extra in (
            ["seed=0"],
            ["seed=3", "algo.loss.alpha=2.5"],
            ["seed=1", "algo.loss.policy_noise=0.1"],
            ["seed=2", "algo.optim.critic_lr=1e-3"],
            ["seed=0", "algo.loss.num_qvalue_nets=2"],
            ["seed=0", "algo=td3bc"],
            ["seed=0", "algo.optim.weight_decay=1e-4"],
        )
    ]
    keys = [group_key(OmegaConf.to_container(cfg, resolve=True)) for cfg in configs]
    assert [group_key(cfg) for cfg in configs] == keys  # a DictConfig groups alike
    assert groups_of(keys) == [[0, 1, 2, 3], [4], [5], [6]]
    assert groups_of(keys, max_members=3) == [[0, 1, 2], [3], [4], [5], [6]]
    assert groups_of(keys, n_jobs=2) == [[0, 1], [2, 3], [4], [5], [6]]  # to fill 2 processes


# ----------------------------------------------------------- the launcher, end to end
@pytest.fixture(scope="module")
def sweeps(tmp_path_factory):
    """The same 3-job sweep (2 of them a population; td3bc alone) by the population
    launcher and by Hydra's basic launcher, lone runs one after the other."""
    tmp = tmp_path_factory.mktemp("population")
    common = [
        "-m",
        "experiment=smoke",
        "algo=sql,td3bc",
        "seed=0,1",
        "train.steps=200",
        "train.eval_every=100",
        "train.checkpoint_every=100",
        "eval.final_episodes=16",
        f"paths.cache_dir={tmp / 'cache'}",
    ]
    env = {"OMP_NUM_THREADS": "2", **os.environ}  # unless set (a pytest -n worker sets its share)
    out = {}
    for name, extra in (("lone", []), ("population", ["hydra/launcher=population"])):
        done = cli(*common, *extra, f"hydra.sweep.dir={tmp / name}", env=env, timeout=600)
        assert done.returncode == 0, done.stderr[-3000:]
        out[name] = tmp / name
    return {"tmp": tmp, "common": common, "env": env, **out}


def job_dirs(sweep):
    return sorted((p for p in sweep.iterdir() if p.is_dir()), key=lambda p: p.name)


def assert_same_runs(a, b, jobs=None):
    pairs = (
        zip(job_dirs(a), job_dirs(b), strict=True)
        if jobs is None
        else [(a / j, b / j) for j in jobs]
    )
    for da, db in pairs:
        if jobs is None:  # the same jobs of the same sweep
            assert (da / ".hydra" / "overrides.yaml").read_text() == (
                db / ".hydra" / "overrides.yaml"
            ).read_text()
        ma, mb = pd.read_csv(da / "metrics.csv"), pd.read_csv(db / "metrics.csv")
        assert list(ma.columns) == list(mb.columns) and ma.shape == mb.shape
        num = ma.select_dtypes("number").columns
        rel = ((ma[num] - mb[num]).abs() / (mb[num].abs() + 1e-3)).max().max()
        assert rel < 1e-4, (da, rel)
        fa = json.loads((da / "summary.json").read_text())["final"]
        fb = json.loads((db / "summary.json").read_text())["final"]
        pa = fa["plant"]["steady"]["policy"]["mean_abs"]
        pb = fb["plant"]["steady"]["policy"]["mean_abs"]
        assert pa == pytest.approx(pb, rel=1e-3)
        assert json.loads((da / "status.json").read_text())["status"] == "complete"


def test_population_launcher_writes_every_run_as_its_lone_run(sweeps):
    lone_dirs, pop_dirs = job_dirs(sweeps["lone"]), job_dirs(sweeps["population"])
    assert len(pop_dirs) == 4
    for d in pop_dirs:
        for name in ("config.yaml", "metrics.csv", "policy.pt", "summary.json", "status.json"):
            assert (d / name).is_file(), (d, name)
        assert (d / "checkpoints" / "last.pt").is_file()
        assert (d / ".hydra" / "config.yaml").is_file()
    assert_same_runs(sweeps["population"], sweeps["lone"])
    status = json.loads((sweeps["population"] / "sweep_status.json").read_text())
    assert [j["status"] for j in status["jobs"]] == ["complete"] * 4
    assert len(lone_dirs) == 4


@pytest.mark.slow  # 40 s more: two more sweeps of two members
def test_a_killed_population_resumes_to_the_uninterrupted_result(sweeps):
    """Killed after update 150 (checkpoints at 100), resumed: the two SQL members of the
    sweep above, update for update."""
    killed = sweeps["tmp"] / "killed"
    common = [a for a in sweeps["common"] if a != "algo=sql,td3bc"]
    common += ["algo=sql", "hydra/launcher=population", f"hydra.sweep.dir={killed}"]
    env = {**sweeps["env"], HALT_ENV: "150"}
    out = cli(*common, env=env, timeout=600)
    assert out.returncode == 75, out.stderr[-3000:]
    assert not (killed / "0" / "summary.json").exists()
    assert (killed / "0" / "checkpoints" / "last.pt").is_file()
    out = cli(*common, "resume=true", env=sweeps["env"], timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert_same_runs(killed, sweeps["population"], jobs=["0", "1"])


@pytest.mark.slow  # about 30 s: five processes start
def test_the_population_benchmark_runs(capsys):
    from benchmarks.speed import bench_population

    medians = bench_population.main(["--tiny", "--no-d3rlpy", "--members", "2"])
    out = capsys.readouterr().out
    assert "GEMM rate" in out and "population K=2, 1 process" in out
    assert len(medians) == 3 and all(rate > 0 for rate in medians.values())
