"""The road texture (edgetraj/sim/road_texture.py, issue 22): seeded and deterministic, visible
at the model's 128x96 input, the ego's motion readable from it, and off it is the flat map of
the recordings made before it, pixel for pixel."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest

from edgetraj.data.frames import preprocess_frame
from edgetraj.sim.traffic import Frame

MODEL_W, MODEL_H = 128, 96
MODEL_PX_PER_M = MODEL_W / 30.0  # the frame spans 30 m along the ego's axis
EGO_LANE_Y = 45.2  # the ring's south straight, right lane, driving east (heading 0)
STRAIGHT_X = np.arange(85.0, 200.0, 10.0)  # ego positions on it (the straight is x 75-225)
# sha256 of frames rendered by the renderer before the texture existed (commit 8caf34d), with
# the pinned opencv-python-headless 5.1.0.95: (frame width, pose) -> digest
FLAT_POSES = ((100.0, 50.0, 0.3), (130.0, EGO_LANE_Y, 0.0), (180.0, 48.0, 0.0),
              (262.0, 70.0, 1.2))
FLAT_DIGESTS = {
    (800, 0): "47e768db25d2c8c8c8642634c425e2976c6a047325533b34b7f4a988df7838cb",
    (160, 0): "b072ecfab81cf77097dc8ad6e06f0c1795d5a4522957fbbfac9a93f33a4d314a",
    (160, 1): "5ea176b1eede81e0ea6e73b8196af80a7b6017a924229e92c9c4ddcb3627efc2",
    (160, 2): "157d59d040def0c30cb870d50ac99373ae2cd60771113a4638a66e56e05da904",
    (160, 3): "36f4bd682c09c5bf5271d712e26015fc5e0dbc3a19b3a343945b48c0ec7d96c1",
}


def _frame(x: float, y: float, heading: float) -> Frame:
    """The ego alone at (x, y, heading): no traffic, so only the ground differs."""
    return Frame(step=0, time_s=0.0, ego=np.array([x, y, heading, 0.0]), leader_gap_m=math.inf,
                 vehicles=np.zeros((0, 9)), vehicle_ids=[], persons=np.zeros((0, 4)),
                 person_ids=[])


@pytest.fixture(scope="module")
def ring_net(tmp_path_factory):
    pytest.importorskip("sumolib")
    from edgetraj.sim.network import build_network

    return build_network(tmp_path_factory.mktemp("net")).net_file


def _map(net_file, width: int, **texture):
    from edgetraj.sim.bev_renderer import IMAGE_WIDTH, PX_PER_M, StaticMap

    # at the frames' own scale, as simulate draws it
    return StaticMap(net_file, scale=PX_PER_M * width / IMAGE_WIDTH, **texture)


def _renderer(static, width: int):
    from edgetraj.sim.bev_renderer import Renderer

    return Renderer(static, (width, width * 3 // 4))


@pytest.fixture(scope="module")
def full_size(ring_net):
    """Renderers of 800x600 frames: the default (textured) map and the flat one."""
    return {"textured": _renderer(_map(ring_net, 800), 800),
            "flat": _renderer(_map(ring_net, 800, texture=False), 800)}


def _model_grey(renderer, x: float, y: float = EGO_LANE_Y, heading: float = 0.0) -> np.ndarray:
    """What the model sees of the frame (preprocess_frame), as float grey levels."""
    rgb = preprocess_frame(renderer.render(_frame(x, y, heading)), MODEL_W, MODEL_H)
    return rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)


def test_same_seed_is_bit_identical_another_seed_differs(ring_net):
    maps = {"a": _map(ring_net, 160, texture_seed=5),
            "a again": _map(ring_net, 160, texture_seed=5),
            "b": _map(ring_net, 160, texture_seed=6),
            "flat": _map(ring_net, 160, texture=False)}
    assert maps["a"].road_texture == {"version": 1, "seed": 5}
    assert maps["flat"].road_texture is None
    frames = {k: [_renderer(m, 160).render(_frame(*p)) for p in FLAT_POSES]
              for k, m in maps.items()}
    for a, again, b, flat in zip(*frames.values(), strict=True):
        assert np.array_equal(a, again)
        # a different texture, not a few different pixels: mean difference of grey levels
        assert np.abs(a.astype(int) - b).mean() > 3
        assert np.abs(a.astype(int) - flat).mean() > 3


def test_texture_off_draws_the_flat_map_of_older_recordings_exactly(ring_net, full_size):
    flat_small = _renderer(_map(ring_net, 160, texture=False), 160)
    for (width, pose), digest in FLAT_DIGESTS.items():
        renderer = full_size["flat"] if width == 800 else flat_small
        img = renderer.render(_frame(*FLAT_POSES[pose]))
        assert hashlib.sha256(img.tobytes()).hexdigest() == digest, (width, pose)


def _road_mask(flat_grey: np.ndarray) -> np.ndarray:
    """Model pixels that are plain asphalt on the flat map (grey 78.7), away from the ego."""
    mask = np.abs(flat_grey - 78.7) < 1.0
    mask[40:57, 48:81] = False
    return mask


def test_texture_is_visible_at_model_resolution(full_size):
    from edgetraj.sim.bev_renderer import MARKING

    for x in STRAIGHT_X[::3]:
        flat = _model_grey(full_size["flat"], x)
        textured = _model_grey(full_size["textured"], x)
        road = _road_mask(flat)
        assert road.sum() > 3000  # most of the frame is the four lanes
        assert flat[road].std() < 0.5
        # features of 0.5-3 m: the std of the road is what survives the 6x area average
        assert textured[road].std() > 6.0
        full = full_size["textured"].render(_frame(x, EGO_LANE_Y, 0.0))
        paint = np.all(full_size["flat"].render(_frame(x, EGO_LANE_Y, 0.0)) == MARKING, axis=2)
        # markings stay on top: brighter than any asphalt, even in a tree's shadow
        assert full[paint].min() > full[~paint & (full.max(axis=2) < 140)].max()


def _block_shifts(a: np.ndarray, b: np.ndarray, block: int = 16) -> tuple[np.ndarray, float]:
    """Ego displacement (metres along its heading) that best explains model frame b from a:
    per block of block x block pixels away from the ego, and from all of them together.
    Exhaustive search, 0.05 m steps over -3..14 m (0-100 km/h at 0.5 s a frame)."""
    import cv2

    candidates = np.arange(-3.0, 14.0, 0.05)
    keep = np.ones((MODEL_H, MODEL_W), np.float32)
    keep[40:57, 48:81] = 0  # the ego, drawn in the same place in every frame
    errors = []
    for d in candidates:
        # the ground moves back by d: b(u) = a(u + d * px/m)
        m = np.array([[1.0, 0.0, d * MODEL_PX_PER_M], [0.0, 1.0, 0.0]])
        warped = cv2.warpAffine(a, m, (MODEL_W, MODEL_H), flags=cv2.INTER_LINEAR
                                | cv2.WARP_INVERSE_MAP, borderValue=-1000)
        seen = keep * cv2.warpAffine(keep, m, (MODEL_W, MODEL_H), flags=cv2.INTER_NEAREST
                                     | cv2.WARP_INVERSE_MAP) * (warped > -1)
        sq = (warped - b) ** 2 * seen
        by_block = sq.reshape(MODEL_H // block, block, MODEL_W // block, block).sum(axis=(1, 3))
        n = seen.reshape(MODEL_H // block, block, MODEL_W // block, block).sum(axis=(1, 3))
        errors.append(np.where(n > block * block / 2, by_block / np.maximum(n, 1), np.inf))
    errors = np.array(errors)  # (candidate, block row, block column)
    blocks = candidates[np.argmin(errors, axis=0)][np.isfinite(errors).all(axis=0)]
    whole = candidates[np.argmin(np.where(np.isfinite(errors), errors, 0).sum(axis=(1, 2)))]
    return blocks, float(whole)


def ego_motion_recovery(renderer, shift_m: float, noise: float = 8.0) -> dict:
    """Over the south straight: the share of 3.75 m blocks of the model frame that recover
    the ego's displacement within 0.5 m, and the whole frame's median error. Seeded noise of
    `noise` grey levels on each frame: a cue fainter than that is no cue to a network that
    must also see cars, people and lighting change (and the renders are noiseless)."""
    rng = np.random.default_rng(0)
    hits, errors = [], []
    for x in STRAIGHT_X:
        a, b = (_model_grey(renderer, at) + rng.normal(0, noise, (MODEL_H, MODEL_W))
                for at in (x, x + shift_m))
        blocks, whole = _block_shifts(a.astype(np.float32), b.astype(np.float32))
        hits.append(np.abs(blocks - shift_m) < 0.5)
        errors.append(abs(whole - shift_m))
    return {"blocks_recovered": float(np.concatenate(hits).mean()),
            "median_error_m": float(np.median(errors))}


def test_the_ego_displacement_is_readable_all_over_the_textured_road(full_size):
    """The real claim of issue 22: 4 m between frames (30 km/h at 0.5 s) is seen in nearly
    every part of the textured frame; on the flat road only where a dash ends (the kerbs,
    the centre line and the asphalt look the same after any shift along the road)."""
    textured = ego_motion_recovery(full_size["textured"], 4.0)
    flat = ego_motion_recovery(full_size["flat"], 4.0)
    assert textured["blocks_recovered"] > 0.9
    assert flat["blocks_recovered"] < 0.4
    assert textured["median_error_m"] < 0.1
