import numpy as np
import pytest

from edgetraj.config import DataConfig
from edgetraj.data.recording import Recording
from edgetraj.data.windows import (
    TEST,
    TRAIN,
    VAL,
    interpolate_track,
    make_windows,
    split_labels,
    to_ego,
)


def _rec(t, xy_map, yaw_deg=None):
    n = len(t)
    z = np.zeros(n)
    from pathlib import Path

    return Recording(Path("/tmp/x.tsv"), np.arange(n), np.asarray(t, float),
                     np.asarray(xy_map)[:, 0].astype(float), -np.asarray(xy_map)[:, 1].astype(float),
                     z, z, z, np.zeros((n, 3)), np.zeros((n, 3)), [f"{i}.png" for i in range(n)],
                     yaw_deg=yaw_deg)


def test_to_ego_hand_computed():
    # ego at (10, 5) heading 90 deg (north): a point 2 m north is 2 m ahead, 3 m west is 3 m left
    p = to_ego(np.array([[10.0, 7.0], [7.0, 5.0]]), np.array([10.0, 5.0]), np.pi / 2)
    np.testing.assert_allclose(p, [[2.0, 0.0], [0.0, 3.0]], atol=1e-12)


def test_interpolation_on_uneven_frames():
    t = np.array([0.0, 0.6, 2.0])
    xy = np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 14.0]])
    q = interpolate_track(t, xy, np.array([0.3, 1.0, 2.0]))
    np.testing.assert_allclose(q, [[3.0, 0.0], [6.0, 4.0], [6.0, 14.0]])


def test_window_targets_hand_computed():
    # straight drive east at 2 m/s, frames 0.6 s apart (uneven spacing is the point)
    t = np.array([0.0, 0.6, 1.2, 1.8, 2.4, 3.0, 3.6])
    xy = np.stack([2.0 * t, np.zeros_like(t)], 1)
    cfg = DataConfig(n_past=2, horizon=2, dt=0.5, split_blocks=1, split=(0.6, 0.2, 0.2))
    w = make_windows(_rec(t, xy), cfg)
    assert w.frame_idx.shape[1] == 2
    # every window: future at +0.5 s and +1.0 s is 1 m and 2 m straight ahead
    np.testing.assert_allclose(w.target, np.tile([[1.0, 0.0], [2.0, 0.0]], (len(w), 1, 1)),
                               atol=1e-5)
    np.testing.assert_allclose(w.past[:, 0], np.tile([-1.2, 0.0], (len(w), 1)), atol=1e-5)


def test_heading_from_yaw_column_rotates_targets():
    # driving north; CARLA yaw for north is -90 deg (clockwise positive, y flipped)
    t = np.arange(12) * 0.5
    xy = np.stack([np.zeros_like(t), 3.0 * t], 1)
    cfg = DataConfig(n_past=2, horizon=1, dt=0.5, split_blocks=1)
    w = make_windows(_rec(t, xy, yaw_deg=np.full(12, -90.0)), cfg)
    np.testing.assert_allclose(w.target[:, 0], np.tile([1.5, 0.0], (len(w), 1)), atol=1e-5)


def test_split_has_no_leakage():
    t = np.cumsum(np.random.default_rng(0).uniform(0.4, 0.9, 600))
    xy = np.stack([t, np.sin(t)], 1)
    cfg = DataConfig(n_past=5, horizon=5, dt=0.5, split_blocks=5)
    w = make_windows(_rec(t, xy), cfg)
    assert set(np.unique(w.split)) == {TRAIN, VAL, TEST}
    t0 = t[0]
    span = [(t[fi[0]] - t0, tl - t0 + w.offsets[-1]) for fi, tl in zip(w.frame_idx, w.t_last, strict=True)]
    frames = {s: set(w.frame_idx[w.split == s].ravel()) for s in (TRAIN, VAL, TEST)}
    assert not frames[TRAIN] & frames[VAL] and not frames[TRAIN] & frames[TEST]
    assert not frames[VAL] & frames[TEST]
    # no window's time span (inputs and future) overlaps a window of another split
    for a in range(len(w)):
        for b in range(a + 1, len(w)):
            if w.split[a] != w.split[b]:
                assert span[a][1] <= span[b][0] + 1e-9 or span[b][1] <= span[a][0] + 1e-9
    frac = np.bincount(w.split, minlength=3) / len(w)
    assert frac[TRAIN] == pytest.approx(0.6, abs=0.08)


def test_split_labels_cover_in_order():
    edges, labels = split_labels(np.array([0.0, 100.0]), (0.6, 0.2, 0.2), 2)
    np.testing.assert_allclose(edges, [0, 30, 40, 50, 80, 90, 100])
    assert labels.tolist() == [TRAIN, VAL, TEST, TRAIN, VAL, TEST]
