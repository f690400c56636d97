"""LagrangeMultiplier: direction of the updates, lambda >= 0, cost limit 0, several constraints, checkpoints."""
import math

import pytest
import torch

from dsmop_torchrl.objectives.lagrangian import LagrangeMultiplier


def trajectory(lag, costs):
    return [float(lag.update(j).sum()) for j in costs]


@pytest.mark.parametrize("kwargs", [
    dict(method="gradient", lr=0.1, betas=(0.0, 0.999)),
    dict(method="gradient", lr=0.1, parameterization="softplus", betas=(0.0, 0.999)),
    dict(method="pid", kp=0.0, ki=0.1, kd=0.0),
], ids=["projection", "softplus", "pid-integral"])
def test_rises_at_every_violated_update_and_falls_at_every_satisfied_one(kwargs):
    lag = LagrangeMultiplier(cost_limit=1.0, **kwargs)
    up = trajectory(lag, [3.0] * 10)
    down = trajectory(lag, [0.0] * 5)
    assert all(b > a for a, b in zip([0.0] + up, up)), up
    assert all(b < a for a, b in zip([up[-1]] + down, down)), down
    assert min(up + down) >= 0


def test_default_adam_rises_while_violated_then_falls_after_its_momentum():
    lag = LagrangeMultiplier(cost_limit=1.0)  # OmniSafe's Adam, lr 0.035, betas (0.9, 0.999)
    up = trajectory(lag, [3.0] * 20)
    down = trajectory(lag, [0.0] * 40)
    assert all(b > a for a, b in zip(up, up[1:])) and up[-1] == pytest.approx(0.7, abs=0.01)  # ~lr per update
    # the momentum lag: still rising for a few satisfied updates, then falling at every update
    assert down[3] > up[-1] and all(b < a for a, b in zip(down[10:], down[11:]))
    assert down[25] < up[-1] and down[-1] < 0.4


def test_sgd_steps_are_proportional_to_the_violation():
    lag = LagrangeMultiplier(cost_limit=1.0, optimizer="sgd", lr=0.1)
    assert trajectory(lag, [3.0, 1.5, 0.5, 0.0]) == pytest.approx([0.2, 0.25, 0.2, 0.1])


def test_projection_keeps_lambda_exactly_zero_while_satisfied():
    lag = LagrangeMultiplier(cost_limit=1.0, lr=0.1)
    assert trajectory(lag, [0.0] * 5) == [0.0] * 5
    lag = LagrangeMultiplier(cost_limit=1.0, lr=0.1, parameterization="softplus")
    assert all(0 < v < 0.011 for v in trajectory(lag, [0.0] * 5))  # softplus: positive, shrinking


def test_cost_limit_zero_is_finite_and_reacts_to_any_cost():
    for method in ("gradient", "pid"):
        lag = LagrangeMultiplier(cost_limit=0.0, method=method)
        values = trajectory(lag, [0.0, 0.0, 0.5, 0.5])
        assert all(math.isfinite(v) for v in values)
        assert values[:2] == [0.0, 0.0] and values[3] > values[2] > 0


def test_pid_derivative_term_reacts_to_a_rising_cost():
    kw = dict(cost_limit=10.0, method="pid", kp=0.0, ki=0.0, pid_ema=0.0, d_delay=1)
    no_d, with_d = LagrangeMultiplier(**kw, kd=0.0), LagrangeMultiplier(**kw, kd=1.0)
    assert trajectory(no_d, [1.0, 2.0, 3.0]) == [0.0, 0.0, 0.0]  # below the limit: P and I stay 0
    assert trajectory(with_d, [1.0, 2.0, 3.0, 3.0]) == pytest.approx([1.0, 1.0, 1.0, 0.0])


def test_constraints_move_independently_and_upper_bound_caps():
    lag = LagrangeMultiplier(cost_limit=[1.0, 1.0], lr=0.5, betas=(0.0, 0.999), upper_bound=1.2)
    for _ in range(5):
        lam = lag.update(torch.tensor([5.0, 0.0]))
    assert lam.tolist() == [pytest.approx(1.2), 0.0]
    assert lag.value.shape == (2,)


def test_state_dict_round_trip_continues_identically():
    for kwargs in (dict(method="gradient"), dict(method="gradient", optimizer="sgd"), dict(method="pid")):
        a = LagrangeMultiplier(cost_limit=1.0, **kwargs)
        trajectory(a, [3.0, 2.5, 0.2])
        b = LagrangeMultiplier(cost_limit=1.0, **kwargs)
        b.load_state_dict(a.state_dict())
        assert trajectory(a, [1.5, 0.0, 4.0]) == trajectory(b, [1.5, 0.0, 4.0])


@pytest.mark.parametrize("kwargs, message", [
    (dict(cost_limit=-1.0), "cost_limit"),
    (dict(cost_limit=float("nan")), "cost_limit"),
    (dict(cost_limit=1.0, init=-0.5), "init"),
    (dict(cost_limit=1.0, method="newton"), "method"),
    (dict(cost_limit=1.0, parameterization="exp"), "parameterization"),
    (dict(cost_limit=1.0, optimizer="lbfgs"), "optimizer"),
    (dict(cost_limit=1.0, lr=0.0), "lr"),
    (dict(cost_limit=1.0, ki=-1.0), "PID gains"),
])
def test_invalid_arguments_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        LagrangeMultiplier(**kwargs)


def test_invalid_costs_are_refused():
    lag = LagrangeMultiplier(cost_limit=[1.0, 2.0])
    with pytest.raises(ValueError, match="finite"):
        lag.update([float("nan"), 0.0])
    with pytest.raises(ValueError, match="constraints"):
        lag.update(1.0)
    assert lag.num_updates == 0 and lag.value.tolist() == [0.0, 0.0]
