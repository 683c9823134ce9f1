"""Distilling the learned MPC into SQL's actor (``algo.teacher``): every batch carries the
teacher's action at its own observation (never a stale one); SQLLoss's ``bc_anchor="teacher"``
clones it on every row, logged or model; cloning recovers a known teacher that the log's
actions do not show; the config errors name the key; a run on the smoke mill saves a plain
network that exports."""

import pytest
import torch
from tensordict import TensorDict

from flatness.cli.compose import compose_config, shipped_algo
from flatness.cli.config import run_settings
from flatness.controllers.teacher import Teacher, TeacherParams, ToIncrement
from flatness.models import make_actor, make_critics
from flatness.models.networks import Integrate, Unscale
from flatness.objectives import SQLLoss, read_algo
from flatness.schema import ConfigError
from flatness.stand import Stand, paper

PAPER = paper()

DIM = 6
# the smoke mill and small networks, for the runs of distillation end to end
SMOKE = ["data.num_coils=20", "data.coil_length=200", "eval.steady_horizon=140"]
SMOKE += ["eval.episodes=16", "eval.final_episodes=32", "model.quality.horizons=[1,10]"]
SMOKE += ["eval.fqe_steps=200", "algo.networks.hidden_sizes=[64,64]"]


class LinearTeacher(torch.nn.Module):
    """A known controller: ``tanh(W s)``."""

    def __init__(self):
        super().__init__()
        g = torch.Generator().manual_seed(3)
        self.register_buffer("w", torch.randn(4, DIM, generator=g) * 0.4)

    def forward(self, observation):
        return torch.tanh(observation @ self.w.T)


def batch(n: int, seed: int, logged_share: float = 1.0) -> TensorDict:
    """Transitions whose logged action has nothing to do with the teacher."""
    g = torch.Generator().manual_seed(seed)
    logged = torch.rand(n, 1, generator=g) < logged_share
    return TensorDict(
        {
            "observation": torch.randn(n, DIM, generator=g),
            "action": torch.rand(n, 4, generator=g) * 2 - 1,
            "logged": logged,
            ("next", "observation"): torch.randn(n, DIM, generator=g),
            ("next", "reward"): -torch.rand(n, 1, generator=g),
            ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        },
        [n],
    )


def stats():
    return {"mean": [0.0] * DIM, "std": [1.0] * DIM}


def loss_of(actor, anchor: str, alpha: float = 0.0) -> SQLLoss:
    critics = make_critics(2, stats(), 4, hidden_sizes=[16])
    loss = SQLLoss(actor, critics, alpha=alpha, bc_anchor=anchor)
    loss.make_value_estimator(gamma=0.9)
    return loss


def test_the_teacher_labels_every_batch_afresh():
    teacher = Teacher(LinearTeacher())
    b = batch(16, 0)
    b.set("teacher_action", torch.full((16, 4), 5.0))  # a stale label from somewhere
    out = teacher.label(b)
    assert torch.allclose(out["teacher_action"], LinearTeacher()(b["observation"]))
    assert out["teacher_action"].abs().max() <= 1
    module = teacher.actor()  # the teacher acting in rollouts
    td = module(TensorDict({"observation": b["observation"]}, [16]))
    assert torch.equal(td["action"], out["teacher_action"])


def test_an_increment_label_is_the_move_the_policy_integrates_back():
    """On an MDP of increments the label, put through the policy's own maps (``Unscale`` by
    the spread, ``Integrate`` onto the setpoints in force), gives the teacher's setpoint
    back wherever its move fits the spread; a larger move is clamped to the spread, in the
    move's direction; a held setpoint is a zero label."""
    g = torch.Generator().manual_seed(5)
    low, high = torch.tensor([0.0, -1.0, 10.0, 5.0]), torch.tensor([100.0, 1.0, 20.0, 6.0])
    spread = (high - low) * 0.05
    previous = (2, 6)  # the setpoints in force, in the observation
    in_force = low + torch.rand(256, 4, generator=g) * (high - low)
    observation = torch.cat((torch.randn(256, 2, generator=g), in_force), 1)
    move = (torch.rand(256, 4, generator=g) * 2 - 1) * spread * 1.5  # a third past the spread
    setpoint = (in_force + move).clamp(low, high)
    scaled = 2 * (setpoint - low) / (high - low) - 1

    label = ToIncrement(previous, low, high, -spread, spread)(observation, scaled)
    assert label.abs().max() <= 1
    back = Integrate(previous, low, high)(observation, Unscale(-spread, spread)(label))
    fits = (setpoint - in_force).abs() < spread * 0.999
    assert fits.float().mean() > 0.5 and (~fits).any()
    assert torch.allclose(back[fits], setpoint[fits], atol=1e-4 * float(spread.max()))
    over = ~fits
    assert torch.equal(label[over].sign(), (setpoint - in_force)[over].sign())
    assert torch.allclose(label[over].abs(), torch.ones(int(over.sum())))
    held = 2 * (in_force - low) / (high - low) - 1
    zero = ToIncrement(previous, low, high, -spread, spread)(observation, held)
    assert zero.abs().max() < 1e-4
    # the labeller and the rollout actor act in these increments alike
    teacher = Teacher(Newest(), ToIncrement(previous, low, high, -spread, spread))
    td = TensorDict({"observation": torch.cat((observation, scaled), 1)}, [256])
    assert torch.allclose(teacher.label(td)["teacher_action"], label)
    assert torch.allclose(teacher.actor()(td.clone())["action"], label)


