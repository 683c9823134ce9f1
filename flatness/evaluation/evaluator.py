"""The evaluations of one training run: :class:`Evaluator`, a :class:`Testbed` that
draws the learning curve and runs the final comparison — each protocol (the steady one,
:mod:`flatness.evaluation.steady`; the paper's, :mod:`flatness.evaluation.paper`) in the
learned model and, where the data is the simulated mill, on the true plant."""

from __future__ import annotations

from typing import Any

import torch

from flatness.evaluation import paper, steady
from flatness.evaluation.ood import ood_reference
from flatness.evaluation.results import (
    FACTORY_PI,
    GENERIC_PI,
    add_flat_views,
    trace_signals,
    trace_start,
)
from flatness.evaluation.rollout import closed_loop, env_target, flatness_stats, pi_return
from flatness.evaluation.testbed import Testbed


class Evaluator(Testbed):
    """The evaluations of one training run, with the same episodes and noise every time.

    * :meth:`curve_row`: the learning curve — ``params.episodes`` episodes in the learned
      model from the evaluation split's states (``params.seed``: the same starts and noise
      at every call).
    * :meth:`final`: the comparison with the factory PI in the learned model
      (``final_episodes``) and, when ``mill`` is given (the data is the simulated mill), on
      the true plant (MillEnv), in both protocols.

    The arguments are :class:`Testbed`'s.
    """

    def curve_row(self, policy: Any, step: int) -> dict[str, Any]:
        """One point of the learning curve, as a ``metrics.csv`` row (``kind="eval"``)."""
        env = self.pnn_env(self.params.episodes, self.params.seed)
        rollout = closed_loop(env, policy, self.params.horizon)
        stats = flatness_stats(rollout, env_target(env))
        row = {
            "step": step,
            "kind": "eval",
            "eval_return": stats["return"],
            "eval_mean_abs": stats["mean_abs_all"],
            "eval_disagreement": float(rollout["next", "model_disagreement"].mean()),
        }
        row.update({f"eval_mean_abs_{i + 1}": v for i, v in enumerate(stats["mean_abs"])})
        return row

    def curve_pi_return(self) -> float:
        """The factory PI on the learning curve's episodes: the curve's baseline."""
        env = self.pnn_env(self.params.episodes, self.params.seed)
        return pi_return(env, self.params.horizon, pi_seed=self.params.seed, **self.pi_kwargs)

    def final(
        self,
        policy: Any,
        clone: Any = None,
        limited: Any = None,
        teacher: Any = None,
        detuned: Any = None,
    ) -> tuple[dict[str, Any], dict[str, torch.Tensor], float | None]:
        """The final comparison: ``(results, traces, the PI's return on the curve's
        episodes)``. Results per env (``pnn``, ``plant``) and protocol (``steady``: the
        headline, :func:`flatness.evaluation.steady.steady_comparison`, with the yardsticks
        on the plant; ``paper``: :func:`flatness.evaluation.paper.compare_with_pi`);
        ``results["protocol"]`` names the headline.

        ``clone``: a behaviour clone of the logged controller (physical units), scored in
        steady rolling in the PNN beside the logged behaviour, and the policy against it
        (``final.pnn.steady.versus.clone``): a mill's own data's baseline, where the PI
        here is the tool's generic one (``results["pi"]`` says so), while it plays the mill's
        controller as well as the log shows it (``final.pnn.steady.clone_fidelity``;
        ``results["reference"]``: ``"clone"``, or ``"logged"`` for the logged behaviour).
        ``limited``: the policy with the rate limit its export runs with, scored in steady
        rolling on the plant beside it (``final.plant.steady.baselines.policy_rate_limited``).
        ``teacher``: the controller a distilled policy learned from (``algo.teacher``), scored
        there too, and the policy against it (``final.plant.steady.versus.teacher``).
        ``detuned``: the policy with the detuned start's rate limit (:data:`flatness.
        evaluation.verdict.DETUNE_RATE` of the export's), on the plant beside it
        (``policy_detuned``)."""
        p = self.params
        final: dict[str, Any] = {"protocol": p.protocol}
        in_model, tr = paper.in_model(self, policy)
        log_tuned = None
        traces = {f"pnn_{k}": v for k, v in tr.items()}
        curve_pi = self.curve_pi_return()
        # the reference from the disagreement the summary reports: one rollout of the logged
        # pairs, here, in the order the random numbers of every run have always been drawn
        logged = self.logged_disagreement()
        self.ood_ref = ood_reference(self.td, self.meta, logged.pop("values"))
        final["pnn"] = {
            "paper": in_model,
            "disagreement_logged": logged,
            "ood_reference": self.ood_ref,
        }
        if self.steady_pool is None:
            final["note"] = (
                "no steady-rolling comparison: the test coils are shorter than "
                "eval.steady_start + eval.steady_horizon"
            )
        else:
            if self.integral_law is not None:  # the simple yardstick (Testbed.integral_law)
                log_tuned, final["log_tuned_integral"] = steady.log_tuned_integral(self)
                law = "factory PI loops" if self.pi_params is not None else "identified gains"
                final["log_tuned_integral"]["law"] = law
            final["pnn"]["steady"], tr = steady.in_model(self, policy, clone, log_tuned)
            traces.update({f"pnn_steady_{k}": v for k, v in tr.items()})
        if self.mill is not None and p.plant:
            plant_paper, tr = paper.on_plant(self, policy)
            traces.update({f"plant_{k}": v for k, v in tr.items()})
            plant_steady, tr = steady.on_plant(self, policy, limited, teacher, log_tuned, detuned)
            traces.update({f"plant_steady_{k}": v for k, v in tr.items()})
            final["plant"] = {"steady": plant_steady, "paper": plant_paper}
        if p.fqe and self.history is not None and self.steady_pool is not None:
            final["fqe"] = steady.fqe_opinion(self, policy)
        final["pi"] = FACTORY_PI if self.pi_params is not None else GENERIC_PI
        if self.pi_params is None and "steady" in final["pnn"]:  # a faithful clone, or the log
            final["reference"] = steady.own_reference(final["pnn"]["steady"])
        add_flat_views(final)
        return final, traces, curve_pi

    def trace_info(self, traces: dict[str, Any]) -> dict[str, Any]:
        """What the report needs to label the traced episode (index 0) in the mill's terms:
        the logged coil it starts from, the sample period and the signals' tags, units and
        bounds."""
        meta = self.meta
        start = trace_start(self.test, meta, traces["pnn_initial_observation"][0])
        info = {
            "file": "eval_traces.npz",
            "episode": 0,
            "pnn": {"start": start},
            "sample_period_s": meta["sample_period_s"],
            "signals": trace_signals(meta),
        }
        if "plant_policy_flatness" in traces:
            info["plant"] = {
                "start": {"coil_id": None, "simulated": True, "env_seed": self.params.seed}
            }
        if "pnn_steady_initial_observation" in traces:  # the steady protocol's episode 0
            p = self.params
            info["steady"] = {
                "steps": [p.steady_start, p.steady_start + p.steady_horizon],
                "pnn": {
                    "start": trace_start(
                        self.test, meta, traces["pnn_steady_initial_observation"][0]
                    )
                },
            }
        return info
