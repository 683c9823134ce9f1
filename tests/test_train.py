"""flatness-train end to end: files, resume, sweeps with both launchers, bad input."""

from __future__ import annotations

import io
import itertools
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
import torch
from helpers import cli, train
from hydra.errors import ConfigCompositionException, MissingConfigException
from omegaconf.errors import ConfigKeyError
from tensordict import TensorDict

from flatness.cli.compose import compose_config
from flatness.cli.config import CONF_DIR, run_settings
from flatness.report import FIGURES as REPORT_FIGURES
from flatness.runs import read_checkpoint
from flatness.schema import ConfigError
from flatness.training import HALT_ENV
from flatness.training.policy import load_policy

FILES = ("config.yaml", "metrics.csv", "policy.pt", "summary.json", "checkpoints/last.pt")


def entries(cache: Path, kind: str) -> list[Path]:
    return list((cache / kind).iterdir())


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("smoke")
    run = tmp / "run"
    summary = train(
        compose_config("experiment=smoke", cache_dir=tmp / "cache"), run, progress=False
    )
    return {"tmp": tmp, "run": run, "summary": summary}


# ---------------------------------------------------------------------------- configs
def conf_options():
    for group in ("data", "mdp", "model", "algo", "eval", "logger", "experiment"):
        for f in sorted((Path(CONF_DIR) / group).glob("*.yaml")):
            yield group, f.stem


@pytest.mark.parametrize("group, name", list(conf_options()))
def test_every_conf_file_composes_and_passes_the_checks(tmp_path, group, name):
    extra = ["data.path=somewhere.csv"] if (group, name) == ("data", "historian") else []
    if (group, name) == ("algo", "mpc"):  # it reads the history MDP's frames (test_mpc.py)
        extra = ["mdp=history", "mdp.history=28"]
    if (group, name) in (("algo", "residual_sql"), ("algo", "mpc_sql")):  # an MPC base or
        # teacher; the critics score setpoints
        extra = ["mdp=history", "mdp.history=28", "mdp.action=absolute"]
    cfg = compose_config(f"{group}={name}", *extra, cache_dir=tmp_path / "cache")
    if group != "logger" or name in ("csv", "none"):  # other loggers need their packages
        run_settings(cfg)


@pytest.mark.parametrize("data", ["synthetic", "historian"])
def test_every_experiment_composes_with_either_data_source(tmp_path, data):
    """An experiment's data settings apply to the source they are for (the simulator's size
    is no key of a mill's log): experiment=smoke runs on a mill's own data too."""
    extra = ["data.path=somewhere.csv"] if data == "historian" else []
    for f in sorted((Path(CONF_DIR) / "experiment").glob("*.yaml")):
        cfg = compose_config(
            f"experiment={f.stem}", f"data={data}", *extra, cache_dir=tmp_path / "cache"
        )
        run_settings(cfg)
        assert cfg.data.source == data
    smoke = compose_config("experiment=smoke", f"data={data}", *extra, cache_dir=tmp_path / "cache")
    assert smoke.train.steps == 600
    if data == "synthetic":
        assert (smoke.data.num_coils, smoke.data.coil_length) == (20, 200)
    else:
        assert "num_coils" not in smoke.data


@pytest.mark.parametrize("launcher", ["local", "slurm", "joblib", "submitit_local"])
def test_launcher_presets_compose(launcher):
    cfg = compose_config(f"hydra/launcher={launcher}", hydra_config=True)
    assert "_target_" in cfg.hydra.launcher


def test_paper_sweeps_are_in_the_experiment_files():
    sweeps = {
        "paper_fig3a": {"algo.loss.num_qvalue_nets": "2,4,6,8,10", "seed": "0,1,2,3,4"},
        "paper_fig3b": {"algo.loss.alpha": "1.5,2.5,3.5,5,10,20,30", "seed": "0,1,2,3,4"},
        "paper_fig4": {"algo": "bc,cql,iql,td3bc,sql", "seed": "0,1,2,3,4"},
        "paper_table2": {"seed": "0,1,2,3,4"},
    }
    for name, params in sweeps.items():
        cfg = compose_config(f"experiment={name}", hydra_config=True)
        assert dict(cfg.hydra.sweeper.params) == params, name
    assert compose_config("experiment=paper_fig3a").algo.loss.alpha == 2.5
    assert compose_config("experiment=paper_fig3b").algo.loss.num_qvalue_nets == 4


