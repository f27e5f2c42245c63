"""What the figures were measured on: CPU model and flags, cores, versions, load."""

from __future__ import annotations

import importlib.metadata
import os
import platform

import numpy as np

CPU_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_tile",
             "amx_int8", "amx_bf16")


def cpu_info() -> dict:
    model, flags = platform.processor() or "unknown", set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, val = line.partition(":")
                key = key.strip()
                if key == "model name":
                    model = val.strip()
                elif key == "flags":
                    flags = set(val.split())
                    break
    except OSError:
        pass
    return {"model": model, "flags": {k: k in flags for k in CPU_FLAGS}}


def _version(dist: str) -> str | None:
    try:  # metadata only: never imports the package (torch must stay out of this process)
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def environment(cores: list[int], threads: int) -> dict:
    import onnxruntime as ort

    return {
        "cpu": cpu_info(), "machine_cores": os.cpu_count(), "cores_used": cores,
        "threads": threads, "python": platform.python_version(),
        "platform": platform.platform(), "onnxruntime": ort.__version__,
        "numpy": np.__version__, "torch": _version("torch"), "openvino": _version("openvino"),
        "edgetraj": _version("edgetraj"),
        # other work on the machine shows here: figures under load are noisier and slower
        "load_average_1m": round(os.getloadavg()[0], 2),
        "thread_env": {k: os.environ[k] for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS",
                                                  "OMP_WAIT_POLICY")
                       if k in os.environ},
    }
