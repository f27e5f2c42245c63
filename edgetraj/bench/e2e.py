"""End to end (issue 23): a camera-size BGR frame through the deployed Predictor
(`Predictor.push`: preprocess, model, state), timed in the same rounds as the model alone
(the session run the push makes) and as the preprocessing alone
(`edgetraj.data.frames.preprocess_frame`), so their ratio and the split come from one run.

The Predictor is used as it is (edgetraj/runtime/predictor.py): what it costs is what a
deployment pays. Frames are the camera's 800x600: decoded images of `data` (full size), or
fixed-seed noise (a resize costs the same on any pixels).
"""

from __future__ import annotations

import itertools
import os
from pathlib import Path

from edgetraj.bench.inputs import InputPool
from edgetraj.bench.timing import Runner
from edgetraj.data.frames import DEFAULT_RESIZE
from edgetraj.runtime.openvino_session import OPENVINO_SETTLE_S

E2E_GOAL_RATIO = 1.3  # push p50 / model-alone p50 (issue 23)


def _model_name(model) -> str:
    if isinstance(model, (str, os.PathLike)):
        return Path(model).name
    return " + ".join(Path(p).name for p in model)


def e2e_runner(model, threads: int, pool: InputPool, spinning: bool,
               runtime: str = "ort") -> Runner:
    """`Predictor(model).push(frame_bgr, t)` on the camera's frames, one push per step.
    `model` is what the Predictor takes: a window or step file, or an (encoder, temporal)
    pair; `runtime` the Predictor's (ort or openvino). The Predictor is primed with n_past frames first, so every timed push runs the
    model (a window predictor runs nothing until its window is full)."""
    from edgetraj.runtime.predictor import Predictor
    from edgetraj.runtime.session import describe_options

    predictor = Predictor(model, threads=threads, spinning=spinning, runtime=runtime)
    width, height = predictor.source_size
    frames = pool.camera_frames(height, width)
    odometry = pool.floats((2,), 900)  # [speed, yaw rate] per push, for models that use it
    ticks = itertools.count()

    def push(i: int):
        return predictor.push(frames[i], next(ticks) * predictor.dt,
                              odometry=odometry[i] if predictor.uses_odometry else None)

    for i in range(predictor.n_past):
        push(i % pool.size)
    paths = [str(p) for p in predictor.paths]
    engine = "openvino" if runtime == "openvino" else "onnxruntime"
    return Runner(f"e2e push {_model_name(model)}" + (" (openvino)" if runtime == "openvino"
                                                      else ""), "e2e", push, {
        "path": paths[0] if len(paths) == 1 else paths, "model_kind": predictor.kind,
        "runtime": f"{engine} (Predictor.push)", "precision": predictor.precision,
        "camera_frame_shape": [height, width, 3],
        "model_input_shape": [predictor.height, predictor.width, 3],
        "what": "Predictor.push(frame_bgr, t): checks, preprocess_frame, model run, state",
        "session": describe_options(threads, spinning) if runtime == "ort" else
        {"openvino_hint": predictor.models[0].hint,
         "hint_choice": predictor.models[0].hint_choice}}, handle=predictor,
        settle_s=OPENVINO_SETTLE_S if runtime == "openvino" else 0.0)


def preprocess_runner(width: int, height: int, camera: tuple[int, int],
                      pool: InputPool, resize: str = DEFAULT_RESIZE) -> Runner:
    """`preprocess_frame` alone on the same camera frames: the push's preprocessing share."""
    from edgetraj.data.frames import preprocess_frame

    frames = pool.camera_frames(camera[1], camera[0])
    return Runner(f"preprocess_frame {camera[0]}x{camera[1]} -> {width}x{height}"
                  + ("" if resize == DEFAULT_RESIZE else f" ({resize})"), "preprocess",
                  lambda i: preprocess_frame(frames[i], width, height, resize=resize), {
                      "function": "edgetraj.data.frames.preprocess_frame", "resize": resize,
                      "camera_frame_shape": [camera[1], camera[0], 3],
                      "model_input_shape": [height, width, 3]})
