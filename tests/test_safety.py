"""A policy that leaves this tool cannot command an actuator outside its physical range.

Property tests (hypothesis) over extreme, huge, tiny, NaN and infinite observations, on a
trained-like actor whose weights are made large so that its output saturates.
"""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from flatness.models import ActionGuard, make_actor, physical_policy
from flatness.stand import paper

PAPER = paper()

LOW = torch.tensor([s.low for s in PAPER.actuators], dtype=torch.float32)
HIGH = torch.tensor([s.high for s in PAPER.actuators], dtype=torch.float32)
STATS = {"mean": [1.0, -0.5, 0.3, -2.0], "std": [1.5, 1.0, 0.8, 2.5]}

finite = st.floats(allow_nan=False, allow_infinity=False, width=32)
extreme = st.sampled_from([0.0, -0.0, 1e-45, -1e-45, 1e-30, 1e30, -1e30, 3.4e38, -3.4e38])
value = st.one_of(finite, extreme)
rows = st.lists(st.lists(value, min_size=4, max_size=4), min_size=1, max_size=16)
nonfinite = st.sampled_from([float("nan"), float("inf"), float("-inf")])


def policy(**kwargs):
    torch.manual_seed(0)
    actor = make_actor(STATS, 4, hidden_sizes=[32, 32])
    with torch.no_grad():
        for p in actor.parameters():
            p.mul_(30.0)  # saturating: the tanh's ends are reached
    return physical_policy(actor, LOW, HIGH, **kwargs).eval()


def act(pol, obs):
    with torch.no_grad():
        return pol(TensorDict({"observation": obs}, [obs.shape[0]]))["action"]


def test_the_bounds_are_the_schemas():
    assert LOW.tolist() == pytest.approx([7056, 65, 77, -0.01])
    assert HIGH.tolist() == pytest.approx([7448, 104, 180, 0.18])


@settings(max_examples=300, deadline=None)
@given(rows)
def test_any_finite_observation_gives_a_finite_action_within_the_bounds(values):
    action = act(policy(), torch.tensor(values, dtype=torch.float32))
    assert torch.isfinite(action).all()
    assert ((action >= LOW) & (action <= HIGH)).all(), action


@settings(max_examples=200, deadline=None)
@given(rows, st.data())
def test_a_non_finite_observation_raises_never_a_silent_nan(values, data):
    obs = torch.tensor(values, dtype=torch.float32)
    row = data.draw(st.integers(0, obs.shape[0] - 1))
    col = data.draw(st.integers(0, 3))
    obs[row, col] = data.draw(nonfinite)
    with pytest.raises(ValueError, match=rf"observation rows \[{row}\] \(signals \[{col}\]\)"):
        act(policy(), obs)


@settings(max_examples=200, deadline=None)
@given(rows, st.data())
def test_hold_repeats_the_rows_last_action_and_the_rest_stays_in_bounds(values, data):
    pol = policy(on_nonfinite="hold")
    obs = torch.tensor(values, dtype=torch.float32)
    first = act(pol, obs)
    bad = obs.clone()
    rows_bad = data.draw(st.lists(st.integers(0, obs.shape[0] - 1), min_size=1, unique=True))
    bad[rows_bad, 0] = data.draw(nonfinite)
    second = act(pol, bad)
    assert torch.equal(second[rows_bad], first[rows_bad])
    assert torch.isfinite(second).all() and ((second >= LOW) & (second <= HIGH)).all()


def test_hold_without_a_previous_action_raises():
    obs = torch.full((2, 4), float("nan"))
    with pytest.raises(ValueError, match="has none to hold yet"):
        act(policy(on_nonfinite="hold"), obs)


@settings(max_examples=100, deadline=None)
@given(st.lists(rows, min_size=2, max_size=6))
def test_the_rate_limit_holds_per_actuator_between_calls(sequence):
    rate = torch.tensor([5.0, 1.0, 2.0, 0.005])
    pol = policy(max_rate=rate.tolist())
    n = len(sequence[0])
    previous = None
    for values in sequence:
        values = (values * n)[:n] if len(values) < n else values[:n]
        action = act(pol, torch.tensor(values, dtype=torch.float32))
        assert ((action >= LOW) & (action <= HIGH)).all()
        if previous is not None:
            assert ((action - previous).abs() <= rate + 1e-6 * HIGH.abs()).all()
        previous = action


def test_guard_arguments_are_checked():
    with pytest.raises(ValueError, match="on_nonfinite must be one of"):
        ActionGuard(LOW, HIGH, on_nonfinite="zero")
    with pytest.raises(ValueError, match="max_rate must be finite and > 0"):
        ActionGuard(LOW, HIGH, max_rate=[1.0, 0.0, 1.0, 1.0])


def test_a_non_finite_actor_output_is_refused_too():
    pol = policy()
    with torch.no_grad():
        next(pol.parameters()).fill_(float("nan"))  # a corrupted network
    with pytest.raises(ValueError, match=r"the actor's output for observation rows \[0, 1\]"):
        act(pol, torch.zeros(2, 4))


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.lists(st.one_of(finite, extreme), min_size=4, max_size=4), min_size=1, max_size=16)
)
def test_the_guard_alone_clamps_any_finite_action_to_the_bounds(values):
    """The last gate before the mill, on its own: whatever finite action reaches it (from an
    actor not followed by Unscale's clamp, say) leaves it inside the bounds."""
    action = torch.tensor(values, dtype=torch.float32)
    obs = torch.zeros(len(action), 4)
    for guard in (ActionGuard(LOW, HIGH), ActionGuard(LOW, HIGH, "hold", [5.0, 1.0, 2.0, 0.005])):
        out = guard(obs, action)
        assert torch.equal(out, torch.minimum(torch.maximum(action, LOW), HIGH))
        out = guard(obs, action * -1.0)  # a second call: within the rate limit of the first
        assert ((out >= LOW) & (out <= HIGH)).all()


def test_the_guard_clamps_actions_far_outside_the_bounds():
    span = HIGH - LOW
    action = torch.stack([LOW - span, HIGH + span, LOW - 1e30, HIGH + 1e30])
    out = ActionGuard(LOW, HIGH)(torch.zeros(4, 4), action)
    assert torch.equal(out, torch.stack([LOW, HIGH, LOW, HIGH]))
