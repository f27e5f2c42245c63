"""The model contract: what an exported file is and how to feed it, stored in the file itself.

`edgetraj export` builds one `ModelSpec` per file and writes it as the ONNX model's
`metadata_props` (keys `edgetraj.*`, string values, structured ones JSON-encoded; the keys
are listed in docs/export.md). The runtime, `edgetraj predict` and the bench read it back
with `ModelSpec.from_path` / `from_session`; this module is the only parser of those keys.

The graph's input and output names are defined here too, and the torch-side export imports
them, so the exporter and the runtime cannot disagree on them.

Torch-free (it imports only the standard library; `onnx` lazily, in `from_path` and
`write_to`): the deployed runtime reads the contract before it builds a session.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from edgetraj.data.frames import LEGACY_RESIZE
from edgetraj.errors import EdgetrajError

PREFIX = "edgetraj."
KINDS = ("window", "encoder", "temporal", "step")
PRECISIONS = ("fp32", "int8")
UNITS = "metres; ego frame at the last past frame: x forward, y left"

# ---- the graphs' I/O names ----------------------------------------------------------------
FRAMES = "frames"            # window: uint8 (batch, n, H, W, 3) RGB
FRAME = "frame"              # encoder: uint8 (batch, H, W, 3); step: (1, H, W, 3)
PREVIOUS_FRAME = "previous_frame"  # the pair stem's encoder and step: the frame before FRAME
FEATURES = "features"        # temporal: float32 (batch, n, F), the encoder's cached outputs
FEATURE = "feature"          # encoder: float32 (batch, F)
ODOMETRY = "odometry"        # float32 [speed m/s, yaw rate rad/s] per frame, if the model uses it
TRAJECTORY = "trajectory"    # float32 (batch, 2H): x1, y1, ..., xH, yH in metres
STATE_H, STATE_C = "state_h", "state_c"                  # step: the LSTM state of the n-1
STATE_H_OUT, STATE_C_OUT = "state_h_out", "state_c_out"  # unfinished windows, in and out

INPUTS = {"window": (FRAMES,), "encoder": (FRAME,), "temporal": (FEATURES,),
          "step": (FRAME, STATE_H, STATE_C)}
OUTPUTS = {"window": (TRAJECTORY,), "encoder": (FEATURE,), "temporal": (TRAJECTORY,),
           "step": (TRAJECTORY, STATE_H_OUT, STATE_C_OUT)}
LAYOUTS = {
    "window": "NTHWC uint8 RGB",
    "encoder": "NHWC uint8 RGB",
    "temporal": "NTF float32 features",
    "step": "NHWC uint8 RGB frame (batch 1) + float32 LSTM state (layers, n-1, hidden)",
}
BATCH = "batch"  # a dynamic batch axis in `input_shapes`


def input_names(kind: str, odometry: bool, stem_frames: int = 1) -> list[str]:
    """The graph inputs of a model of `kind`, in order (the encoder never takes odometry);
    with the pair stem (`stem_frames` 2) the encoder and step take the previous frame after
    the frame."""
    names = list(INPUTS[kind])
    if stem_frames == 2 and kind in ("encoder", "step"):
        names.insert(1, PREVIOUS_FRAME)
    return names + ([ODOMETRY] if odometry and kind != "encoder" else [])


def stem_frames(config: Mapping) -> int:
    """Frames the encoder's stem reads per feature, from a run's config (model.stem): 1, or 2
    for the pair stem (the frame and the one before). Files exported before the pair stem
    have no model.stem: 1."""
    return 2 if config.get("model", {}).get("stem", "single") == "pair" else 1


def output_names(kind: str) -> list[str]:
    return list(OUTPUTS[kind])


def step_odometry_frames(prior: str | None) -> int:
    """Frames of odometry the step model takes: the new one, and with the cca prior the one
    before too (its acceleration needs two speeds)."""
    return 2 if prior == "cca" else 1


# Keys the runtime cannot do without (older exports lack camera_ahead_m: read as 0, the
# paper's camera; only encoder, temporal and step files carry feature_size).
_REQUIRED = ("n_past", "horizon", "dt", "image_width", "image_height", "offsets_s")
_INTS = ("image_width", "image_height", "n_past", "horizon", "feature_size")
_FLOATS = ("dt", "camera_ahead_m")
_JSONS = ("normalisation", "offsets_s", "config")


@dataclass(frozen=True)
class ModelSpec:
    """One exported file's contract (see the module docstring)."""

    kind: str                       # window, encoder, temporal or step
    n_past: int                     # frames per window
    horizon: int                    # future positions predicted
    dt: float                       # seconds between them
    offsets_s: tuple[float, ...]    # dt, 2 dt, ..., H dt
    image_width: int                # model input size (after preprocess_frame)
    image_height: int
    precision: str | None = None    # fp32 or int8
    odometry: bool = False          # takes [speed, yaw rate] per frame
    feature_size: int | None = None  # the encoder's output width (not on window files)
    camera_ahead_m: float = 0.0     # where the BEV camera was in the training frames
    normalisation: dict = field(default_factory=dict)
    config: dict = field(default_factory=dict)  # the run's whole config
    version: str = ""               # edgetraj version that exported the file
    input_layout: str = ""
    units: str = UNITS
    extra: dict = field(default_factory=dict)  # keys this version does not know, kept as read
    source: str = field(default="", compare=False)  # the file it was read from (for errors)

    # -- derived: what the graph must look like ----------------------------------------------

    @property
    def inputs(self) -> list[str]:
        return input_names(self.kind, self.odometry, self.stem_frames)

    @property
    def stem_frames(self) -> int:
        """1, or 2 for the pair stem: each feature reads the frame and the one before."""
        return stem_frames(self.config)

    @property
    def resize(self) -> str:
        """How the training frames were resized (data.resize; files exported before it
        existed were made by "halvings")."""
        return str(self.config.get("data", {}).get("resize", LEGACY_RESIZE))

    @property
    def window_frames(self) -> int:
        """Frames a window model takes: n_past, and one more before them for the pair stem."""
        return self.n_past + self.stem_frames - 1

    @property
    def outputs(self) -> list[str]:
        return output_names(self.kind)

    @property
    def prior(self) -> str | None:
        return self.config.get("model", {}).get("prior")

    @property
    def step_odometry_frames(self) -> int:
        return step_odometry_frames(self.prior)

    @property
    def state_shape(self) -> tuple[int, int, int] | None:
        """(layers, n_past - 1, hidden) of a step model, from the run's config (None when
        the config does not say, or for another kind)."""
        model = self.config.get("model", {})
        if self.kind != "step" or "lstm_layers" not in model or "lstm_hidden" not in model:
            return None
        return int(model["lstm_layers"]), self.n_past - 1, int(model["lstm_hidden"])

    @property
    def input_shapes(self) -> dict[str, tuple]:
        """Input name -> shape; `BATCH` marks a dynamic batch axis, None a size the spec
        does not know."""
        n, h, w, f = self.n_past, self.image_height, self.image_width, self.feature_size
        shapes: dict[str, tuple] = {
            "window": {FRAMES: (BATCH, self.window_frames, h, w, 3), ODOMETRY: (BATCH, n, 2)},
            "encoder": {FRAME: (BATCH, h, w, 3), PREVIOUS_FRAME: (BATCH, h, w, 3)},
            "temporal": {FEATURES: (BATCH, n, f), ODOMETRY: (BATCH, n, 2)},
            "step": {FRAME: (1, h, w, 3), PREVIOUS_FRAME: (1, h, w, 3), STATE_H: self.state_shape or (None,) * 3,
                     STATE_C: self.state_shape or (None,) * 3,
                     ODOMETRY: (1, 2) if self.step_odometry_frames == 1 else (1, 2, 2)},
        }[self.kind]
        return {k: shapes[k] for k in self.inputs}

    # -- writing (export) --------------------------------------------------------------------

    @classmethod
    def for_export(cls, config: dict, kind: str, precision: str, feature_size: int | None,
                   version: str, mean, std, camera_ahead_m: float = 0.0) -> ModelSpec:
        """The spec of a file exported from a run with `config` (its `to_dict()`)."""
        if kind not in KINDS or precision not in PRECISIONS:
            raise ValueError(f"kind {kind!r} / precision {precision!r}")
        d = config["data"]
        horizon, dt = int(d["horizon"]), float(d["dt"])
        return cls(
            kind=kind, precision=precision, n_past=int(d["n_past"]), horizon=horizon, dt=dt,
            offsets_s=tuple(round(dt * (k + 1), 9) for k in range(horizon)),
            image_width=int(d["image_width"]), image_height=int(d["image_height"]),
            odometry=bool(config["model"].get("odometry")),
            feature_size=None if kind == "window" else int(feature_size),
            camera_ahead_m=float(camera_ahead_m),
            normalisation={"mean": list(mean), "std": list(std), "input_scale": "1/255",
                           "where": "folded into the stem conv"},
            config=config, version=version, input_layout=LAYOUTS[kind])

    def to_props(self) -> dict[str, str]:
        """The `metadata_props` strings (key order as written since the first export)."""
        props = {
            "version": self.version,
            "kind": self.kind,
            "precision": self.precision,
            "input_layout": self.input_layout,
            "image_width": str(self.image_width),
            "image_height": str(self.image_height),
            "normalisation": json.dumps(self.normalisation),
            "n_past": str(self.n_past),
            "horizon": str(self.horizon),
            "dt": repr(self.dt),
            "offsets_s": json.dumps(list(self.offsets_s)),
            "units": self.units,
            "odometry": "true" if self.odometry else "false",
            "camera_ahead_m": repr(float(self.camera_ahead_m)),
            "config": json.dumps(self.config, sort_keys=True),
        }
        if self.feature_size is not None:
            props["feature_size"] = str(self.feature_size)
        return {PREFIX + k: v for k, v in props.items()} | self.extra

    def write_to(self, model) -> None:
        """Replace an onnx.ModelProto's edgetraj.* metadata_props with this spec (in place;
        other keys are kept)."""
        keep = [p for p in model.metadata_props if not p.key.startswith(PREFIX)]
        del model.metadata_props[:]
        for p in keep:
            model.metadata_props.add(key=p.key, value=p.value)
        for k, v in self.to_props().items():
            model.metadata_props.add(key=k, value=str(v))

    # -- reading (runtime, predict, bench) ---------------------------------------------------

    @classmethod
    def from_props(cls, props: Mapping[str, str], where: str = "model") -> ModelSpec:
        """Parse `metadata_props` (edgetraj.* keys; others are ignored). `where` names the
        file in the one-line errors: no edgetraj metadata, a required key missing, a value
        that does not parse."""
        raw = {k[len(PREFIX):]: v for k, v in props.items() if k.startswith(PREFIX)}
        if "kind" not in raw:
            raise EdgetrajError(f"{where}: no edgetraj metadata (not written by "
                                "`edgetraj export`)")
        values = parse_values(raw, where)
        kind = values["kind"]
        if kind not in KINDS:
            raise EdgetrajError(f"{where}: {PREFIX}kind is {kind!r}, not one of "
                                f"{', '.join(KINDS)} (exported by a newer edgetraj?)")
        for key in _REQUIRED:
            if key not in values:
                raise EdgetrajError(f"{where}: metadata lacks {PREFIX}{key} (re-export the "
                                    "model)")
        known = {f for f in cls.__dataclass_fields__ if f not in ("extra", "source")}
        spec = cls(**{k: v for k, v in values.items() if k in known},
                   extra={PREFIX + k: v for k, v in raw.items() if k not in known},
                   source=where)
        if len(spec.offsets_s) != spec.horizon:
            raise EdgetrajError(f"{where}: {PREFIX}offsets_s has {len(spec.offsets_s)} "
                                f"entries, horizon is {spec.horizon}")
        return spec

    @classmethod
    def from_path(cls, path: str | os.PathLike) -> ModelSpec:
        """The spec of an exported ONNX file (weights are not loaded)."""
        import onnx

        path = Path(path)
        if not path.is_file():
            raise EdgetrajError(f"{path}: model file not found")
        if path.stat().st_size == 0:
            raise EdgetrajError(f"{path}: empty file (0 bytes), not an ONNX model")
        try:
            model = onnx.load(str(path), load_external_data=False)
        except Exception as e:  # onnx raises DecodeError and friends for a damaged file
            raise EdgetrajError(f"{path}: not a readable ONNX file ({type(e).__name__})") \
                from None
        return cls.from_props({p.key: p.value for p in model.metadata_props}, str(path))

    @classmethod
    def from_session(cls, sess, where: str = "model",
                     missing_ok: bool = False) -> ModelSpec | None:
        """The spec of an onnxruntime.InferenceSession's model; with `missing_ok`, None for a
        model without edgetraj metadata (a foreign ONNX file the bench may still time)."""
        props = dict(sess.get_modelmeta().custom_metadata_map)
        if missing_ok and PREFIX + "kind" not in props:
            return None
        return cls.from_props(props, where)

    def typed_props(self) -> dict:
        """`edgetraj.<key>` -> typed value (the dict `read_metadata` has always returned)."""
        return parse_values({k[len(PREFIX):]: v for k, v in self.to_props().items()},
                            self.source or "model", prefixed=True)

    def check_io(self, inputs: list[str], outputs: list[str], where: str | None = None,
                 shapes: Mapping[str, list] | None = None) -> None:
        """The graph's input names (any order), output names (the spec's first, in order)
        and, given `shapes` (name -> the graph's input dims), its fixed input sizes must be
        the spec's."""
        where = where or self.source or "model"
        if set(inputs) != set(self.inputs):
            raise EdgetrajError(f"{where}: graph inputs {sorted(inputs)} do not match the "
                                f"metadata (expected {sorted(self.inputs)})")
        want = self.outputs
        if list(outputs[:len(want)]) != want:
            raise EdgetrajError(f"{where}: graph outputs {list(outputs)} do not match the "
                                f"metadata (expected {', '.join(want)} first)")
        for name, dims in (shapes or {}).items():
            spec = self.input_shapes.get(name, ())
            bad = len(dims) != len(spec) or any(
                isinstance(d, int) and isinstance(s, int) and d != s
                for d, s in zip(dims, spec, strict=False))
            if bad:
                shown = ", ".join("batch" if s == BATCH else "?" if s is None else str(s)
                                  for s in spec)
                raise EdgetrajError(f"{where}: input '{name}' has shape {list(dims)}, the "
                                    f"metadata says ({shown})")


def parse_values(raw: Mapping[str, str], where: str, prefixed: bool = False) -> dict:
    """Metadata strings keyed by their short names -> typed values: ints, dt and the camera
    offset as floats, odometry as bool, JSON decoded, offsets as a tuple (a list with
    `prefixed`, whose keys keep the `edgetraj.` prefix). A value that does not parse is a
    one-line EdgetrajError naming `where` and the key."""
    out: dict = {}
    for key, value in raw.items():
        try:
            if key in _INTS:
                v = int(value)
            elif key in _FLOATS:
                v = float(value)
            elif key == "odometry":
                v = value.strip().lower() == "true"
            elif key in _JSONS:
                v = json.loads(value)
                if key == "offsets_s" and not prefixed:
                    v = tuple(float(x) for x in v)
            else:
                v = value
        except (ValueError, TypeError):  # JSONDecodeError is a ValueError
            raise EdgetrajError(f"{where}: metadata {PREFIX}{key}: cannot parse "
                                f"{value[:80]!r}") from None
        out[PREFIX + key if prefixed else key] = v
    return out
