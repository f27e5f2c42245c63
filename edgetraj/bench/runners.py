"""Runner factories for ONNX Runtime, one per kind of thing timed: an ONNX window model, a
step model, a streaming encoder + temporal pair (OpenVINO is in ov_runner.py, the Predictor
end to end in e2e.py). Each checks the model's inputs, resolves their shapes once
(bench/model_info.py) and returns a `Runner` whose `step(i)` feeds entry i of the shared
`InputPool`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from edgetraj.bench.inputs import InputPool
from edgetraj.bench.model_info import FRAME_DIMS, WINDOW_DIMS, input_shape, meta_int, metadata
from edgetraj.bench.timing import Runner
from edgetraj.errors import EdgetrajError
from edgetraj.runtime.session import BoundSession

# ORT through IO binding (BoundSession) or sess.run, by model kind, when not asked: measured
# side by side, each model alone with its twin, 5 repeats of 600-1000 rounds at load ~2-3
# (docs/bench.md, "ORT at its best"): IO binding made the step models 2 % faster (per-round
# ratio 0.98, every repeat below 1: no output allocation, no dict of three inputs) and the
# window models 0.3-2.6 % slower (the 180 KB window is copied into the bound buffer, where
# sess.run reads the caller's array in place).
ORT_IO_BINDING = {"window": False, "step": True}


def _is_float32(inp) -> bool:
    return inp.type == "tensor(float)"


def image_input(path, sess, rank: int, what: str):
    """The model's one uint8 image input of the given rank, or an error saying what it is."""
    imgs = [i for i in sess.get_inputs() if i.type == "tensor(uint8)"]
    if len(imgs) != 1 or len(imgs[0].shape) != rank:
        got = ", ".join(f"'{i.name}' {i.type} rank {len(i.shape)}" for i in sess.get_inputs())
        raise EdgetrajError(f"{path}: not {what} (inputs: {got})")
    return imgs[0]


def _float_inputs(path, sess, skip: set, batch: int, n: int, pool: InputPool) -> dict:
    """Pool tensors for the float32 side inputs (batch, n, ...), e.g. odometry."""
    feeds = {}
    for k, inp in enumerate(sess.get_inputs()):
        if inp.name in skip:
            continue
        if not _is_float32(inp):
            raise EdgetrajError(f"{path}: input '{inp.name}' has type {inp.type}; only a uint8 "
                                f"image input and float32 side inputs are supported")
        shape = input_shape(path, inp, {}, batch, [n] + [None] * (len(inp.shape) - 2))
        feeds[inp.name] = pool.floats(shape, k)
    return feeds


def window_feeds(path, sess, batch: int, pool: InputPool):
    """Metadata, the resolved (batch, n, H, W, 3) input shape and one feed dict per pool
    entry, for a window model (ORT and OpenVINO runners see the same tensors)."""
    meta = metadata(sess)
    img = image_input(path, sess, 5, "a window model with an image-sequence input "
                       "(uint8 (batch, n, H, W, 3))")
    shape = input_shape(path, img, meta, batch, WINDOW_DIMS)
    frames = pool.windows(shape)
    side = _float_inputs(path, sess, {img.name}, batch, shape[1], pool)
    return meta, shape, pool.feeds({img.name: frames, **side})


def _ort_feed_info(io_binding: bool) -> str:
    return ("io binding: inputs copied into buffers bound once, outputs preallocated"
            if io_binding else "InferenceSession.run with a feed dict per call")


