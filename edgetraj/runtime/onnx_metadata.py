"""The older names of the model contract, kept for code that imports them: the contract itself
(and the only parser of the edgetraj.* metadata) is `edgetraj.runtime.model_spec.ModelSpec`.
"""

from __future__ import annotations

import os

from edgetraj.runtime.model_spec import KINDS, LAYOUTS, PRECISIONS, PREFIX, UNITS, ModelSpec

__all__ = ["KINDS", "LAYOUTS", "PRECISIONS", "PREFIX", "UNITS", "build_metadata",
           "set_metadata", "read_metadata"]


def build_metadata(config: dict, kind: str, precision: str, feature_size: int,
                   version: str, mean, std, camera_ahead_m: float = 0.0) -> dict[str, str]:
    """The `metadata_props` strings of one exported file (`ModelSpec.for_export(...).to_props()`)."""
    return ModelSpec.for_export(config, kind, precision, feature_size, version, mean, std,
                                camera_ahead_m).to_props()


def set_metadata(model, props: dict[str, str]) -> None:
    """Replace an onnx.ModelProto's edgetraj.* metadata_props with `props` (in place)."""
    ModelSpec.from_props(props, "metadata").write_to(model)


def read_metadata(path: str | os.PathLike) -> dict:
    """`edgetraj.<key>` -> typed value of an exported file (`ModelSpec.from_path(path)`)."""
    return ModelSpec.from_path(path).typed_props()
