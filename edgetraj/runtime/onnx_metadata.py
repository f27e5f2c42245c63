"""What a consumer of an exported model needs to know, stored in the ONNX file itself.

Every file `edgetraj export` writes carries `metadata_props` (string key -> string value):
input layout and size, normalisation, n_past, horizon, time offsets, units, feature size,
odometry, the camera offset of the training frames, the edgetraj version and the run's
config. Structured values are JSON-encoded.

This module uses only `onnx` (never torch, never onnxruntime): the runtime reads the
metadata with it before it builds a session.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from edgetraj.errors import EdgetrajError

PREFIX = "edgetraj."
INT_KEYS = ("image_width", "image_height", "n_past", "horizon", "feature_size")
FLOAT_KEYS = ("dt", "camera_ahead_m")
BOOL_KEYS = ("odometry",)
JSON_KEYS = ("normalisation", "offsets_s", "config")
KINDS = ("window", "encoder", "temporal", "step")
PRECISIONS = ("fp32", "int8")
UNITS = "metres; ego frame at the last past frame: x forward, y left"
LAYOUTS = {
    "window": "NTHWC uint8 RGB",
    "encoder": "NHWC uint8 RGB",
    "temporal": "NTF float32 features",
    "step": "NHWC uint8 RGB frame (batch 1) + float32 LSTM state (layers, n-1, hidden)",
}


def build_metadata(config: dict, kind: str, precision: str, feature_size: int,
                   version: str, mean, std, camera_ahead_m: float = 0.0) -> dict[str, str]:
    """The `metadata_props` of one exported file, as strings (see docs/export.md)."""
    if kind not in KINDS or precision not in PRECISIONS:
        raise ValueError(f"kind {kind!r} / precision {precision!r}")
    d = config["data"]
    n, horizon, dt = int(d["n_past"]), int(d["horizon"]), float(d["dt"])
    props = {
        "version": version,
        "kind": kind,
        "precision": precision,
        "input_layout": LAYOUTS[kind],
        "image_width": str(int(d["image_width"])),
        "image_height": str(int(d["image_height"])),
        "normalisation": json.dumps({"mean": list(mean), "std": list(std),
                                     "input_scale": "1/255",
                                     "where": "folded into the stem conv"}),
        "n_past": str(n),
        "horizon": str(horizon),
        "dt": repr(dt),
        "offsets_s": json.dumps([round(dt * (k + 1), 9) for k in range(horizon)]),
        "units": UNITS,
        "odometry": "true" if config["model"].get("odometry") else "false",
        # where the BEV camera was in the frames it learnt from (edgetraj.data.camera; 0: the paper's)
        "camera_ahead_m": repr(float(camera_ahead_m)),
        "config": json.dumps(config, sort_keys=True),
    }
    if kind in ("encoder", "temporal", "step"):
        props["feature_size"] = str(int(feature_size))
    return {PREFIX + k: v for k, v in props.items()}


def set_metadata(model, props: dict[str, str]) -> None:
    """Replace the model's edgetraj.* metadata_props with `props` (in place)."""
    keep = [p for p in model.metadata_props if not p.key.startswith(PREFIX)]
    del model.metadata_props[:]
    for p in keep:
        model.metadata_props.add(key=p.key, value=p.value)
    for k, v in props.items():
        model.metadata_props.add(key=k, value=str(v))


def parse_metadata(raw: dict[str, str]) -> dict:
    """String props -> typed values (ints as int, dt as float, odometry as bool, JSON
    decoded). Keys keep their full `edgetraj.` names; other keys pass through as strings."""
    out: dict = {}
    for key, value in raw.items():
        short = key[len(PREFIX):] if key.startswith(PREFIX) else None
        try:
            if short in INT_KEYS:
                out[key] = int(value)
            elif short in FLOAT_KEYS:
                out[key] = float(value)
            elif short in BOOL_KEYS:
                out[key] = value.strip().lower() == "true"
            elif short in JSON_KEYS:
                out[key] = json.loads(value)
            else:
                out[key] = value
        except (ValueError, json.JSONDecodeError):
            raise EdgetrajError(f"metadata {key}: cannot parse {value[:80]!r}") from None
    return out


def read_metadata(path: str | os.PathLike) -> dict:
    """The parsed metadata of an exported ONNX file (weights are not loaded)."""
    import onnx

    path = Path(path)
    if not path.is_file():
        raise EdgetrajError(f"{path}: model file not found")
    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as e:  # onnx raises DecodeError and friends for a damaged file
        raise EdgetrajError(f"{path}: not a readable ONNX file ({type(e).__name__})") from None
    meta = parse_metadata({p.key: p.value for p in model.metadata_props})
    if PREFIX + "kind" not in meta:
        raise EdgetrajError(f"{path}: no edgetraj metadata (not written by `edgetraj export`)")
    return meta
