"""The `edgetraj` command line: one thin click command per verb over a library function.

One grammar for all verbs: every input a verb reads is a named option (`--data REC`,
`--run RUN`, `--model MODEL.onnx`, `--streaming ENCODER TEMPORAL` for an encoder/temporal
pair); no positional arguments. Every verb takes `--json`: the result as strict JSON on
stdout (edgetraj.atomic.to_json, the serializer of the files too), messages on stderr.

Heavy imports (torch, onnxruntime, cv2) happen inside the commands so `edgetraj --help` is
fast and the runtime commands never import torch. A user mistake raises EdgetrajError, which
the group prints as one line with its exit code (EXIT_CODES below).
"""

from __future__ import annotations

import click

from edgetraj import __version__
from edgetraj.errors import EdgetrajError, describe_os_error

# Exit 1 is what Python gives an uncaught exception, so it only ever means a bug; click's own
# usage errors exit 2 like EdgetrajError; a verdict that failed gets a code of its own so a
# script can tell "the model does not fit" from "I called it wrong". Ctrl-C, which click
# would turn into 1, gets the shell's 128 + SIGINT.
EXIT_USER_ERROR = 2
EXIT_VERDICT_FAILED = 3
EXIT_INTERRUPTED = 130
EXIT_CODES = """\b
Exit codes:
  0    success
  1    crash: a bug in edgetraj (the traceback says where)
  2    user error: a bad option, value or input file (one line on stderr)
  3    the verdict failed: over budget (budget), INT8 accuracy gate failed
       (export); the report is still printed and the files are kept
  130  interrupted (ctrl-C); files being written are left as they were
"""


class _Command(click.Command):
    """A verb: every one documents the exit codes in its --help."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("epilog", EXIT_CODES)
        super().__init__(*args, **kwargs)


class _Group(click.Group):
    """Turns a user mistake (EdgetrajError) into one line on stderr and its exit code, and
    ctrl-C into EXIT_INTERRUPTED; anything else propagates (exit 1, with its traceback)."""

    command_class = _Command

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except EdgetrajError as e:
            click.echo(f"edgetraj: error: {e}", err=True)
            ctx.exit(e.exit_code)
        except OSError as e:  # the machine's fault (read-only, disk full, not a folder, ...)
            click.echo(f"edgetraj: error: {describe_os_error(e)}", err=True)
            ctx.exit(EXIT_USER_ERROR)
        except KeyboardInterrupt:
            click.echo("edgetraj: interrupted", err=True)
            ctx.exit(EXIT_INTERRUPTED)


@click.group(cls=_Group, epilog=EXIT_CODES)
@click.version_option(__version__, prog_name="edgetraj")
def cli():
    """Short-term ego-trajectory prediction, from BEV frames to a <1 TOPS device."""


def _print_result(result, as_json: bool, format_text) -> None:
    """The verb's result on stdout: strict JSON with --json, else `format_text(result)`."""
    from edgetraj.atomic import to_json

    click.echo(to_json(result) if as_json else format_text(result))


def _note(message: str) -> None:
    """A line for the person (where files went, what is missing): stderr, so that stdout
    holds only the result and `--json` output stays parseable."""
    click.echo(message, err=True)


# --- options several verbs share: one definition each, so they read alike everywhere -----

_json_option = click.option(
    "--json", "as_json", is_flag=True,
    help="Print the result as strict JSON on stdout (NaN and infinity as null); messages "
         "stay on stderr.")
_quiet_option = click.option("--quiet", is_flag=True, help="No progress bar.")
_overwrite_option = click.option("--overwrite", is_flag=True,
                                 help="Replace a non-empty --out folder.")
_run_option = click.option("--run", "run", required=True, type=click.Path(), metavar="RUN",
                           help="Run folder written by `edgetraj train`.")
_recordings_option = click.option(
    "--data", "data", multiple=True, required=True, type=click.Path(), metavar="REC",
    help="Recording folder or annotation table; repeat for several.")