class Newest(torch.nn.Module):
    """A "teacher" whose scaled setpoint is the observation's last 4 entries."""

    def forward(self, observation):
        return observation[:, -4:]


def test_the_cloning_term_is_the_teachers_on_every_row():
    torch.manual_seed(0)
    actor = make_actor(stats(), 4, hidden_sizes=[16])
    teacher = Teacher(LinearTeacher())
    b = teacher.label(batch(64, 1, logged_share=0.5))  # half of it model rows
    out = loss_of(actor, "teacher")(b)
    with torch.no_grad():
        a = actor(b.select("observation"))["action"]
    expected = (a - b["teacher_action"]).pow(2).mean()  # model rows count as logged ones
    assert out["bc_loss"] == pytest.approx(float(expected), rel=1e-5)
    # TD3+BC's anchor (the logged action, logged rows only) is another number
    assert loss_of(actor, "logged")(b)["bc_loss"] != pytest.approx(float(expected), rel=1e-2)
    with pytest.raises(ValueError, match="teacher_action"):
        loss_of(actor, "teacher")(batch(8, 2))  # a batch nobody labelled


def test_cloning_the_teacher_recovers_it_where_the_log_does_not():
    """α = 0: the actor trained on labelled batches converges to the known teacher, though
    the logged actions are noise; cloning the log instead does not get near it."""
    teacher = Teacher(LinearTeacher())
    test = batch(512, 99)
    want = LinearTeacher()(test["observation"])
    errors = {}
    for anchor in ("teacher", "logged"):
        torch.manual_seed(0)
        actor = make_actor(stats(), 4, hidden_sizes=[64, 64])
        loss = loss_of(actor, anchor)
        opt = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=3e-3)
        for step in range(400):
            opt.zero_grad()
            loss.actor_loss(teacher.label(batch(256, step)))[0].backward()
            opt.step()
        with torch.no_grad():
            got = actor(test.select("observation"))["action"]
        errors[anchor] = float((got - want).abs().mean())
    assert errors["teacher"] < 0.05, errors  # the teacher's range is [-1, 1]
    assert errors["logged"] > 0.25, errors


def test_config_and_its_errors(tmp_path):
    settings = run_settings(compose_config("experiment=recommended_sql", cache_dir=tmp_path))
    algo = settings.algo
    assert algo.name == "mpc_sql" and algo.actor_kind == "deterministic"
    assert algo.teacher.base == "mpc" and algo.teacher.rollouts == "actor"
    assert algo.loss["bc_anchor"] == "teacher" and algo.model_based is not None
    assert algo.residual is None
    assert settings.dataset.history == 28 and settings.dataset.action == "increment"
    cases = [
        (["experiment=recommended_sql", "algo.teacher.base=pi"], "algo.teacher.base"),
        (["experiment=recommended_sql", "algo.teacher.rollouts=pi"], "algo.teacher.rollouts"),
        (["experiment=recommended_sql", "algo.teacher.mpc.horizon=0"], "algo.teacher.mpc"),
        (["experiment=recommended_sql", "mdp.history=8"], "mdp.history=28"),
        (["algo=mpc_sql"], "mdp=history"),
    ]
    for overrides, key in cases:
        with pytest.raises(ConfigError, match=key):
            run_settings(compose_config(*overrides, cache_dir=tmp_path))
    with pytest.raises(ConfigError, match="algo.teacher distils"):
        read_algo({**shipped_algo("cql"), "teacher": {"base": "mpc"}})
    with pytest.raises(ConfigError, match="exclude each other"):
        read_algo({**shipped_algo("sql"), "residual": {"base": "mpc"}, "teacher": {}})
    # on a plain SQL config, the anchor becomes the teacher unless the loss says otherwise
    spec = read_algo({**shipped_algo("sql"), "teacher": {"mpc": {"horizon": 5}}})
    assert spec.loss["bc_anchor"] == "teacher" and spec.teacher.mpc.horizon == 5
    assert TeacherParams.from_dict(None, "t").rollouts == "actor"


