"""``eval.*``: how policies are evaluated (:class:`EvalParams`) and the protocols' names."""

from __future__ import annotations

from dataclasses import dataclass, field

from flatness.envs.pnn_env import MODES, STARTS
from flatness.evaluation.verdict import VerdictParams
from flatness.params import Params

PROTOCOLS = ("steady", "paper")


@dataclass
class EvalParams(Params):
    """``eval.*`` (``flatness/conf/eval/default.yaml``): how policies are evaluated."""

    episodes: int = 32  # E PNNEnv episodes per evaluation during training
    horizon: int = 50  # H steps per episode (the paper's evaluation episodes)
    final_episodes: int = 128  # episodes of the final comparison with PI (each env)
    mode: str = "ts1"  # PNNEnv: "ts1" (sampled, a random elite per step) or "mean"
    split: str = "test"  # initial states from this split's coils
    start: str = "coil_start"  # ... at coil starts or at "any" step
    plant: bool = True  # also on MillEnv (ground truth) when the data is the simulated mill
    seed: int = 1000  # fixed: every evaluation sees the same initial states and noise
    # the headline protocol: "steady" (mid-coil starts after the head end, every controller
    # warm-started from the setpoints in force) or "paper" (``horizon`` steps from coil
    # starts, the paper's); both are reported, the headline first
    protocol: str = "steady"
    steady_start: int = 50  # [samples] where steady episodes start: after the head end
    steady_horizon: int = 250  # [samples] length of a steady episode
    # updates of the behaviour clone of the logged controller: a mill's own data's baseline
    # in the learned model (the data has no known factory PI); 0: none
    clone_steps: int = 3000
    # a history MDP: FQE of the policy and the PI on the log beside the model; off by default,
    # since it ranks controllers unlike the plant (docs/evaluation.md, "FQE")
    fqe: bool = False
    fqe_steps: int = 1000  # Adam updates of each FQE critic (the policy's and the PI's)
    # the verdict from the log and its logging plan: ``eval.verdict.*``
    verdict: VerdictParams = field(default_factory=VerdictParams)

    def check_values(self, key: str) -> None:
        for name in ("episodes", "horizon", "final_episodes", "steady_horizon"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise self.error(key, name, "must be an integer >= 1")
        steps = self.fqe_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise self.error(key, "fqe_steps", "must be an integer >= 1 (eval.fqe=false: none)")
        steps = self.clone_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
            raise self.error(key, "clone_steps", "must be an integer >= 0 (0: no clone)")
        if self.protocol not in PROTOCOLS:
            raise self.error(key, "protocol", f"must be one of {PROTOCOLS}")
        start = self.steady_start
        if isinstance(start, bool) or not isinstance(start, int) or start < 0:
            raise self.error(key, "steady_start", "must be an integer >= 0")
        for name, allowed in (
            ("mode", MODES),
            ("start", STARTS),
            ("split", ("train", "val", "test")),
        ):
            if getattr(self, name) not in allowed:
                raise self.error(key, name, f"must be one of {allowed}")
