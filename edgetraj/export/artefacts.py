"""The export as a table: one `Artefact` row per model file pair ({stem}.fp32.onnx and
{stem}.int8.onnx), saying what is exported (torch module, example inputs, I/O names), how
its FP32 file is checked (parity), how its INT8 file is calibrated, and how it predicts for
the accuracy gate. `edgetraj.export.pipeline.export_run` runs the rows; the backend of a row
(backends.py) writes, quantizes, loads and audits its files.

A new target is one more row in `build_artefacts` (and, for another file format or runtime,
one more backend), not more code in the pipeline.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from edgetraj.export.backends import ONNX, OnnxBackend
from edgetraj.runtime.model_spec import (
    FEATURES,
    FRAME,
    FRAMES,
    ODOMETRY,
    PREVIOUS_FRAME,
    STATE_C,
    STATE_H,
    input_names,
    output_names,
    stem_frames,
    step_odometry_frames,
)

EXPORT_BATCH = 2  # a batch-1 example can freeze the batch dimension at 1; test 1 and 3
PARITY_BATCHES = (1, 3)
WINDOW = "model"  # the window model's stem: the reference every other path is checked against

Feeds = dict[str, np.ndarray]


@dataclass
class ExportData:
    """The run being exported and the frames it is checked and calibrated on."""

    net: Any                # the trained TrajectoryNet (unchanged: the parity reference)
    cfg: Any                # its Config
    ds: Any                 # the loaded dataset (frames + windows)
    train_w: Any            # training-split windows: calibration
    test_w: Any             # test-split windows: parity and the accuracy gate
    camera_ahead_m: float   # where the camera was in the frames the run learnt from
    parity_idx: dict[int, np.ndarray]  # test windows per parity batch size
    calib_idx: np.ndarray   # training windows to calibrate on

    @property
    def n(self) -> int:
        return self.cfg.data.n_past

    @property
    def odometry(self) -> bool:
        return bool(self.cfg.model.odometry)

    @property
    def stem_frames(self) -> int:
        return stem_frames(self.cfg.to_dict())

    def feeds(self, windows, idx) -> Feeds:
        """The window model's feeds for windows[idx]: frames (n + 1 for the pair stem)
        [+ odometry]."""
        rows = self.ds.window_rows(windows, idx, self.stem_frames)
        feeds = {FRAMES: np.ascontiguousarray(self.ds.frames[rows])}
        if self.odometry:
            feeds[ODOMETRY] = np.ascontiguousarray(windows.odometry[idx])
        return feeds

    @cached_property
    def test_feeds(self) -> Feeds:
        return self.feeds(self.test_w, np.arange(len(self.test_w)))

    @cached_property
    def calibration_feeds(self) -> Feeds:
        return self.feeds(self.train_w, self.calib_idx)


@dataclass(frozen=True)
class Artefact:
    """One row of the export table."""

    stem: str                     # file name stem: model, encoder, temporal, step
    kind: str                     # its ModelSpec kind
    module: Any                   # the torch module exported
    example: tuple                # example inputs for the exporter (torch tensors)
    inputs: list[str]             # graph I/O names (model_spec)
    outputs: list[str]
    # FP32 checks -> export.json "parity" entries (metres)
    parity: Callable[[Checks], dict[str, float]]
    # the INT8 calibration feeds, from the FP32 sessions and the calibration windows' feeds
    calibration: Callable[[Sessions, Feeds], Feeds | list[Feeds]]
    # this path's trajectories over window feeds (None: the encoder predicts only with the
    # temporal head, whose row covers the pair)
    trajectories: Callable[[Sessions, Feeds], np.ndarray] | None = None
    accuracy_key: str | None = None   # its INT8 entry in export.json "accuracy"
    announce: str | None = None       # progress line before it is quantized ({windows} and
    #                                   {calibration} are filled in)
    streaming: bool = True            # written only with --streaming
    dynamic_batch: bool = True
    backend: OnnxBackend = field(default=ONNX)
    gated: bool = False               # its INT8 ADE is judged by the accuracy gate
    # INT8 checks beyond the gate's trajectories -> export.json "parity" entries
    int8_parity: Callable[[Checks, Sessions], dict[str, float]] | None = None

    def file(self, precision: str) -> str:
        return f"{self.stem}.{precision}{self.backend.suffix}"

    @property
    def key(self) -> str:
        """Its name in `Sessions`: the stem, with the suffix for a non-ONNX file (the
        TFLite step beside the ONNX one is "step.tflite")."""
        return self.stem if self.backend is ONNX else self.stem + self.backend.suffix


class Sessions:
    """The runtime sessions of one precision's files in `work`, each built on first use."""

    def __init__(self, rows: list[Artefact], work: Path, precision: str, threads: int):
        self.rows = {r.key: r for r in rows}
        self.work, self.precision, self.threads = work, precision, threads
        self._open: dict[str, Any] = {}

    def __getitem__(self, stem: str):
        if stem not in self._open:
            row = self.rows[stem]
            self._open[stem] = row.backend.session(self.work / row.file(self.precision),
                                                   self.threads)
        return self._open[stem]


