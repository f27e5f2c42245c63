"""The quantization peer (issue 24): our INT8 recipe against NNCF on the same FP32 window
model and the same calibration windows, latency and test-split ADE on both runtimes.

    .venv/bin/python benchmarks/bench_quant_peer.py [--frames 300] [--epochs 3] [--runs 300]
        [--repeats 2] [--calib-samples 128] [--out benchmarks/results] [--keep DIR]

1. trains the default architecture briefly on a synthetic drive (latency does not depend on
   training; ADE does, so the ADE figures show the mechanism, not the recipe's accuracy on
   real data);
2. exports it with `export_run` (our recipe) while recording the calibration feeds the
   export hands to `quantize.quantize_model` for the window model: the very arrays, not a
   re-derivation (their SHA-256 is checked against export.json's `calib_data_sha256`);
   and again with our OpenVINO recipe (`export --runtime openvino`), checked to calibrate
   on the same windows;
3. quantizes the same FP32 file with NNCF on those windows, twice: `nncf.quantize` on the
   ONNX model (a QDQ ONNX file both runtimes run) and on OpenVINO's model of it (an IR for
   OpenVINO);
4. times FP32, ours (both recipes) and NNCF's on ORT and on OpenVINO, interleaved (`run_bench`, the order
   reversed every other repeat), and computes each one's test-split ADE on the runtime it
   was timed on;
5. writes benchmarks/results/quant_peer.md and quant_peer.json.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

# Before training imports torch (see run_latency.py): libgomp's spinning workers would slow
# the runtimes timed after it.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import _fixtures  # noqa: E402

WINDOW_FP32 = "model.fp32.onnx"
# `export --runtime openvino`'s INT8 recipe (edgetraj.export.quantize.RUNTIME_RECIPES)
OPENVINO_RECIPE = {"fc": "static", "lstm": "fp32"}


@contextlib.contextmanager
def recorded_quantize_inputs():
    """Wrap `edgetraj.export.quantize.quantize_model` so that the calibration inputs each
    call receives are kept (file name -> inputs); the export itself runs unchanged."""
    from edgetraj.export import quantize

    original, seen = quantize.quantize_model, {}

    def recording(fp32_path, out_path, inputs, *args, **kwargs):
        seen[Path(fp32_path).name] = inputs
        return original(fp32_path, out_path, inputs, *args, **kwargs)

    quantize.quantize_model = recording
    try:
        yield seen
    finally:
        quantize.quantize_model = original


def export_capturing_calibration(run: Path, out: Path, calib_samples: int = 16,
                                 **recipe) -> dict:
    """`export_run` with INT8 (our recipe; `recipe`: export_run's fc=/lstm=), and the window
    model's calibration feeds."""
    from edgetraj.export.pipeline import export_run

    with recorded_quantize_inputs() as seen:
        report = export_run(run, out, int8=True, streaming=True, calib_samples=calib_samples,
                            **recipe)
    feeds = seen[WINDOW_FP32]
    h = hashlib.sha256(feeds["frames"].tobytes())  # as export.json's calib_data_sha256
    if "odometry" in feeds:
        h.update(feeds["odometry"].tobytes())
    return {"report": report, "calibration": {"feeds": feeds, "sha256": h.hexdigest(),
                                              "windows": len(feeds["frames"])}}


def nncf_models(fp32: Path, feeds: dict[str, np.ndarray], out: Path) -> dict:
    """NNCF's default post-training quantization (CPU target, default preset) of the FP32
    file on the given calibration windows, one window per sample, all of them: as a QDQ
    ONNX file and as an OpenVINO IR (weights kept FP32 where not quantized)."""
    import nncf
    import onnx
    import openvino as ov

    out.mkdir(parents=True, exist_ok=True)
    n = len(next(iter(feeds.values())))
    samples = [{k: np.ascontiguousarray(v[i:i + 1]) for k, v in feeds.items()} for i in range(n)]
    settings = {"nncf": nncf.__version__, "target_device": "CPU", "preset": "default",
                "subset_size": n, "calibration_windows": n}
    t0 = time.perf_counter()
    q = nncf.quantize(onnx.load(str(fp32)), nncf.Dataset(samples), subset_size=n,
                      target_device=nncf.TargetDevice.CPU)
    onnx_path = out / "model.nncf-onnx.int8.onnx"
    onnx.save(q, str(onnx_path))
    settings["onnx_seconds"] = round(time.perf_counter() - t0, 1)
    t0 = time.perf_counter()
    # NNCF's default quantizes the LSTM's inputs too, and OpenVINO's CPU plugin then refuses
    # the model ("LSTMSequence node ... expects Constant for port 5", NNCF 3.4 with
    # OpenVINO 2026.4), so the LSTM stays float: as NNCF on the ONNX model leaves it anyway
    qo = nncf.quantize(ov.Core().read_model(str(fp32)), nncf.Dataset(samples), subset_size=n,
                       target_device=nncf.TargetDevice.CPU,
                       ignored_scope=nncf.IgnoredScope(types=["LSTMSequence"]))
    settings["openvino_ignored_scope"] = "LSTMSequence (see nncf_models)"
    xml = out / "model.nncf-ov.int8.xml"
    ov.save_model(qo, str(xml), compress_to_fp16=False)
    settings["openvino_seconds"] = round(time.perf_counter() - t0, 1)
    return {"nncf_onnx": str(onnx_path), "nncf_ov_xml": str(xml), "settings": settings}


def test_split(run: Path, recording: Path):
    """(dataset, test windows) of the run's data config on `recording`."""
    from edgetraj.config import config_from_json
    from edgetraj.data.dataset import load_dataset

    ds = load_dataset([recording], config_from_json(run / "config.json").data)
    return ds, ds.split("test")


def _window_feed(ds, w, k: int, odometry: bool) -> dict[str, np.ndarray]:
    return {"frames": np.ascontiguousarray(ds.frames[w.frame_idx[k:k + 1]]),
            **({"odometry": w.odometry[k:k + 1]} if odometry else {})}


def openvino_predict(source: Path, ds, w, threads: int) -> np.ndarray:
    """(N, H, 2) predictions through OpenVINO, compiled as bench times it (batch 1)."""
    import openvino as ov

    from edgetraj.runtime.openvino_session import OpenVINORequest, compile_static

    core = ov.Core()
    odometry = any("odometry" in i.get_names() for i in core.read_model(str(source)).inputs)
    first = _window_feed(ds, w, 0, odometry)
    compiled = compile_static(core, source, {k: v.shape for k, v in first.items()}, threads,
                              "latency")
    req = OpenVINORequest(compiled, first)
    out = []
    for k in range(len(w)):
        req.run(_window_feed(ds, w, k, odometry))
        out.append(next(iter(req.outputs.values())).copy())
    return np.concatenate(out).reshape(len(w), -1, 2)


def accuracy(candidates: dict[str, dict], ds, w, threads: int) -> dict:
    """Test-split ADE/FDE of each candidate on the runtime it is timed on, and how far its
    predictions are from the FP32 model's on that runtime (mean |difference|, metres). The
    spread of the FP32 predictions over the windows says whether the briefly trained model
    looks at its input at all (a model that answers the same path for every window hides
    quantization error in its ADE). The signed mean error at the horizon's last step (x
    forward, y left) says whether a quantizer's change of ADE is a systematic shift."""
    from edgetraj.eval.metrics import summary
    from edgetraj.runtime.batch_predict import onnx_predict

    preds, out = {}, {}
    for name, c in candidates.items():
        preds[name] = onnx_predict(Path(c["file"]), ds, w) if c["runtime"] == "onnxruntime" \
            else openvino_predict(Path(c["file"]), ds, w, threads)
    for name, c in candidates.items():
        s, ref = summary(preds[name], w.target), preds[f"fp32 {c['runtime']}"]
        out[name] = {"ade_m": s["ade_m"], "fde_m": s["fde_m"], "windows": len(w),
                     "vs_fp32_mean_abs_m": float(np.abs(preds[name] - ref).mean()),
                     "fp32_spread_m": float(ref.std(axis=0).mean()),
                     "last_step_bias_m": [float(v) for v in
                                          (preds[name] - w.target)[:, -1].mean(axis=0)]}
    return out


def latency(fp32: Path, candidates: dict[str, dict], rec: Path, args) -> list[dict]:
    """`run_bench` of every candidate, interleaved, `args.repeats` times (the order
    reversed every other repeat: the model timed after the FP32 one is slowed most)."""
    from edgetraj.bench.harness import format_table, run_bench
    from edgetraj.bench.ov_runner import openvino_runner

    def factory(c):
        if c["runtime"] == "onnxruntime":
            from edgetraj.bench.runners import window_runner

            return lambda t, b, pool: window_runner(c["file"], t, b, pool, False)
        return lambda t, b, pool: openvino_runner(fp32, t, b, pool, source=c["file"])

    names = list(candidates)
    results = []
    for k in range(args.repeats):
        order = names if k % 2 == 0 else names[::-1]
        print(f"bench_quant_peer: latency {k + 1}/{args.repeats}", file=sys.stderr, flush=True)
        r = run_bench([], threads=args.threads, warmup=args.warmup, runs=args.runs, data=rec,
                      extra=[factory(candidates[n]) for n in order])
        print(format_table(r), flush=True)
        results.append({"order": order, "p50_ms": dict(zip(order, (m["p50_ms"] for m in
                                                                   r["models"]), strict=True)),
                        "environment": r["environment"], "result": r})
    return results


def markdown(report: dict) -> str:
    from edgetraj.bench.format import cpu_flags

    reps = report["latency"]
    env = reps[0]["environment"]
    model_line = f"Model: the run {report['run']}." if report.get("run") else (
        f"Model: default architecture trained {report['epochs']} epoch(s) on a synthetic drive "
        f"of {report['frames']} frames: enough for the mechanism, not for the recipe's "
        "accuracy on real data.")
    lines = [
        "# The quantization peer: our INT8 recipe vs NNCF", "",
        f"Made by `{report['command']}`. Host: {env['cpu']['model']} (flags: {cpu_flags(env)}), "
        f"{env['machine_cores']} cores, {report['threads']} threads pinned; load average (1 min) "
        f"{', '.join(str(r['environment']['load_average_1m']) for r in reps)} at the end of "
        "each repeat: a shared, loaded machine, so absolute times are noisy; compare the ratios "
        "within a repeat.", "",
        model_line + f" Calibration: the {report['calibration']['windows']} training-split "
        f"windows our export used (SHA-256 {report['calibration']['sha256'][:12]}, equal to "
        f"export.json's: {report['calibration']['sha256_matches_export']}; the same windows "
        "for the `--runtime openvino` export: "
        f"{report['calibration'].get('openvino_recipe_sha256_matches')}). ADE on "
        f"{report['accuracy_windows']} test windows.", "",
        "| model | quantizer | runtime | p50 ms per repeat | p50 / FP32 on the same runtime "
        "| test ADE m | ADE vs FP32 | mean abs diff to FP32 m | last-step bias x, y m |",
        "|---|---|---|---|---|---:|---:|---:|---:|"]
    for name, c in report["candidates"].items():
        ref = f"fp32 {c['runtime']}"
        p50 = [r["p50_ms"][name] for r in reps]
        ratio = [r["p50_ms"][name] / r["p50_ms"][ref] for r in reps]
        a, a32 = report["accuracy"][name]["ade_m"], report["accuracy"][ref]["ade_m"]
        lines.append(f"| {c['file_name']} | {c['quantizer']} | {c['runtime']} | "
                     f"{' / '.join(f'{v:.3f}' for v in p50)} | "
                     f"{' / '.join(f'{v:.2f}' for v in ratio)} | {a:.4f} | "
                     f"{100 * (a - a32) / a32:+.2f} % | "
                     f"{report['accuracy'][name]['vs_fp32_mean_abs_m']:.4f} | "
                     + ", ".join(f"{v:+.3f}" for v in report["accuracy"][name].get(
                         "last_step_bias_m", [])) + " |")
    spread = report["accuracy"]["fp32 onnxruntime"]["fp32_spread_m"]
    lines += ["", f"Spread of the FP32 predictions over the test windows (std, mean over "
              f"horizon and axes): {spread:.3f} m.", "",
              f"NNCF settings: {report['nncf']['settings']}", ""]
    return "\n".join(lines)


def candidates_for(e: Path, e_ov: Path, nncf: dict) -> dict[str, dict]:
    out = {}
    for runtime in ("onnxruntime", "openvino"):
        out[f"fp32 {runtime}"] = {"file": str(e / WINDOW_FP32), "quantizer": "none (FP32)",
                                  "runtime": runtime}
        out[f"ours {runtime}"] = {"file": str(e / "model.int8.onnx"), "runtime": runtime,
                                  "quantizer": "ours (ORT static QDQ + dynamic FC/LSTM)"}
        out[f"ours-openvino {runtime}"] = {
            "file": str(e_ov / "model.int8.onnx"), "runtime": runtime,
            "quantizer": "ours, --runtime openvino (static QDQ convs and FC, LSTM FP32)"}
        out[f"nncf-onnx {runtime}"] = {"file": nncf["nncf_onnx"], "runtime": runtime,
                                       "quantizer": "NNCF on the ONNX model"}
    out["nncf-ov openvino"] = {"file": nncf["nncf_ov_xml"], "runtime": "openvino",
                               "quantizer": "NNCF on OpenVINO's model (IR)"}
    for c in out.values():
        c["file_name"] = Path(c["file"]).name
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300, help="synthetic drive length")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--calib-samples", type=int, default=128, help="as export's default")
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--run", type=Path, help="a trained run folder (default: train one)")
    ap.add_argument("--data", type=Path, help="with --run: its recording (800x600 frames)")
    ap.add_argument("--out", type=Path, default=_fixtures.ROOT / "benchmarks" / "results")
    ap.add_argument("--keep", type=Path, metavar="DIR",
                    help="keep the exports and NNCF files here (for bench_app_rounds.py)")
    args = ap.parse_args(argv)
    if (args.run is None) != (args.data is None):
        ap.error("--run and --data go together")

    from edgetraj.atomic import write_json, write_text

    with tempfile.TemporaryDirectory(prefix="edgetraj-quant-peer-") as tmp:
        work = args.keep or Path(tmp)
        if args.run:
            run, rec = args.run, args.data
        else:
            rec = _fixtures.synthetic_recording(work / "rec", n_frames=args.frames)
            print("bench_quant_peer: training ...", file=sys.stderr, flush=True)
            run, _ = _fixtures.fresh_run(work, rec, [f"train.epochs={args.epochs}"])
        print("bench_quant_peer: exporting (our recipe) ...", file=sys.stderr, flush=True)
        exp = export_capturing_calibration(run, work / "export", args.calib_samples)
        e = work / "export"
        print("bench_quant_peer: exporting (our OpenVINO recipe) ...", file=sys.stderr,
              flush=True)
        exp_ov = export_capturing_calibration(run, work / "export-openvino", args.calib_samples,
                                              **OPENVINO_RECIPE)
        e_ov = work / "export-openvino"
        print("bench_quant_peer: NNCF ...", file=sys.stderr, flush=True)
        nncf = nncf_models(e / WINDOW_FP32, exp["calibration"]["feeds"], work / "nncf")
        cands = candidates_for(e, e_ov, nncf)
        ds, test_w = test_split(run, rec)
        acc = accuracy(cands, ds, test_w, args.threads)
        lat = latency(e / WINDOW_FP32, cands, rec, args)
        cal = exp["calibration"]
        report = {
            "command": "python benchmarks/bench_quant_peer.py " + " ".join(argv or sys.argv[1:]),
            "frames": args.frames, "epochs": args.epochs, "threads": args.threads,
            "run": str(args.run) if args.run else None,
            "calibration": {"windows": cal["windows"], "sha256": cal["sha256"],
                            "sha256_matches_export": cal["sha256"] ==
                            exp["report"]["quantization"]["calib_data_sha256"],
                            "openvino_recipe_sha256_matches": cal["sha256"] ==
                            exp_ov["calibration"]["sha256"]},
            "export_quantization": exp["report"]["quantization"], "nncf": nncf,
            "candidates": cands, "accuracy": acc, "accuracy_windows": len(test_w),
            "latency": [{k: v for k, v in r.items() if k != "result"} for r in lat],
            "bench": [r["result"] for r in lat]}
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "quant_peer.json", report)
    text = markdown(report)
    write_text(args.out / "quant_peer.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
