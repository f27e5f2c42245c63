"""`edgetraj bench`: latency of ONNX models on pinned CPU cores, measured side by side.

How it measures (and why):
- the process is pinned to the first `threads` allowed cores and every runtime gets that many
  intra-op threads, so figures mean "on N cores of this machine", not "on whatever was free";
- the models run interleaved, round by round (A B C A B C ...), so drift on a shared machine
  (turbo, a neighbour's job, thermal) hits all of them alike; besides the p50 ratio we report
  the median of the per-round ratios, which is what CI judges;
- every model of a round gets the same input (real windows of a recording with `data`, else
  a small pool of fixed-seed tensors of the declared shape: latency does not depend on the
  pixel values, but cycling a pool keeps caches honest);
- the garbage collector is paused while timing (collections run between chunks instead) so a
  GC pass does not land in one model's sample;
- current RSS is sampled between chunks: a soak run (`--runs 100000`) shows whether memory
  grows after warm-up.

Never imports torch (the eager baseline is an `extra` runner from train/torch_bench.py);
OpenVINO only when asked for.
"""

from __future__ import annotations

import gc
import importlib.metadata
import os
import platform
import resource
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edgetraj.errors import EdgetrajError

CPU_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_tile",
             "amx_int8", "amx_bf16")
POOL_SIZE = 8  # distinct fixed-seed inputs cycled when no recording is given
OPENVINO_SETTLE_S = 0.001  # untimed pause after each OpenVINO run (see openvino_runner)
SEED = 0


@dataclass
class Runner:
    """One thing to time: `step(i)` runs it once on input number i of the shared pool."""

    name: str
    kind: str  # onnxruntime | streaming | torch | openvino
    step: Callable[[int], object]
    info: dict = field(default_factory=dict)
    settle_s: float = 0.0  # untimed pause after each step (see openvino_runner)


# --------------------------------------------------------------------------- statistics


def latency_stats(times_ns: Sequence[float] | np.ndarray, batch: int = 1) -> dict:
    """Per-run latencies (ns) -> p50/p90/p99/mean/std/min/max in ms, runs, samples per second."""
    t = np.asarray(times_ns, dtype=np.float64) / 1e6
    if t.size == 0:
        raise EdgetrajError("runs: no timed runs to summarise")
    mean = float(t.mean())
    return {
        "p50_ms": float(np.percentile(t, 50)), "p90_ms": float(np.percentile(t, 90)),
        "p99_ms": float(np.percentile(t, 99)), "mean_ms": mean, "std_ms": float(t.std()),
        "min_ms": float(t.min()), "max_ms": float(t.max()), "runs": int(t.size),
        "throughput_per_s": batch * 1000.0 / mean if mean > 0 else float("inf"),
    }


def per_round_ratio_median(times: np.ndarray, j: int, ref: int = 0) -> float:
    """Median over rounds of times[r, j] / times[r, ref]: robust to drift and outliers."""
    return float(np.median(times[:, j] / times[:, ref]))


# --------------------------------------------------------------------------- the loop