def _one_recording(ctx, param, value):
    """For an option that takes one recording: repeated, click would keep the last one
    silently (train's --data repeats, so users do repeat it)."""
    if len(value) > 1:
        raise EdgetrajError(f"{param.opts[0]} given {len(value)} times: {ctx.info_name} takes "
                            "one recording")
    return value[0] if value else None


_set_option = click.option("--set", "overrides", multiple=True, metavar="SECTION.FIELD=VALUE",
                           help="Override one config field, e.g. --set model.lstm_layers=3 "
                                "(repeatable).")


def _int8_option(help: str):
    """`--int8/--no-int8`, on by default as in the library (export_run, run_ablation)."""
    return click.option("--int8/--no-int8", default=True, show_default=True, help=help)


def _streaming_option(help: str, multiple: bool = False):
    """`--streaming ENCODER TEMPORAL`: always an (encoder, temporal) model pair."""
    return click.option("--streaming", "streaming", nargs=2, multiple=multiple,
                        type=click.Path(), default=() if multiple else None,
                        metavar="ENCODER TEMPORAL", help=help)


@cli.command()
@click.option("--data", "data", required=True, multiple=True, type=click.Path(), metavar="REC",
              help="Recording folder, annotation table or dataset folder (every drive) to "
                   "inspect; repeat for several (then --json gives a list).")
@click.option("--quick", is_flag=True,
              help="Decode a sample of about 50 frames instead of every frame (the headers "
                   "of all images are still read).")
@_json_option
def inspect(data, quick, as_json):
    """Summarise a recording and list every problem found, with its row."""
    from edgetraj.data.inspect_recording import format_inspection, inspect_recording
    from edgetraj.data.manifest import expand_recordings, is_dataset

    if len(data) == 1 and not is_dataset(data[0]):
        report = inspect_recording(data[0], quick=quick)
        _print_result(report, as_json, format_inspection)
        if not report["usable"]:
            raise EdgetrajError(f"{report['table']}: not usable: {report['fatal'][0]}")
        return
    reports = [inspect_recording(p, quick=quick) for p in expand_recordings(list(data))]
    _print_result(reports, as_json, lambda rs: "\n\n".join(format_inspection(r) for r in rs))
    bad = [r for r in reports if not r["usable"]]
    if bad:
        raise EdgetrajError(f"{', '.join(data)}: {len(bad)} of {len(reports)} drives not "
                            f"usable, first {bad[0]['table']}: {bad[0]['fatal'][0]}")


@cli.command()
@click.option("--model", "models", multiple=True, type=click.Path(), metavar="MODEL.onnx",
              help="Window or step ONNX model to time (repeatable).")
@_streaming_option("One new frame through this encoder + temporal head pair (repeatable).",
                   multiple=True)
@click.option("--torch", "torch_run", type=click.Path(), default=None, metavar="RUN",
              help="Also time this run folder's PyTorch eager FP32 model.")
@click.option("--openvino", "openvino", multiple=True, type=click.Path(), metavar="MODEL.onnx",
              help="Also time this ONNX file with OpenVINO (extra 'bench'; skipped if absent; "
                   "repeatable).")
@click.option("--data", type=click.Path(), multiple=True, callback=_one_recording,
              metavar="REC", help="Feed real frames of this recording instead of fixed-seed tensors.")
@click.option("--threads", type=int, default=2, show_default=True,
              help="Cores to pin to (the first N allowed) and intra-op threads.")
@click.option("--warmup", type=int, default=50, show_default=True, help="Untimed rounds.")
@click.option("--runs", type=int, default=500, show_default=True, help="Timed rounds.")
@click.option("--batch", type=int, default=1, show_default=True,
              help="Windows (or frames) per inference call.")
@click.option("--spinning", type=click.Choice(["auto", "on", "off"]), default="auto",
              show_default=True, help="ORT thread spinning (auto: see docs/bench.md).")
@click.option("--e2e", "e2e", multiple=True, type=click.Path(), metavar="MODEL",
              help="Also time Predictor.push on 800x600 camera frames (preprocess + model + "
                   "state) beside MODEL alone and preprocess_frame alone (repeatable).")
