"""`edgetraj export`: a trained run -> ONNX models for the device, FP32 and INT8.

Writes into `out/` (default `export/`, see export/README.md and docs/export.md):
    model.fp32.onnx / model.int8.onnx        the window model: n uint8 frames -> 2H metres
    encoder.{fp32,int8}.onnx                 streaming: one frame -> feature
    temporal.{fp32,int8}.onnx                streaming: n cached features -> 2H metres
    export.json                              versions, settings, parity, sizes, accuracy gate

Every check runs ONNX Runtime on real frames of the run's recordings: the FP32 export against
torch (batch 1 and 3), the streaming chain against the window model, INT8 against FP32 on the
test split (ADE/FDE, the accuracy gate). All files are built in a temporary folder inside
`out/` and renamed into place only when everything succeeded, so an interrupted export leaves
the previous artefacts whole.

This module is the training side and imports torch; the runtime never imports it.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from edgetraj import __version__
from edgetraj.atomic import write_json
from edgetraj.errors import EdgetrajError
from edgetraj.export.onnx_passes import CELLS, drop_zero_lstm_states

OPSET = 17
EXPORT_BATCH = 2  # a batch-1 example can freeze the batch dimension at 1; test 1 and 3
PARITY_TOLERANCE_M = 1e-3  # FP32 ONNX vs torch, and streaming vs window: "tiny"
ARTEFACTS = ("model.fp32.onnx", "model.int8.onnx", "encoder.fp32.onnx", "encoder.int8.onnx",
             "temporal.fp32.onnx", "temporal.int8.onnx", "step.fp32.onnx", "step.int8.onnx")
CALIB_SEED = 0


# ---- torch modules that are exported ------------------------------------------------------

def _wrappers(net, cfg):
    """(window, encoder, temporal) modules with the normalisation folded into the stem.

    The window model reshapes with constant n/H/W/F and -1 for the batch, so the graph has a
    truly dynamic batch and no Shape arithmetic.
    """
    import torch
    from torch import nn

    net = copy.deepcopy(net).eval()
    net.encoder.fold_normalisation_()
    d = cfg.data
    n, h, w, f = d.n_past, d.image_height, d.image_width, net.encoder.out_features
    enc = net.encoder
    k, cout = enc.stem.kernel_size[0], enc.stem.out_channels
    if enc.stem.stride[0] != k or enc.stem.padding[0] != 0:
        raise RuntimeError("FrameEncoder.stem is expected to be a k x k stride-k patchify conv")
    patch = nn.Conv2d(3 * k, cout, (k, 1), (k, 1), bias=True)
    with torch.no_grad():  # (cout, c, dy, dx) -> (cout, dx*3 + c, dy, 1)
        patch.weight.copy_(enc.stem.weight.permute(0, 3, 1, 2).reshape(cout, k * 3, k, 1))
        patch.bias.copy_(enc.stem.bias)

    class Encoder(nn.Module):
        """The FrameEncoder, its k x k stride-k stem rewritten as a (k, 1) stride-(k, 1) conv
        over 3k channels of the frame viewed as (H, W/k, 3k) (a free reshape of NHWC).

        Same arithmetic (parity is checked against torch), but ORT's int8 im2col then copies
        k runs of 3k bytes per output pixel instead of k*k runs of 3 bytes: the stem went
        from 174 to 93 us of a ~1.25 ms INT8 window (whole window -20 % p50 in
        `edgetraj bench`); FP32 is unchanged. A full space-to-depth + 1x1 conv was slower
        (ORT's 6-D uint8 Transpose alone took 150 us).
        """

        def __init__(self):
            super().__init__()
            self.patch, self.stem_act = patch, enc.stem_act
            self.convs, self.pool, self.fc = enc.convs, enc.pool, enc.fc
            self.out_features = enc.out_features

        def forward(self, frames: torch.Tensor) -> torch.Tensor:
            x = frames.reshape(-1, h, w // k, k * 3).permute(0, 3, 1, 2).float()
            x = self.convs(self.stem_act(self.patch(x)))
            if nhwc_flatten:  # squeeze conv + ReLU, flattened in NHWC order (see below)
                x = self.pool[1](self.pool[0](x)).permute(0, 2, 3, 1).flatten(1)
            else:
                x = self.pool(x)
            return self.fc(x)

    # With the squeeze + flatten head, flatten in NHWC order and permute the first FC layer's
    # input columns to match: ORT runs the convs channels-last, so an NCHW flatten costs a
    # Transpose, whereas the NHWC permute cancels against ORT's own layout transpose.
    nhwc_flatten = isinstance(enc.pool[0], nn.Conv2d)
    if nhwc_flatten:
        fc0 = enc.fc[0]
        c = enc.pool[0].out_channels
        with torch.no_grad():
            fc0.weight.copy_(fc0.weight.view(fc0.out_features, c, -1).transpose(1, 2)
                             .reshape(fc0.out_features, -1))
    encoder = Encoder().eval()

    # The exported models output metres: the de-normalisation goes into the last layer.
    net.fold_denormalisation_()
    _short_prior_(net.temporal)

    class Temporal(nn.Module):
        def __init__(self):
            super().__init__()
            self.temporal = net.temporal

        def forward(self, features: torch.Tensor, odometry: torch.Tensor | None = None):
            return self.temporal(features, odometry)  # metres (de-normalisation folded)

    class Window(nn.Module):
        def __init__(self, temporal: Temporal):
            super().__init__()
            self.encoder, self.head = encoder, temporal

        def forward(self, frames: torch.Tensor, odometry: torch.Tensor | None = None):
            feats = self.encoder(frames.reshape(-1, h, w, 3)).reshape(-1, n, f)
            return self.head(feats, odometry)

    temporal = Temporal().eval()
    return Window(temporal).eval(), encoder, temporal, _step_module(encoder, net.temporal, n)


# Below this |yaw rate| (rad/s) the prior divides by this value instead (x = v t exactly in
# float32, y ~ 0): only an exact 0 is singular, and odometry never holds values this small.
PRIOR_TINY_YAW_RATE = 1e-12


def _short_prior_(temporal) -> None:
    """Give the (copied) TemporalHead an `output` with the same CTRV prior and standstill
    switch in 14 ONNX ops instead of ~36.

    Each of those ops works on a (batch, 2H) tensor, so each costs only ORT's per-op
    overhead, the same absolute time in the FP32 and the INT8 model (cutting them all off
    took the INT8 window 0.681 -> 0.617 ms, FP32 1.681 -> 1.651 ms). The same functions,
    rewritten: with a = w t, x = v t sin(a)/a = v sin(w t)/w and y = v t (1 - cos a)/a =
    v 2 sin^2(w t/2)/w, so one Sin over the interleaved angles [w t1, w t1/2, w t2, ...] and
    one Pow with exponents [1, 2, 1, 2, ...] give x1, y1, x2, ... up to the factor
    v/w (and 2 for y, folded into a constant with prior_scale); the small-angle series of
    `kinematic_prior` is not needed (sin and the division are accurate in float32 down to
    the tiniest rates; only w = 0 is replaced, by PRIOR_TINY_YAW_RATE). The standstill
    switch `moving * y + (moving - 1) * mean_scaled` is `where(moving, y, -mean_scaled)`.
    Parity against the unchanged torch model is checked like every other rewrite.
    """
    import types

    import torch

    if temporal.prior != "ctrv":  # cca keeps kinematic_prior's ops (no short form of it yet)
        return
    t = temporal.offsets
    angles = torch.stack([t, t / 2], -1).flatten()  # x1, y1, x2, y2, ...
    powers = torch.tensor([1.0, 2.0]).repeat(len(t))
    scale = torch.tensor([1.0, 2.0]).repeat(len(t)) * temporal.prior_scale
    tiny = torch.tensor(PRIOR_TINY_YAW_RATE)
    standstill = temporal.standstill_speed

    def output(self, hidden, odometry):
        y = self.head(hidden)
        last = odometry[:, -1]
        v, w = last[:, 0:1], last[:, 1:2]
        w = torch.where(w.abs() < tiny, tiny, w)
        prior = torch.pow(torch.sin(w * angles), powers) * (v / w) * scale
        if standstill > 0:
            y = torch.where(v >= standstill, y, -self.mean_scaled)
        return y + prior

    temporal.output = types.MethodType(output, temporal)


def _step_module(encoder, temporal, n: int):
    """The streaming step: one new frame + the recurrent state -> trajectory + next state.

    The window model runs its LSTM from a zero state over the last n frames, so a stream
    cannot carry one LSTM state from push to push. But every frame is step k of exactly n
    windows (those ending at it and the n-1 after), so the step keeps the n-1 unfinished runs'
    states (per layer h and c, rows ordered by steps done), starts a new run from zero, moves
    all n one time step with the new frame's feature (one batch-n step, not n batch-1 steps),
    and the run that now has n steps is the window ending at this frame: its last hidden state
    goes through the head. Same arithmetic per run as the window (checked by the parity
    check), in one session run instead of an encoder run plus an n-step LSTM run.

    The LSTM time step is written as one Gemm per layer on [x, h] plus the gate functions:
    ORT's LSTM kernels cost 30-45 us per call whatever the sequence length (weights are
    re-processed each call), a prepacked Gemm on the same weights a few us.
    """
    import torch
    from torch import nn

    lstm = temporal.lstm
    hid, layers = lstm.hidden_size, lstm.num_layers
    # torch's gate order is i, f, g, o; put the three sigmoid gates first: i, f, o | g
    order = torch.cat([torch.arange(0, 2 * hid), torch.arange(3 * hid, 4 * hid),
                       torch.arange(2 * hid, 3 * hid)])

    class Cell(nn.Module):
        def __init__(self, layer: int):
            super().__init__()
            w_ih = getattr(lstm, f"weight_ih_l{layer}").detach()
            w_hh = getattr(lstm, f"weight_hh_l{layer}").detach()
            bias = getattr(lstm, f"bias_ih_l{layer}").detach() + \
                getattr(lstm, f"bias_hh_l{layer}").detach()
            self.gates = nn.Linear(w_ih.shape[1] + hid, 4 * hid)
            with torch.no_grad():
                self.gates.weight.copy_(torch.cat([w_ih, w_hh], 1)[order])
                self.gates.bias.copy_(bias[order])

        def forward(self, x, h0, c0):
            x = x.expand(n, x.shape[1])  # layer 0: the same new frame for all n runs
            s, g = self.gates(torch.cat([x, h0], 1)).split([3 * hid, hid], 1)
            i, f, o = s.sigmoid().split(hid, 1)
            c = f * c0 + i * g.tanh()
            return o * c.tanh(), c

    class Step(nn.Module):
        def __init__(self):
            super().__init__()
            self.encoder, self.temporal = encoder, temporal
            setattr(self, CELLS, nn.ModuleList([Cell(k) for k in range(layers)]))
            self.register_buffer("zero", torch.zeros(layers, 1, hid))

        def forward(self, frame, state_h, state_c, odometry=None):
            # odometry: the new frame's (1, 2); with the cca prior the previous frame's and
            # the new one's (1, 2, 2), since the acceleration needs two speeds. The cells
            # take the new frame's, the head's prior the (1, k, 2) sequence.
            new, seq = odometry, odometry
            if odometry is not None:
                if odometry.dim() == 2:
                    seq = odometry[:, None]
                else:
                    new = odometry[:, -1]
            x = self.encoder(frame)  # (1, F)
            if temporal.odometry:
                x = torch.cat([x, new], 1)
            h0, c0 = torch.cat([self.zero, state_h], 1), torch.cat([self.zero, state_c], 1)
            hs, cs = [], []
            for k, cell in enumerate(getattr(self, CELLS)):
                x, c = cell(x, h0[k], c0[k])
                hs.append(x)
                cs.append(c)
            # the run that started n-1 frames ago is done; head + prior as TemporalHead.forward
            y = temporal.output(x[n - 1:], seq)
            return y, torch.stack(hs)[:, :n - 1], torch.stack(cs)[:, :n - 1]

    return Step().eval()


def _torch_export(module, args: tuple, path: Path, input_names: list[str],
                  output_name: str | list[str], dynamic_batch: bool = True) -> None:
    import torch

    outputs = [output_name] if isinstance(output_name, str) else list(output_name)
    dynamic = {name: {0: "batch"} for name in input_names + outputs} if dynamic_batch else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TorchScript-exporter deprecation and tracer notes
        # dynamo=False: the TorchScript exporter turns nn.LSTM into one ONNX LSTM op per
        # layer, which ORT runs as a fused kernel and the quantizer understands.
        torch.onnx.export(module, args, str(path), dynamo=False, opset_version=OPSET,
                          input_names=input_names, output_names=outputs,
                          dynamic_axes=dynamic, do_constant_folding=True)
    import onnx

    model = onnx.load(str(path))
    if drop_zero_lstm_states(model):
        onnx.save(model, str(path))


# ---- data ---------------------------------------------------------------------------------

def _data_paths(run: Path, run_meta: dict, calib_data) -> tuple[list[Path], list[Path]]:
    """The recordings to calibrate and check on, and the run's mined ones (train --mine:
    loaded as mined again, their zebra-approach windows only, and never tested on)."""
    if calib_data:
        paths = [calib_data] if isinstance(calib_data, (str, os.PathLike)) else list(calib_data)
        return [Path(p) for p in paths], []
    sources = run_meta.get("sources", [])
    tables = [s.get("table") for s in sources]
    if not tables:
        raise EdgetrajError(f"{run / 'run.json'}: no data sources recorded; pass --calib-data REC")
    missing = [t for t in tables if not Path(t).is_file()]
    if missing:
        raise EdgetrajError(f"{missing[0]}: the run's recording is gone; pass --calib-data REC")
    return ([Path(s["table"]) for s in sources if not s.get("mined")],
            [Path(s["table"]) for s in sources if s.get("mined")])


def _check_frame_size(paths: list[Path]) -> None:
    """Camera frames must be the 800x600 the runtime resizes from (docs/format.md)."""
    import cv2

    from edgetraj.data.camera import IMAGE_HEIGHT, IMAGE_WIDTH
    from edgetraj.data.recording import load_recording

    for p in paths:
        rec = load_recording(p)
        img = cv2.imread(str(rec.image_path(0)), cv2.IMREAD_COLOR)
        if img is None:
            raise EdgetrajError(f"{rec.image_path(0)} (row 0): cannot decode image")
        if img.shape[:2] != (IMAGE_HEIGHT, IMAGE_WIDTH):
            raise EdgetrajError(
                f"{rec.image_path(0)} (row 0): frame is {img.shape[1]}x{img.shape[0]}, "
                f"calibration needs the camera's {IMAGE_WIDTH}x{IMAGE_HEIGHT} frames")


def _inputs(ds, w, idx, odometry: bool) -> dict[str, np.ndarray]:
    feeds = {"frames": np.ascontiguousarray(ds.frames[w.frame_idx[idx]])}
    if odometry:
        feeds["odometry"] = np.ascontiguousarray(w.odometry[idx])
    return feeds


def _run(sess, feeds: dict[str, np.ndarray], batch: int = 64) -> np.ndarray:
    n = len(next(iter(feeds.values())))
    out = [sess.run(None, {k: v[s:s + batch] for k, v in feeds.items()})[0]
           for s in range(0, n, batch)]
    return np.concatenate(out) if out else np.zeros((0,), np.float32)


def _chain(enc, tmp, feeds: dict[str, np.ndarray], n: int) -> np.ndarray:
    """The streaming pair over whole windows: encoder on every frame, then the head."""
    frames = feeds["frames"]
    b = len(frames)
    feats = _run(enc, {"frame": frames.reshape(b * n, *frames.shape[2:])}).reshape(b, n, -1)
    tfeeds = {"features": feats}
    if "odometry" in feeds:
        tfeeds["odometry"] = feeds["odometry"]
    return _run(tmp, tfeeds)


STEP_INPUTS = ["frame", "state_h", "state_c"]
STEP_OUTPUTS = ["trajectory", "state_h_out", "state_c_out"]


def step_odometry_frames(prior: str) -> int:
    """Frames of odometry the step model takes: the new one, and for cca the one before."""
    return 2 if prior == "cca" else 1


def step_odometry(odo: np.ndarray, t: int, frames: int) -> np.ndarray:
    """The step model's odometry feed at step t of a window's (n, 2) odometry: (1, 2), or
    (1, 2, 2) [previous, new] (the first step repeats the new frame: no earlier one)."""
    if frames == 1:
        return odo[t:t + 1]
    return odo[[max(t - 1, 0), t]][None]


def _step_windows(sess, feeds: dict[str, np.ndarray], n: int, shape: tuple,
                  calibration: bool = False, odometry_frames: int = 1):
    """Each window through the step model from a zero state, frame by frame: the final
    trajectories (B, 2H); or, with `calibration`, the feeds of each window's last step
    (its frame and the state the first n-1 frames left), for calibrating the INT8 step."""
    frames, odo = feeds["frames"], feeds.get("odometry")
    out, last = [], []
    for b in range(len(frames)):
        h = c = np.zeros(shape, np.float32)
        for t in range(n):
            f = {"frame": frames[b, t:t + 1], "state_h": h, "state_c": c}
            if odo is not None:
                f["odometry"] = step_odometry(odo[b], t, odometry_frames)
            if calibration and t == n - 1:
                last.append(f)
                break
            y, h, c = sess.run(None, f)
        else:
            out.append(y)
    return last if calibration else np.concatenate(out)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _versions() -> dict:
    import onnx
    import onnxruntime
    import torch

    return {"edgetraj": __version__, "torch": torch.__version__, "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__, "numpy": np.__version__,
            "python": sys.version.split()[0]}


# ---- the export ---------------------------------------------------------------------------

def export_run(run, out="export", int8: bool = True, calib_data=None, calib_samples: int = 128,
               calibration: str = "minmax", per_channel: bool = True,
               max_ade_increase: float = 0.02, streaming: bool = True, *, lstm: str = "dynamic",
               fc: str = "dynamic", threads: int = 2, gemm_convs: bool = False,
               log=None) -> dict:
    """Export a run folder; returns the content of export.json.

    The accuracy gate never raises: a failing INT8 model is written and marked
    `"status": "failed"` in export.json (the CLI exits 1 on it; the user decides).
    `gemm_convs` opts into the AMX-INT8 conv rewrite (`quantize.gemm_path_convs`): faster
    for a runtime on one thread, slower on two with spinning off (docs/export.md).
    """
    import onnx
    import torch

    from edgetraj.export import quantize
    from edgetraj.data.dataset import load_dataset
    from edgetraj.eval.metrics import summary
    from edgetraj.train.model import RGB_MEAN, RGB_STD
    from edgetraj.runtime.onnx_metadata import build_metadata, set_metadata
    from edgetraj.runtime.session import describe_options, make_session
    from edgetraj.train.loop import load_run

    say = log or (lambda m: None)
    t_start = time.perf_counter()
    run, out = Path(run), Path(out)
    if calib_samples < 1:
        raise EdgetrajError(f"--calib-samples: must be >= 1, got {calib_samples}")
    if calibration not in quantize.CALIBRATIONS:
        raise EdgetrajError(f"--calibration: unknown method {calibration!r} "
                            f"(one of {', '.join(quantize.CALIBRATIONS)})")
    if fc not in quantize.FC_CHOICES:
        raise EdgetrajError(f"fc: unknown choice {fc!r} (one of {', '.join(quantize.FC_CHOICES)})")
    if lstm not in quantize.LSTM_CHOICES:
        raise EdgetrajError(f"lstm: unknown choice {lstm!r} (one of "
                            f"{', '.join(quantize.LSTM_CHOICES)})")
    if out.exists() and not out.is_dir():
        raise EdgetrajError(f"{out}: exists and is not a folder")

    net, cfg, run_meta = load_run(run)
    d = cfg.data
    n, horizon, odo = d.n_past, d.horizon, cfg.model.odometry
    paths, mined = _data_paths(run, run_meta, calib_data)
    _check_frame_size(paths + mined)
    say(f"loading frames of {len(paths)} recording(s)"
        + (f" and the mined windows of {len(mined)}" if mined else ""))
    ds = load_dataset(paths, d, mine=mined)
    # the camera the model learnt from; calibration and the accuracy check need its frames
    camera = float((run_meta.get("sources") or [{}])[0].get("camera_ahead_m", 0.0))
    if abs(ds.camera_ahead_m - camera) > 1e-9:
        raise EdgetrajError(f"{paths[0]}: frames from a camera {ds.camera_ahead_m:g} m ahead, "
                            f"but the run was trained on a camera {camera:g} m ahead")
    train_w, test_w = ds.split("train"), ds.split("test")
    if len(train_w) < 1:
        raise EdgetrajError(f"{paths[0]}: no training-split windows to calibrate on")
    if len(test_w) < 1:
        raise EdgetrajError(f"{paths[0]}: no test-split windows for the accuracy check")

    window_t, encoder_t, temporal_t, step_t = _wrappers(net, cfg)
    feat_size = encoder_t.out_features
    state_shape = (net.temporal.lstm.num_layers, n - 1, net.temporal.lstm.hidden_size)
    step_odo = step_odometry_frames(cfg.model.prior)
    cfg_dict = cfg.to_dict()
    warn: list[str] = []
    files: dict[str, dict] = {}
    report: dict = {
        "status": "ok", "failure": None, "edgetraj_version": __version__,
        "versions": _versions(), "opset": OPSET, "run": str(run),
        "run_best_epoch": run_meta.get("best_epoch"), "config": cfg_dict,
        "data": {"recordings": [str(p) for p in paths], "mined": [str(p) for p in mined],
                 "sha256": [s["sha256"] for s in ds.sources],
                 "windows": {"train": len(train_w), "test": len(test_w)}},
        "session": describe_options(threads),
    }

    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=".export-", suffix=".tmp", dir=out))
    try:
        def finish(name: str, kind: str, precision: str, model=None) -> None:
            """Stamp metadata on a file in `work` and record its size and node counts."""
            path = work / name
            model = model if model is not None else onnx.load(str(path))
            set_metadata(model, build_metadata(cfg_dict, kind, precision, feat_size,
                                               __version__, RGB_MEAN, RGB_STD, camera))
            onnx.save(model, str(path))
            onnx.checker.check_model(str(path), full_check=True)
            files[name] = {"kind": kind, "precision": precision, "bytes": path.stat().st_size,
                           "sha256": _sha256(path), "nodes": quantize.node_counts(model)}

        # -- FP32 export, checked against torch on real frames at batch 1 and 3
        say("exporting FP32 ONNX")
        ex = _inputs(ds, train_w, np.arange(min(EXPORT_BATCH, len(train_w))), odo)
        if len(ex["frames"]) < EXPORT_BATCH:  # one training window: repeat it
            ex = {k: np.concatenate([v] * EXPORT_BATCH) for k, v in ex.items()}
        names = ["frames"] + (["odometry"] if odo else [])
        args = tuple(torch.from_numpy(ex[k]) for k in names)
        _torch_export(window_t, args, work / "model.fp32.onnx", names, "trajectory")
        finish("model.fp32.onnx", "window", "fp32")
        if streaming:
            _torch_export(encoder_t, (args[0][0],), work / "encoder.fp32.onnx", ["frame"],
                          "feature")
            finish("encoder.fp32.onnx", "encoder", "fp32")
            with torch.no_grad():
                feats = encoder_t(args[0].reshape(-1, *args[0].shape[2:]))
            targs = (feats.reshape(EXPORT_BATCH, n, -1),) + args[1:]
            tnames = ["features"] + (["odometry"] if odo else [])
            _torch_export(temporal_t, targs, work / "temporal.fp32.onnx", tnames, "trajectory")
            finish("temporal.fp32.onnx", "temporal", "fp32")
            zeros = torch.zeros(state_shape)
            sargs = (args[0][0, :1], zeros, zeros) + (
                (torch.from_numpy(step_odometry(ex["odometry"][0], n - 1, step_odo)),)
                if odo else ())
            _torch_export(step_t, sargs, work / "step.fp32.onnx",
                          STEP_INPUTS + (["odometry"] if odo else []), STEP_OUTPUTS,
                          dynamic_batch=False)
            finish("step.fp32.onnx", "step", "fp32")

        fp32 = make_session(work / "model.fp32.onnx", threads)
        parity: dict = {}
        rng = np.random.default_rng(CALIB_SEED)
        for b in (1, 3):
            idx = rng.choice(len(test_w), size=b, replace=len(test_w) < b)
            feeds = _inputs(ds, test_w, idx, odo)
            with torch.no_grad():
                ref = net(*(torch.from_numpy(feeds[k]) for k in names)).numpy()
            got = fp32.run(None, feeds)[0]
            if got.shape != ref.shape:
                raise RuntimeError(f"exported model returned {got.shape} at batch {b}, "
                                   f"expected {ref.shape}")
            parity[f"torch_vs_fp32_batch{b}_max_abs_m"] = float(np.max(np.abs(got - ref)))
        test_feeds = _inputs(ds, test_w, np.arange(len(test_w)), odo)
        pred = {"fp32": _run(fp32, test_feeds)}
        if streaming:
            enc = make_session(work / "encoder.fp32.onnx", threads)
            tmp = make_session(work / "temporal.fp32.onnx", threads)
            chain = _chain(enc, tmp, test_feeds, n)
            parity["streaming_vs_window_fp32_max_abs_m"] = float(
                np.max(np.abs(chain - pred["fp32"])))
            step32 = make_session(work / "step.fp32.onnx", threads)
            parity["step_vs_window_fp32_max_abs_m"] = float(np.max(np.abs(
                _step_windows(step32, test_feeds, n, state_shape,
                              odometry_frames=step_odo) - pred["fp32"])))
        for k, v in parity.items():
            if v > PARITY_TOLERANCE_M:
                warn.append(f"parity {k} = {v:.3g} m exceeds {PARITY_TOLERANCE_M:g} m")
        report["parity"] = parity

        # -- INT8: static QDQ calibrated on training-split windows
        if int8:
            cpu = quantize.cpu_info()
            types = quantize.choose_types(cpu, gemm_convs)
            cidx = np.sort(rng.choice(len(train_w), size=min(calib_samples, len(train_w)),
                                      replace=False))
            cal = _inputs(ds, train_w, cidx, odo)
            h = hashlib.sha256(cal["frames"].tobytes())
            if odo:
                h.update(cal["odometry"].tobytes())
            report["cpu"] = cpu
            report["quantization"] = {
                "format": "QDQ static" + (", fully connected layers dynamic" if fc == "dynamic"
                                          else "") + (", LSTM dynamic" if lstm == "dynamic" else ""),
                "op_types_static": quantize.OP_TYPES,
                "activation_type": types["activation_type"], "weight_type": types["weight_type"],
                "per_channel": per_channel, "reduce_range": types["reduce_range"],
                "why": types["why"], "calibration": calibration,
                "calib_samples": int(len(cidx)), "calib_split": "train",
                "calib_data_sha256": h.hexdigest(),
                "input": "uint8 frame fed to the stem's DequantizeLinear (scale 1, zero point 0)",
                "lstm": {"precision": "int8-dynamic" if lstm == "dynamic" else "fp32",
                         "why": quantize.LSTM_CHOICES[lstm]},
                "fc": {"precision": "int8-dynamic" if fc == "dynamic" else "int8-static",
                       "why": quantize.FC_CHOICES[fc]},
                "gemm_path_convs": {"applied": types["gemm_convs"],
                                    "why": types["gemm_convs_why"]},
            }
            qargs = dict(calibration=calibration, per_channel=per_channel,
                         reduce_range=types["reduce_range"], lstm=lstm, fc=fc,
                         gemm_convs=types["gemm_convs"])
            say(f"quantizing the window model ({len(cidx)} calibration windows, {calibration})")
            m = quantize.quantize_model(work / "model.fp32.onnx", work / "model.int8.onnx", cal,
                                        work / "q", **qargs)
            finish("model.int8.onnx", "window", "int8", m)
            if streaming:
                say("quantizing the streaming encoder and temporal head")
                frames1 = cal["frames"].reshape(-1, *cal["frames"].shape[2:])
                m = quantize.quantize_model(work / "encoder.fp32.onnx", work / "encoder.int8.onnx",
                                            {"frame": frames1}, work / "q", **qargs)
                finish("encoder.int8.onnx", "encoder", "int8", m)
                tfeeds = {"features": _run(enc, {"frame": frames1}).reshape(len(cidx), n, -1)}
                if odo:
                    tfeeds["odometry"] = cal["odometry"]
                m = quantize.quantize_model(work / "temporal.fp32.onnx",
                                            work / "temporal.int8.onnx", tfeeds, work / "q",
                                            **qargs)
                finish("temporal.int8.onnx", "temporal", "int8", m)
                say("quantizing the streaming step model")
                sfeeds = _step_windows(step32, cal, n, state_shape, calibration=True,
                                       odometry_frames=step_odo)
                m = quantize.quantize_model(work / "step.fp32.onnx", work / "step.int8.onnx",
                                            sfeeds, work / "q", **qargs)
                finish("step.int8.onnx", "step", "int8", m)

            # accuracy gate on the test split
            say(f"accuracy check on {len(test_w)} test windows")
            q8 = make_session(work / "model.int8.onnx", threads)
            pred["int8"] = _run(q8, test_feeds)
            if streaming:
                pred["int8_streaming"] = _chain(make_session(work / "encoder.int8.onnx", threads),
                                                make_session(work / "temporal.int8.onnx", threads),
                                                test_feeds, n)
                pred["int8_step"] = _step_windows(make_session(work / "step.int8.onnx", threads),
                                                  test_feeds, n, state_shape,
                                                  odometry_frames=step_odo)
            diff = np.abs(pred["int8"] - pred["fp32"])
            report["parity"]["int8_vs_fp32_max_abs_m"] = float(diff.max())
            report["parity"]["int8_vs_fp32_mean_abs_m"] = float(diff.mean())
            acc = {k: summary(v.reshape(len(test_w), horizon, 2), test_w.target)
                   for k, v in pred.items()}
            a32, a8 = acc["fp32"]["ade_m"], acc["int8"]["ade_m"]
            increase = (a8 - a32) / max(a32, 1e-9)
            passed = bool(increase <= max_ade_increase)
            report["accuracy"] = {
                "split": "test", "windows": len(test_w), **acc,
                "ade_increase_rel": increase, "max_ade_increase_rel": max_ade_increase,
                "passed": passed,
            }
            if not passed:
                report["status"] = "failed"
                report["failure"] = (
                    f"INT8 ADE {a8:.4f} m vs FP32 {a32:.4f} m: +{100 * increase:.2f} % exceeds "
                    f"--max-ade-increase {100 * max_ade_increase:.2f} % (FDE "
                    f"{acc['int8']['fde_m']:.4f} vs {acc['fp32']['fde_m']:.4f} m)")
            fsize = files["model.fp32.onnx"]["bytes"]
            report["size_ratio_int8_fp32"] = files["model.int8.onnx"]["bytes"] / fsize
        else:
            report["accuracy"] = {"split": "test", "windows": len(test_w),
                                  "fp32": summary(pred["fp32"].reshape(len(test_w), horizon, 2),
                                                  test_w.target)}
        # what ORT actually runs (graph optimisation ALL, as deployed)
        opt: dict = {}
        for name in files:
            info = quantize.check_optimized_graph(work / name, work / "q" / f"opt.{name}",
                                                  threads)
            warn += info.pop("warnings") if files[name]["precision"] == "int8" else []
            opt[name] = info
        report["optimized_graph"] = opt
        report["files"] = files
        report["warnings"] = warn
        report["seconds"] = round(time.perf_counter() - t_start, 2)
        write_json(work / "export.json", report)
        _commit(work, out, list(files))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    for w_ in warn:
        say(f"warning: {w_}")
    return json.loads((out / "export.json").read_text())


def _commit(work: Path, out: Path, names: list[str]) -> None:
    """Move the finished files into `out`, export.json last; drop stale artefacts of an
    earlier export that this one did not produce (e.g. INT8 files after --no-int8)."""
    for name in names:
        os.replace(work / name, out / name)
    for name in ARTEFACTS:
        if name not in names and (out / name).exists():
            (out / name).unlink()
    os.replace(work / "export.json", out / "export.json")


def format_report(r: dict) -> str:
    lines = [f"export {r['status']}: {', '.join(r['files'])}"]
    p = r.get("parity", {})
    lines.append("parity (max abs, m): " + ", ".join(f"{k} {v:.2e}" for k, v in p.items()))
    acc = r.get("accuracy", {})
    for k in ("fp32", "int8", "int8_streaming", "int8_step"):
        if k in acc and acc[k]["windows"]:
            lines.append(f"  {k:15s} ADE {acc[k]['ade_m']:.4f} m  FDE {acc[k]['fde_m']:.4f} m "
                         f"({acc[k]['windows']} test windows)")
    if "ade_increase_rel" in acc:
        lines.append(f"INT8 ADE change {100 * acc['ade_increase_rel']:+.2f} % "
                     f"(limit {100 * acc['max_ade_increase_rel']:+.2f} %)")
    if "size_ratio_int8_fp32" in r:
        lines.append(f"size int8/fp32 {r['size_ratio_int8_fp32']:.3f}")
    og = r.get("optimized_graph", {})
    for name, info in og.items():
        if name.endswith("int8.onnx"):
            lines.append(f"  {name}: {info['int8_convs']} int8 convs, {info['float_convs']} "
                         f"float convs, {info['dequantize_linear']} DequantizeLinear left")
    for w in r.get("warnings", []):
        lines.append(f"warning: {w}")
    if r.get("failure"):
        lines.append(f"FAILED: {r['failure']}")
    return "\n".join(lines)
