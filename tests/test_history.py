"""The history MDP: frames stored once and stacked as TorchRL's CatFrames stacks them,
increments scaled by their logged spread and integrated into bounded setpoints."""

import numpy as np
import pandas as pd
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import EnvBase

from flatness.cli.compose import build, build_and_load, compose_config
from flatness.controllers.handover import HoldSetpoints
from flatness.data.dataset import load_dataset
from flatness.data.historian import DataError
from flatness.data.mdp import (
    build_transitions,
    history_index,
    increment_integration,
    piece_offsets,
    stack_history,
)
from flatness.data.replay import make_replay_buffer
from flatness.envs import MillEnv
from flatness.envs.specs import flatness_output, set_flatness_specs
from flatness.evaluation import (
    closed_loop,
    factory_pi,
    steady_comparison,
)
from flatness.models import make_actor, physical_policy
from flatness.plant.simulate import simulate_log
from flatness.schema import ConfigError
from flatness.stand import paper

PAPER = paper()

K = 4


class FrameReplay(EnvBase):
    """Emits given frames, one per step, whatever the action: a logged piece replayed."""

    def __init__(self, frames: torch.Tensor) -> None:
        super().__init__(batch_size=torch.Size([1]))
        self.frames, self.t, self.history = frames, 0, K
        self.target = torch.zeros(4)
        set_flatness_specs(self, frames.shape[-1], -torch.ones(4), torch.ones(4))

    def _reset(self, tensordict, **kwargs):
        self.t = 0
        return flatness_output(self, self.frames[:1])

    def _step(self, tensordict):
        self.t += 1
        return flatness_output(self, self.frames[self.t : self.t + 1], torch.tensor([False]))

    def _set_seed(self, seed):
        pass


@pytest.fixture(scope="module")
def frames_td():
    """History transitions (frames) of 3 coils x 30 samples."""
    td, _ = build_transitions(simulate_log(num_coils=3, coil_length=30, seed=3), "history")
    return td


def test_stacking_equals_catframes_at_run_time(frames_td):
    td = frames_td
    offsets = piece_offsets(td["coil_id"], td["step"])
    obs, nxt = stack_history(
        td["observation"], td["next", "observation"], history_index(offsets, K)
    )
    coil = td["coil_id"] == 1
    piece = torch.cat((td["observation"][coil], td["next", "observation"][coil][-1:]))
    # the piece replayed through the transform the envs use: the same stacked observations,
    # padding at the piece's first transition included
    still = TensorDictModule(
        lambda o: torch.zeros(1, 4), in_keys=["observation"], out_keys=["action"]
    )
    rollout = closed_loop(FrameReplay(piece), still, len(piece) - 1)
    assert torch.equal(rollout["observation"][0], obs[coil])
    assert torch.equal(rollout["next", "observation"][0], nxt[coil])
    assert obs.shape[-1] == K * td["observation"].shape[-1]
    # the newest frame is last (CatFrames order), the padding repeats the first frame
    first = int(coil.nonzero()[0, 0])
    assert torch.equal(obs[first], td["observation"][first].repeat(K))


def test_mill_env_frames_are_the_logged_frames():
    """A MillEnv history rollout under the PI, logged, gives the dataset's frames and, from
    the K-th sample on (before: padding with the coil's first frame differs), its stacks."""
    env = MillEnv(2, coil_length=40, mdp="history", history=K, seed=5)
    roll = closed_loop(env, factory_pi(env, 1), 39)
    f = roll["observation"].shape[-1] // K
    frames = roll["observation"][..., -f:]
    rows = []
    for b in range(2):
        for t in range(39):
            rows.append(
                {
                    "coil_id": b,
                    "step": t,
                    **dict(zip(PAPER.flatness_names, frames[b, t, :4].tolist(), strict=True)),
                    **dict(zip(PAPER.action_names, roll["action"][b, t].tolist(), strict=True)),
                    **dict(zip(PAPER.actual_names, frames[b, t, 8:].tolist(), strict=True)),
                }
            )
    td, _ = build_transitions(pd.DataFrame(rows), "history")
    offsets = piece_offsets(td["coil_id"], td["step"])
    obs, _ = stack_history(td["observation"], td["next", "observation"], history_index(offsets, K))
    for b in range(2):
        mine = td["coil_id"] == b
        assert torch.allclose(td["observation"][mine], frames[b, 1:38], atol=1e-5)
        assert torch.allclose(obs[mine][K - 1 :], roll["observation"][b, K:38], atol=1e-5)
    # the setpoints in force are the previous action as the plant took it
    assert torch.allclose(frames[:, 1:, 4:8], roll["action"][:, :-1], atol=1e-3)


