"""The statistics of a comparison: % change per state, paired bootstrap intervals over
episodes or over the coils they start on, and the share of the PI → oracle gap a policy
closes.

Example:
    >>> percent_change([0.5, 2.0], [1.0, 1.0])
    [-50.0, 100.0]
    >>> gap_closed([0.6], [1.0], [0.2])
    [0.5]
"""

from __future__ import annotations

import torch


def percent_change(value: list[float], reference: list[float]) -> list[float]:
    """``100 (value − reference) / reference`` per entry (negative: a reduction)."""
    return [
        100.0 * (v - r) / r if r else float("nan") for v, r in zip(value, reference, strict=True)
    ]


def finite_mean(x: torch.Tensor, dim: int | tuple[int, ...] | None = None) -> torch.Tensor:
    """``x.mean(dim)`` over its finite entries (NaN: a zone a strip leaves uncovered)."""
    if torch.isfinite(x).all():
        return x.mean() if dim is None else x.mean(dim)
    return x.nanmean() if dim is None else x.nanmean(dim)


def group_change(
    groups: dict[str, tuple[int, ...]],
    value: list[float],
    reference: list[float],
    counts: list[float] | None = None,
) -> dict[str, float]:
    """Per group of states (``{name: indices}``, e.g. a stand's zone groups), the % change
    of the group's mean of ``value`` against the same mean of ``reference``: the group's
    mean |flatness - target| over its samples, each state weighed by its ``counts``
    (default: the same number each, as in a steady window; a zone a strip leaves uncovered
    has fewer, none: left out)."""
    w = [1.0] * len(value) if counts is None else [float(c) for c in counts]

    def total(x: list[float], idx: tuple[int, ...]) -> float:
        return sum(x[i] * w[i] for i in idx if w[i])

    return {
        name: percent_change([total(value, idx)], [total(reference, idx)])[0]
        for name, idx in groups.items()
    }


N_BOOT = 2000  # bootstrap resamples of every interval of a comparison


def paired_bootstrap(
    policy_abs: torch.Tensor,
    pi_abs: torch.Tensor,
    n_boot: int = N_BOOT,
    seed: int = 0,
    level: float = 0.95,
    groups: torch.Tensor | None = None,
) -> dict[str, list[list[float]]]:
    """Paired bootstrap intervals of the % change of mean and STD of |flatness| per state.

    ``policy_abs`` and ``pi_abs`` are ``[episodes, steps, states]`` from the same initial
    states and random numbers; episodes are resampled with replacement, the *same* indices
    for both (the pairing), and the percentile interval at ``level`` is returned per state.
    ``groups`` (``[episodes]``, e.g. the coil each episode starts on): whole groups are
    resampled instead, all the episodes of a drawn group together, so that episodes of one
    coil, which are not independent, count as the one piece of evidence they are. A NaN
    sample (a zone a strip leaves uncovered: the same for both, same coils) is none.
    """
    g = torch.Generator().manual_seed(seed)
    b, t = policy_abs.shape[:2]
    if groups is None:
        member = torch.eye(b, dtype=torch.float64)  # [units, episodes]: each its own unit
    else:
        _, inverse = torch.unique(torch.as_tensor(groups), return_inverse=True)
        member = torch.nn.functional.one_hot(inverse).T.double()
    units = member.shape[0]
    counts = torch.zeros(n_boot, units, dtype=torch.float64)
    counts.scatter_add_(
        1, torch.randint(0, units, (n_boot, units), generator=g), torch.ones(n_boot, units).double()
    )
    weight = counts @ member  # [n_boot, episodes]: how often each episode is in a resample
    n = weight.sum(1, keepdim=True) * t  # samples in a resample, per state
    ok = torch.isfinite(policy_abs) & torch.isfinite(pi_abs)  # NaN: a zone off the strip
    if not ok.all():  # the samples of a state in a resample: those that are
        n = weight @ ok.double().sum(1)

    def mean_std(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # a resample's mean and (unbiased) STD from its episodes' sums and sums of squares,
        # in float64: [n_boot, S] without forming the [n_boot, b*T, S] resamples
        x = x.double() if ok.all() else torch.where(ok, x.double(), 0.0)
        s1, s2 = weight @ x.sum(1), weight @ x.square().sum(1)
        var = ((s2 - s1.square() / n) / (n - 1).clamp_min(1)).clamp_min(0)
        return s1 / n, var.sqrt()

    (p_mean, p_std), (q_mean, q_std) = mean_std(policy_abs), mean_std(pi_abs)
    mean_change = 100 * (p_mean / q_mean - 1)
    std_change = 100 * (p_std / q_std - 1)
    lo, hi = (1 - level) / 2, 1 - (1 - level) / 2

    def interval(x: torch.Tensor) -> list[list[float]]:
        # a resample without a sample of a state (its zone off the strip on every episode
        # drawn) has no change there: the interval is over those that have
        quantile = torch.quantile if ok.all() else torch.nanquantile
        qs = quantile(x.double(), torch.tensor([lo, hi], dtype=torch.float64), dim=0)
        return qs.T.tolist()

    return {
        "mean_abs_change_pct": interval(mean_change),
        "std_abs_change_pct": interval(std_change),
    }


def gap_closed(policy: list[float], pi: list[float], oracle: list[float]) -> list[float]:
    """Per state, the fraction of the PI -> oracle gap of mean |flatness - target| that a
    policy closes: 1 at the oracle, 0 at the PI, < 0 worse than the PI."""
    return [
        (q - p) / (q - o) if q != o else float("nan")
        for p, q, o in zip(policy, pi, oracle, strict=True)
    ]