@click.option("--litert", "litert", multiple=True, type=click.Path(), metavar="MODEL.tflite",
              help="Also time this .tflite in the LiteRT interpreter (XNNPACK; the Arm-CPU "
                   "path; the 'npu' extra; repeatable).")
@click.option("--openvino-hint", type=click.Choice(["auto", "latency", "none"]),
              default="auto", show_default=True,
              help="OpenVINO performance hint (auto: whichever is faster, recorded).")
@click.option("--io-binding", type=click.Choice(["auto", "on", "off"]), default="auto",
              show_default=True,
              help="ORT IO binding (auto: on for step models, where it measured faster).")
@click.option("--runtime", type=click.Choice(["ort", "openvino"]), default="ort",
              show_default=True,
              help="Time --model (and --e2e's Predictor) on ONNX Runtime or OpenVINO "
                   "(extra 'bench').")
@_json_option
@click.option("--markdown", is_flag=True, help="Print a markdown table.")
@_quiet_option
def bench(models, streaming, torch_run, openvino, data, threads, warmup, runs, batch, spinning,
          e2e, litert, openvino_hint, io_binding, runtime, as_json, markdown, quiet):
    """Latency of ONNX models on pinned cores, interleaved run by run, side by side."""
    from edgetraj.bench.harness import format_markdown, format_table, run_bench

    if as_json and markdown:
        raise EdgetrajError("--json and --markdown: choose one")
    n = (len(models) + len(streaming) + len(openvino) + (torch_run is not None) + 3 * len(e2e)
         + len(litert))
    if n == 0:
        raise EdgetrajError("bench: nothing to time: give --model MODEL.onnx, --streaming "
                            "ENCODER TEMPORAL, --openvino MODEL.onnx, --e2e MODEL, --litert "
                            "MODEL.tflite or --torch RUN")
    extra = []
    if torch_run is not None:
        from edgetraj.train.torch_bench import torch_runner_for

        extra.append(torch_runner_for(torch_run))
    if litert:
        from edgetraj.bench.litert_runner import litert_runner_for

        extra += [litert_runner_for(m) for m in litert]
    on_off = {"auto": None, "on": True, "off": False}
    r = run_bench(list(models), threads=threads, warmup=warmup, runs=runs, batch=batch,
                  streaming=[tuple(p) for p in streaming], extra=extra, data=data,
                  progress=not quiet and (warmup + runs) * n >= 2000,
                  openvino=list(openvino), spinning=on_off[spinning], e2e=list(e2e),
                  openvino_hint=openvino_hint, io_binding=on_off[io_binding], runtime=runtime)
    _print_result(r, as_json, format_markdown if markdown else format_table)


@cli.command("budget")
@click.option("--model", "model", required=True, type=click.Path(), metavar="MODEL",
              help="ONNX or .tflite model to count (window, step or encoder model).")
@_streaming_option("Also cost one frame of this encoder + temporal head pair; its verdict "
                   "then decides.")
@click.option("--device", default="generic-npu-1tops", show_default=True,
              help="Shipped device name (ethos-u55-256, ethos-u65-512, k210-kpu, rpi4-cpu, "
                   "generic-npu-1tops) or a device .toml file.")
@click.option("--fps", type=float, default=10.0, show_default=True,
              help="Target frame rate the device must sustain.")
@click.option("--batch", type=int, default=1, show_default=True,
              help="Size given to the model's symbolic batch dimension.")
@click.option("--dim", "dims", multiple=True, metavar="NAME=N",
              help="Size of another symbolic input dimension (repeatable).")
@click.option("--per-layer", is_flag=True, help="Add a table with one row per node.")
@click.option("--allow-unknown", is_flag=True,
              help="Count ops without a handler as unknown (with a warning) instead of failing.")
@click.option("--max-bytes", type=int, default=2 * 1024**3, show_default=True,
              help="Refuse model files larger than this.")
@click.option("--memory-mode", default=None, metavar="MODE",
              help="Ethos-U: a Vela memory mode of the profile (U55 Shared_Sram|Sram_Only; "
                   "U65 Dedicated_Sram_384KB|Shared_Sram|Sram_Only; default: the profile's).")
