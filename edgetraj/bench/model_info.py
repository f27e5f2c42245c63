"""What bench reads from a model besides its graph: the edgetraj metadata (keys named by the
model contract, edgetraj/runtime/model_spec.py) and the concrete shape of an input. The one
place in bench that does."""

from __future__ import annotations

from collections.abc import Sequence

from edgetraj.errors import EdgetrajError
from edgetraj.runtime.model_spec import PREFIX

# an image input's dims after the batch: metadata keys where they may be symbolic, else sizes
FRAME_DIMS = (PREFIX + "image_height", PREFIX + "image_width", 3)
WINDOW_DIMS = (PREFIX + "n_past", *FRAME_DIMS)


def metadata(sess) -> dict:
    """The export's custom metadata (edgetraj.kind, .precision, .n_past, ...), or {}. Read
    as raw strings, not through ModelSpec: bench also times foreign or partly annotated
    graphs, whose missing keys it fills from the graph's own shapes."""
    try:
        return dict(sess.get_modelmeta().custom_metadata_map)
    except Exception:
        return {}


def meta_int(meta: dict, key: str) -> int | None:
    try:
        return int(meta[key])
    except (KeyError, ValueError, TypeError):
        return None


def input_shape(path, inp, meta: dict, batch: int,
                dims: Sequence[str | int | None]) -> tuple[int, ...]:
    """Concrete dims of ORT input `inp`: dim 0 is `batch`, dim k+1 comes from `dims[k]`, a
    metadata key, a size, or None (must be fixed in the model). Dims the model fixes are
    kept; one that disagrees with what was asked for is an error."""
    want = [batch] + [meta_int(meta, d) if isinstance(d, str) else d for d in dims]
    keys = ["batch"] + [d if isinstance(d, str) else None for d in dims]
    out = []
    for k, d in enumerate(inp.shape):
        w = want[k] if k < len(want) else None
        if isinstance(d, int) and d > 0:
            if w is not None and d != w:
                raise EdgetrajError(f"{path}: input '{inp.name}' has its batch fixed at {d}; "
                                    f"use --batch {d}" if k == 0 else
                                    f"{path}: input '{inp.name}' dim {k} is {d}, expected {w} "
                                    f"(channels-last {list(inp.shape)} vs metadata/--batch)")
            out.append(d)
        elif w is not None:
            out.append(w)
        else:
            key = keys[k] if k < len(keys) else None
            raise EdgetrajError(f"{path}: input '{inp.name}' dim {k} is symbolic ({d}) and "
                                f"the model has no {key or 'metadata'} to fix it")
    return tuple(out)