def current_rss_mb() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def interleave(runners: Sequence[Runner], warmup: int, runs: int, pool_size: int,
               progress: bool = False) -> tuple[np.ndarray, dict]:
    """Run every runner once per round, in order, for `warmup` untimed then `runs` timed
    rounds. Returns (times_ns of shape (runs, len(runners)), memory figures)."""
    total = warmup + runs
    # np.full writes every page now: a lazily mapped np.zeros would grow RSS as it fills
    # (0.8 MB per 100k runs) and look like a leak in the soak figures.
    times = np.full((runs, len(runners)), np.nan, dtype=np.float64)
    chunk = max(1, min(1000, total // 25))  # ~25 progress updates, GC passes, RSS samples
    bar = _progress_bar(total, progress)
    samples: list[float] = []
    rss_after_warmup = None
    clock = time.perf_counter_ns
    gc_was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        r = 0
        while r < total:
            end = min(total, r + chunk, warmup if r < warmup else total)
            for k in range(r, end):
                i = k % pool_size
                row = k - warmup
                for j, runner in enumerate(runners):
                    t0 = clock()
                    runner.step(i)
                    t1 = clock()
                    if row >= 0:
                        times[row, j] = t1 - t0
                    if runner.settle_s:
                        time.sleep(runner.settle_s)
            gc.collect(1)  # young generations only: a full pass costs ~0.1 s with torch loaded
            if end == warmup:
                rss_after_warmup = current_rss_mb()
            elif end > warmup:
                samples.append(current_rss_mb())
            if bar is not None:
                bar.update(end - r)
            r = end
    finally:
        if gc_was_enabled:
            gc.enable()
        if bar is not None:
            bar.close()
    if rss_after_warmup is None:  # warmup == 0
        rss_after_warmup = samples[0] if samples else current_rss_mb()
    end_rss = samples[-1] if samples else current_rss_mb()
    memory = {
        "peak_rss_mb": round(max([peak_rss_mb(), rss_after_warmup] + samples), 1),
        "rss_after_warmup_mb": round(rss_after_warmup, 1),
        "rss_end_mb": round(end_rss, 1),
        "rss_max_after_warmup_mb": round(max(samples + [rss_after_warmup]), 1),
        "rss_growth_after_warmup_mb": round(end_rss - rss_after_warmup, 1),
        "rss_samples": len(samples),
        # a one-off step early on (an allocator arena) is not a leak; growth in the second half is
        "rss_growth_second_half_mb": round(end_rss - samples[len(samples) // 2], 2) if samples
        else 0.0,
        # up to 20 evenly spaced samples: growth that keeps climbing is a leak, a step is not
        "rss_trace_mb": [round(samples[int(k)], 2) for k in
                         np.linspace(0, len(samples) - 1, min(20, len(samples)))] if samples
        else [],
    }
    return times, memory


def _progress_bar(total: int, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is in the train extra; the runtime image may lack it
        return None
    return tqdm(total=total, desc="bench", unit="round", file=sys.stderr, leave=False,
                mininterval=1.0)


# --------------------------------------------------------------------------- inputs


def _ort_type(t: str) -> np.dtype | None:
    return {"tensor(uint8)": np.uint8, "tensor(float)": np.float32}.get(t)


def _metadata(sess) -> dict:
    try:
        return dict(sess.get_modelmeta().custom_metadata_map)
    except Exception:
        return {}


def _meta_int(meta: dict, key: str) -> int | None:
    try:
        return int(meta[key])
    except (KeyError, ValueError, TypeError):
        return None


def _resolve(path, inp, want: list, meta_keys: list) -> tuple[int, ...]:
    """Concrete dims of an input: fixed dims kept (a mismatch with `want` is an error),
    symbolic ones taken from `want` or the named metadata key."""
    dims = []
    for k, d in enumerate(inp.shape):
        w = want[k] if k < len(want) else None
        if isinstance(d, int) and d > 0:
            if w is not None and d != w:
                raise EdgetrajError(f"{path}: input '{inp.name}' has its batch fixed at {d}; "
                                    f"use --batch {d}" if k == 0 else
                                    f"{path}: input '{inp.name}' dim {k} is {d}, expected {w} "
                                    f"(channels-last {list(inp.shape)} vs metadata/--batch)")
            dims.append(d)
        elif w is not None:
            dims.append(w)
        else:
            key = meta_keys[k] if k < len(meta_keys) else None
            raise EdgetrajError(f"{path}: input '{inp.name}' dim {k} is symbolic ({d}) and "
                                f"the model has no {key or 'metadata'} to fix it")
    return tuple(dims)


def _image_input(path, sess, rank: int, what: str):
    imgs = [i for i in sess.get_inputs() if i.type == "tensor(uint8)"]
    if len(imgs) != 1 or len(imgs[0].shape) != rank:
        got = ", ".join(f"'{i.name}' {i.type} rank {len(i.shape)}" for i in sess.get_inputs())
        raise EdgetrajError(f"{path}: not {what} (inputs: {got})")
    return imgs[0]


def _meta_dims(meta: dict, *keys: str) -> list:
    return [_meta_int(meta, k) for k in keys]


class InputPool:
    """Fixed-seed (or recording) inputs shared by all runners, keyed by shape."""

    def __init__(self, batch: int, data: str | os.PathLike | None = None):
        self.batch, self.data = batch, data
        self._frames: dict[tuple[int, int], np.ndarray] = {}
        self._cache: dict[tuple, list[np.ndarray]] = {}
        self.size = POOL_SIZE

    def _recording_frames(self, h: int, w: int) -> np.ndarray:
        if (h, w) not in self._frames:
            from edgetraj.data.frames import load_frames
            from edgetraj.data.recording import load_recording

            rec = load_recording(self.data)
            self._frames[(h, w)] = load_frames(rec, w, h)
        return self._frames[(h, w)]

    def windows(self, shape: tuple[int, ...]) -> list[np.ndarray]:
        """uint8 (B, n, H, W, 3) batches: consecutive windows of the recording, or noise."""
        key = ("win", shape)
        if key not in self._cache:
            b, n, h, w, _ = shape
            if self.data is None:
                rng = np.random.default_rng(SEED)
                self._cache[key] = [rng.integers(0, 256, shape, dtype=np.uint8)
                                    for _ in range(self.size)]
            else:
                f = self._recording_frames(h, w)
                if len(f) < n:
                    raise EdgetrajError(f"{self.data}: {len(f)} frames, fewer than the "
                                        f"model's window of {n}")
                n_starts = len(f) - n + 1  # batch k holds windows k*b ... k*b+b-1 (wrapping)
                self._cache[key] = [
                    np.ascontiguousarray(np.stack([f[s:s + n] for s in
                                                   (np.arange(b) + k * b) % n_starts]))
                    for k in range(self.size)]
        return self._cache[key]

    def frames(self, shape: tuple[int, ...]) -> list[np.ndarray]:
        """uint8 (B, H, W, 3) single frames: consecutive frames of the recording, or noise."""
        key = ("frame", shape)
        if key not in self._cache:
            b, h, w, _ = shape
            if self.data is None:
                rng = np.random.default_rng(SEED + 1)
                self._cache[key] = [rng.integers(0, 256, shape, dtype=np.uint8)
                                    for _ in range(self.size)]
            else:
                f = self._recording_frames(h, w)
                self._cache[key] = [np.ascontiguousarray(f[(np.arange(b) + k * b) % len(f)])
                                    for k in range(self.size)]
        return self._cache[key]

    def floats(self, shape: tuple[int, ...], salt: int) -> list[np.ndarray]:
        """float32 side inputs (odometry, cached features): fixed-seed, small values. Their
        values do not change the cost of an LSTM or a linear layer."""
        key = ("float", shape, salt)
        if key not in self._cache:
            rng = np.random.default_rng(SEED + 100 + salt)
            self._cache[key] = [rng.normal(0, 1, shape).astype(np.float32)
                                for _ in range(self.size)]
        return self._cache[key]


def _float_feeds(path, sess, skip: set, batch: int, n: int, pool: InputPool) -> dict:
    feeds = {}
    for k, inp in enumerate(sess.get_inputs()):
        if inp.name in skip:
            continue
        if _ort_type(inp.type) is not np.float32:
            raise EdgetrajError(f"{path}: input '{inp.name}' has type {inp.type}; only a uint8 "
                                f"image input and float32 side inputs are supported")
        want = [batch, n] + [None] * (len(inp.shape) - 2)
        feeds[inp.name] = pool.floats(_resolve(path, inp, want, []), k)
    return feeds


# --------------------------------------------------------------------------- runners


def _window_feeds(path, sess, batch: int, pool: InputPool):
    """Metadata, the resolved (batch, n, H, W, 3) input shape and one feed dict per pool
    entry, for a window model (ORT and OpenVINO runners see the same tensors)."""
    meta = _metadata(sess)
    img = _image_input(path, sess, 5, "a window model with an image-sequence input "
                       "(uint8 (batch, n, H, W, 3))")
    shape = _resolve(path, img, [batch] + _meta_dims(meta, "edgetraj.n_past",
                                                     "edgetraj.image_height",
                                                     "edgetraj.image_width") + [3],
                     ["batch", "edgetraj.n_past", "edgetraj.image_height",
                      "edgetraj.image_width"])
    frames = pool.windows(shape)
    side = _float_feeds(path, sess, {img.name}, batch, shape[1], pool)
    feeds = [{img.name: frames[i], **{k: v[i] for k, v in side.items()}}
             for i in range(pool.size)]
    return meta, shape, feeds


def window_runner(path, threads: int, batch: int, pool: InputPool, spinning: bool) -> Runner:
    """An ONNX window model: uint8 frames (B, n, H, W, 3) [+ float side inputs]; a step
    model (kind "step" in its metadata) goes to `step_runner`."""
    from edgetraj.runtime.session import describe_options, make_session

    sess = make_session(path, threads=threads, spinning=spinning)
    if _metadata(sess).get("edgetraj.kind") == "step":
        return step_runner(path, sess, threads, batch, pool, spinning)
    meta, shape, feeds = _window_feeds(path, sess, batch, pool)
    run = sess.run
    return Runner(Path(path).name, "onnxruntime", lambda i: run(None, feeds[i]), {
        "path": str(path), "input_shape": list(shape), "precision": meta.get("edgetraj.precision"),
        "model_kind": meta.get("edgetraj.kind", "window"),
        "session": describe_options(threads, spinning)})


def step_runner(path, sess, threads: int, batch: int, pool: InputPool,
                spinning: bool) -> Runner:
    """The streaming step model: one new frame + the LSTM state in, trajectory + next state
    out, the state fed back run to run as the Predictor does: one push, one session run."""
    from edgetraj.runtime.session import describe_options

    meta = _metadata(sess)
    img = _image_input(path, sess, 4, "a step model with one image input (uint8 (1, H, W, 3))")
    fshape = _resolve(path, img, [batch] + _meta_dims(meta, "edgetraj.image_height",
                                                      "edgetraj.image_width") + [3],
                      ["batch", "edgetraj.image_height", "edgetraj.image_width"])
    frames = pool.frames(fshape)
    names = [i.name for i in sess.get_inputs()]
    outs = [o.name for o in sess.get_outputs()]
    if names[1:3] != ["state_h", "state_c"] or outs[1:3] != ["state_h_out", "state_c_out"]:
        raise EdgetrajError(f"{path}: a step model needs inputs frame, state_h, state_c and "
                            f"outputs trajectory, state_h_out, state_c_out (has {names} -> "
                            f"{outs})")
    shapes = {}
    for inp in sess.get_inputs()[1:]:
        if not all(isinstance(d, int) and d > 0 for d in inp.shape) or \
                _ort_type(inp.type) is not np.float32:
            raise EdgetrajError(f"{path}: input '{inp.name}' must be float32 of a fixed shape "
                                f"(is {inp.type} {inp.shape})")
        shapes[inp.name] = tuple(inp.shape)
    side = {k: pool.floats(v, i) for i, (k, v) in enumerate(shapes.items())
            if not k.startswith("state_")}
    state = {k: np.zeros(v, np.float32) for k, v in shapes.items() if k.startswith("state_")}
    feeds = [{img.name: frames[i], **{k: v[i] for k, v in side.items()}}
             for i in range(pool.size)]
    run = sess.run

    def step(i: int):
        f = feeds[i]
        f["state_h"], f["state_c"] = state["state_h"], state["state_c"]
        y, state["state_h"], state["state_c"] = run(None, f)
        return y

    return Runner(f"step {Path(path).name}", "step", step, {
        "path": str(path), "frame_shape": list(fshape), "state_shape": list(shapes["state_h"]),
        "precision": meta.get("edgetraj.precision"), "model_kind": "step",
        "session": describe_options(threads, spinning)})


def streaming_runner(encoder, temporal, threads: int, batch: int, pool: InputPool,
                     spinning: bool) -> Runner:
    """One new frame through the encoder, the feature cache rolled, then the temporal head:
    the per-frame cost of a deployed streaming predictor."""
    from edgetraj.runtime.session import describe_options, make_session

    enc = make_session(encoder, threads=threads, spinning=spinning)
    tmp = make_session(temporal, threads=threads, spinning=spinning)
    emeta, tmeta = _metadata(enc), _metadata(tmp)
    img = _image_input(encoder, enc, 4, "a streaming encoder with one image input "
                       "(uint8 (batch, H, W, 3))")
    fshape = _resolve(encoder, img, [batch] + _meta_dims(emeta, "edgetraj.image_height",
                                                         "edgetraj.image_width") + [3],
                      ["batch", "edgetraj.image_height", "edgetraj.image_width"])
    outs = enc.get_outputs()
    fout = next((o for o in outs if o.name == "feature"), outs[0])
    f_enc = fout.shape[1] if len(fout.shape) == 2 and isinstance(fout.shape[1], int) else \
        _meta_int(emeta, "edgetraj.feature_size")
    if len(fout.shape) != 2 or f_enc is None:
        raise EdgetrajError(f"{encoder}: output '{fout.name}' is not a (batch, F) feature")
    tins = tmp.get_inputs()
    if any(i.type == "tensor(uint8)" for i in tins):
        raise EdgetrajError(f"{temporal}: not a temporal head (it takes an image input); "
                            f"--streaming takes ENCODER then TEMPORAL")
    tin = next((i for i in tins if i.name == "features"), tins[0])
    if len(tin.shape) != 3 or _ort_type(tin.type) is not np.float32:
        raise EdgetrajError(f"{temporal}: input '{tin.name}' is not float32 (batch, n, F)")
    f_tmp = tin.shape[2] if isinstance(tin.shape[2], int) else \
        _meta_int(tmeta, "edgetraj.feature_size")
    if f_tmp != f_enc:
        raise EdgetrajError(f"--streaming {encoder} {temporal}: feature size mismatch "
                            f"(encoder outputs {f_enc}, temporal head expects {f_tmp})")
    cshape = _resolve(temporal, tin, [batch, _meta_int(tmeta, "edgetraj.n_past"), f_enc],
                      ["batch", "edgetraj.n_past", "edgetraj.feature_size"])
    frames = pool.frames(fshape)
    side = _float_feeds(temporal, tmp, {tin.name}, batch, cshape[1], pool)
    cache = np.zeros(cshape, np.float32)
    enc_feeds = [{img.name: frames[i]} for i in range(pool.size)]
    tmp_feeds = [{tin.name: cache, **{k: v[i] for k, v in side.items()}}
                 for i in range(pool.size)]
    erun, trun, fname = enc.run, tmp.run, fout.name

    def step(i: int):
        (feat,) = erun([fname], enc_feeds[i])
        cache[:, :-1] = cache[:, 1:]  # oldest feature out, newest in (in place: no alloc)
        cache[:, -1] = feat
        return trun(None, tmp_feeds[i])

    return Runner(f"streaming {Path(encoder).name} + {Path(temporal).name}", "streaming", step, {
        "encoder": str(encoder), "temporal": str(temporal), "frame_shape": list(fshape),
        "feature_size": int(f_enc), "n_past": int(cshape[1]),
        "precision": emeta.get("edgetraj.precision"),
        "session": describe_options(threads, spinning)})


def openvino_runner(path, threads: int, batch: int, pool: InputPool) -> Runner:
    """OpenVINO's CPU plugin on the same ONNX file, default precision (bf16 where AMX is).

    The file is checked and its shapes resolved through ORT first, so a bad file gets the
    same one-line errors as everywhere else and both runtimes see the same tensors."""
    import openvino as ov

    from edgetraj.runtime.session import make_session

    sess = make_session(path, threads=1, optimization="disable")
    meta, shape, feeds = _window_feeds(path, sess, batch, pool)
    del sess
    try:
        compiled = ov.Core().compile_model(os.fspath(path), "CPU", {
            "INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1})
    except Exception as e:  # OpenVINO raises RuntimeError with a multi-line story
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise EdgetrajError(f"{path}: OpenVINO cannot compile it: {first[:300]}") from e
    req = compiled.create_infer_request()

    def prop(name):
        try:
            v = compiled.get_property(name)
        except Exception:
            return None
        return v.to_string() if hasattr(v, "to_string") else str(v)

    # OpenVINO's TBB workers keep spinning for a while after infer() returns: the ORT INT8
    # window timed right after it ran 1.25x slower (0.91 vs 0.72 ms p50, 3 repeats, load
    # 1.7) than the same model timed before it; after an untimed 1 ms pause the difference
    # was gone. So the next runner gets the cores back before it is timed (on a device the
    # frames are 100 ms apart anyway).
    return Runner(f"openvino {Path(path).name}", "openvino", lambda i: req.infer(feeds[i]), {
        "path": str(path), "input_shape": list(shape), "openvino": ov.__version__,
        "inference_precision": prop("INFERENCE_PRECISION_HINT"),
        "inference_threads": prop("INFERENCE_NUM_THREADS"),
        "cpu_pinning": prop("ENABLE_CPU_PINNING"), "settle_after_ms": OPENVINO_SETTLE_S * 1e3,
        "precision": meta.get("edgetraj.precision")}, settle_s=OPENVINO_SETTLE_S)


# --------------------------------------------------------------------------- the bench


def pin_cores(threads) -> list[int]:
    """The first `threads` cores of those this process may use (raises on a bad count)."""
    allowed = sorted(os.sched_getaffinity(0))
    if not isinstance(threads, int) or isinstance(threads, bool) or threads < 1:
        raise EdgetrajError(f"--threads {threads}: must be at least 1")
    if threads > len(allowed):
        raise EdgetrajError(f"--threads {threads}: only {len(allowed)} core(s) available to "
                            f"this process ({','.join(map(str, allowed))})")
    return allowed[:threads]


def _streaming_pairs(streaming) -> list[tuple]:
    if not streaming:
        return []
    if isinstance(streaming[0], (str, os.PathLike)):
        streaming = [streaming]
    pairs = []
    for p in streaming:
        if len(p) != 2:
            raise EdgetrajError(f"--streaming: expected ENCODER TEMPORAL, got {list(p)}")
        pairs.append(tuple(p))
    return pairs


def run_bench(models: Sequence[str | os.PathLike] = (), threads: int = 2, warmup: int = 50,
              runs: int = 500, batch: int = 1, streaming=None, extra=(), data=None,
              progress: bool = False, openvino: Sequence[str | os.PathLike] = (),
              spinning: bool | None = None) -> dict:
    """Benchmark window models (and optionally streaming pairs, OpenVINO on ONNX files, and
    `extra` runner factories, each `f(threads, batch, pool) -> Runner`: the torch eager model
    is one, train/torch_bench.py, so this module never imports torch) interleaved on
    `threads` pinned cores.

    `streaming` is one (encoder, temporal) pair or a list of pairs. `spinning` None means
    the Predictor's default, ORT thread spinning off (spinning bought ~20 % p50 only on an
    idle machine and cost a 3x longer p90, and under load even the p50, see docs/bench.md).
    Returns a JSON-ready dict (see docs/bench.md for the keys).
    """
    for name, v, lo in (("--warmup", warmup, 0), ("--runs", runs, 1), ("--batch", batch, 1)):
        if not isinstance(v, int) or isinstance(v, bool) or v < lo:
            raise EdgetrajError(f"{name} {v}: must be a whole number >= {lo}")
    models, openvino = [os.fspath(m) for m in models], [os.fspath(m) for m in openvino]
    pairs = _streaming_pairs(streaming)
    if not (models or pairs or extra or openvino):
        raise EdgetrajError("nothing to benchmark: give MODEL.onnx, --streaming or --torch")
    cores = pin_cores(threads)
    if spinning is None:
        spinning = False
    before = _pin_process(cores)
    pool = InputPool(batch, data)
    skipped = []
    try:
        runners = [window_runner(m, threads, batch, pool, spinning) for m in models]
        for m in openvino:
            try:
                import openvino  # noqa: F401
            except ImportError:
                skipped.append({"name": f"openvino {Path(m).name}", "reason":
                                "openvino is not installed (pip install 'edgetraj[bench]')"})
                continue
            runners.append(openvino_runner(m, threads, batch, pool))
        runners += [streaming_runner(e, t, threads, batch, pool, spinning) for e, t in pairs]
        runners += [make(threads, batch, pool) for make in extra]
        _unique_names(runners)
        pinned = _threads_on(cores)  # after the runtimes made their pools: all on our cores?
        times, memory = interleave(runners, warmup, runs, pool.size, progress)
    finally:
        _restore_affinity(before)
    stats = [latency_stats(times[:, j], batch) for j in range(len(runners))]
    results = [{"name": r.name, "kind": r.kind, **r.info, **s,
                "ratio_p50": s["p50_ms"] / stats[0]["p50_ms"],
                "ratio_per_round_median": per_round_ratio_median(times, j)}
               for j, (r, s) in enumerate(zip(runners, stats, strict=True))]
    inputs = f"recording {data}" if data is not None else \
        f"fixed-seed uint8 noise (seed {SEED}, pool of {pool.size})"
    return {
        "models": results, "reference": runners[0].name, "skipped": skipped,
        "settings": {"threads": threads, "warmup": warmup, "runs": runs, "batch": batch,
                     "order": "interleaved round by round: " + " ".join(r.name for r in runners),
                     "inputs": inputs, "ort_spinning": bool(spinning),
                     "gc": "paused while timing, collected between chunks"},
        "memory": memory,
        "environment": {**environment(cores, threads), **pinned},
    }


def _tids() -> list[int]:
    return [int(t) for t in os.listdir("/proc/self/task")]


def _pin_process(cores: list[int]) -> dict[int, set]:
    """Pin every thread of the process (not just the caller: a torch or BLAS pool made
    earlier would stay free) to `cores`; new threads inherit it. Returns what to restore."""
    before = {}
    for tid in _tids():
        try:
            before[tid] = os.sched_getaffinity(tid)
            os.sched_setaffinity(tid, cores)
        except OSError:  # the thread ended meanwhile
            pass
    return before


def _restore_affinity(before: dict[int, set]) -> None:
    for tid, cpus in before.items():
        try:
            os.sched_setaffinity(tid, cpus)
        except OSError:
            pass


def _threads_on(cores: list[int]) -> dict:
    """How many of the process's threads may run only on `cores` (all of them, normally)."""
    tids, ok = _tids(), 0
    for tid in tids:
        try:
            ok += os.sched_getaffinity(tid) <= set(cores)
        except OSError:
            pass
    return {"process_threads": len(tids), "threads_pinned": ok}


def _unique_names(runners: list[Runner]) -> None:
    seen: dict[str, int] = {}
    for r in runners:
        if r.name in seen:
            seen[r.name] += 1
            r.name = f"{r.name} #{seen[r.name]}"
        else:
            seen[r.name] = 1


# --------------------------------------------------------------------------- environment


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


# --------------------------------------------------------------------------- output

_COLUMNS = (("p50 ms", "p50_ms"), ("p90 ms", "p90_ms"), ("p99 ms", "p99_ms"),
            ("mean ms", "mean_ms"), ("std ms", "std_ms"), ("min ms", "min_ms"),
            ("runs", "runs"), ("per s", "throughput_per_s"), ("p50 ratio", "ratio_p50"),
            ("round ratio", "ratio_per_round_median"))


def _cells(m: dict) -> list[str]:
    out = []
    for _, k in _COLUMNS:
        v = m[k]
        out.append(str(v) if k == "runs" else f"{v:.3f}" if k.startswith("ratio") or
                   k.endswith("_ms") else f"{v:.1f}")
    return out


def _summary_lines(result: dict) -> list[str]:
    env, s, mem = result["environment"], result["settings"], result["memory"]
    flags = " ".join(k for k, v in env["cpu"]["flags"].items() if v) or "none"
    lines = [
        f"cpu: {env['cpu']['model']} (flags: {flags}); cores used {env['cores_used']} of "
        f"{env['machine_cores']}",
        f"onnxruntime {env['onnxruntime']}, torch {env['torch'] or '-'}, openvino "
        f"{env['openvino'] or '-'}; threads {s['threads']} (ORT intra-op {s['threads']}, "
        f"inter-op 1, sequential, opt level ALL, spinning {'on' if s['ort_spinning'] else 'off'})",
        f"batch {s['batch']}, warm-up {s['warmup']}, runs {s['runs']}; inputs: {s['inputs']}; "
        f"load average at the end {env.get('load_average_1m', '-')}",
        f"peak RSS {mem['peak_rss_mb']} MB; RSS after warm-up {mem['rss_after_warmup_mb']} MB, "
        f"at end {mem['rss_end_mb']} MB (growth {mem['rss_growth_after_warmup_mb']:+.1f} MB, "
        f"in the second half {mem['rss_growth_second_half_mb']:+.2f} MB)",
        f"ratios are to {result['reference']}: 'p50 ratio' = p50 / its p50, 'round ratio' = "
        f"median over rounds of this run's time / its time in the same round",
    ]
    lines += [f"skipped {k['name']}: {k['reason']}" for k in result["skipped"]]
    return lines


def format_table(result: dict) -> str:
    """A fixed-width table for people, then the settings and environment."""
    head = ["model"] + [c for c, _ in _COLUMNS]
    rows = [[m["name"]] + _cells(m) for m in result["models"]]
    widths = [max(len(r[k]) for r in [head] + rows) for k in range(len(head))]
    fmt = lambda r: "  ".join(c.ljust(w) if k == 0 else c.rjust(w)  # noqa: E731
                              for k, (c, w) in enumerate(zip(r, widths, strict=True)))
    return "\n".join([fmt(head), fmt(["-" * w for w in widths])] + [fmt(r) for r in rows]
                     + [""] + _summary_lines(result))


def format_markdown(result: dict) -> str:
    """The same as a markdown table (for benchmarks/results and pull requests)."""
    head = ["model"] + [c for c, _ in _COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1))
             + "|"]
    lines += ["| " + " | ".join([m["name"]] + _cells(m)) + " |" for m in result["models"]]
    return "\n".join(lines + [""] + [f"- {ln}" for ln in _summary_lines(result)]) + "\n"
