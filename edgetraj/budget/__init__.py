"""The budgeter: count the work of one inference of an ONNX model and say whether it fits a
device at a frame rate. Only onnx, numpy and the standard library: never torch.

    from edgetraj.budget import count_model, load_device, verdict
    count = count_model("export/model.int8.onnx", batch=1)
    result = verdict(count, load_device("ethos-u55-256"), fps=10)
"""

from edgetraj.budget.counter import CONVENTION, HANDLERS, Count, NodeCount, count_model
from edgetraj.budget.devices import DEFAULT_DEVICE, Device, load_device, shipped_devices
from edgetraj.budget.report import budget, format_report
from edgetraj.budget.verdict import combine, verdict

__all__ = ["CONVENTION", "DEFAULT_DEVICE", "HANDLERS", "Count", "Device", "NodeCount",
           "budget", "combine", "count_model", "format_report", "load_device",
           "shipped_devices", "verdict"]
