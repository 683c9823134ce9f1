"""Evaluation statistics on known answers, common random numbers, and the report's pieces."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from flatness.controllers.pi import PIController
from flatness.envs import MillEnv, PNNEnv
from flatness.evaluation import (
    compare_with_pi,
    flatness_stats,
    gap_closed,
    paired_bootstrap,
    percent_change,
)
from flatness.models.pnn import PNNEnsemble, PNNParams
from flatness.report import iqm, iqm_interval, probability_of_improvement


def test_flatness_stats_on_a_hand_made_rollout():
    obs = torch.tensor([[[1.0, -2.0, 3.0, -4.0], [-3.0, 2.0, -1.0, 0.0]]])  # [1, 2 steps, 4]
    reward = -obs.abs().mean(-1, keepdim=True)
    rollout = TensorDict({("next", "flatness"): obs, ("next", "reward"): reward}, [1, 2])
    s = flatness_stats(rollout, torch.zeros(4))
    assert s["mean_abs"] == [2.0, 2.0, 2.0, 2.0]
    # against a target: |flatness - target|, what the reward measures
    shifted = flatness_stats(rollout, torch.tensor([1.0, -2.0, 3.0, -4.0]))
    assert shifted["mean_abs"] == [2.0] * 4 and shifted["std_abs"] == pytest.approx([8**0.5] * 4)
    assert s["std_abs"] == pytest.approx([2**0.5, 0.0, 2**0.5, 8**0.5])
    assert s["return"] == pytest.approx(-(2.5 + 1.5))
    assert percent_change([0.9, 1.5], [1.0, 1.0]) == pytest.approx([-10.0, 50.0])


def test_the_gap_closed_is_measured_from_the_pi_towards_the_oracle():
    """Known answers: 0 at the PI, 1 at the oracle, 0.5 halfway, -1 a whole gap worse than
    the PI, per state and whatever the levels; an oracle no better than the PI has no gap."""
    pi, oracle = [1.0, 2.0, 0.8, 0.5], [0.2, 1.5, 0.3, 0.5]
    halfway = [(p + o) / 2 for p, o in zip(pi, oracle, strict=True)]
    worse = [2 * p - o for p, o in zip(pi, oracle, strict=True)]
    assert gap_closed(pi, pi, oracle)[:3] == pytest.approx([0.0] * 3)
    assert gap_closed(oracle, pi, oracle)[:3] == pytest.approx([1.0] * 3)
    assert gap_closed(halfway, pi, oracle)[:3] == pytest.approx([0.5] * 3)
    assert gap_closed(worse, pi, oracle)[:3] == pytest.approx([-1.0] * 3)
    assert np.isnan(gap_closed(halfway, pi, oracle)[3])
    # a change of units changes nothing
    scaled = gap_closed([3 * h for h in halfway], [3 * p for p in pi], [3 * o for o in oracle])
    assert scaled[:3] == pytest.approx([0.5] * 3)


def test_paired_bootstrap_covers_the_true_change_at_the_nominal_rate():
    g = torch.Generator().manual_seed(0)
    hits, reps = 0, 300
    true = 100 * (0.9 * 2.0 / 2.0 - 1)  # policy = 0.9 x PI + zero-mean noise: -10 %
    for r in range(reps):
        pi = 2.0 + 0.5 * torch.randn(60, 1, 1, generator=g)
        policy = 0.9 * pi + 0.3 * torch.randn(60, 1, 1, generator=g)
        lo, hi = paired_bootstrap(policy, pi, n_boot=400, seed=r)["mean_abs_change_pct"][0]
        hits += lo <= true <= hi
    assert 0.91 <= hits / reps <= 0.99, hits / reps


def test_paired_bootstrap_is_the_statistic_of_the_resampled_samples():
    """Its sums-of-episodes form gives the mean and STD of each resample's samples, the
    same episodes drawn for the policy and the PI."""
    g = torch.Generator().manual_seed(1)
    policy, pi = torch.rand(9, 7, 4, generator=g), 0.5 + torch.rand(9, 7, 4, generator=g)
    got = paired_bootstrap(policy, pi, n_boot=50, seed=3)
    idx = torch.randint(0, 9, (50, 9), generator=torch.Generator().manual_seed(3))
    p, q = policy.double()[idx].flatten(1, 2), pi.double()[idx].flatten(1, 2)
    levels = torch.tensor([0.025, 0.975], dtype=torch.float64)
    for key, change in (
        ("mean_abs_change_pct", 100 * (p.mean(1) / q.mean(1) - 1)),
        ("std_abs_change_pct", 100 * (p.std(1) / q.std(1) - 1)),
    ):
        want = torch.quantile(change, levels, dim=0).T
        assert torch.allclose(torch.tensor(got[key], dtype=torch.float64), want, atol=1e-9)


def test_a_bootstrap_over_coils_covers_where_one_over_episodes_does_not():
    """Episodes that start on the same coil share its effect: resampling them one by one
    takes 12 episodes of a coil for 12 pieces of evidence and its interval misses the true
    change most of the time; resampling whole coils covers it near the nominal rate."""
    g = torch.Generator().manual_seed(0)
    groups = torch.arange(10).repeat_interleave(12)  # 10 coils, 12 episodes each
    hits, reps = {"episodes": 0, "coils": 0}, 200
    for r in range(reps):
        pi = 2.0 + 0.1 * torch.randn(120, 5, 1, generator=g)
        coil = 0.9 + 0.15 * torch.randn(10, generator=g)  # the change differs by coil: -10 %
        policy = pi * coil[groups][:, None, None] + 0.05 * torch.randn(120, 5, 1, generator=g)
        for name, grp in (("episodes", None), ("coils", groups)):
            ci = paired_bootstrap(policy, pi, n_boot=400, seed=r, groups=grp)
            lo, hi = ci["mean_abs_change_pct"][0]
            hits[name] += lo <= -10.0 <= hi
    assert hits["coils"] / reps >= 0.85 and hits["episodes"] / reps <= 0.6, hits


def test_the_coil_bootstrap_is_the_statistic_of_the_resampled_coils():
    """Its weighted form gives the mean of each resample of whole coils; a coil per episode
    is the episode bootstrap itself."""
    gen = torch.Generator().manual_seed(2)
    policy, pi = torch.rand(6, 5, 2, generator=gen), 0.5 + torch.rand(6, 5, 2, generator=gen)
    groups = torch.tensor([7, 7, 3, 3, 3, 9])
    got = paired_bootstrap(policy, pi, n_boot=40, seed=5, groups=groups)
    pick = torch.randint(0, 3, (40, 3), generator=torch.Generator().manual_seed(5))
    coils = [torch.tensor([2, 3, 4]), torch.tensor([0, 1]), torch.tensor([5])]  # sorted ids
    change = []
    for row in pick:
        idx = torch.cat([coils[int(c)] for c in row])
        p, q = policy.double()[idx].flatten(0, 1), pi.double()[idx].flatten(0, 1)
        change.append(100 * (p.mean(0) / q.mean(0) - 1))
    levels = torch.tensor([0.025, 0.975], dtype=torch.float64)
    want = torch.quantile(torch.stack(change), levels, dim=0).T
    assert torch.allclose(torch.tensor(got["mean_abs_change_pct"]).double(), want, atol=1e-9)
    alone = paired_bootstrap(policy, pi, n_boot=40, seed=5, groups=torch.arange(6))
    assert alone == paired_bootstrap(policy, pi, n_boot=40, seed=5)


def test_robust_aggregates():
    assert iqm(np.array([0.0, 1, 2, 3, 4, 5, 6, 100])) == pytest.approx(3.5)
    lo, hi = iqm_interval(np.array([1.0, 2, 3, 4, 5]))
    assert lo <= iqm(np.array([1.0, 2, 3, 4, 5])) <= hi
    assert iqm_interval(np.array([3.0])) == (3.0, 3.0)
    assert probability_of_improvement(np.array([2.0, 3]), np.array([1.0, 2])) == 0.875


def _pi_vs_pi(make_env):
    pi = PIController(batch_size=8, seed=7)
    result, traces = compare_with_pi(make_env, pi, 40, pi_seed=7, env_seed=3)
    return result, traces


def test_common_random_numbers_pi_against_itself_is_exactly_zero():
    result, traces = _pi_vs_pi(lambda s: MillEnv(8, coil_length=100, seed=s))
    assert result["mean_abs_change_pct"] == [0.0] * 4 and result["std_abs_change_pct"] == [0.0] * 4
    assert result["ci95"]["mean_abs_change_pct"] == [[0.0, 0.0]] * 4
    assert torch.equal(traces["policy_flatness"], traces["pi_flatness"])
    assert set(result["phases"]) == {"head", "rest"} and result["phases"]["head"]["steps"] == [
        0,
        20,
    ]
    model = PNNEnsemble(4, 4, PNNParams(ensemble_size=3, num_elites=2, hidden_sizes=[16]))
    low, high = torch.tensor([7056.0, 65, 77, -0.01]), torch.tensor([7448.0, 104, 180, 0.18])
    pool = torch.randn(50, 4)
    result, _ = _pi_vs_pi(
        lambda s: PNNEnv(model, pool, (low, high), batch_size=8, horizon=40, seed=s)
    )
    assert result["mean_abs_change_pct"] == [0.0] * 4
    assert "disagreement_mean" in result["policy"]


@pytest.mark.parametrize("target", [[0.0] * 4, [-1.0, 0.5, 0.5, -1.0]])
def test_one_target_for_reward_statistics_and_the_comparison_s_pi(target):
    # the PI of compare_with_pi regulates to the env's own target: a PI built by hand with
    # that target is the same controller (0 %, bit for bit), one with another target is not
    def make_env(seed):
        return MillEnv(8, coil_length=120, seed=seed, target=target)

    pi = PIController(batch_size=8, seed=3, target=target)
    result, traces = compare_with_pi(make_env, pi, 120, pi_seed=3, env_seed=5)
    assert result["mean_abs_change_pct"] == [0.0] * 4
    assert torch.equal(traces["policy_flatness"], traces["pi_flatness"])
    other = PIController(batch_size=8, seed=3, target=[t + 1.0 for t in target])
    moved, _ = compare_with_pi(make_env, other, 120, pi_seed=3, env_seed=5)
    assert all(c > 0 for c in moved["mean_abs_change_pct"])  # aims elsewhere: worse
    # the reward and the statistics measure |flatness - target|
    flat = traces["pi_flatness"]
    expected = (flat - torch.tensor(target)).abs().mean(-1).sum(-1).mean()
    assert result["pi"]["return"] == pytest.approx(-float(expected), rel=1e-5)
    assert result["pi"]["mean_abs"] == pytest.approx(
        (flat - torch.tensor(target)).abs().mean((0, 1)).tolist(), rel=1e-5
    )
