import numpy as np
import pytest

from edgetraj.data.stops import stopping_windows
from edgetraj.data.windows import Windows
from edgetraj.eval.baselines import constant_velocity
from edgetraj.eval.safety import per_tag, stop_metrics


def _windows(targets, past, tags):
    n, h = targets.shape[:2]
    m = past.shape[1]
    t_past = np.tile(np.arange(-(m - 1), 1) * 0.5, (n, 1))
    return Windows(np.zeros((n, m), int), targets.astype(np.float32), past.astype(np.float32),
                   np.zeros((n, m, 2), np.float32), t_past, np.zeros(n), np.zeros(n), tags,
                   0.5 * np.arange(1, h + 1))


PAST = np.array([[[-4.0, 0], [-2.0, 0], [0.0, 0]]] * 2)  # 4 m/s
BRAKING = np.array([[1.5, 0], [2.5, 0], [3.0, 0], [3.0, 0], [3.0, 0]])
CRUISING = np.array([[2.0, 0], [4.0, 0], [6.0, 0], [8.0, 0], [10.0, 0]])


def _braking_and_cruising():
    return _windows(np.stack([BRAKING, CRUISING]), PAST,
                    [frozenset({"stopping_for_pedestrian"}), frozenset({"cruising"})])


def test_stop_is_found_and_cv_misses_it():
    w = _braking_and_cruising()
    mask, k = stopping_windows(w)
    assert mask.tolist() == [True, False]
    assert k[0] == 2  # the ego stands from the third offset on
    cv = constant_velocity(w.past.astype(float), w.t_past, w.offsets)
    m = stop_metrics(cv, w)
    assert m["stopping_windows"] == 1 and m["missed_stop_rate"] == 1.0
    assert m["stop_position_error_m"] > 5
    perfect = stop_metrics(w.target.astype(float), w)
    assert perfect["missed_stop_rate"] == 0.0 and perfect["stop_position_error_m"] < 1e-6
    tags = per_tag(cv, w)
    assert tags["stopping_for_pedestrian"]["windows"] == 1
    assert tags["cruising"]["ade_m"] < 1e-6 and tags["bend"] == {"windows": 0}


@pytest.mark.parametrize("over, missed", [(1.5, 0.0), (2.5, 1.0)])
def test_a_stop_overshot_by_more_than_2_m_is_missed(over, missed):
    w = _braking_and_cruising()
    p = w.target.astype(float).copy()
    p[0, 2:, 0] += over  # runs on `over` metres past where the ego stands
    assert stop_metrics(p, w)["missed_stop_rate"] == missed


def test_standing_car_is_not_a_stopping_window():
    past = np.zeros((1, 3, 2))
    w = _windows(np.zeros((1, 5, 2)), past, [frozenset({"stopped"})])
    assert not stopping_windows(w)[0].any()
    assert stop_metrics(np.zeros((1, 5, 2)), w)["stopping_windows"] == 0


def test_false_stop_is_a_prediction_that_stops_short_of_a_moving_ego():
    past = np.array([[[-4.0, 0], [-2.0, 0], [0.0, 0]]] * 3)  # 4 m/s
    cruising = np.array([[2.0, 0], [4.0, 0], [6.0, 0], [8.0, 0], [10.0, 0]])
    braking = np.array([[1.5, 0], [2.5, 0], [3.0, 0], [3.0, 0], [3.0, 0]])
    w = _windows(np.stack([cruising, cruising, braking]), past, [frozenset({"cruising"})] * 3)
    slowing = np.array([[2.0, 0], [4.0, 0], [6.0, 0], [7.0, 0], [7.6, 0]])  # short, still moving
    pred = np.stack([braking, slowing, braking])  # window 0: brakes for nothing
    m = stop_metrics(pred, w)
    assert m["going_windows"] == 2 and m["false_stop_rate"] == 0.5
    assert m["cut_short_rate"] == 1.0  # window 1 slows 2.4 m short without stopping
    assert m["stopping_windows"] == 1 and m["missed_stop_rate"] == 0.0
    # stopping within 2 m of where the ego ends up is not a false stop
    near = cruising.copy()
    near[3:] = 8.5, 0
    assert stop_metrics(np.stack([near, cruising, braking]), w)["false_stop_rate"] == 0.0
    assert stop_metrics(w.target.astype(float), w)["false_stop_rate"] == 0.0
    assert stop_metrics(np.stack([near, cruising, braking]), w)["cut_short_rate"] == 0.0
    assert stop_metrics(w.target.astype(float), w)["cut_short_rate"] == 0.0
