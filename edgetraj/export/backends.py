"""How an artefact becomes files, and how they are checked: one backend per file format and
runtime. The export table (artefacts.py) names a backend per row; the pipeline calls only
the methods below, so another target is one more class with the same methods, and the rows
that use it: the Ethos-U TFLite files are `tflite_backend.TfliteBackend`.
"""

from __future__ import annotations

import hashlib
from pathlib import Path


class OnnxBackend:
    """ONNX files run by ONNX Runtime: the TorchScript exporter, ORT's static + dynamic
    quantization (quantize.py), the ModelSpec in metadata_props, ORT's optimized graph."""

    suffix = ".onnx"
    precisions = ("fp32", "int8")
    audit_key = "optimized_graph"  # export.json's section for what `audit` returns

    def export(self, row, path: Path) -> None:
        """The row's torch module -> an FP32 file at `path`."""
        from edgetraj.export.torch_wrappers import torch_export

        torch_export(row.module, row.example, path, row.inputs, row.outputs,
                     dynamic_batch=row.dynamic_batch)

    def quantize(self, row, fp32: Path, int8: Path, feeds, work: Path, recipe: dict):
        """FP32 file -> INT8 file calibrated on `feeds`; returns the INT8 model."""
        from edgetraj.export import quantize

        return quantize.quantize_model(fp32, int8, feeds, work, **recipe)

    def finish(self, path: Path, spec, model=None) -> dict:
        """Write the spec into the file, validate it; its export.json "files" entry."""
        import onnx

        from edgetraj.export.quantize import node_counts

        model = model if model is not None else onnx.load(str(path))
        spec.write_to(model)
        onnx.save(model, str(path))
        onnx.checker.check_model(str(path), full_check=True)
        return {"kind": spec.kind, "precision": spec.precision, "bytes": path.stat().st_size,
                "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
                "nodes": node_counts(model)}

    def session(self, path: Path, threads: int):
        """A session as deployed: `.run(None, feeds)` -> outputs."""
        from edgetraj.runtime.session import make_session

        return make_session(path, threads)

    def audit(self, path: Path, work: Path, threads: int) -> dict:
        """What the runtime actually runs (graph optimisation ALL, as deployed); the entry's
        "warnings" say what defeats the INT8 file's purpose."""
        from edgetraj.export.quantize import check_optimized_graph

        return check_optimized_graph(path, work / f"opt.{path.name}", threads)


ONNX = OnnxBackend()
