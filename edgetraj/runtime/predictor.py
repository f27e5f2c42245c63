"""The deployed predictor: raw BEV camera frames in, the ego's future positions out (metres).

    p = Predictor("export/model.int8.onnx")                   # the window model, or
    p = Predictor("export/step.int8.onnx")                    # the streaming step model, or
    p = Predictor(("export/encoder.int8.onnx", "export/temporal.int8.onnx"))  # streaming pair
    traj = p.predict_window([bgr_0, ..., bgr_n-1])             # (H, 2): x forward, y left
    for bgr, t in camera:                                      # the car's loop
        traj = p.push(bgr, t)                                  # None until n frames are in

Everything the predictor needs comes from the model files' `ModelSpec` (their edgetraj.*
metadata: input size, n_past, horizon, offsets, odometry, I/O names), so a model and its
preprocessing cannot drift apart.
Frames are preprocessed by `edgetraj.data.frames.preprocess_frame`, the same function training
used. With the streaming pair each frame goes through the encoder once and its feature is
cached; the temporal head runs on the last n features (the window model instead reruns the
whole window on every push). The step model does a push in one session run: the new frame
and the LSTM state of the n-1 unfinished windows in, the trajectory and the next state out
(`edgetraj.export.torch_wrappers.step_module`); it is the fastest way to stream, and its
outputs equal the window model's (FP32 parity is checked at export).

Mistakes fail loudly: a frame of the wrong size or channel count, a timestamp not after the
previous one, a model without edgetraj metadata, an encoder and a head that do not belong
together, missing odometry for a model that uses it.

A pair-stem model (model.stem = "pair") reads each frame with the one before it: the
predictor keeps the previous preprocessed frame (a stream's first frame is its own
predecessor, as a recording's first row is in training), and its window model and
`predict_window` take n_past + 1 frames.

No torch here, ever: this is what the torch-free runtime image runs.
"""

from __future__ import annotations

import os
from collections import deque
from pathlib import Path

import numpy as np

from edgetraj.data.camera import IMAGE_HEIGHT, IMAGE_WIDTH
from edgetraj.data.frames import FramePreprocessor, check_resize
from edgetraj.errors import EdgetrajError
from edgetraj.runtime.model_spec import (
    FEATURES,
    FRAME,
    FRAMES,
    ODOMETRY,
    PREFIX,
    PREVIOUS_FRAME,
    STATE_C,
    STATE_H,
    ModelSpec,
)
from edgetraj.runtime.session import BoundSession

RUNTIMES = ("ort", "openvino")  # ONNX Runtime (the core install) or OpenVINO (extra 'bench')

# What an encoder and its temporal head (exported together) must share.
_SHARED = ("n_past", "horizon", "dt", "image_width", "image_height", "odometry",
           "feature_size", "precision")


def _check_kind(spec: ModelSpec, want: str | tuple) -> str:
    wants = (want,) if isinstance(want, str) else want
    if spec.kind not in wants:
        raise EdgetrajError(f"{spec.source}: {PREFIX}kind is {spec.kind!r}, expected "
                            f"{' or '.join(map(repr, wants))}"
                            + (" (pass the encoder and temporal files as a pair)"
                               if spec.kind in ("encoder", "temporal") and "window" in wants
                               else ""))
    return spec.kind


