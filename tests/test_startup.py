"""`edgetraj budget` counts without `import onnx` (edgetraj/budget/onnx_light.py: ml_dtypes'
import alone took 1.2 s), to the same figures, and onnx imported afterwards in the same
process still works (one set of protobuf classes, one C++ extension)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from edgetraj.budget import count_model

ROOT = Path(__file__).resolve().parents[1]

_LIGHT = """
import json, sys
from edgetraj.budget import count_model
counts = {p: [count_model(p).summary(), count_model(p).layers()] for p in sys.argv[1:]}
heavy = sorted(m for m in ("onnx", "ml_dtypes", "torch", "onnxruntime") if m in sys.modules)
import onnx  # afterwards: the full onnx works beside what the budget loaded
from edgetraj.budget import onnx_light
model = onnx.load(sys.argv[1])
onnx.checker.check_model(model)
onnx.shape_inference.infer_shapes(model)
same = onnx.ModelProto is onnx_light.ModelProto and onnx.onnx_cpp2py_export is onnx_light._C
print(json.dumps({"counts": counts, "heavy": heavy, "same_classes": same}))
"""


def _run_light(paths: list[Path]) -> dict:
    env = os.environ | {"PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-c", _LIGHT, *map(str, paths)], env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_budget_counts_without_importing_onnx_and_onnx_still_loads_after(exported_dir):
    models = sorted(exported_dir.glob("*.onnx"))
    assert len(models) >= 4  # window, encoder, temporal, step models; FP32 and INT8
    got = _run_light(models)
    assert got["heavy"] == [], got["heavy"]
    assert got["same_classes"] is True
    for path in models:  # this process imported onnx itself: its own helpers, exactly
        c = count_model(path)
        assert got["counts"][str(path)] == json.loads(json.dumps([c.summary(), c.layers()])), \
            path.name


@pytest.mark.parametrize("verb", [["--help"], ["budget", "--help"]])
def test_help_imports_no_heavy_module(verb):
    code = ("import sys; from edgetraj.cli import cli\n"
            f"try:\n    cli({verb!r}, prog_name='edgetraj')\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in ('onnx', 'ml_dtypes', 'torch', 'onnxruntime', 'cv2') "
            "if m in sys.modules), file=sys.stderr)")
    r = subprocess.run([sys.executable, "-c", code], env=os.environ | {"PYTHONPATH": str(ROOT)},
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stderr.strip().splitlines()[-1] == "[]"