def test_no_frame_crosses_a_coil_or_a_split(tmp_path):
    cfg = compose_config(
        "experiment=smoke", "mdp=history", f"mdp.history={K}", cache_dir=tmp_path / "cache"
    )
    _, td, meta = build_and_load(cfg)
    assert meta["mdp"]["frame"] == meta["mdp"]["observation"]
    assert len(meta["mdp"]["policy_observation"]) == K * len(meta["mdp"]["frame"])
    for split in ("train", "val", "test"):
        a, b = meta["split_ranges"][split]
        rb = make_replay_buffer((td, meta), split, batch_size=8)
        batch = rb.storage.get(torch.arange(b - a))
        view = td[a:b]
        f = view["observation"].shape[-1]
        for r in range(b - a):  # by hand: the frames of the same coil, the first repeated
            coil, step = int(view["coil_id"][r]), int(view["step"][r])
            want = []
            for lag in range(K - 1, -1, -1):
                j = r - lag
                while j < r and (
                    int(view["coil_id"][j]) != coil or int(view["step"][j]) != step - (r - j)
                ):
                    j += 1
                want.append(view["observation"][j])
            assert torch.equal(batch["observation"][r], torch.cat(want)), (split, r)
            assert torch.equal(batch["next", "observation"][r, -f:], view["next", "observation"][r])


def test_increment_scaling_round_trips_and_stays_in_bounds(tmp_path):
    cfg = compose_config(
        "experiment=smoke", "mdp=history", "mdp.action=increment", cache_dir=tmp_path / "cache"
    )
    _, td, meta = build_and_load(cfg)
    spread = torch.tensor(meta["mdp"]["increment"]["spread"])
    rb = make_replay_buffer((td, meta), batch_size=512, seed=0, scale_actions=True)
    batch = rb.sample()
    stored = td[meta["split_ranges"]["train"][0] :]["action"][batch["index"]]
    inside = (stored.abs() <= spread).all(-1)
    assert inside.float().mean() > 0.9
    assert torch.allclose(batch["action"][inside] * spread, stored[inside], atol=1e-5)
    assert batch["action"].abs().max() <= 1  # the largest logged moves clamp to the spread
    # a policy of increments writes setpoints, inside the bounds whatever it is fed
    inc = increment_integration(meta)
    n_obs = len(meta["mdp"]["policy_observation"])
    stats = {"mean": [0.0] * n_obs, "std": [1.0] * n_obs}
    torch.manual_seed(0)
    actor = make_actor(stats, 4, hidden_sizes=[16])
    policy = physical_policy(actor, -spread, spread, increment=inc)
    low, high = PAPER.action_bounds()
    obs = torch.randn(256, n_obs) * 1e3
    obs[:, inc["previous"][0] : inc["previous"][1]] = torch.where(
        torch.rand(256, 4) < 0.5, low, high
    ) + torch.randn(256, 4) * (high - low)
    a = policy(TensorDict({"observation": obs}, [256]))["action"]
    assert torch.isfinite(a).all() and (a >= low).all() and (a <= high).all()


class Zero(nn.Module):
    def forward(self, obs):
        return torch.zeros(*obs.shape[:-1], 4)


def test_zero_increments_hold_the_warm_start_setpoints_exactly():
    low, high = PAPER.action_bounds()
    spread = (high - low) * 0.02
    f = 12
    inc = {
        "previous": [f * (K - 1) + 4, f * (K - 1) + 8],
        "low": low.tolist(),
        "high": high.tolist(),
    }
    actor = TensorDictModule(Zero(), in_keys=["observation"], out_keys=["action"])
    policy = physical_policy(actor, -spread, spread, increment=inc)
    obs = torch.randn(5, f * K)
    held = low + torch.rand(5, 4) * (high - low)
    obs[:, inc["previous"][0] : inc["previous"][1]] = held
    assert torch.equal(policy(TensorDict({"observation": obs}, [5]))["action"], held)
    # in steady rolling on the plant: exactly what holding the PI's last setpoints does

    def make_env(seed):
        return MillEnv(4, coil_length=80, mdp="history", history=K, seed=seed)

    res, _ = steady_comparison(
        make_env,
        policy,
        30,
        40,
        pi_seed=2,
        env_seed=3,
        baselines={"hold": lambda env: HoldSetpoints()},
    )
    assert res["policy"]["mean_abs"] == res["baselines"]["hold"]["mean_abs"]