def window_runner(path, threads: int, batch: int, pool: InputPool, spinning: bool,
                  io_binding: bool | None = None) -> Runner:
    """An ONNX window model: uint8 frames (B, n, H, W, 3) [+ float side inputs]; a step
    model (kind "step" in its metadata) goes to `step_runner`. `io_binding` runs it through
    `BoundSession` instead of `sess.run` (None: ORT_IO_BINDING for its kind)."""
    from edgetraj.runtime.session import describe_options, make_session

    sess = make_session(path, threads=threads, spinning=spinning)
    if metadata(sess).get("edgetraj.kind") == "step":
        return step_runner(path, sess, threads, batch, pool, spinning, io_binding)
    if io_binding is None:
        io_binding = ORT_IO_BINDING["window"]
    meta, shape, feeds = window_feeds(path, sess, batch, pool)
    if io_binding:
        run = BoundSession(sess, feeds[0], batch).run
        step = lambda i: run(feeds[i])  # noqa: E731
    else:
        run_dict = sess.run
        step = lambda i: run_dict(None, feeds[i])  # noqa: E731
    return Runner(Path(path).name + (" (io binding)" if io_binding else ""), "onnxruntime",
                  step, {
                      "path": str(path), "runtime": "onnxruntime", "input_shape": list(shape),
                      "precision": meta.get("edgetraj.precision"),
                      "model_kind": meta.get("edgetraj.kind", "window"),
                      "feed": _ort_feed_info(io_binding),
                      "session": describe_options(threads, spinning)})


def _step_state_shapes(path, sess) -> dict[str, tuple[int, ...]]:
    """The fixed float32 shapes of a step model's inputs after the frame (state_h, state_c,
    then any side input), after checking its input and output names."""
    names = [i.name for i in sess.get_inputs()]
    outs = [o.name for o in sess.get_outputs()]
    if names[1:3] != ["state_h", "state_c"] or outs[1:3] != ["state_h_out", "state_c_out"]:
        raise EdgetrajError(f"{path}: a step model needs inputs frame, state_h, state_c and "
                            f"outputs trajectory, state_h_out, state_c_out (has {names} -> "
                            f"{outs})")
    shapes = {}
    for inp in sess.get_inputs()[1:]:
        if not all(isinstance(d, int) and d > 0 for d in inp.shape) or not _is_float32(inp):
            raise EdgetrajError(f"{path}: input '{inp.name}' must be float32 of a fixed shape "
                                f"(is {inp.type} {inp.shape})")
        shapes[inp.name] = tuple(inp.shape)
    return shapes


def step_feeds(path, sess, batch: int, pool: InputPool):
    """A step model's metadata, frame shape, fixed input shapes (state_h, state_c, side
    inputs), one feed dict per pool entry without the state, and the zero start state: the
    same tensors for every runtime that times it."""
    meta = metadata(sess)
    img = image_input(path, sess, 4, "a step model with one image input (uint8 (1, H, W, 3))")
    fshape = input_shape(path, img, meta, batch, FRAME_DIMS)
    shapes = _step_state_shapes(path, sess)
    side = {k: pool.floats(v, i) for i, (k, v) in enumerate(shapes.items())
            if not k.startswith("state_")}
    state = {k: np.zeros(v, np.float32) for k, v in shapes.items() if k.startswith("state_")}
    return meta, fshape, shapes, pool.feeds({img.name: pool.frames(fshape), **side}), state


def step_runner(path, sess, threads: int, batch: int, pool: InputPool,
                spinning: bool, io_binding: bool | None = None) -> Runner:
    """The streaming step model: one new frame + the LSTM state in, trajectory + next state
    out, the state fed back run to run as the Predictor does: one push, one session run."""
    from edgetraj.runtime.session import describe_options

    if io_binding is None:
        io_binding = ORT_IO_BINDING["step"]
    meta, fshape, shapes, feeds, state = step_feeds(path, sess, batch, pool)
    if io_binding:
        bound = BoundSession(sess, {**feeds[0], **state}, batch)
        inputs = bound.inputs

        def step(i: int):
            y, h, c = bound.run(feeds[i])[:3]  # the state stays in its bound buffers
            np.copyto(inputs["state_h"], h)
            np.copyto(inputs["state_c"], c)
            return y
    else:
        run = sess.run

        def step(i: int):
            f = feeds[i]
            f["state_h"], f["state_c"] = state["state_h"], state["state_c"]
            y, state["state_h"], state["state_c"] = run(None, f)
            return y

    return Runner(f"step {Path(path).name}" + (" (io binding)" if io_binding else ""), "step",
                  step, {
                      "path": str(path), "runtime": "onnxruntime", "frame_shape": list(fshape),
                      "state_shape": list(shapes["state_h"]),
                      "precision": meta.get("edgetraj.precision"), "model_kind": "step",
                      "feed": _ort_feed_info(io_binding),
                      "session": describe_options(threads, spinning)})