class Checks:
    """What the FP32 parity checks compare against: the trained torch model, and the FP32
    window model's trajectories on the test split (computed once its file exists)."""

    def __init__(self, data: ExportData, fp32: Sessions):
        self.data, self.fp32 = data, fp32

    @cached_property
    def window_fp32(self) -> np.ndarray:
        return run_batches(self.fp32[WINDOW], self.data.test_feeds)


# ---- the table ----------------------------------------------------------------------------

def build_artefacts(data: ExportData, device=None) -> list[Artefact]:
    """The rows, in export order: the window model first (every other row is checked
    against it), then the streaming encoder, temporal head and step model; for an Ethos-U
    `device` (a profile with [vela]) then the TFLite window, encoder and step."""
    import torch

    from edgetraj.export.torch_wrappers import export_modules

    modules = export_modules(data.net, data.cfg)
    n, odo, sf = data.n, data.odometry, data.stem_frames
    frames_odo = [FRAMES] + ([ODOMETRY] if odo else [])
    ex = data.feeds(data.train_w, np.arange(min(EXPORT_BATCH, len(data.train_w))))
    if len(ex[FRAMES]) < EXPORT_BATCH:  # one training window: repeat it
        ex = {k: np.concatenate([v] * EXPORT_BATCH) for k, v in ex.items()}
    args = tuple(torch.from_numpy(ex[k]) for k in frames_odo)
    # one window's frames as the encoder's inputs: (frame,) or (frame, previous frame)
    enc_example = (args[0][0, sf - 1:],) + ((args[0][0, :-1],) if sf == 2 else ())
    with torch.no_grad():
        feats = modules.encoder(*(torch.from_numpy(v) for v in
                                  encoder_feeds(ex[FRAMES], sf).values()))
    lstm = data.net.temporal.lstm
    zeros = torch.zeros(lstm.num_layers, n - 1, lstm.hidden_size)
    step_odo = step_odometry_frames(data.cfg.model.prior)
    step_example = tuple(f[:1] for f in enc_example) + (zeros, zeros) + (
        (torch.from_numpy(step_odometry(ex[ODOMETRY][0], n - 1, step_odo)),) if odo else ())
    state_shape = tuple(zeros.shape)

    def io(kind: str) -> dict:
        return {"kind": kind, "inputs": input_names(kind, odo, sf),
                "outputs": output_names(kind)}

    def steps(s: Sessions, feeds: Feeds, step: str = "step", **kw):
        return step_through_windows(s[step], feeds, n, state_shape, odometry_frames=step_odo,
                                    stem_frames=sf, **kw)

    def encoder_frames(cal: Feeds) -> Feeds:
        return encoder_feeds(cal[FRAMES], sf)

    def temporal_calibration(s: Sessions, cal: Feeds) -> Feeds:
        feeds = {FEATURES: run_batches(s["encoder"], encoder_frames(cal))
                 .reshape(len(cal[FRAMES]), n, -1)}
        return feeds | ({ODOMETRY: cal[ODOMETRY]} if odo else {})

    rows = [
        Artefact(WINDOW, module=modules.window, example=args, **io("window"), gated=True,
                 parity=lambda c: torch_parity(c, frames_odo),
                 calibration=lambda s, cal: cal,
                 trajectories=lambda s, feeds: run_batches(s[WINDOW], feeds),
                 accuracy_key="int8", streaming=False,
                 announce="quantizing the window model ({windows} calibration windows, "
                          "{calibration})"),
        Artefact("encoder", module=modules.encoder, example=enc_example, **io("encoder"),
                 parity=lambda c: {},  # checked as part of the pair, in the temporal row
                 calibration=lambda s, cal: encoder_frames(cal),
                 announce="quantizing the streaming encoder and temporal head"),
        Artefact("temporal", module=modules.temporal,
                 example=(feats.reshape(EXPORT_BATCH, n, -1),) + args[1:], **io("temporal"),
                 parity=against_window("streaming_vs_window_fp32_max_abs_m",
                                       lambda s, feeds: chain(s, feeds, n, sf)),
                 calibration=temporal_calibration,
                 trajectories=lambda s, feeds: chain(s, feeds, n, sf),
                 accuracy_key="int8_streaming"),
        Artefact("step", module=modules.step, example=step_example, **io("step"),
                 dynamic_batch=False,
                 parity=against_window("step_vs_window_fp32_max_abs_m", steps),
                 calibration=lambda s, cal: steps(s, cal, calibration=True),
                 trajectories=steps, accuracy_key="int8_step",
                 announce="quantizing the streaming step model"),
    ]
    if device is None or device.vela is None:
        return rows
    return rows + npu_rows(data, device, io, steps, encoder_frames)