@_json_option
def budget_cmd(model, streaming, device, fps, batch, dims, per_layer, allow_unknown, max_bytes,
               memory_mode, as_json):
    """Count MACs/ops of an ONNX model and judge it against a device at a frame rate.

    Over budget is exit code 3; the message says which limit."""
    import warnings

    from edgetraj.budget import budget, format_budget

    parsed = {}
    for d in dims:
        name, _, value = d.partition("=")
        if not name or not value.isdigit() or int(value) < 1:
            raise EdgetrajError(f"--dim {d!r}: expected NAME=N with N a positive integer")
        parsed[name] = int(value)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unknown ops are reported below, loudly, once
        r = budget(model, device, fps, batch, parsed, allow_unknown, max_bytes, streaming,
                   per_layer, memory_mode=memory_mode)
    unknown = sorted(set(r["unknown_ops"] + r.get("streaming", {}).get("unknown_ops", [])))
    if unknown:
        click.echo(f"edgetraj: WARNING: operators without a counting handler were NOT counted: "
                   f"{', '.join(unknown)}; the figures are lower bounds", err=True)
    _print_result(r, as_json, format_budget)
    if not r["within_budget_overall"]:
        part = r["streaming"] if r["decided_by"] == "streaming" else r
        raise EdgetrajError(f"{model}: over budget on {r['device']} at {fps:g} fps "
                            f"({r['decided_by']}): {'; '.join(part['over_budget'])}",
                            exit_code=EXIT_VERDICT_FAILED)


@cli.command()
@_run_option
@click.option("--out", default="export", show_default=True, type=click.Path(),
              help="Folder to write the ONNX models and export.json to.")
@_int8_option("Also write INT8 models (static QDQ) and judge them with the accuracy gate; "
              "--no-int8: FP32 only.")
@click.option("--calib-data", type=click.Path(), multiple=True, callback=_one_recording,
              metavar="REC",
              help="Recording for calibration and the gate (default: the run's recordings).")
@click.option("--calib-samples", type=int, default=128, show_default=True,
              help="Training-split windows to calibrate on.")
@click.option("--calibration", type=click.Choice(["minmax", "entropy", "percentile"]),
              default="minmax", show_default=True,
              help="INT8 models: how activation ranges are taken from the calibration data.")
@click.option("--per-channel/--per-tensor", default=True, show_default=True,
              help="INT8 models: one weight scale per output channel, or one per tensor.")
@click.option("--max-ade-increase", type=float, default=0.02, show_default=True,
              help="Relative INT8-vs-FP32 test ADE increase allowed (0.02 = 2 %); else exit 3.")
@click.option("--streaming-models/--no-streaming-models", "streaming_models", default=True,
              show_default=True,
              help="Also write encoder.*, temporal.* and step.* for frame-by-frame inference.")
@click.option("--runtime", type=click.Choice(["ort", "openvino"]), default="ort",
              show_default=True,
              help="INT8 models: the runtime they are made for (its --fc/--lstm defaults: ort "
                   "dynamic/dynamic, openvino static/fp32; docs/export.md). Both run on either.")
@click.option("--lstm", type=click.Choice(["dynamic", "fp32"]), default=None,
              help="INT8 models: DynamicQuantizeLSTM or keep the LSTM FP32 [default: from "
                   "--runtime].")
@click.option("--fc", type=click.Choice(["dynamic", "static"]), default=None,
              help="INT8 models: fully connected layers dynamic or static [default: from "
                   "--runtime].")
@click.option("--gemm-convs/--no-gemm-convs", default=False, show_default=True,
              help="INT8 models: AMX-INT8 conv path (faster under load or on 1 thread; "
                   "slower on a quiet machine at 2 threads, docs/export.md).")
@click.option("--target", default="host", show_default=True, metavar="host|DEVICE",
              help="host: this CPU's INT8 recipe; a device profile (e.g. ethos-u55-256): its "
                   "recipe, and for Ethos-U also full-INT8 TFLite compiled by Vela (the 'npu' "
                   "extra, docs/npu.md).")
