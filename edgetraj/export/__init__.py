"""Stage 3: a trained run to ONNX (FP32 and INT8) with parity checks and the accuracy gate.
Imports torch (the export side); what it writes is read by the torch-free runtime."""