def npu_rows(data: ExportData, device, io, steps, encoder_frames) -> list[Artefact]:
    """The Ethos-U rows: full-INT8 TFLite window, encoder and step (tflite_backend.py),
    calibrated like the ONNX ones and predicting through the LiteRT interpreter; `io`,
    `steps` and `encoder_frames` are build_artefacts' helpers."""
    from edgetraj.export.npu_wrappers import npu_modules
    from edgetraj.export.tflite_backend import TfliteBackend

    npu, tflite = npu_modules(data.net, data.cfg), TfliteBackend(device)

    def encoder_parity(c: Checks, s: Sessions) -> dict[str, float]:
        frames = encoder_frames(data.feeds(data.test_w, data.parity_idx[3]))
        ref, got = run_batches(c.fp32["encoder"], frames), run_batches(s["encoder.tflite"],
                                                                       frames)
        return {"tflite_encoder_vs_fp32_max_abs": float(np.max(np.abs(got - ref))),
                "tflite_encoder_vs_fp32_mean_abs": float(np.mean(np.abs(got - ref))),
                "encoder_fp32_absmax": float(np.max(np.abs(ref)))}

    return [
        Artefact(WINDOW, module=npu.window, example=(), **io("window"), backend=tflite,
                 calibration=lambda s, cal: cal, parity=lambda c: {},
                 trajectories=lambda s, feeds: run_batches(s[f"{WINDOW}.tflite"], feeds),
                 accuracy_key="tflite", gated=True, streaming=False,
                 announce=f"TFLite for {device.name}: converting the window model"),
        Artefact("encoder", module=npu.encoder, example=(), **io("encoder"), backend=tflite,
                 calibration=lambda s, cal: encoder_frames(cal), parity=lambda c: {},
                 int8_parity=encoder_parity,
                 announce=f"TFLite for {device.name}: converting the encoder"),
        Artefact("step", module=npu.step, example=(), **io("step"), backend=tflite,
                 calibration=lambda s, cal: steps(s, cal, calibration=True),
                 parity=lambda c: {}, accuracy_key="tflite_step", gated=True,
                 trajectories=lambda s, feeds: steps(s, feeds, step="step.tflite"),
                 announce=f"TFLite for {device.name}: converting the step model"),
    ]


# ---- parity checks ------------------------------------------------------------------------

