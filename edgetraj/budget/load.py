"""Load an untrusted ONNX file for counting: bounded, validated, weights left on disk.

The model file is data from anyone, so before anything is parsed:
- its size is checked against a bound (`max_bytes`) before it is read;
- a file that does not parse as an ONNX model is refused with one line, saying what it looks
  like from its first bytes (a pickle, a zip archive, NumPy, safetensors, text); pickles are
  never unpickled, protobuf parsing runs no code;
- after parsing, the structure is checked (opset, graph, every node input defined before use,
  every graph output produced), which catches truncated files that still parse;
- external-data locations must stay inside the model's folder (the path-traversal class of
  CVE-2024-27318): absolute paths, `..` and symlinks that leave the folder are refused, and
  each referenced byte range must exist in its file.

Counting needs only the shapes of the weights, never their values, so external data is not
read, except for small tensors (shape constants) that shape inference needs.
"""

from __future__ import annotations

import os
from pathlib import Path, PureWindowsPath

from edgetraj.budget import onnx_light as onnx  # not `import onnx`: start-up (onnx_light)
from edgetraj.budget.onnx_light import TensorProto
from edgetraj.errors import EdgetrajError

DEFAULT_MAX_BYTES = 2 * 1024**3  # protobuf cannot hold more than 2 GiB in one message anyway
SMALL_EXTERNAL_BYTES = 64 * 1024  # external tensors up to this size are read (shape constants)


def _sniff(path: Path, head: bytes) -> str | None:
    """What a non-ONNX file looks like, from its first bytes (None: could be ONNX)."""
    if not head:
        return "an empty file"
    if head[:1] == b"\x80" and len(head) > 1 and head[1] in (2, 3, 4, 5):
        return "a Python pickle (refused: unpickling runs code)"
    if head.startswith(b"PK\x03\x04"):
        return "a zip archive (a torch checkpoint?)"
    if head.startswith(b"\x93NUMPY"):
        return "a NumPy .npy file"
    if len(head) >= 9 and head[8:9] == b"{" and int.from_bytes(head[:8], "little") < 10**8:
        return "a safetensors file"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return None
    if text and all(c.isprintable() or c in "\r\n\t" for c in text):
        return "a text file"
    return None


def load_model(path: str | os.PathLike, max_bytes: int = DEFAULT_MAX_BYTES) -> onnx.ModelProto:
    """Parse and validate `path`; the returned model has no external data loaded (except
    small tensors), only `external_bytes` checked."""
    path = Path(path)
    if not path.exists():
        raise EdgetrajError(f"{path}: no such file")
    if not path.is_file():
        raise EdgetrajError(f"{path}: not a file")
    size = path.stat().st_size
    if size > max_bytes:
        raise EdgetrajError(f"{path}: {size} bytes is more than the {max_bytes}-byte bound "
                            "(--max-bytes)")
    with open(path, "rb") as f:
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:  # grew while we looked
        raise EdgetrajError(f"{path}: more than the {max_bytes}-byte bound (--max-bytes)")
    # Parsing protobuf runs no code whatever the bytes are; the sniff only explains a failure.
    looks = _sniff(path, data[:64])
    try:
        model = onnx.ModelProto.FromString(data)
    except Exception:  # protobuf's DecodeError and friends
        what = f": looks like {looks}" if looks else " (truncated or corrupt)"
        raise EdgetrajError(f"{path}: not an ONNX model{what}") from None
    if not model.HasField("graph") or model.ir_version < 3 or not model.opset_import \
            or not model.graph.node:
        what = f": looks like {looks}" if looks else ": no graph, opset or ir_version"
        raise EdgetrajError(f"{path}: not an ONNX model{what}")
    _check_structure(path, model.graph)
    _check_external_data(path, model)
    _densify_sparse_initializers(path, model.graph, max_bytes)
    return model


def _check_structure(path: Path, graph: onnx.GraphProto) -> None:
    defined = {i.name for i in graph.input} | {t.name for t in graph.initializer}
    defined |= {t.values.name for t in graph.sparse_initializer}  # named by their values
    for node in graph.node:
        for name in node.input:
            if name and name not in defined:
                raise EdgetrajError(
                    f"{path}: node {node.name or node.op_type!r} ({node.op_type}): input "
                    f"{name!r} is used before it is defined (truncated, corrupt, or not in "
                    "topological order)")
        defined.update(o for o in node.output if o)
    for out in graph.output:
        if out.name not in defined:
            raise EdgetrajError(f"{path}: graph output {out.name!r} is never produced "
                                "(truncated or corrupt)")


