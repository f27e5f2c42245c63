"""Runner factories, one per kind of thing timed: an ONNX window model, a step model, a
streaming encoder + temporal pair (all on ONNX Runtime) and OpenVINO on a window model.
Each checks the model's inputs, resolves their shapes once (bench/model_info.py) and
returns a `Runner` whose `step(i)` feeds entry i of the shared `InputPool`."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from edgetraj.bench.inputs import InputPool
from edgetraj.bench.model_info import FRAME_DIMS, WINDOW_DIMS, input_shape, meta_int, metadata
from edgetraj.bench.timing import Runner
from edgetraj.errors import EdgetrajError

OPENVINO_SETTLE_S = 0.001  # untimed pause after each OpenVINO run (see openvino_runner)


def _is_float32(inp) -> bool:
    return inp.type == "tensor(float)"


def _image_input(path, sess, rank: int, what: str):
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


def _window_feeds(path, sess, batch: int, pool: InputPool):
    """Metadata, the resolved (batch, n, H, W, 3) input shape and one feed dict per pool
    entry, for a window model (ORT and OpenVINO runners see the same tensors)."""
    meta = metadata(sess)
    img = _image_input(path, sess, 5, "a window model with an image-sequence input "
                       "(uint8 (batch, n, H, W, 3))")
    shape = input_shape(path, img, meta, batch, WINDOW_DIMS)
    frames = pool.windows(shape)
    side = _float_inputs(path, sess, {img.name}, batch, shape[1], pool)
    return meta, shape, pool.feeds({img.name: frames, **side})


def window_runner(path, threads: int, batch: int, pool: InputPool, spinning: bool) -> Runner:
    """An ONNX window model: uint8 frames (B, n, H, W, 3) [+ float side inputs]; a step
    model (kind "step" in its metadata) goes to `step_runner`."""
    from edgetraj.runtime.session import describe_options, make_session

    sess = make_session(path, threads=threads, spinning=spinning)
    if metadata(sess).get("edgetraj.kind") == "step":
        return step_runner(path, sess, threads, batch, pool, spinning)
    meta, shape, feeds = _window_feeds(path, sess, batch, pool)
    run = sess.run
    return Runner(Path(path).name, "onnxruntime", lambda i: run(None, feeds[i]), {
        "path": str(path), "input_shape": list(shape), "precision": meta.get("edgetraj.precision"),
        "model_kind": meta.get("edgetraj.kind", "window"),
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


def step_runner(path, sess, threads: int, batch: int, pool: InputPool,
                spinning: bool) -> Runner:
    """The streaming step model: one new frame + the LSTM state in, trajectory + next state
    out, the state fed back run to run as the Predictor does: one push, one session run."""
    from edgetraj.runtime.session import describe_options

    meta = metadata(sess)
    img = _image_input(path, sess, 4, "a step model with one image input (uint8 (1, H, W, 3))")
    fshape = input_shape(path, img, meta, batch, FRAME_DIMS)
    frames = pool.frames(fshape)
    shapes = _step_state_shapes(path, sess)
    side = {k: pool.floats(v, i) for i, (k, v) in enumerate(shapes.items())
            if not k.startswith("state_")}
    state = {k: np.zeros(v, np.float32) for k, v in shapes.items() if k.startswith("state_")}
    feeds = pool.feeds({img.name: frames, **side})
    run = sess.run

    def step(i: int):
        f = feeds[i]
        f["state_h"], f["state_c"] = state["state_h"], state["state_c"]
        y, state["state_h"], state["state_c"] = run(None, f)
        return y

    return Runner(f"step {Path(path).name}", "step", step, {
        "path": str(path), "frame_shape": list(fshape), "state_shape": list(shapes["state_h"]),
        "precision": meta.get("edgetraj.precision"), "model_kind": "step",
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
    img = _image_input(encoder_path, encoder, 4, "a streaming encoder with one image input "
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


def openvino_runner(path, threads: int, batch: int, pool: InputPool) -> Runner:
    """OpenVINO's CPU plugin on the same ONNX file, default precision (bf16 where AMX is).

    The file is checked and its shapes resolved through ORT first, so a bad file gets the
    same one-line errors as everywhere else and both runtimes see the same tensors."""
    import openvino as ov

    from edgetraj.runtime.session import make_session

    sess = make_session(path, threads=1, optimization="disable")
    meta, shape, feeds = _window_feeds(path, sess, batch, pool)
    del sess
    try:
        compiled = ov.Core().compile_model(os.fspath(path), "CPU", {
            "INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1})
    except Exception as e:  # OpenVINO raises RuntimeError with a multi-line story
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise EdgetrajError(f"{path}: OpenVINO cannot compile it: {first[:300]}") from e
    req = compiled.create_infer_request()

    def prop(name):
        try:
            v = compiled.get_property(name)
        except Exception:
            return None
        return v.to_string() if hasattr(v, "to_string") else str(v)

    # OpenVINO's TBB workers keep spinning for a while after infer() returns: the ORT INT8
    # window timed right after it ran 1.25x slower (0.91 vs 0.72 ms p50, 3 repeats, load
    # 1.7) than the same model timed before it; after an untimed 1 ms pause the difference
    # was gone. So the next runner gets the cores back before it is timed (on a device the
    # frames are 100 ms apart anyway).
    return Runner(f"openvino {Path(path).name}", "openvino", lambda i: req.infer(feeds[i]), {
        "path": str(path), "input_shape": list(shape), "openvino": ov.__version__,
        "inference_precision": prop("INFERENCE_PRECISION_HINT"),
        "inference_threads": prop("INFERENCE_NUM_THREADS"),
        "cpu_pinning": prop("ENABLE_CPU_PINNING"), "settle_after_ms": OPENVINO_SETTLE_S * 1e3,
        "precision": meta.get("edgetraj.precision")}, settle_s=OPENVINO_SETTLE_S)