@pytest.mark.parametrize("name", ["history_sql_n", "history_sql_alpha", "history_fig4"])
def test_the_history_sweeps_compose_in_every_combination(name):
    # every run a sweep launches composes and passes the checks (a renamed key or a value a
    # loss refuses fails here, not hours into the sweep)
    sweep = compose_config(f"experiment={name}", hydra_config=True).hydra.sweeper.params
    axes = {k: str(v).split(",") for k, v in sweep.items() if k != "seed"}
    assert sweep["seed"] == "0,1,2,3,4"  # 5 seeds each
    for values in itertools.product(*axes.values()):
        overrides = [f"{k}={v}" for k, v in zip(axes, values, strict=True)]
        cfg = compose_config(f"experiment={name}", *overrides)
        run_settings(cfg)
        assert cfg.mdp.name == "history", overrides


# ------------------------------------------------------------------------- end to end
def test_smoke_writes_the_documented_files_and_sql_improves(smoke):
    run, summary = smoke["run"], smoke["summary"]
    for name in FILES:
        assert (run / name).is_file(), name
    metrics = pd.read_csv(run / "metrics.csv")
    evals = metrics[metrics["kind"] == "eval"]
    assert list(evals["step"]) == [0, 100, 200, 300, 400, 500, 600]
    assert {"loss_actor", "loss_qvalue", "eval_return", "eval_disagreement"} <= set(metrics)
    assert evals["eval_return"].iloc[-1] > evals["eval_return"].iloc[0]
    saved = json.loads((run / "summary.json").read_text())
    final = saved["final"]
    assert final["protocol"] == "steady"
    for where in ("pnn", "plant"):
        for protocol in ("steady", "paper"):
            res = final[where][protocol]
            assert len(res["policy"]["mean_abs"]) == len(res["pi"]["mean_abs"]) == 4
            assert len(res["mean_abs_change_pct"]) == len(res["ci95"]["mean_abs_change_pct"]) == 4
    steady = final["plant"]["steady"]
    assert set(steady["baselines"]) == {
        "pi_quiet",
        "pi_retuned",
        "oracle",
        "hold",
        "integral_log_tuned",  # the simple controller, its gain chosen in the learned model
        "policy_rate_limited",  # the policy as its export runs it
        "policy_detuned",  # ... at half that rate limit: a detuned start
    }
    assert len(steady["gap_closed"]) == 4 and steady["steps"] == [50, 190]
    logged = final["pnn"]["steady"]["baselines"]["logged"]  # the log's own controller
    assert len(logged["mean_abs"]) == 4 and all(v > 0 for v in logged["mean_abs"])
    assert summary["eval_curve"][0]["step"] == 0
    assert (run / "logs").is_dir()  # TorchRL's CSVLogger


def test_saved_policy_runs_in_physical_units_within_the_bounds(smoke):
    policy = load_policy(smoke["run"] / "policy.pt")
    obs = torch.randn(500, 4) * 50
    action = policy(TensorDict({"observation": obs}, [500]))["action"]
    meta = json.loads((Path(smoke["summary"]["dataset"]) / "meta.json").read_text())
    low = torch.tensor(meta["normalisation"]["action"]["low"])
    high = torch.tensor(meta["normalisation"]["action"]["high"])
    assert ((action >= low) & (action <= high)).all() and action[:, 0].min() > 7000