def torch_parity(checks: Checks, names: list[str]) -> dict[str, float]:
    """The FP32 window file against the trained torch model on real test frames, at batch
    1 and 3 (a dynamic batch that works)."""
    import torch

    data, sess = checks.data, checks.fp32[WINDOW]
    parity = {}
    for b in PARITY_BATCHES:
        feeds = data.feeds(data.test_w, data.parity_idx[b])
        with torch.no_grad():
            ref = data.net(*(torch.from_numpy(feeds[k]) for k in names)).numpy()
        got = sess.run(None, feeds)[0]
        if got.shape != ref.shape:
            raise RuntimeError(f"exported model returned {got.shape} at batch {b}, "
                               f"expected {ref.shape}")
        parity[f"torch_vs_fp32_batch{b}_max_abs_m"] = float(np.max(np.abs(got - ref)))
    return parity


def against_window(key: str, trajectories: Callable[[Sessions, Feeds], np.ndarray]):
    """A parity check: this path's FP32 trajectories against the FP32 window model's on
    every test window (max abs difference, metres)."""
    def check(checks: Checks) -> dict[str, float]:
        got = trajectories(checks.fp32, checks.data.test_feeds)
        return {key: float(np.max(np.abs(got - checks.window_fp32)))}
    return check


# ---- running the files over windows -------------------------------------------------------

def run_batches(sess, feeds: Feeds, batch: int = 64) -> np.ndarray:
    """The first output of `sess` over feeds, `batch` rows per run."""
    n = len(next(iter(feeds.values())))
    out = [sess.run(None, {k: v[s:s + batch] for k, v in feeds.items()})[0]
           for s in range(0, n, batch)]
    return np.concatenate(out) if out else np.zeros((0,), np.float32)


def encoder_feeds(frames: np.ndarray, stem_frames: int = 1) -> Feeds:
    """The encoder's feeds for every feature of window frames (B, T, H, W, 3): each frame
    (B n, H, W, 3), and for the pair stem (T = n + 1) each one's predecessor beside it."""
    shape = frames.shape[2:]
    if stem_frames == 1:
        return {FRAME: frames.reshape(-1, *shape)}
    return {FRAME: np.ascontiguousarray(frames[:, 1:]).reshape(-1, *shape),
            PREVIOUS_FRAME: np.ascontiguousarray(frames[:, :-1]).reshape(-1, *shape)}


def chain(s: Sessions, feeds: Feeds, n: int, stem_frames: int = 1) -> np.ndarray:
    """The streaming pair over whole windows: encoder on every frame, then the head."""
    b = len(feeds[FRAMES])
    feats = run_batches(s["encoder"], encoder_feeds(feeds[FRAMES], stem_frames))
    tfeeds = {FEATURES: feats.reshape(b, n, -1)}
    if ODOMETRY in feeds:
        tfeeds[ODOMETRY] = feeds[ODOMETRY]
    return run_batches(s["temporal"], tfeeds)


def step_odometry(odo: np.ndarray, t: int, frames: int) -> np.ndarray:
    """The step model's odometry feed at step t of a window's (n, 2) odometry: (1, 2), or
    (1, 2, 2) [previous, new] (the first step repeats the new frame: no earlier one)."""
    if frames == 1:
        return odo[t:t + 1]
    return odo[[max(t - 1, 0), t]][None]


def step_through_windows(sess, feeds: Feeds, n: int, shape: tuple, calibration: bool = False,
                         odometry_frames: int = 1, stem_frames: int = 1):
    """Each window through the step model from a zero state, frame by frame: the final
    trajectories (B, 2H); or, with `calibration`, the feeds of each window's last step
    (its frame and the state the first n-1 frames left), for calibrating the INT8 step.
    The pair stem's window has n + 1 frames: step t reads frame t + 1 and frame t."""
    frames, odo = feeds[FRAMES], feeds.get(ODOMETRY)
    pair = stem_frames == 2
    out, last = [], []
    for b in range(len(frames)):
        h = c = np.zeros(shape, np.float32)
        for t in range(n):
            f = {FRAME: frames[b, t + pair:t + pair + 1], STATE_H: h, STATE_C: c}
            if pair:
                f[PREVIOUS_FRAME] = frames[b, t:t + 1]
            if odo is not None:
                f[ODOMETRY] = step_odometry(odo[b], t, odometry_frames)
            if calibration and t == n - 1:
                last.append(f)
                break
            y, h, c = sess.run(None, f)
        else:
            out.append(y)
    return last if calibration else np.concatenate(out)

