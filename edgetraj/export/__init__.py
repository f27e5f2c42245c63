"""Stage 3: a trained run to ONNX (FP32 and INT8) with parity checks and the accuracy gate.
Imports torch (the export side); what it writes is read by the torch-free runtime through
`edgetraj.runtime.model_spec.ModelSpec`.

pipeline.export_run runs the table of artefacts.py (one row per file pair) through each
row's backend (backends.py); torch_wrappers.py holds the exported torch modules,
onnx_passes.py the exact graph rewrites, quantize.py the INT8 recipe (docs/export.md)."""
