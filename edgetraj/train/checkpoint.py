"""A run's tensors on disk: safetensors files (never pickle) written atomically, and the
optimizer's state as tensors plus JSON-able scalars, so that a resumed run restores it
exactly (edgetraj.train.loop)."""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors.torch import load_file
from safetensors.torch import save as save_tensors

from edgetraj.atomic import write_bytes
from edgetraj.errors import EdgetrajError


def save_state_dict(sd: dict, path: Path) -> None:
    """Write tensors as safetensors, atomically. Serialised in memory and written by Python,
    so a full disk is an OSError naming `path` (safetensors' own writer raises a
    SafetensorError that names nothing) and the file gets the usual permissions."""
    data = save_tensors({k: v.contiguous() for k, v in sd.items()})
    write_bytes(path, data)


def load_tensors(path: Path, what: str = "") -> dict:
    """A safetensors file, or one line saying it is missing or damaged (`what`: why it was
    needed, appended)."""
    then = f"; {what}" if what else ""
    if not path.is_file():
        raise EdgetrajError(f"{path}: missing{then}")
    try:
        return load_file(str(path))
    except Exception as e:  # safetensors raises its own error types for corrupt files
        raise EdgetrajError(f"{path}: corrupt checkpoint, truncated or damaged "
                            f"({str(e).splitlines()[0]}){then}") from None


def optimizer_to_tensors(opt: torch.optim.Optimizer) -> tuple[dict, dict]:
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"{pid}.{k}"] = v
            else:
                scalars[f"{pid}.{k}"] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def optimizer_from_tensors(opt, tensors: dict, meta: dict) -> None:
    state: dict = {}
    for key, v in tensors.items():
        pid, k = key.split(".", 1)
        state.setdefault(int(pid), {})[k] = v
    for key, v in meta["scalars"].items():
        pid, k = key.split(".", 1)
        state.setdefault(int(pid), {})[k] = v
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
