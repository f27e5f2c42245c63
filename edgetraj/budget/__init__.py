"""The budgeter: count the work of one inference of an ONNX model and say whether it fits a
device at a frame rate. Only onnx, numpy and the standard library: never torch.

    from edgetraj.budget import count_model, load_device, verdict
    count = count_model("export/model.int8.onnx", batch=1)
    result = verdict(count, load_device("ethos-u55-256"), fps=10)

Where things are: counter.py walks the graph, handlers.py holds one function per op type
(HANDLERS, register_handler), graph.py the node context a handler sees (Ctx), costs.py the
results (Cost, NodeCount, Count), memory.py weight bytes and peak activations, shapes.py
shape inference, load.py the safe loading, devices.py and verdict.py the judgement,
report.py the whole report and its text form.
"""

from edgetraj.budget.costs import CONVENTION, Cost, Count, NodeCount
from edgetraj.budget.counter import count_model
from edgetraj.budget.devices import DEFAULT_DEVICE, Device, load_device, shipped_devices
from edgetraj.budget.graph import Ctx
from edgetraj.budget.handlers import HANDLERS, Handler, register_handler
from edgetraj.budget.report import budget, format_budget
from edgetraj.budget.verdict import combine, verdict

__all__ = ["CONVENTION", "DEFAULT_DEVICE", "HANDLERS", "Cost", "Count", "Ctx", "Device",
           "Handler", "NodeCount", "budget", "combine", "count_model", "format_budget",
           "load_device", "register_handler", "shipped_devices", "verdict"]