def _all_tensors(model: onnx.ModelProto):
    """Every TensorProto that can carry external data, wherever it sits: initializers,
    sparse initializers (values and indices), and attribute tensors, sparse tensors and
    graphs (control-flow bodies: If, Loop, Scan) of every node, in subgraphs and local
    functions too. Fields are read whatever the attribute's declared type says: a file
    can fill a field its type does not name, and a runtime may still read it."""
    def sparse(sp):
        yield sp.values
        yield sp.indices

    def nodes(node_list):
        for node in node_list:
            for a in node.attribute:
                if a.HasField("t"):
                    yield a.t
                yield from a.tensors
                if a.HasField("sparse_tensor"):
                    yield from sparse(a.sparse_tensor)
                for sp in a.sparse_tensors:
                    yield from sparse(sp)
                if a.HasField("g"):
                    yield from graph(a.g)
                for sub in a.graphs:
                    yield from graph(sub)

    def graph(g):
        yield from g.initializer
        for sp in g.sparse_initializer:
            yield from sparse(sp)
        yield from nodes(g.node)

    yield from graph(model.graph)
    for f in model.functions:
        yield from nodes(f.node)
    for info in model.training_info:
        yield from graph(info.initialization)
        yield from graph(info.algorithm)


def _densify_sparse_initializers(path: Path, graph: onnx.GraphProto, max_bytes: int) -> None:
    """Sparse initializers as the dense tensors a runtime makes of them (ONNX Runtime
    densifies them when it loads the model): what its ops compute on and what it holds."""
    if not graph.sparse_initializer:
        return
    import numpy as np

    from edgetraj.budget.onnx_light import numpy_helper

    for sp in graph.sparse_initializer:
        name, dims = sp.values.name, [int(d) for d in sp.dims]
        try:
            values = numpy_helper.to_array(sp.values).reshape(-1)
            indices = numpy_helper.to_array(sp.indices).astype(np.int64)
        except Exception as e:  # onnx raises several types for a malformed tensor
            raise EdgetrajError(f"{path}: sparse initializer {name!r}: unreadable "
                                f"({str(e).splitlines()[0] if str(e) else type(e).__name__})"
                                ) from None
        size = int(np.prod(dims)) if dims else 1
        if min(dims, default=1) < 0 or size * values.itemsize > max_bytes:
            raise EdgetrajError(f"{path}: sparse initializer {name!r}: dense shape {dims} is "
                                f"more than the {max_bytes}-byte bound (--max-bytes)")
        if indices.ndim == 2:  # (NNZ, rank) coordinates -> flat indices
            indices = np.ravel_multi_index(tuple(indices.T), dims) if len(indices) else \
                indices.reshape(-1)
        indices = indices.reshape(-1)
        if len(indices) != len(values) or (len(indices) and (indices.min() < 0
                                                              or indices.max() >= size)):
            raise EdgetrajError(f"{path}: sparse initializer {name!r}: indices do not fit its "
                                f"{len(values)} values and shape {dims}")
        dense = np.zeros(size, values.dtype)
        dense[indices] = values
        graph.initializer.append(numpy_helper.from_array(dense.reshape(dims), name))
    del graph.sparse_initializer[:]


def _check_external_data(path: Path, model: onnx.ModelProto) -> None:
    base = path.parent.resolve()
    for t in _all_tensors(model):
        if t.data_location == TensorProto.EXTERNAL:
            _check_external_tensor(path, base, t, load=False)
    # the main graph's sparse initializers are densified, for which their values are read
    for sp in model.graph.sparse_initializer:
        for t in (sp.values, sp.indices):
            if t.data_location == TensorProto.EXTERNAL:
                _check_external_tensor(path, base, t, load=True)


def _check_external_tensor(path: Path, base: Path, t: TensorProto, load: bool) -> None:
    """Refuse an external-data reference that leaves the model's folder or its file; read
    the bytes in when `load` or when they are small (shape constants)."""
    info = {e.key: e.value for e in t.external_data}
    where = f"{path}: tensor {t.name!r}: external data"
    loc = info.get("location", "")
    if not loc:
        raise EdgetrajError(f"{where} has no location")
    if os.path.isabs(loc) or PureWindowsPath(loc).drive or loc.startswith(("/", "\\")):
        raise EdgetrajError(f"{where} location {loc!r} is absolute (refused)")
    target = (base / loc).resolve()
    if target != base and base not in target.parents:
        raise EdgetrajError(f"{where} location {loc!r} points outside the model's folder "
                            "(refused: path traversal)")
    if not target.is_file():
        raise EdgetrajError(f"{where} file {loc!r} is missing")
    try:
        offset = int(info.get("offset", 0))
        length = int(info["length"]) if "length" in info else None
    except ValueError:
        raise EdgetrajError(f"{where}: offset/length are not integers") from None
    file_size = target.stat().st_size
    if length is None:
        length = file_size - offset
    if offset < 0 or length < 0 or offset + length > file_size:
        raise EdgetrajError(f"{where} range {offset}+{length} is beyond the end of "
                            f"{loc!r} ({file_size} bytes; truncated?)")
    if length <= SMALL_EXTERNAL_BYTES or load:
        with open(target, "rb") as f:
            f.seek(offset)
            t.raw_data = f.read(length)
        del t.external_data[:]
        t.data_location = TensorProto.DEFAULT