def test_resume_reproduces_the_uninterrupted_run(smoke, tmp_path):
    cache = smoke["tmp"] / "cache"
    common = ["experiment=smoke", f"paths.cache_dir={cache}"]
    killed = tmp_path / "killed"
    env = {**os.environ, HALT_ENV: "300"}
    out = cli(*common, f"hydra.run.dir={killed}", env=env)
    assert out.returncode == 75, out.stderr
    assert not (killed / "summary.json").exists()
    out = cli(*common, "resume=true", f"hydra.run.dir={killed}")
    assert out.returncode == 0, out.stderr
    # the run explains itself: its report and figures, its last line naming them, and what
    # it printed in Hydra's job log
    report = killed / "report" / "report.md"
    assert out.stdout.strip().splitlines()[-1].startswith(f"report: {report}")
    assert report.is_file() and len(list(report.parent.glob("*.png"))) >= 3
    log = (killed / "train.log").read_text()
    assert "flatness-train: sql seed 0" in log and "steady rolling" in log
    a = pd.read_csv(smoke["run"] / "metrics.csv")
    b = pd.read_csv(killed / "metrics.csv")
    pd.testing.assert_frame_equal(a, b)
    sa = json.loads((smoke["run"] / "summary.json").read_text())["final"]
    sb = json.loads((killed / "summary.json").read_text())["final"]
    assert sa == sb
    status = json.loads((killed / "status.json").read_text())
    assert status["status"] == "complete"


def test_resume_ignores_the_clone_but_nothing_else():
    """The behaviour clone and FQE run after the loop and are never checkpointed: a run
    saved before they existed (no ``clone``, no ``eval.clone_steps``, no ``eval.fqe_steps``)
    or with other clone or FQE settings resumes; any other change is refused, naming the
    key."""
    from flatness.training import check_resume

    saved = {"seed": 0, "eval": {"horizon": 50}, "algo": {"name": "sql"}}
    later = {"clone_steps": 3000, "fqe": True, "fqe_steps": 1000}
    now = {**saved, "eval": {"horizon": 50, **later}, "clone": {"name": "bc"}}
    check_resume(saved, now)
    with pytest.raises(ConfigError, match="eval.horizon"):
        check_resume(saved, {**now, "eval": {"horizon": 60, **later}})


def test_sigkill_at_random_points_then_resume_gives_the_uninterrupted_result(smoke, tmp_path):
    """SIGKILL the CLI at seeded random moments until 5 kills hit a running job (one run,
    killed again after each resume; checkpoints every 50 updates), resume each time, and
    compare with the uninterrupted run."""
    common = [
        "experiment=smoke",
        f"paths.cache_dir={smoke['tmp'] / 'cache'}",
        "train.checkpoint_every=50",
    ]
    reference = tmp_path / "reference"
    assert cli(*common, f"hydra.run.dir={reference}").returncode == 0
    run = tmp_path / "killed"
    rng = random.Random(2026)
    kills = attempts = 0

    def resume() -> list[str]:  # a run killed before its first checkpoint starts afresh
        done = any((run / "checkpoints" / f).is_file() for f in ("last.pt", "previous.pt"))
        return ["resume=true"] if done else []

    while kills < 5 and attempts < 12:
        attempts += 1
        args = [sys.executable, "-m", "flatness.cli.train", *common, f"hydra.run.dir={run}"]
        proc = subprocess.Popen(
            [*args, *resume()], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        time.sleep(rng.uniform(2.0, 6.0))  # start-up ~3 s, training ~4 s, final ~2 s
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            kills += 1
        proc.wait(timeout=120)
        if (run / "summary.json").exists() and kills < 5:  # finished before a kill: again
            shutil.rmtree(run)
    out = cli(*common, f"hydra.run.dir={run}", *resume())
    assert out.returncode == 0, out.stderr[-2000:]
    print(f"flatness-train: {kills} SIGKILLs hit a running job in {attempts} attempts")
    assert kills == 5, (kills, attempts)
    a = pd.read_csv(reference / "metrics.csv")
    b = pd.read_csv(run / "metrics.csv")
    pd.testing.assert_frame_equal(a, b)
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (reference, run))
    assert sa["final"] == sb["final"]