@_json_option
def export(run, out, int8, calib_data, calib_samples, calibration, per_channel,
           max_ade_increase, streaming_models, runtime, lstm, fc, gemm_convs, target, as_json):
    """ONNX export (FP32 and INT8) with parity checks and the INT8 accuracy gate.

    A failed gate is exit code 3; the files are kept and export.json says "failed"."""
    from edgetraj.export.pipeline import export_run, format_export

    r = export_run(run, out, int8=int8, calib_data=calib_data, calib_samples=calib_samples,
                   calibration=calibration, per_channel=per_channel,
                   max_ade_increase=max_ade_increase, streaming=streaming_models,
                   runtime=runtime, lstm=lstm, fc=fc, gemm_convs=gemm_convs, target=target,
                   log=_note)
    _print_result(r, as_json, format_export)
    if r["status"] != "ok":
        raise EdgetrajError(f"{out}/export.json: {r['failure']} (files kept, marked failed)",
                            exit_code=EXIT_VERDICT_FAILED)


@cli.command()
@click.option("--model", type=click.Path(), metavar="MODEL.onnx",
              help="Exported window or step model, e.g. export/model.int8.onnx.")
@_streaming_option("Use this encoder + temporal head pair instead of --model (one encoder "
                   "run per frame).")
@click.option("--data", required=True, type=click.Path(), multiple=True,
              callback=_one_recording, metavar="REC",
              help="Recording folder or annotation table to predict on.")
@click.option("--out", default="predictions", show_default=True, type=click.Path(),
              help="Output folder (predictions.json/.csv, frames/*.png, predictions.mp4).")
