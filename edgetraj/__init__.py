"""edgetraj: short-term ego-trajectory prediction from BEV frames, trained in PyTorch and
shipped as an INT8 ONNX model to a <1 TOPS device.

Importing this package never imports torch: the deployment image ships without it.
"""

__version__ = "0.1.0"

from edgetraj.data.recording import Recording, load_recording  # noqa: E402
from edgetraj.errors import EdgetrajError  # noqa: E402

__all__ = ["__version__", "EdgetrajError", "Recording", "load_recording", "Predictor"]


def __getattr__(name):
    # The Predictor pulls in onnxruntime; load it only when asked for.
    if name == "Predictor":
        from edgetraj.runtime.predictor import Predictor

        return Predictor
    raise AttributeError(f"module 'edgetraj' has no attribute {name!r}")