def test_the_checkpoint_hash_catches_a_payload_that_torch_would_load(tmp_path):
    # a payload swapped for another well-formed one: torch.load reads it without complaint,
    # so only the recorded SHA-256 can tell (this fails if the hash check is removed)
    from flatness.runs import save_checkpoint

    path = tmp_path / "last.pt"
    save_checkpoint(path, {"step": 300, "weights": torch.ones(3)})
    assert read_checkpoint(path)["step"] == 300
    blob = torch.load(path, weights_only=True)
    other = io.BytesIO()
    torch.save({"step": 300, "weights": torch.full((3,), 1e30)}, other)
    blob["payload"] = torch.frombuffer(bytearray(other.getvalue()), dtype=torch.uint8)
    torch.save(blob, path)
    assert torch.load(io.BytesIO(blob["payload"].numpy().tobytes()), weights_only=True)["step"]
    with pytest.raises(ValueError, match="does not match its SHA-256"):
        read_checkpoint(path)


def test_a_damaged_last_checkpoint_resumes_from_the_previous_one(smoke, tmp_path):
    cache = smoke["tmp"] / "cache"
    common = ["experiment=smoke", f"paths.cache_dir={cache}", "train.checkpoint_every=100"]
    run = tmp_path / "run"
    out = cli(*common, f"hydra.run.dir={run}", env={**os.environ, HALT_ENV: "350"})
    assert out.returncode == 75
    last, previous = run / "checkpoints" / "last.pt", run / "checkpoints" / "previous.pt"
    assert read_checkpoint(last)["step"] == 300 and read_checkpoint(previous)["step"] == 200
    data = last.read_bytes()
    last.write_bytes(data[: len(data) // 2])  # truncated, as by a full disk
    out = cli(*common, f"hydra.run.dir={run}", "resume=true", "report=false")
    assert out.returncode == 0, out.stderr[-2000:]
    assert not (run / "report").exists()  # report=false: no report, the run complete
    assert f"warning: {last}: " in out.stderr and f"resuming from {previous} (update 200)" in (
        out.stderr
    )
    pd.testing.assert_frame_equal(
        pd.read_csv(smoke["run"] / "metrics.csv"), pd.read_csv(run / "metrics.csv")
    )
    # a bit flipped inside: the hash catches what torch.load would read without complaint
    blob = bytearray(last.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    last.write_bytes(bytes(blob))
    with pytest.raises(ValueError, match="does not match its SHA-256"):
        read_checkpoint(last)
    previous.unlink()
    cfg = compose_config(
        *common[:1], "resume=true", "train.checkpoint_every=100", cache_dir=smoke["tmp"] / "cache"
    )
    with pytest.raises(ConfigError, match=f"{last}: .*; {previous}: missing"):
        train(cfg, run, progress=False)


def test_resume_refuses_a_changed_config(smoke):
    cfg = compose_config(
        "experiment=smoke", "resume=true", "algo.loss.alpha=2.5", cache_dir=smoke["tmp"] / "cache"
    )
    with pytest.raises(ConfigError, match=r"resume=true: .*algo\.loss\.alpha \(20\.0 -> 2\.5\)"):
        train(cfg, smoke["run"], progress=False)
    cfg = compose_config("experiment=smoke", "resume=true", cache_dir=smoke["tmp"] / "cache")
    with pytest.raises(ConfigError, match="no checkpoint of this run can be read .*missing"):
        train(cfg, smoke["tmp"] / "never-ran", progress=False)


@pytest.mark.parametrize("launcher", ["local", "submitit_local"])
def test_two_job_sweep_shares_dataset_and_model(tmp_path, launcher):
    sweep = tmp_path / "sweep"
    cache = tmp_path / "cache"
    out = cli(
        "-m",
        "experiment=smoke",
        "seed=0,1",
        "train.steps=100",
        "train.eval_every=50",
        f"hydra/launcher={launcher}",
        f"hydra.sweep.dir={sweep}",
        f"paths.cache_dir={cache}",
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    for job in ("0", "1"):
        for name in FILES:
            assert (sweep / job / name).is_file(), (job, name)
    status = json.loads((sweep / "sweep_status.json").read_text())
    assert status["complete"] == 2 and status["failed"] == 0
    assert not (sweep / "0" / "report").exists()  # a sweep's report: flatness-report on it
    assert len(entries(cache, "dataset")) == 1 and len(entries(cache, "pnn")) == 1
    s0 = json.loads((sweep / "0" / "summary.json").read_text())
    s1 = json.loads((sweep / "1" / "summary.json").read_text())
    assert s0["pnn"]["entry"] == s1["pnn"]["entry"] and s0["seed"] != s1["seed"]
    if launcher == "local":  # flatness-report on the sweep: every figure and the report
        out = subprocess.run(
            [sys.executable, "-m", "flatness.cli.report", str(sweep)],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert out.returncode == 0, out.stderr
        for name in REPORT_FIGURES:
            for ext in ("png", "pdf"):
                assert (sweep / "report" / f"{name}.{ext}").stat().st_size > 1000, name
        md = (sweep / "report" / "report.md").read_text()
        assert "![learning curves](learning_curves.png)" in md and "Spearman" in md
        groups = pd.read_csv(sweep / "report" / "groups.csv")
        assert list(groups["seeds"]) == [2]  # one configuration over its two seeds


def test_a_failing_job_does_not_lose_the_others(tmp_path):
    sweep = tmp_path / "sweep"
    out = cli(
        "-m",
        "experiment=smoke",
        "train.steps=50",
        "algo.batch_size=64,999999",
        "hydra/launcher=local",
        f"hydra.sweep.dir={sweep}",
        f"paths.cache_dir={tmp_path}/cache",
        timeout=600,
    )
    status = json.loads((sweep / "sweep_status.json").read_text())
    assert status["complete"] == 1 and status["failed"] == 1, status
    failed = next(j for j in status["jobs"] if j["status"] == "failed")
    assert "algo.batch_size=999999" in failed["overrides"] and "algo.batch_size" in failed["error"]
    assert (sweep / "0" / "summary.json").is_file()
    assert "FAILED" in out.stdout


# ------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "overrides, match",
    [
        (["algo.loss.num_qvalue_nets=0"], "algo.loss.num_qvalue_nets must be an integer >= 1"),
        (["algo.loss.alpha=-1"], "algo.loss .*alpha must be a finite number >= 0"),
        (["train.steps=0"], "train.steps must be an integer >= 1"),
        (["eval.mode=best"], "eval.mode must be one of"),
        (["device=tpu"], "device must be auto, cpu, cuda"),
        (["logger.backend=paper"], "logger.backend must be one of"),
    ],
)
def test_bad_values_are_named_before_any_work(tmp_path, overrides, match):
    with pytest.raises(ConfigError, match=match):
        run_settings(compose_config(*overrides, cache_dir=tmp_path / "cache"))
    assert not (tmp_path / "cache").exists()  # nothing was built


def test_unknown_algo_and_unknown_key_are_rejected_by_the_schema():
    with pytest.raises(MissingConfigException, match="algo/sqll"):
        compose_config("algo=sqll")
    with pytest.raises((ConfigCompositionException, ConfigKeyError), match="trian"):
        compose_config("trian.steps=5")
    with pytest.raises((ConfigCompositionException, ConfigKeyError), match="algo.alpah"):
        compose_config("algo.alpah=5")
    # forced in with Hydra's "+": the checks before any work still name it
    with pytest.raises(ConfigError, match=r"algo: unknown key\(s\) \['alpah'\]"):
        run_settings(compose_config("+algo.alpah=5"))
    with pytest.raises(ConfigError, match="algo.loss .*alpah"):
        run_settings(compose_config("+algo.loss.alpah=5"))


def test_batch_larger_than_the_dataset_and_missing_path(tmp_path):
    cfg = compose_config(
        "experiment=smoke", "algo.batch_size=1000000", cache_dir=tmp_path / "cache"
    )
    with pytest.raises(ConfigError, match="algo.batch_size=1000000 is larger than the"):
        train(cfg, tmp_path / "run", progress=False)
    cfg = compose_config("data=historian", cache_dir=tmp_path / "cache")
    with pytest.raises(ConfigError, match="data.path is required"):
        train(cfg, tmp_path / "run2", progress=False)


def test_a_numerical_failure_stops_naming_term_and_update_and_keeps_the_checkpoint(smoke, tmp_path):
    run = tmp_path / "run"
    out = cli(
        "experiment=smoke",
        f"paths.cache_dir={smoke['tmp'] / 'cache'}",
        f"hydra.run.dir={run}",
        "algo.optim.critic_lr=1e30",
        "train.checkpoint_every=1",
    )
    assert out.returncode == 4, out.stderr[-2000:]
    assert "Traceback" not in out.stderr
    message = next(line for line in out.stderr.splitlines() if "numerical failure" in line)
    assert "numerical failure: non-finite loss_" in message and "at update" in message
    update = int(message.split("at update ")[1].split(";")[0])
    assert f"(update {update - 1}), is kept" in message
    checkpoint = read_checkpoint(run / "checkpoints" / "last.pt")
    assert checkpoint["step"] == update - 1
    assert all(torch.isfinite(v).all() for v in checkpoint["loss"].values())
    assert json.loads((run / "status.json").read_text())["status"] == "failed"


def test_cli_config_error_exit_code(tmp_path):
    out = cli(
        "algo.loss.num_qvalue_nets=0",
        f"paths.cache_dir={tmp_path}/cache",
        f"hydra.run.dir={tmp_path}/run",
    )
    assert out.returncode == 2 and "num_qvalue_nets" in out.stderr
    assert "Traceback" not in out.stderr
    status = json.loads((tmp_path / "run" / "status.json").read_text())
    assert status["status"] == "failed" and "num_qvalue_nets" in status["error"]


@pytest.mark.parametrize("backend", ["tensorboard", "wandb", "mlflow"])
def test_optional_logger_without_its_package_says_what_to_install(tmp_path, backend):
    from flatness.runs import make_logger

    try:
        logger = make_logger(backend, "flatness", {}, tmp_path)
    except ConfigError as err:
        assert f"pip install -e '.[{backend}]'" in str(err)
    else:  # the package is installed here
        assert logger is not None


@pytest.mark.parametrize(
    "command", ["flatness.cli.train", "flatness.cli.data", "flatness.cli.model"]
)
def test_an_override_hydra_cannot_compose_exits_2_like_any_config_error(tmp_path, command):
    run = tmp_path / "run"
    cases = [("traim.steps=3", "Key 'traim' not in")]
    if command == "flatness.cli.train":
        cases.append(("algo=sql2", "Could not find 'algo/sql2'"))
    for override, message in cases:
        out = subprocess.run(
            [sys.executable, "-m", command, override, f"hydra.run.dir={run}"],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert out.returncode == 2, (override, out.stderr[-2000:])
        assert message in out.stderr
    if command != "flatness.cli.train":
        return
    options = out.stderr.split("Available options in 'algo':")[1].split("Config search")[0]
    shipped = ["bc", "cql", "iql", "mopo_sql", "mopo_td3bc", "mpc", "mpc_sql", "residual_sql"]
    shipped += ["sql", "td3bc"]
    assert options.split() == shipped  # no internal schema


def test_resume_of_a_run_that_does_not_exist_leaves_nothing_behind(tmp_path):
    run = tmp_path / "outputs" / "2026-12-13" / "10-00-00"  # a typo of a real run's time
    out = cli("resume=true", f"hydra.run.dir={run}", f"paths.cache_dir={tmp_path}/cache")
    assert out.returncode == 2 and "holds no run to continue" in out.stderr
    assert "Traceback" not in out.stderr
    assert not run.exists() and not (tmp_path / "cache").exists()
