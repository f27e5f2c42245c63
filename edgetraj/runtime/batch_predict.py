"""Predictions of an exported window model over many windows at once (evaluation, ablation):
the batch counterpart of the streaming Predictor, on the same ONNX Runtime session."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def onnx_predict(model_path: Path, ds, w, batch: int = 64) -> np.ndarray:
    """(N, H, 2) predictions of an exported window model through ONNX Runtime."""
    from edgetraj.runtime.model_spec import ModelSpec
    from edgetraj.runtime.session import make_session

    sess = make_session(str(model_path))
    names = {i.name for i in sess.get_inputs()}
    spec = ModelSpec.from_session(sess, str(model_path), missing_ok=True)
    stem_frames = 1 if spec is None else spec.stem_frames  # the pair stem: n + 1 frames
    out = []
    for s in range(0, len(w), batch):
        idx = np.arange(s, min(s + batch, len(w)))
        feeds = {"frames": ds.frames[ds.window_rows(w, idx, stem_frames)]}
        if "odometry" in names:
            feeds["odometry"] = w.odometry[idx]
        out.append(sess.run(["trajectory"], feeds)[0])
    return np.concatenate(out).reshape(len(w), -1, 2) if out else np.zeros((0, 1, 2))