@click.option("--video", is_flag=True, help="Also write predictions.mp4 (truth blue, predicted red).")
@click.option("--video-fps", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Frame rate of predictions.mp4 (default: the recording's real time).")
@click.option("--every", type=int, default=10, show_default=True,
              help="Write a PNG of every N-th predicted frame (0: none).")
@click.option("--threads", type=int, default=2, show_default=True,
              help="Inference threads (ORT intra-op, or OpenVINO's).")
@click.option("--runtime", type=click.Choice(["ort", "openvino"]), default="ort",
              show_default=True, help="ONNX Runtime, or OpenVINO (extra 'bench').")
@_overwrite_option
@_json_option
def predict(model, streaming, data, out, video, video_fps, every, threads, runtime, overwrite,
            as_json):
    """Predict the ego's future path on every frame of a recording (torch-free runtime)."""
    from edgetraj.runtime.predict import format_result, predict_recording

    if bool(model) == bool(streaming):
        raise EdgetrajError("predict: give either --model MODEL.onnx or --streaming ENCODER "
                            "TEMPORAL")
    import sys

    def progress(done, total):  # a one-line counter, only where a person watches
        if sys.stderr.isatty() and (done % 25 == 0 or done == total):
            sys.stderr.write(f"\rpredict: {done}/{total} frames" + ("\n" if done == total else ""))

    r = predict_recording(model or tuple(streaming), data, out, video=video, every=every,
                          threads=threads, fps=video_fps, overwrite=overwrite,
                          progress=progress, runtime=runtime)
    _print_result(r, as_json, format_result)


@cli.command()
@click.option("--out", required=True, type=click.Path(), help="Recording folder to write.")
@click.option("--level", type=click.Choice(["1", "2"]), default="1", show_default=True,
              help="1: 1000 frames, light traffic; 2: 5000 frames, dense traffic.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of the traffic, the route and the sensor noise.")
@click.option("--frames", type=int, default=None, help="Frames to record (default: the level's).")
@click.option("--frame-interval", type=float, default=0.5, show_default=True,
              help="Seconds between recorded frames (a multiple of SUMO's 0.1 s step).")
@click.option("--network", default="ring", show_default=True, help="Shipped road network.")
@click.option("--osm", type=click.Path(), metavar="FILE",
              help="Drive on this map instead of --network: an OpenStreetMap extract (.osm) "
                   "or a SUMO network (.net.xml, .net.xml.gz).")
@click.option("--sensor-noise", is_flag=True, help="Add seeded Gaussian IMU/gyro noise.")
@click.option("--camera-ahead", type=float, default=0.0, show_default=True,
              help="Metres the BEV camera sits ahead of the ego (0: the paper's camera).")
@click.option("--flat-road", is_flag=True,
              help="Flat asphalt colours as in recordings before the road texture (default: a "
                   "seeded textured surface, docs/simulator.md).")
@click.option("--seeds", default=None, metavar="LIST",
              help="Many drives, one per Ray task, into the dataset folder --out, e.g. 0-31 "
                   "(the 'scale' extra); a re-run skips finished drives.")
@click.option("--address", default=None, metavar="ADDR",
              help="With --seeds: a Ray cluster (HOST:PORT, ray://HOST:PORT, auto; default "
                   "RAY_ADDRESS, else this machine).")
@click.option("--workers", type=click.IntRange(1), default=None,
              help="With --seeds: drives at once (default: all cores).")
@click.option("--frame-store/--no-frame-store", default=False,
              help="With --seeds: also build each drive's frame store at the model's size.")
@_overwrite_option
@_quiet_option
@_json_option
def simulate(out, level, seed, frames, frame_interval, network, osm, sensor_noise, camera_ahead,
             flat_road, seeds, address, workers, frame_store, overwrite, quiet, as_json):
    """Simulate a Level 1/2 recording with SUMO and the BEV camera renderer (with --seeds:
    a dataset of many drives on Ray, with a dataset.json manifest)."""
    import sys

    from edgetraj.sim import simulate as run_simulation

    if seeds is not None:
        return _simulate_many(out, level, seeds, frames, address, workers, frame_store, quiet,
                              as_json, overwrite, frame_interval=frame_interval,
                              network=network, osm=osm, sensor_noise=sensor_noise,
                              camera_ahead_m=camera_ahead, road_texture=not flat_road)
    if address or workers or frame_store:
        raise EdgetrajError("--address/--workers/--frame-store: only with --seeds")

    with click.progressbar(length=1, label="simulate", hidden=quiet, file=sys.stderr) as bar:
        def on_frame(done, total):
            bar.length = total
            bar.update(done - bar.pos)

        r = run_simulation(out, level=int(level), seed=seed, frames=frames,
                           frame_interval=frame_interval, network=network, osm=osm,
                           overwrite=overwrite, sensor_noise=sensor_noise,
                           camera_ahead_m=camera_ahead, on_frame=on_frame,
                           road_texture=not flat_road)

    def summary_line(r):
        tags = ", ".join(f"{k} {v}" for k, v in r["tags"].items())
        return (f"recording {out}: {r['frames']} frames in {r['timings']['total_s']:.1f} s "
                f"(teleports {r['traffic']['teleports']}, passes {r['traffic']['passes']}); "
                f"tags: {tags}")

    _print_result(r, as_json, summary_line)


def _simulate_many(out, level, seeds, frames, address, workers, frame_store, quiet, as_json,
                   overwrite, **simulate_kwargs) -> None:
    """`simulate --seeds`: edgetraj.scale.simulate_many, one drive per Ray task."""
    if overwrite:
        raise EdgetrajError("--overwrite: not with --seeds (a re-run keeps finished drives and "
                            "simulates missing or changed ones)")
    from edgetraj.config import DataConfig
    from edgetraj.scale import parse_seeds, simulate_many

    d = DataConfig()
    r = simulate_many(out, int(level), parse_seeds(seeds), frames=frames, address=address,
                      workers=workers, progress=not quiet,
                      frame_store_size=(d.image_width, d.image_height) if frame_store else None,
                      **simulate_kwargs)
    _print_result(r, as_json, lambda r: (
        f"dataset {out}: {len(r['simulated'])} drives simulated, {len(r['skipped'])} already "
        f"complete in {r['wall_s']:.0f} s (Ray start-up {r['ray_start_s']:.1f} s); "
        f"manifest {r['manifest']}"))


@cli.command()
@_recordings_option
@click.option("--out", required=True, type=click.Path(), metavar="RUN",
              help="Run folder to write.")
@click.option("--mine", "mine", multiple=True, type=click.Path(), metavar="REC",
              help="More recordings of which only the zebra-approach windows (a pedestrian "
                   "on a crossing ahead, or a stop) are trained on; repeat for several.")
@click.option("--config", "config_path", type=click.Path(), metavar="FILE.toml",
              help="TOML config file ([data], [model], [train] tables).")
@_set_option
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last epoch.")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(1, 1024),
              help="Data-parallel processes (DDP on Ray Train, each with train.threads "
                   "threads; extra `ddp`, docs/scale.md); 1 trains in this process.")
@click.option("--address", metavar="ADDR",
              help="With --workers > 1: the Ray cluster (HOST:PORT, ray://HOST:PORT, auto); "
                   "default: this machine.")
@_quiet_option
@_json_option
def train(data, out, mine, config_path, overrides, resume, workers, address, quiet, as_json):
    """Train the CNN-LSTM on the recordings' train split."""
    from edgetraj.config import load_config

    cfg = load_config(config_path, list(overrides))
    if workers > 1:
        from edgetraj.scale.ddp_train import train_ddp

        run = train_ddp(list(data), out, cfg, workers=workers, address=address, resume=resume,
                        log=_note, mine=list(mine))
    elif address:
        raise EdgetrajError("--address: only with --workers 2 or more (one worker trains in "
                            "this process)")
    else:
        from edgetraj.train.loop import train as train_run

        run = train_run(list(data), out, cfg, resume=resume, progress=not quiet, log=_note,
                        mine=list(mine))

    def summary_line(run):
        sel = run["selected_on"]
        return (f"run {out}: best epoch {run['best_epoch']} ({sel.replace('_', ' ')} "
                f"{run['best_' + sel]:.4f}), "
                f"{run['parameters']:,} parameters, windows {run['windows']}")

    _print_result(run, as_json, summary_line)


@cli.command()
@_run_option
@_recordings_option
@click.option("--split", type=click.Choice(["train", "val", "test"]), default="test",
              show_default=True, help="Which split of the recordings to evaluate on.")
@click.option("--plot", type=click.Path(), metavar="FILE.png",
              help="Write a PNG of truth vs predicted paths.")
@_json_option
def evaluate(run, data, split, plot, as_json):
    """ARMSE, AMAPE, AED, ADE, FDE on a split, beside the kinematic baselines."""
    from edgetraj.eval.evaluate import format_evaluation
    from edgetraj.train.run_eval import evaluate_run

    r = evaluate_run(run, list(data), split, plot=plot)
    _print_result(r, as_json, format_evaluation)


@cli.command()
@click.option("--data", "data", multiple=True, required=True, type=click.Path(), metavar="REC",
              help="One recording per level (Level 1, Level 2, ...); repeat.")
@click.option("--out", default="ablation", show_default=True, type=click.Path(),
              help="Folder for ablation.md/.json/.png and the runs and exports.")
@click.option("--lstm-layers", default="1,2,3,4", show_default=True,
              help="Comma-separated LSTM depths to compare.")
@click.option("--seeds", default=3, show_default=True, type=click.IntRange(1, 20),
              help="Training seeds per depth and level.")
@_set_option
@click.option("--quick", is_flag=True, help="CI-sized: depths 1,2, one seed, two epochs.")
@_int8_option("Also export every variant to INT8 and evaluate it; --no-int8: FP32 only.")
@_quiet_option
@_json_option
def ablate(data, out, lstm_layers, seeds, overrides, quick, int8, quiet, as_json):
    """The paper's Table 3: LSTM depth x level, several seeds, FP32 and INT8."""
    from pathlib import Path

    from edgetraj.train.ablate import QUICK, format_markdown, run_ablation

    try:
        depths = tuple(int(d) for d in lstm_layers.split(",") if d.strip())
    except ValueError:
        raise EdgetrajError(f"--lstm-layers {lstm_layers!r}: expected e.g. 1,2,3,4") from None
    overrides = list(overrides)
    if quick:
        depths, seeds = QUICK["lstm_layers"], QUICK["seeds"]
        overrides = QUICK["overrides"] + overrides
    levels = {}
    for d in data:
        name = Path(d).name if Path(d).is_dir() else Path(d).parent.name
        levels[name if name not in levels else f"{name}-{len(levels)}"] = [d]
    r = run_ablation(levels, out, depths, seeds, overrides, int8=int8, progress=not quiet,
                     log=_note)
    _print_result(r, as_json, format_markdown)
    _note(f"wrote {Path(out) / 'ablation.md'}, ablation.json, ablation.png")


@cli.command()
@_run_option
@_recordings_option
@click.option("--int8-model", type=click.Path(), metavar="MODEL.onnx",
              help="Exported INT8 window model to compare with the run's FP32 model.")
@click.option("--out", default="report", show_default=True, type=click.Path(),
              help="Folder for safety.json/.md and the figures.")
@_json_option
def report(run, data, int8_model, out, as_json):
    """Safety metrics per scenario tag and the results figures for one run."""
    from pathlib import Path

    from edgetraj.eval.report import format_safety
    from edgetraj.train.run_eval import make_report

    rep = make_report(run, list(data), out, int8_model)
    _print_result(rep, as_json, format_safety)
    written = sorted(p.name for p in Path(out).iterdir() if not p.name.startswith("."))
    _note(f"wrote {out}: {', '.join(written)}")
    if rep["speed_profile"] is None:
        _note("no speed profile: the test split has no window in which the ego stops")


@cli.command()
@_recordings_option
@click.option("--space", default="paper", show_default=True, metavar="paper|SPACE.toml",
              help="Search space: the paper's table (paper) or a space file (docs/sweep.md).")
@click.option("--trials", type=click.IntRange(1), required=True, help="Trials to run.")
@click.option("--device", required=True, metavar="PROFILE",
              help="Device profile a trial's INT8 model must fit (a shipped name or a .toml).")
@click.option("--fps", type=float, default=10.0, show_default=True,
              help="Frame rate the device must sustain.")
@click.option("--out", default="sweep", show_default=True, type=click.Path(), metavar="SWEEP",
              help="Folder for trials.csv/.json, pareto.png, best.toml, test.json.")
@click.option("--address", default=None, metavar="ADDR",
              help="Ray cluster (HOST:PORT, ray://HOST:PORT, auto); default: this machine.")
@click.option("--max-concurrent", type=click.IntRange(1), default=2, show_default=True,
              help="Trials at a time.")
@click.option("--epochs", type=click.IntRange(1), default=None,
              help="Fix train.epochs for every trial (a quick pass over a space).")
@click.option("--workers-per-trial", type=click.IntRange(1), default=1, show_default=True,
              help="Data-parallel workers of each trial's training (DDP on Ray Train, the "
                   "ddp extra; docs/scale.md).")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seeds the searcher and the trials' training.")
@click.option("--resume", is_flag=True, help="Continue the sweep in --out.")
@click.option("--quiet", is_flag=True, help="No line per finished trial.")
@_json_option
def sweep(data, space, trials, device, fps, out, address, max_concurrent, epochs,
          workers_per_trial, seed, resume, quiet, as_json):
    """Hyperparameter search on Ray Tune (ASHA + Optuna) for the most accurate model that fits
    a device (the 'sweep' extra); test numbers never steer it."""
    from edgetraj.scale.sweep import format_summary, run_sweep

    result = run_sweep(list(data), space, trials, device, fps=fps, out=out, address=address,
                       resume=resume, max_concurrent=max_concurrent, seed=seed, epochs=epochs,
                       workers_per_trial=workers_per_trial,
                       log=(lambda m: None) if quiet else _note)
    _print_result(result, as_json, format_summary)


def main() -> None:
    cli(prog_name="edgetraj")


if __name__ == "__main__":  # `python -m edgetraj.cli`, e.g. to run a worktree's code
    main()
