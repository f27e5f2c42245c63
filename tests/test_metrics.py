import numpy as np
import pytest

from edgetraj.eval import metrics
from edgetraj.eval.baselines import constant_turn_rate, constant_velocity


def test_metrics_hand_computed():
    true = np.array([[[1.0, 0.0], [2.0, 0.0]], [[4.0, 0.0], [8.0, 2.0]]])
    pred = np.array([[[1.0, 0.0], [2.0, 1.0]], [[1.0, 4.0], [8.0, 2.0]]])
    # distances: [0, 1], [5, 0] -> ADE 1.5, FDE 0.5
    assert metrics.ade(pred, true) == pytest.approx(1.5)
    assert metrics.fde(pred, true) == pytest.approx(0.5)
    assert metrics.aed(pred, true) == pytest.approx(1.5)
    # coordinate errors per output (x1, y1, x2, y2): [0, 3], [0, 4], [0, 0], [1, 0]
    expected_armse = np.mean([np.sqrt(9 / 2), np.sqrt(16 / 2), 0.0, np.sqrt(1 / 2)])
    assert metrics.armse(pred, true) == pytest.approx(expected_armse)
    # AMAPE with the 1 m guard: |err| / max(|true|, 1)
    ape = [0, 0, 0, 1 / 1, 3 / 4, 4 / 1, 0, 0]
    assert metrics.amape(pred, true) == pytest.approx(100 * np.mean(ape))


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError):
        metrics.ade(np.zeros((2, 3, 2)), np.zeros((2, 4, 2)))


def test_baselines_straight_and_turning():
    t_past = np.array([[-1.0, -0.5, 0.0]])
    offsets = np.array([0.5, 1.0])
    past = np.array([[[-4.0, 0.0], [-2.0, 0.0], [0.0, 0.0]]])  # 4 m/s straight
    np.testing.assert_allclose(constant_velocity(past, t_past, offsets)[0], [[2, 0], [4, 0]])
    np.testing.assert_allclose(constant_turn_rate(past, t_past, offsets)[0], [[2, 0], [4, 0]],
                               atol=1e-9)
    # on a circle of radius 10 m at 5 m/s (yaw rate 0.5 rad/s), CTRV follows the circle
    w, r, v = 0.5, 10.0, 5.0
    ang = w * np.array([-1.0, -0.5, 0.0])
    pts = np.stack([r * np.sin(ang), r * (1 - np.cos(ang))], 1)
    # express in the ego frame at t=0 with heading of the last chord (what the data gives)
    h = np.arctan2(*(pts[2] - pts[1])[::-1])
    c, s = np.cos(h), np.sin(h)
    ego = np.stack([c * pts[:, 0] + s * pts[:, 1], -s * pts[:, 0] + c * pts[:, 1]], 1)
    pred = constant_turn_rate(ego[None], t_past, offsets)[0]
    fut = w * offsets
    truth = np.stack([r * np.sin(fut), r * (1 - np.cos(fut))], 1)
    truth = np.stack([c * truth[:, 0] + s * truth[:, 1], -s * truth[:, 0] + c * truth[:, 1]], 1)
    assert np.max(np.linalg.norm(pred - truth, axis=1)) < 0.2
    cv = constant_velocity(ego[None], t_past, offsets)[0]
    assert np.linalg.norm(cv[-1] - truth[-1]) > np.linalg.norm(pred[-1] - truth[-1])
    del v


def test_constant_curvature_acceleration_stops_a_braking_car_and_keeps_its_line():
    """CCA-odo: a car braking at 2 m/s^2 from 4 m/s stops after 4 m and stays there; with no
    acceleration it is CTRV exactly; on a bend it keeps the curvature while it slows; a car
    accelerating from standstill moves off without a blow-up of w / v."""
    from edgetraj.eval.baselines import (
        constant_curvature_acceleration_odometry,
        constant_turn_rate_odometry,
    )

    t = 0.5 * np.arange(1, 6)
    odo = np.array([[[5.0, 0.0], [4.0, 0.0]],     # braking 2 m/s^2 (speeds 0.5 s apart)
                    [[8.0, 0.2], [8.0, 0.2]],     # steady on a bend
                    [[6.0, 0.3], [4.0, 0.2]],     # braking on a bend: curvature 0.05 / m
                    [[0.0, 0.0], [0.5, 0.0]]])    # moving off at 1 m/s^2
    p = constant_curvature_acceleration_odometry(odo, t)
    tc = np.minimum(t, 2.0)  # v t + a t^2 / 2 until the stop at t = 2 s, then it stands
    s = 4 * tc - tc * tc
    np.testing.assert_allclose(p[0, :, 0], s, atol=1e-12)
    np.testing.assert_allclose(p[0, :, 1], 0, atol=1e-12)
    np.testing.assert_allclose(p[1], constant_turn_rate_odometry(odo[1:2], t)[0], atol=1e-9)
    # on the circle of radius 1 / 0.05 = 20 m about (0, 20): every point, whatever the speed
    np.testing.assert_allclose(np.hypot(p[2, :, 0], p[2, :, 1] - 20.0), 20.0, atol=1e-9)
    np.testing.assert_allclose(p[3, :, 0], 0.5 * t + 0.5 * t * t, atol=1e-12)
    # the time step of t_past, when given, sets the acceleration
    t_past = np.array([[-1.0, 0.0]] * 4)
    q = constant_curvature_acceleration_odometry(odo, t, t_past)
    np.testing.assert_allclose(q[0, :, 0], 4 * t - 0.5 * t * t, atol=1e-12)  # 1 m/s^2
