"""The one place where ONNX Runtime session options are chosen.

Export (parity and the optimized-graph check), `edgetraj bench` and the Predictor all build
their sessions here, so what is measured is what is deployed. The settings follow the export
issue's measurements on a 2-core Xeon:
- intra-op threads = `threads` (2 threads were 1.4-1.8x faster than 1), inter-op 1,
  sequential execution: the models are one chain of ops, parallel execution only adds
  scheduling;
- graph optimisation level ALL: BASIC does not fuse Q/DQ pairs into int8 kernels and
  EXTENDED keeps convs NCHW;
- thread spinning is a parameter. Spinning workers pick up the next op at once (a lone window
  session: ~1.8 ms vs ~3.2 ms without, quiet machine), but a pool that keeps spinning after
  `run()` returns steals the cores from the next session (two sessions back to back, as in
  streaming: p90 4.7 ms vs 1.0 ms in the export issue). So with spinning on we also set
  `session.force_spinning_stop`: the pool spins during a run and stops the moment it returns
  (idle between frames on a device, and no starving of the next session). The Predictor
  and `edgetraj bench` nevertheless default to spinning off: on a machine where anything
  else runs, a preempted spinning worker stalls the op it holds (p90 ~3x longer, and at load
  5 even the INT8 window's p50 0.85-1.82 ms vs 0.94-0.98 ms off; docs/bench.md).
"""

from __future__ import annotations

import os

import numpy as np

from edgetraj.errors import EdgetrajError, first_line

OPTIMIZATION_LEVELS = ("disable", "basic", "extended", "layout", "all")


def session_options(threads: int = 2, spinning: bool = True, optimization: str = "all",
                    optimized_model_path: str | os.PathLike | None = None):
    """The `onnxruntime.SessionOptions` that `make_session` uses (exposed for reporting)."""
    import onnxruntime as ort

    if not isinstance(threads, int) or isinstance(threads, bool) or threads < 1:
        raise EdgetrajError(f"threads: must be a whole number >= 1, got {threads!r}")
    levels = {
        "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
        "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
        "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    }
    if hasattr(ort.GraphOptimizationLevel, "ORT_ENABLE_LAYOUT"):
        levels["layout"] = ort.GraphOptimizationLevel.ORT_ENABLE_LAYOUT
    if optimization not in levels:
        raise EdgetrajError(
            f"optimization: unknown level {optimization!r} (one of {', '.join(levels)})")
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = levels[optimization]
    so.log_severity_level = 3  # warnings about unused initializers etc. are noise for users
    flag = "1" if spinning else "0"
    so.add_session_config_entry("session.intra_op.allow_spinning", flag)
    so.add_session_config_entry("session.inter_op.allow_spinning", flag)
    if spinning:
        so.add_session_config_entry("session.force_spinning_stop", "1")
    if optimized_model_path is not None:
        so.optimized_model_filepath = str(optimized_model_path)
    return so


def make_session(path: str | os.PathLike, threads: int = 2, spinning: bool = True,
                 optimization: str = "all", optimized_model_path: str | os.PathLike | None = None):
    """An `onnxruntime.InferenceSession` on the CPU EP with edgetraj's settings.

    A missing or unreadable model is a user mistake: one-line EdgetrajError naming the file.
    """
    import onnxruntime as ort

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise EdgetrajError(f"{path}: model file not found")
    if os.path.getsize(path) == 0:  # ORT loads 0 bytes as an empty graph without complaint
        raise EdgetrajError(f"{path}: empty file (0 bytes), not an ONNX model")
    so = session_options(threads, spinning, optimization, optimized_model_path)
    try:
        return ort.InferenceSession(path, sess_options=so, providers=["CPUExecutionProvider"])
    except Exception as e:  # ORT raises its own Fail/InvalidGraph/... types
        first = first_line(e)
        raise EdgetrajError(f"{path}: cannot load ONNX model: {first[:300]}") from e


def describe_options(threads: int = 2, spinning: bool = True, optimization: str = "all") -> dict:
    """The settings as plain values, for benchmark and export reports."""
    return {"intra_op_threads": threads, "inter_op_threads": 1, "execution_mode": "sequential",
            "graph_optimization": optimization, "allow_spinning": bool(spinning),
            "force_spinning_stop": bool(spinning),
            "providers": ["CPUExecutionProvider"]}


class BoundSession:
    """ORT's IO binding on preallocated buffers: each input bound once to a numpy buffer
    that new data is copied into (as a camera driver would write into it), each output to a
    preallocated array where its shape is known, so a run allocates nothing. `run(feed)`
    returns the outputs in graph order (the bound arrays: copy what you keep). The bench's
    ORT step runner and the Predictor run through it (docs/bench.md, "ORT at its best")."""

    def __init__(self, sess, first_feed: dict[str, np.ndarray], batch: int):
        self.sess, self.binding = sess, sess.io_binding()
        self.inputs = {k: np.zeros_like(v) for k, v in first_feed.items()}
        for k, buf in self.inputs.items():
            self.binding.bind_cpu_input(k, buf)
        self.outputs: dict[str, np.ndarray | None] = {}
        for out in sess.get_outputs():
            shape = [batch if k == 0 and not isinstance(d, int) else d
                     for k, d in enumerate(out.shape)]
            if out.type == "tensor(float)" and all(isinstance(d, int) and d > 0 for d in shape):
                arr = np.zeros(shape, np.float32)
                self.binding.bind_output(out.name, "cpu", 0, np.float32, arr.shape,
                                         arr.ctypes.data)
                self.outputs[out.name] = arr
            else:  # shape unknown before the run: ORT allocates it
                self.binding.bind_output(out.name, "cpu")
                self.outputs[out.name] = None

    def run(self, feed: dict[str, np.ndarray]) -> list[np.ndarray]:
        for k, v in feed.items():
            np.copyto(self.inputs[k], v)
        self.sess.run_with_iobinding(self.binding)
        if all(v is not None for v in self.outputs.values()):
            return list(self.outputs.values())
        return self.binding.copy_outputs_to_cpu()
