"""The torch-free deployment runtime: ONNX Runtime sessions (`session.make_session`) and the
streaming predictor. Nothing here may import torch."""