class Predictor:
    """Loads an exported window model, a step model, or an (encoder, temporal) pair, and
    predicts.

    `source_size` is the camera's (width, height): frames of any other size are refused
    (None accepts any 4:3 frame, resized like training's frame cache does).
    `threads` / `spinning` go to `edgetraj.runtime.session.make_session`. Spinning defaults
    to off: on a machine where anything else runs it made the tail ~3x longer (docs/bench.md);
    pass spinning=True on a dedicated device. `runtime` is "ort" (ONNX Runtime) or
    "openvino" (OpenVINO's CPU plugin, the `bench` extra; edgetraj.runtime.openvino_session).

    Each model runs on buffers bound once (`self.models`: ORT IO binding or OpenVINO shared
    tensors, batch 1): a push preprocesses into the model's input buffer, the step model's
    next state is copied back into its state inputs, and nothing is allocated per frame but
    the (H, 2) result.
    """

    def __init__(self, model, threads: int = 2, spinning: bool | None = None,
                 source_size: tuple[int, int] | None = (IMAGE_WIDTH, IMAGE_HEIGHT),
                 runtime: str = "ort"):
        from edgetraj.runtime.session import make_session

        if runtime not in RUNTIMES:
            raise EdgetrajError(f"runtime: {runtime!r} is not one of {', '.join(RUNTIMES)}")
        if runtime == "openvino":
            from edgetraj.runtime.openvino_session import import_openvino

            import_openvino()  # not installed: one line before anything is loaded
        self.runtime = runtime

        if isinstance(model, (str, os.PathLike)):
            paths = (Path(model),)
        else:
            paths = tuple(Path(p) for p in model)
            if len(paths) not in (1, 2):
                raise EdgetrajError(f"model: expected a window model or an (encoder, temporal) "
                                    f"pair, got {len(paths)} paths")
        self.paths = paths
        self.specs = tuple(ModelSpec.from_path(p) for p in paths)
        if len(paths) == 1:
            self.kind = _check_kind(self.specs[0], ("window", "step"))
        else:
            enc, tmp = self.specs
            _check_kind(enc, "encoder")
            _check_kind(tmp, "temporal")
            for key in _SHARED:
                a, b = getattr(enc, key), getattr(tmp, key)
                if a != b:
                    raise EdgetrajError(f"{paths[1]}: {PREFIX}{key} is {b!r} but the encoder "
                                        f"{paths[0]} has {a!r}: not an encoder/temporal pair")
            if enc.config != tmp.config:
                raise EdgetrajError(f"{paths[1]}: exported from another run than the encoder "
                                    f"{paths[0]} (edgetraj.config differs)")
            self.kind = "streaming"
        # the encoder's spec for a pair: it sees the frames (size, camera); the rest is shared
        self.spec = self.specs[0]
        self.n_past = self.spec.n_past
        self.pair = self.spec.stem_frames == 2
        self.window_frames = self.spec.window_frames  # frames predict_window takes
        self.horizon = self.spec.horizon
        self.dt = self.spec.dt
        self.offsets_s = np.asarray(self.spec.offsets_s, dtype=np.float64)
        self.width = self.spec.image_width
        self.height = self.spec.image_height
        self.uses_odometry = self.spec.odometry
        self.precision = self.spec.precision
        self.source_size = None if source_size is None else tuple(int(v) for v in source_size)
        if spinning is None:
            spinning = False
        # ORT checks every file and its shapes for either runtime (the same one-line errors);
        # for OpenVINO a light session (1 thread, no graph optimisation), dropped below
        ort = runtime == "ort"
        self.sessions = [make_session(p, threads=threads if ort else 1, spinning=spinning,
                                      optimization="all" if ort else "disable") for p in paths]
        for spec, sess in zip(self.specs, self.sessions, strict=True):
            spec.check_io([i.name for i in sess.get_inputs()],
                          [o.name for o in sess.get_outputs()],
                          shapes={i.name: i.shape for i in sess.get_inputs()})
        if self.kind == "step":
            shape = next(i.shape for i in self.sessions[0].get_inputs() if i.name == STATE_H)
            if not all(isinstance(k, int) and k > 0 for k in shape) or shape[1] != self.n_past - 1:
                raise EdgetrajError(f"{paths[0]}: state input shape {shape} is not "
                                    f"(layers, n_past - 1 = {self.n_past - 1}, hidden)")
            self._state_shape = tuple(shape)
        feeds = [_zero_feed(spec, sess) for spec, sess in zip(self.specs, self.sessions,
                                                               strict=True)]
        if ort:
            self.models = [BoundSession(sess, feed, batch=1)
                           for sess, feed in zip(self.sessions, feeds, strict=True)]
        else:
            from edgetraj.runtime.openvino_session import openvino_request

            self.models = [openvino_request(p, feed, threads)
                           for p, feed in zip(paths, feeds, strict=True)]
            self.sessions = []
        self.resize = check_resize(self.spec.resize, f"{self.spec.source}: {PREFIX}config "
                                   "data.resize")
        self._preprocess = FramePreprocessor(self.width, self.height, self.resize)
        self.reset()

    @property
    def metadata(self) -> dict:
        """The files' edgetraj.* metadata as typed values (for a pair: {"encoder": ...,
        "temporal": ...}); `spec` / `specs` hold the same as ModelSpec."""
        metas = [s.typed_props() for s in self.specs]
        return metas[0] if len(metas) == 1 else {"encoder": metas[0], "temporal": metas[1]}

    # -- model I/O ---------------------------------------------------------------------------

    def _run_step(self, odometry, previous=None) -> np.ndarray:
        """One step-model run on the frame in its input buffer and the state in its state
        buffers; the next state is copied back into them (outputs land in buffers of their
        own, so a failed run leaves the state as it was). `odometry` is the new frame's
        (1, 2), `previous` the frame before's, if any. Returns the (1, 2H) output buffer."""
        m = self.models[0]
        if self.uses_odometry:
            if self.spec.step_odometry_frames == 2:
                m.inputs[ODOMETRY][0, 0] = odometry[0] if previous is None else previous[0]
                m.inputs[ODOMETRY][0, 1] = odometry[0]
            else:
                m.inputs[ODOMETRY][...] = odometry
        y, h, c = m.run({})[:3]
        np.copyto(m.inputs[STATE_H], h)
        np.copyto(m.inputs[STATE_C], c)
        return y

    def _trajectory(self, m, name: str, rows, odometry_rows) -> np.ndarray:
        """A window or temporal model on the n rows (frames or features) and their odometry."""
        np.stack(rows, out=m.inputs[name][0])
        if self.uses_odometry:
            np.stack(odometry_rows, out=m.inputs[ODOMETRY][0])
        return m.run({})[0].reshape(self.horizon, 2).copy()

    def _encode(self, image: np.ndarray | None = None,
                previous: np.ndarray | None = None) -> np.ndarray:
        """The encoder's (F,) feature of `image` (None: of the frame already in its input);
        `previous` goes to the pair stem's previous-frame input (None: what it holds)."""
        m = self.models[0]
        if image is not None:
            np.copyto(m.inputs[FRAME][0], image)
        if previous is not None:
            np.copyto(m.inputs[PREVIOUS_FRAME][0], previous)
        return m.run({})[0][0].copy()

    def _saved_inputs(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(buffer, copy) of the stream's inputs that predict_window overwrites: the step
        model's state and the pair stem's previous frame."""
        if self.kind == "window":
            return []
        names = ([STATE_H, STATE_C] if self.kind == "step" else []) + \
            ([PREVIOUS_FRAME] if self.pair else [])
        return [(self.models[0].inputs[n], self.models[0].inputs[n].copy()) for n in names]

    # -- input checks ------------------------------------------------------------------------

    def preprocess(self, frame_bgr: np.ndarray, where: str = "frame",
                   out: np.ndarray | None = None) -> np.ndarray:
        """A raw camera frame (BGR uint8, source_size) -> the model's RGB input (h, w, 3),
        into `out` if given; the bytes of `edgetraj.data.frames.preprocess_frame`."""
        if not isinstance(frame_bgr, np.ndarray):
            raise EdgetrajError(f"{where}: expected a numpy image array, got "
                                f"{type(frame_bgr).__name__}")
        if frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3:
            raise EdgetrajError(f"{where}: expected a BGR image (height, width, 3), got shape "
                                f"{frame_bgr.shape}")
        if self.source_size is not None and frame_bgr.shape[:2] != self.source_size[::-1]:
            w, h = self.source_size
            raise EdgetrajError(f"{where}: frame is {frame_bgr.shape[1]}x{frame_bgr.shape[0]}, "
                                f"the camera's frames are {w}x{h}")
        return self._preprocess(frame_bgr, where, out)

    def _odometry(self, odometry, n: int, where: str) -> np.ndarray | None:
        if not self.uses_odometry:
            return None  # a model without odometry input ignores it
        if odometry is None:
            raise EdgetrajError(f"{where}: this model uses odometry: pass [speed m/s, yaw rate "
                                "rad/s] per frame")
        odo = np.asarray(odometry, dtype=np.float32)
        if odo.shape != (n, 2):
            raise EdgetrajError(f"{where}: odometry must be {n}x2 [speed m/s, yaw rate "
                                f"rad/s], got shape {odo.shape}")
        if not np.all(np.isfinite(odo)):
            raise EdgetrajError(f"{where}: odometry is not finite ({odo.tolist()} [speed m/s, "
                                "yaw rate rad/s])")
        return odo

    @staticmethod
    def _check_times(times, where: str) -> None:
        t = np.asarray(times, dtype=np.float64)
        bad = np.flatnonzero(~(np.diff(t) > 0))
        if len(bad):
            i = int(bad[0]) + 1
            raise EdgetrajError(f"{where} {i}: timestamp {float(t[i])!r} is not after the previous "
                                f"frame's {float(t[i - 1])!r} (frames out of order)")

    # -- prediction --------------------------------------------------------------------------

    def predict_window(self, frames_bgr, odometry=None, timestamps=None) -> np.ndarray:
        """n_past raw frames (window_frames = n_past + 1 for the pair stem: the first one's
        predecessor first), oldest first -> (H, 2) future positions in metres, in the ego
        frame of the last frame, at `offsets_s` after it. Stateless (the stream is untouched).
        Odometry: n_past rows, the last n_past frames'."""
        frames_bgr = list(frames_bgr)
        nf = self.window_frames
        if len(frames_bgr) != nf:
            raise EdgetrajError(f"frames: this model takes {nf} past frames, got "
                                f"{len(frames_bgr)}")
        if timestamps is not None:
            if len(timestamps) != nf:
                raise EdgetrajError(f"timestamps: expected {nf}, got {len(timestamps)}")
            self._check_times(timestamps, "frame")
        images = np.stack([self.preprocess(f, f"frame {i}") for i, f in enumerate(frames_bgr)])
        odo = self._odometry(odometry, self.n_past, "odometry")
        if self.kind == "window":
            return self._trajectory(self.models[0], FRAMES, images, odo)
        p = int(self.pair)  # images[k + p] is the frame of step k, images[k] its predecessor
        saved = self._saved_inputs()  # put back after: the stream is untouched
        try:
            if self.kind == "streaming":
                feats = [self._encode(images[k + p], images[k] if p else None)
                         for k in range(self.n_past)]
                return self._trajectory(self.models[1], FEATURES, feats, odo)
            m = self.models[0]  # the step model: n steps from a zero state
            m.inputs[STATE_H][...] = 0
            m.inputs[STATE_C][...] = 0
            for k in range(self.n_past):
                np.copyto(m.inputs[FRAME][0], images[k + p])
                if p:
                    np.copyto(m.inputs[PREVIOUS_FRAME][0], images[k])
                y = self._run_step(None if odo is None else odo[k:k + 1],
                                   None if odo is None or k == 0 else odo[k - 1:k])
            return y.reshape(self.horizon, 2).copy()
        finally:
            for buf, copy in saved:
                np.copyto(buf, copy)

    def reset(self) -> None:
        """Forget the stream (a new drive, or a gap the model must not bridge)."""
        # model inputs (window_frames of them) or encoder features (n_past)
        self._cache: deque = deque(maxlen=self.window_frames if self.kind == "window"
                                   else self.n_past)
        self._odo: deque = deque(maxlen=self.n_past)
        self._prev_odo: np.ndarray | None = None  # the step model's previous odometry
        self._last_t: float | None = None
        self._timed: bool | None = None
        self._pushed = 0
        if self.kind == "step":  # any start state works: runs begun before the stream are
            self.models[0].inputs[STATE_H][...] = 0  # never output (None until n frames
            self.models[0].inputs[STATE_C][...] = 0  # are in)

    def push(self, frame_bgr: np.ndarray, timestamp: float | None = None,
             odometry=None, source: str | None = None) -> np.ndarray | None:
        """Add the newest camera frame; returns the (H, 2) trajectory once n_past frames are
        in, else None. With timestamps (seconds), each must be after the previous one; give
        them on every push or on none. `source` names the frame in error messages (a file
        and row, say; default: the push count)."""
        where = source or f"push {self._pushed}"
        if self._timed is not None and self._timed != (timestamp is not None):
            raise EdgetrajError(f"{where}: timestamps were given on "
                                f"{'earlier' if self._timed else 'no earlier'} pushes; give "
                                "them on every push or on none")
        if timestamp is not None:
            t = float(timestamp)
            if not np.isfinite(t):
                raise EdgetrajError(f"{where}: timestamp {t} is not finite")
            if self._last_t is not None and not t > self._last_t:
                raise EdgetrajError(f"{where}: timestamp {t!r} is not after the previous frame's "
                                    f"{self._last_t!r} (frame out of order; reset() for a new "
                                    "stream)")
        # the step model and the encoder read the frame from their input buffer; the window
        # model's frames stay in the cache, so each gets an array of its own
        into = None if self.kind == "window" else self.models[0].inputs[FRAME][0]
        image = self.preprocess(frame_bgr, where, into)
        odo = self._odometry(None if odometry is None else [odometry], 1, where)
        # Everything is checked: only now does the stream change.
        self._timed = timestamp is not None
        if timestamp is not None:
            self._last_t = float(timestamp)
        first = self._pushed == 0
        self._pushed += 1
        if self.pair and self.kind != "window" and first:
            # a stream's first frame is its own predecessor (as a recording's first row)
            np.copyto(self.models[0].inputs[PREVIOUS_FRAME], self.models[0].inputs[FRAME])
        if self.kind == "step":
            y = self._run_step(odo, self._prev_odo)
            self._prev_odo = odo
            self._keep_as_previous()
            if self._pushed < self.n_past:
                return None
            return y.reshape(self.horizon, 2).copy()
        if self.kind == "window":
            if self.pair and not self._cache:
                self._cache.append(image)
            self._cache.append(image)
        else:
            self._cache.append(self._encode())
            self._keep_as_previous()
        if odo is not None:
            self._odo.append(odo[0])
        if len(self._cache) < self._cache.maxlen:
            return None
        name = FRAMES if self.kind == "window" else FEATURES
        return self._trajectory(self.models[-1], name, self._cache, self._odo)

    def _keep_as_previous(self) -> None:
        """The pair stem: the frame just run is the next push's previous frame."""
        if self.pair:
            np.copyto(self.models[0].inputs[PREVIOUS_FRAME], self.models[0].inputs[FRAME])


def _zero_feed(spec: ModelSpec, sess) -> dict[str, np.ndarray]:
    """A zero array per graph input at batch 1 (sizes the graph leaves open from the spec):
    the buffers a model is bound to."""
    feed = {}
    for inp in sess.get_inputs():
        want = spec.input_shapes.get(inp.name, ())
        shape = [d if isinstance(d, int) and d > 0 else 1 if k == 0 else
                 want[k] if k < len(want) else None for k, d in enumerate(inp.shape)]
        if not all(isinstance(d, int) and d > 0 for d in shape):
            raise EdgetrajError(f"{spec.source}: input '{inp.name}' has shape {inp.shape}, "
                                "which neither the graph nor the metadata fixes")
        feed[inp.name] = np.zeros(shape, np.uint8 if inp.type == "tensor(uint8)" else np.float32)
    return feed
