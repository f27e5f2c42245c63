"""The budgeter: count the work of one inference of an ONNX model and say whether it fits a
device at a frame rate. Only onnx, numpy and the standard library: never torch."""

from edgetraj.budget.counter import CONVENTION, HANDLERS, Count, NodeCount, count_model

__all__ = ["CONVENTION", "HANDLERS", "Count", "NodeCount", "count_model"]