def test_history_bad_input(tmp_path):
    smoke = ["experiment=smoke", "mdp=history"]
    with pytest.raises(ConfigError, match="mdp.history must be an integer >= 1"):
        build(compose_config(*smoke, "mdp.history=0", cache_dir=tmp_path / "c1"))
    with pytest.raises(ConfigError, match="mdp.history=500 is longer than the shortest coil piece"):
        build(compose_config(*smoke, "mdp.history=500", cache_dir=tmp_path / "c2"))
    # an actuator that never moves: no spread to scale its increments by
    log = simulate_log(num_coils=4, coil_length=60, seed=2)[list(PAPER.log_columns)]
    log["roll_tilt_mm"] = 0.05
    path = tmp_path / "log.parquet"
    log.to_parquet(path, index=False)
    cfg = compose_config(
        "data=historian",
        f"data.path={path}",
        "mdp=history",
        "mdp.action=increment",
        "data.validation.min_coil_length=10",
        cache_dir=tmp_path / "c3",
    )
    with pytest.raises(DataError, match=r"roll_tilt_mm.*do not move"):
        build(cfg)
    assert np.isfinite(log["flatness_1"]).all()  # nothing the user gave was touched


def test_a_policy_of_increments_trains_compares_and_exports(tmp_path):
    """End to end on the smoke mill: BC on mdp=history with increments is compared with the
    PI (no "no comparison" note), its policy.pt writes setpoints, and its export takes the
    history and the setpoints in force as inputs and never leaves the bounds."""
    from helpers import train

    from flatness.export import ExportedController, export
    from flatness.training.policy import load_policy, policy_info

    cfg = compose_config(
        "experiment=smoke",
        "mdp=history",
        "algo=bc",
        "train.steps=200",
        "eval.plant=false",
        cache_dir=tmp_path / "cache",
    )
    summary = train(cfg, tmp_path / "run", progress=False)
    final = summary["final"]
    assert "note" not in final and "steady" in final["pnn"]
    assert np.isfinite(final["pnn"]["steady"]["mean_abs_change_pct"]).all()
    path = tmp_path / "run" / "policy.pt"
    info = policy_info(path)
    assert info["increment"] is not None and info["observation_names"][-1].endswith("[t]")
    policy = load_policy(path)
    n = len(info["observation_names"])
    lo, hi = (torch.tensor(v) for v in (info["increment"]["low"], info["increment"]["high"]))
    start, stop = info["increment"]["previous"]
    td, meta = load_dataset(next((tmp_path / "cache" / "dataset").iterdir()))
    rb = make_replay_buffer((td, meta), "test", batch_size=64, seed=1)
    obs = rb.sample()["observation"]
    with torch.no_grad():
        a = policy(TensorDict({"observation": obs}, [64]))["action"]
    step = a - obs[:, start:stop]
    assert (step.abs() <= torch.tensor(info["high"]) * (1 + 1e-5) + 1e-6).all()
    out = export(path, "torchscript", max_rate="none")
    ctrl = ExportedController(out)
    side = ctrl.sidecar
    assert side["inputs"]["observation"]["signals"] == info["observation_names"]
    assert "oldest first" in side["inputs"]["observation"]["note"]
    assert "plus its increment" in side["inputs"]["previous_action"]["note"]
    act, valid = ctrl(obs.numpy(), obs[:, start:stop].numpy())
    assert valid.all() and np.allclose(act, a.numpy(), atol=1e-3 * float((hi - lo).max()))
    junk = np.random.default_rng(0).normal(0, 1e6, (64, n)).astype(np.float32)
    junk[::3] = np.nan
    act, valid = ctrl(junk, np.full((64, 4), np.inf, np.float32))
    assert np.isfinite(act).all() and (act >= lo.numpy()).all() and (act <= hi.numpy()).all()