def test_a_distilled_run_saves_a_plain_network(tmp_path):
    """On the smoke mill: the run trains on labelled batches, its policy file is a plain
    actor (the teacher is not needed to run it) that names its teacher, and it exports."""
    import numpy as np
    from helpers import train

    from flatness.export import ExportedController, export
    from flatness.training.policy import policy_info

    cfg = compose_config(
        "experiment=recommended_sql", "mdp.action=absolute", *SMOKE, "train.steps=100",
        "train.eval_every=100", "algo.model_based.refresh_every=50", cache_dir=tmp_path / "cache",
    )  # fmt: skip
    summary = train(cfg, tmp_path / "run", progress=False)
    assert summary["algo"] == "mpc_sql" and summary["steps"] == 100
    # the teacher is scored beside its actor on the plant, as algo=mpc scores it alone
    mpc = train(
        compose_config("experiment=recommended", *SMOKE[:-1], "mdp.action=absolute",
                       cache_dir=tmp_path / "cache"),
        tmp_path / "mpc", progress=False,
    )  # fmt: skip
    steady = summary["final"]["plant"]["steady"]
    teacher = steady["baselines"]["teacher"]["mean_abs"]
    alone = mpc["final"]["plant"]["steady"]["policy"]["mean_abs"]
    assert teacher == pytest.approx(alone, rel=1e-4)
    versus = steady["versus"]["teacher"]["mean_abs_change_pct"]
    own = steady["policy"]["mean_abs"]
    assert versus == pytest.approx(
        [100 * (a / b - 1) for a, b in zip(own, alone, strict=True)], rel=1e-4
    )
    # the report shows the teacher beside the policy, and the change against it
    from flatness.report.frame import load_runs
    from flatness.report.markdown import _yardsticks_md
    from flatness.runs import RunDir

    md = "\n".join(_yardsticks_md(load_runs([RunDir(tmp_path / "run")])))
    assert "its teacher, the learned MPC" in md and f"{versus[0]:+.1f} [" in md
    info = policy_info(tmp_path / "run" / "policy.pt")
    assert info["kind"] == "deterministic"
    assert info["info"]["teacher"]["base"] == "mpc" and info["info"]["teacher_model"]
    out = export(tmp_path / "run" / "policy.pt", "onnx", tmp_path / "p.onnx", max_rate="none")
    limits = info["info"]["limits"]
    mid = (np.array(limits["observation"]["low"]) + limits["observation"]["high"]) / 2
    obs = np.tile(mid.astype(np.float32), (3, 1))
    obs[1, 0] = np.nan  # a broken sample
    previous = np.tile(np.array(limits["preset"], np.float32), (3, 1))
    got, valid = ExportedController(out)(obs, previous)
    assert np.isfinite(got).all() and not valid[1] and valid[[0, 2]].all()
    assert np.allclose(got[1], previous[1])  # the setpoints held


def test_a_distilled_policy_of_increments_keeps_to_its_teachers_range(tmp_path):
    """mdp.action=increment (experiment=recommended_sql's): the actor learns the MPC's moves;
    its policy integrates them
    within the setpoint range the MPC may choose (bounds=logged: the train coils' logged
    range, narrower than the Table 1 bounds), in the file, on the plant and in the export."""
    import json
    from pathlib import Path

    import numpy as np
    from helpers import train

    from flatness.data.dataset import load_dataset
    from flatness.data.limits import logged_range
    from flatness.export import export
    from flatness.training.policy import policy_info

    cfg = compose_config(
        "experiment=recommended_sql", "mdp.action=increment", *SMOKE, "train.steps=60",
        "train.eval_every=60", "algo.model_based.refresh_every=30", cache_dir=tmp_path / "cache",
    )  # fmt: skip
    run = tmp_path / "run"
    summary = train(cfg, run, progress=False)
    assert summary["final"]["plant"]["steady"]["baselines"]["teacher"]["mean_abs"]
    td, meta = load_dataset(json.loads((run / "dataset.json").read_text())["path"])
    low, high = logged_range(td, meta)
    info = policy_info(run / "policy.pt")
    inc = info["increment"]
    assert inc["low"] == pytest.approx(low.tolist()) and inc["high"] == pytest.approx(high.tolist())
    stand = Stand.from_meta(meta)  # the recommended stand's: the force gauge control's
    bounds = stand.action_bounds()
    assert (torch.tensor(inc["high"]) - torch.tensor(inc["low"]) < bounds[1] - bounds[0]).all()
    traces = np.load(run / "eval_traces.npz")
    written = traces["plant_steady_policy_action"].reshape(-1, stand.n_actions)
    tol = 1e-4 * (high - low).numpy()
    assert (written >= low.numpy() - tol).all() and (written <= high.numpy() + tol).all()
    out = export(run / "policy.pt", "onnx", tmp_path / "p.onnx")
    sidecar = json.loads(Path(f"{out}.json").read_text())
    written_bounds = np.array([sidecar["bounds"][n] for n in stand.action_names])
    assert np.allclose(written_bounds, np.stack((low.numpy(), high.numpy()), 1))
