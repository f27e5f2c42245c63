"""Per-frame scenario tags (the vocabulary is edgetraj.data.recording.TAGS), from simulation state.

Thresholds are in one place so a user slicing by tag knows what a tag means.
"""

from __future__ import annotations

import math

import numpy as np

STOPPED_MS = 0.1
BRAKING_MS2 = -0.5
BEND_DEG_S = 3.0
# a pedestrian on a crossing of the ego's route (traffic.py flags those) this far ahead ...
AHEAD_M = (0.0, 30.0)
AHEAD_LATERAL_M = 12.0     # ... and at most this far to either side counts as "ahead"
STOP_FOR_PED_M = 25.0      # the ego brakes/stands for a pedestrian this close
ALONGSIDE_X_M = 8.0        # a vehicle level with the ego (longitudinal offset) ...
ALONGSIDE_Y_M = (1.5, 6.0)  # ... on a neighbouring lane (lateral offset)
SAME_DIRECTION_DEG = 30.0
PASS_SPEED_MS = 0.5        # relative speed for a pass


def _ego_frame(pts: np.ndarray, ego: np.ndarray) -> np.ndarray:
    c, s = math.cos(ego[2]), math.sin(ego[2])
    dx, dy = pts[:, 0] - ego[0], pts[:, 1] - ego[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1)


def frame_tags(frame, speed: float, a_long: float, yaw_rate: float) -> set[str]:
    tags: set[str] = set()
    if speed < STOPPED_MS:
        tags.add("stopped")
    if a_long < BRAKING_MS2:
        tags.add("braking")
    if abs(math.degrees(yaw_rate)) > BEND_DEG_S:
        tags.add("bend")
    p = frame.persons
    if len(p):
        on = p[p[:, 3] > 0]
        if len(on):
            e = _ego_frame(on, frame.ego)
            ahead = (e[:, 0] > AHEAD_M[0]) & (e[:, 0] < AHEAD_M[1]) \
                & (np.abs(e[:, 1]) < AHEAD_LATERAL_M)
            if ahead.any():
                tags.add("ped_on_crossing_ahead")
                nearest = float(e[ahead, 0].min())
                # slowing or standing for the person, with no other car between us
                if (("braking" in tags or "stopped" in tags or a_long < -0.2)
                        and nearest < STOP_FOR_PED_M
                        and frame.leader_gap_m > nearest - 3.0):
                    tags.add("stopping_for_pedestrian")
    v = frame.vehicles
    if len(v):
        e = _ego_frame(v, frame.ego)
        dh = np.degrees(np.abs((v[:, 2] - frame.ego[2] + math.pi) % (2 * math.pi) - math.pi))
        along = (np.abs(e[:, 0]) < ALONGSIDE_X_M) & (np.abs(e[:, 1]) > ALONGSIDE_Y_M[0]) \
            & (np.abs(e[:, 1]) < ALONGSIDE_Y_M[1]) & (dh < SAME_DIRECTION_DEG)
        if along.any():
            rel = v[along, 6] - speed
            if (rel > PASS_SPEED_MS).any():
                tags.add("overtaken")
            if (rel < -PASS_SPEED_MS).any() and speed > 1.0:
                tags.add("overtaking")
    if not tags - {"cruising"}:
        tags.add("cruising")
    return tags