def _encoder_feature(path, sess, meta: dict) -> tuple[str, int]:
    """The name and size F of a streaming encoder's (batch, F) feature output."""
    outs = sess.get_outputs()
    out = next((o for o in outs if o.name == "feature"), outs[0])
    size = out.shape[1] if len(out.shape) == 2 and isinstance(out.shape[1], int) else \
        meta_int(meta, "edgetraj.feature_size")
    if len(out.shape) != 2 or size is None:
        raise EdgetrajError(f"{path}: output '{out.name}' is not a (batch, F) feature")
    return out.name, size


def _temporal_features(path, sess, meta: dict):
    """A temporal head's float32 (batch, n, F) feature input and its F (None if unknown)."""
    inputs = sess.get_inputs()
    if any(i.type == "tensor(uint8)" for i in inputs):
        raise EdgetrajError(f"{path}: not a temporal head (it takes an image input); "
                            f"--streaming takes ENCODER then TEMPORAL")
    inp = next((i for i in inputs if i.name == "features"), inputs[0])
    if len(inp.shape) != 3 or not _is_float32(inp):
        raise EdgetrajError(f"{path}: input '{inp.name}' is not float32 (batch, n, F)")
    size = inp.shape[2] if isinstance(inp.shape[2], int) else \
        meta_int(meta, "edgetraj.feature_size")
    return inp, size


def streaming_runner(encoder_path, temporal_path, threads: int, batch: int, pool: InputPool,
                     spinning: bool) -> Runner:
    """One new frame through the encoder, the feature cache rolled, then the temporal head:
    the per-frame cost of a deployed streaming predictor."""
    from edgetraj.runtime.session import describe_options, make_session

    encoder = make_session(encoder_path, threads=threads, spinning=spinning)
    temporal = make_session(temporal_path, threads=threads, spinning=spinning)
    encoder_meta, temporal_meta = metadata(encoder), metadata(temporal)
    img = image_input(encoder_path, encoder, 4, "a streaming encoder with one image input "
                       "(uint8 (batch, H, W, 3))")
    fshape = input_shape(encoder_path, img, encoder_meta, batch, FRAME_DIMS)
    feature, f_encoder = _encoder_feature(encoder_path, encoder, encoder_meta)
    features_in, f_temporal = _temporal_features(temporal_path, temporal, temporal_meta)
    if f_temporal != f_encoder:
        raise EdgetrajError(f"--streaming {encoder_path} {temporal_path}: feature size mismatch "
                            f"(encoder outputs {f_encoder}, temporal head expects {f_temporal})")
    cshape = input_shape(temporal_path, features_in, temporal_meta, batch,
                         ("edgetraj.n_past", f_encoder))
    frames = pool.frames(fshape)
    side = _float_inputs(temporal_path, temporal, {features_in.name}, batch, cshape[1], pool)
    cache = np.zeros(cshape, np.float32)
    encoder_feeds = pool.feeds({img.name: frames})
    temporal_feeds = pool.feeds(side, fixed={features_in.name: cache})
    run_encoder, run_temporal = encoder.run, temporal.run

    def step(i: int):
        (feat,) = run_encoder([feature], encoder_feeds[i])
        cache[:, :-1] = cache[:, 1:]  # oldest feature out, newest in (in place: no alloc)
        cache[:, -1] = feat
        return run_temporal(None, temporal_feeds[i])

    return Runner(f"streaming {Path(encoder_path).name} + {Path(temporal_path).name}",
                  "streaming", step, {
                      "encoder": str(encoder_path), "temporal": str(temporal_path),
                      "frame_shape": list(fshape), "feature_size": int(f_encoder),
                      "n_past": int(cshape[1]),
                      "precision": encoder_meta.get("edgetraj.precision"),
                      "session": describe_options(threads, spinning)})
