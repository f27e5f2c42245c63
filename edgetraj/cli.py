"""The `edgetraj` command line: one thin click command per verb over a library function.

Heavy imports (torch, onnxruntime, cv2) happen inside the commands so `edgetraj --help` is
fast and the runtime commands never import torch. A user mistake raises EdgetrajError, which
`main` prints as one line with exit code 2.
"""

from __future__ import annotations

import click

from edgetraj import __version__
from edgetraj.errors import EdgetrajError


class _Group(click.Group):
    """Turns a user mistake (EdgetrajError) into one line on stderr and its exit code."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except EdgetrajError as e:
            click.echo(f"edgetraj: error: {e}", err=True)
            ctx.exit(e.exit_code)


@click.group(cls=_Group)
@click.version_option(__version__, prog_name="edgetraj")
def cli():
    """Short-term ego-trajectory prediction, from BEV frames to a <1 TOPS device."""


def _echo_json(obj) -> None:
    from edgetraj.atomic import to_json

    click.echo(to_json(obj))


@cli.command()
@click.argument("recording", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
def inspect(recording, as_json):
    """Summarise a recording and list every problem found, with its row."""
    from edgetraj.data.inspect_recording import format_report, inspect_recording

    report = inspect_recording(recording)
    if as_json:
        _echo_json(report)
    else:
        click.echo(format_report(report))
    if not report["usable"]:
        raise EdgetrajError(f"{report['table']}: not usable: {report['fatal'][0]}")


# --- commands of later stages are added below this line, one block each ------------------


@cli.command()
@click.argument("models", nargs=-1, type=click.Path())
@click.option("--threads", type=int, default=2, show_default=True,
              help="Cores to pin to (the first N allowed) and intra-op threads.")
@click.option("--warmup", type=int, default=50, show_default=True, help="Untimed rounds.")
@click.option("--runs", type=int, default=500, show_default=True, help="Timed rounds.")
@click.option("--batch", type=int, default=1, show_default=True)
@click.option("--streaming", "streaming", nargs=2, multiple=True, type=click.Path(),
              metavar="ENCODER TEMPORAL", help="One new frame through encoder + temporal head "
              "(repeatable).")
@click.option("--torch", "torch_run", type=click.Path(), default=None, metavar="RUN",
              help="Also time the run's PyTorch eager FP32 model.")
@click.option("--openvino", "openvino", multiple=True, type=click.Path(), metavar="MODEL",
              help="Also time this ONNX file with OpenVINO (extra 'bench'; skipped if absent).")
@click.option("--data", type=click.Path(), default=None, metavar="REC",
              help="Feed real frames of this recording instead of fixed-seed tensors.")
@click.option("--spinning", type=click.Choice(["auto", "on", "off"]), default="auto",
              show_default=True, help="ORT thread spinning (auto: see docs/bench.md).")
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
@click.option("--markdown", is_flag=True, help="Print a markdown table.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def bench(models, threads, warmup, runs, batch, streaming, torch_run, openvino, data, spinning,
          as_json, markdown, quiet):
    """Latency of ONNX models on pinned cores, interleaved run by run, side by side."""
    from edgetraj.bench.harness import format_markdown, format_table, run_bench

    if as_json and markdown:
        raise EdgetrajError("--json and --markdown: choose one")
    n = len(models) + len(streaming) + len(openvino) + (torch_run is not None)
    extra = []
    if torch_run is not None:
        from edgetraj.train.torch_bench import torch_runner_for

        extra.append(torch_runner_for(torch_run))
    r = run_bench(list(models), threads=threads, warmup=warmup, runs=runs, batch=batch,
                  streaming=[tuple(p) for p in streaming], extra=extra, data=data,
                  progress=not quiet and (warmup + runs) * max(n, 1) >= 2000,
                  openvino=list(openvino), spinning={"auto": None, "on": True,
                                                     "off": False}[spinning])
    if as_json:
        _echo_json(r)
    else:
        click.echo(format_markdown(r) if markdown else format_table(r))


@cli.command("budget")
@click.argument("model", type=click.Path())
@click.option("--device", default="generic-npu-1tops", show_default=True,
              help="Shipped device name (ethos-u55-256, ethos-u65-512, k210-kpu, rpi4-cpu, "
                   "generic-npu-1tops) or a device .toml file.")
@click.option("--fps", type=float, default=10.0, show_default=True, help="Frame rate to meet.")
@click.option("--batch", type=int, default=1, show_default=True,
              help="Size given to the model's symbolic batch dimension.")
@click.option("--dim", "dims", multiple=True, metavar="NAME=N",
              help="Size of another symbolic input dimension (repeatable).")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@click.option("--per-layer", is_flag=True, help="Add a table with one row per node.")
@click.option("--streaming", nargs=2, type=click.Path(), default=None,
              metavar="ENCODER TEMPORAL", help="Also cost one frame of the streaming pair.")
@click.option("--allow-unknown", is_flag=True,
              help="Count ops without a handler as unknown (with a warning) instead of failing.")
@click.option("--max-bytes", type=int, default=2 * 1024**3, show_default=True,
              help="Refuse model files larger than this.")
def budget_cmd(model, device, fps, batch, dims, as_json, per_layer, streaming, allow_unknown,
               max_bytes):
    """Count MACs/ops of an ONNX model and judge it against a device at a frame rate.

    Exit 0 within budget, 1 over budget (the message says which limit), 2 bad input."""
    import warnings

    from edgetraj.budget import budget, format_report

    parsed = {}
    for d in dims:
        name, _, value = d.partition("=")
        if not name or not value.isdigit() or int(value) < 1:
            raise EdgetrajError(f"--dim {d!r}: expected NAME=N with N a positive integer")
        parsed[name] = int(value)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unknown ops are reported below, loudly, once
        r = budget(model, device, fps, batch, parsed, allow_unknown, max_bytes, streaming,
                   per_layer)
    unknown = sorted(set(r["unknown_ops"] + r.get("streaming", {}).get("unknown_ops", [])))
    if unknown:
        click.echo(f"edgetraj: WARNING: operators without a counting handler were NOT counted: "
                   f"{', '.join(unknown)}; the figures are lower bounds", err=True)
    _echo_json(r) if as_json else click.echo(format_report(r))
    if not r["within_budget_overall"]:
        part = r["streaming"] if r["decided_by"] == "streaming" else r
        raise EdgetrajError(f"{model}: over budget on {r['device']} at {fps:g} fps "
                            f"({r['decided_by']}): {'; '.join(part['over_budget'])}", exit_code=1)


@cli.command()
@click.option("--run", "run", required=True, type=click.Path(), help="Run folder from train.")
@click.option("--out", default="export", show_default=True, type=click.Path())
@click.option("--int8/--no-int8", default=False, show_default=True,
              help="Also write INT8 models (static QDQ) and run the accuracy gate.")
@click.option("--calib-data", type=click.Path(), default=None,
              help="Recording for calibration and the gate (default: the run's recordings).")
@click.option("--calib-samples", type=int, default=128, show_default=True,
              help="Training-split windows to calibrate on.")
@click.option("--calibration", type=click.Choice(["minmax", "entropy", "percentile"]),
              default="minmax", show_default=True)
@click.option("--per-channel/--per-tensor", default=True, show_default=True)
@click.option("--max-ade-increase", type=float, default=0.02, show_default=True,
              help="Relative INT8-vs-FP32 test ADE increase allowed (0.02 = 2 %); else exit 1.")
@click.option("--streaming/--no-streaming", default=True, show_default=True,
              help="Also write encoder.* and temporal.* for frame-by-frame inference.")
@click.option("--lstm", type=click.Choice(["dynamic", "fp32"]), default="dynamic",
              show_default=True, help="INT8 models: DynamicQuantizeLSTM or keep the LSTM FP32.")
@click.option("--fc", type=click.Choice(["dynamic", "static"]), default="dynamic",
              show_default=True, help="INT8 models: fully connected layers dynamic or static.")
@click.option("--gemm-convs/--no-gemm-convs", default=False, show_default=True,
              help="INT8 models: AMX-INT8 conv path (faster under load or on 1 thread; "
                   "slower on a quiet machine at 2 threads, docs/export.md).")
@click.option("--json", "as_json", is_flag=True)
def export(run, out, int8, calib_data, calib_samples, calibration, per_channel,
           max_ade_increase, streaming, lstm, fc, gemm_convs, as_json):
    """ONNX export (FP32, optional INT8) with parity checks and the INT8 accuracy gate."""
    from edgetraj.export.pipeline import export_run, format_report

    r = export_run(run, out, int8=int8, calib_data=calib_data, calib_samples=calib_samples,
                   calibration=calibration, per_channel=per_channel,
                   max_ade_increase=max_ade_increase, streaming=streaming, lstm=lstm, fc=fc,
                   gemm_convs=gemm_convs, log=lambda m: click.echo(m, err=True))
    _echo_json(r) if as_json else click.echo(format_report(r))
    if r["status"] != "ok":
        raise EdgetrajError(f"{out}/export.json: {r['failure']} (files kept, marked failed)",
                            exit_code=1)


@cli.command()
@click.option("--model", type=click.Path(), help="Exported window model, e.g. export/model.int8.onnx.")
@click.option("--streaming", nargs=2, type=click.Path(), metavar="ENCODER TEMPORAL",
              help="Use the streaming pair instead of --model (one encoder run per frame).")
@click.option("--data", required=True, type=click.Path(), help="Recording folder or table.")
@click.option("--out", default="predictions", show_default=True, type=click.Path(),
              help="Output folder (predictions.json/.csv, frames/*.png, predictions.mp4).")
@click.option("--video", is_flag=True, help="Also write predictions.mp4 (truth blue, predicted red).")
@click.option("--every", type=int, default=10, show_default=True,
              help="Write a PNG of every N-th predicted frame (0: none).")
@click.option("--fps", type=float, default=None, help="Video frame rate (default: real time).")
@click.option("--threads", type=int, default=2, show_default=True)
@click.option("--overwrite", is_flag=True, help="Replace a non-empty --out folder.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def predict(model, streaming, data, out, video, every, fps, threads, overwrite, as_json):
    """Predict the ego's future path on every frame of a recording (torch-free runtime)."""
    from edgetraj.runtime.predict import format_result, predict_recording

    if bool(model) == bool(streaming):
        raise EdgetrajError("predict: give either --model MODEL.onnx or --streaming ENCODER TEMPORAL")
    import sys

    def progress(done, total):  # a one-line counter, only where a person watches
        if sys.stderr.isatty() and (done % 25 == 0 or done == total):
            sys.stderr.write(f"\rpredict: {done}/{total} frames" + ("\n" if done == total else ""))

    r = predict_recording(model or tuple(streaming), data, out, video=video, every=every,
                          threads=threads, fps=fps, overwrite=overwrite, progress=progress)
    if as_json:
        _echo_json(r)
    else:
        click.echo(format_result(r))


@cli.command()
@click.option("--level", type=click.Choice(["1", "2"]), default="1", show_default=True,
              help="1: 1000 frames, light traffic; 2: 5000 frames, dense traffic.")
@click.option("--out", required=True, type=click.Path(), help="Recording folder to write.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--frames", type=int, default=None, help="Frames to record (default: the level's).")
@click.option("--frame-interval", type=float, default=0.5, show_default=True,
              help="Seconds between recorded frames (a multiple of SUMO's 0.1 s step).")
@click.option("--network", default="ring", show_default=True, help="Shipped road network.")
@click.option("--osm", type=click.Path(), help="Drive on an OpenStreetMap extract instead.")
@click.option("--sensor-noise", is_flag=True, help="Add seeded Gaussian IMU/gyro noise.")
@click.option("--camera-ahead", type=float, default=0.0, show_default=True,
              help="Metres the BEV camera sits ahead of the ego (0: the paper's camera).")
@click.option("--overwrite", is_flag=True, help="Replace a non-empty --out folder.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def simulate(level, out, seed, frames, frame_interval, network, osm, sensor_noise, camera_ahead,
             overwrite, quiet):
    """Simulate a Level 1/2 recording with SUMO and the BEV camera renderer."""
    import sys

    from edgetraj.sim import simulate as run_simulation

    with click.progressbar(length=1, label="simulate", hidden=quiet, file=sys.stderr) as bar:
        def on_frame(done, total):
            bar.length = total
            bar.update(done - bar.pos)

        r = run_simulation(out, level=int(level), seed=seed, frames=frames,
                           frame_interval=frame_interval, network=network, osm=osm,
                           overwrite=overwrite, sensor_noise=sensor_noise,
                           camera_ahead_m=camera_ahead, on_frame=on_frame)
    tags = ", ".join(f"{k} {v}" for k, v in r["tags"].items())
    click.echo(f"recording {out}: {r['frames']} frames in {r['timings']['total_s']:.1f} s "
               f"(teleports {r['traffic']['teleports']}, passes {r['traffic']['passes']}); "
               f"tags: {tags}")


def _config_options(f):
    f = click.option("--set", "overrides", multiple=True, metavar="SECTION.FIELD=VALUE",
                     help="Override one config field, e.g. --set model.lstm_layers=3.")(f)
    f = click.option("--config", "config_path", type=click.Path(),
                     help="TOML config file ([data], [model], [train] tables).")(f)
    return f


@cli.command()
@click.option("--data", "data", multiple=True, required=True, type=click.Path(),
              help="Recording folder or annotation table; repeat for several.")
@click.option("--out", required=True, type=click.Path(), help="Run folder to write.")
@click.option("--mine", "mine", multiple=True, type=click.Path(),
              help="More recordings of which only the zebra-approach windows (a pedestrian "
                   "on a crossing ahead, or a stop) are trained on; repeat for several.")
@_config_options
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last epoch.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def train(data, out, mine, config_path, overrides, resume, quiet):
    """Train the CNN-LSTM on the recordings' train split."""
    from edgetraj.config import load_config
    from edgetraj.train.loop import train as train_run

    cfg = load_config(config_path, list(overrides))
    run = train_run(list(data), out, cfg, resume=resume, progress=not quiet,
                    log=lambda m: click.echo(m, err=True), mine=list(mine))
    sel = run["selected_on"]
    click.echo(f"run {out}: best epoch {run['best_epoch']} ({sel.replace('_', ' ')} "
               f"{run['best_' + sel]:.4f}), "
               f"{run['parameters']:,} parameters, windows {run['windows']}")


@cli.command()
@click.option("--run", "run", required=True, type=click.Path(), help="Run folder from train.")
@click.option("--data", "data", multiple=True, required=True, type=click.Path())
@click.option("--split", type=click.Choice(["train", "val", "test"]), default="test",
              show_default=True)
@click.option("--plot", type=click.Path(), help="Write a PNG of truth vs predicted paths.")
@click.option("--json", "as_json", is_flag=True)
def evaluate(run, data, split, plot, as_json):
    """ARMSE, AMAPE, AED, ADE, FDE on a split, beside the kinematic baselines."""
    from edgetraj.eval.evaluate import format_evaluation
    from edgetraj.train.run_eval import evaluate_run

    r = evaluate_run(run, list(data), split, plot=plot)
    _echo_json(r) if as_json else click.echo(format_evaluation(r))


@cli.command()
@click.option("--data", "data", multiple=True, required=True, type=click.Path(),
              help="One recording per level (Level 1, Level 2, ...); repeat.")
@click.option("--lstm-layers", default="1,2,3,4", show_default=True,
              help="Comma-separated LSTM depths to compare.")
@click.option("--seeds", default=3, show_default=True, type=click.IntRange(1, 20))
@click.option("--out", default="ablation", show_default=True, type=click.Path())
@_config_options
@click.option("--quick", is_flag=True, help="CI-sized: depths 1,2, one seed, two epochs.")
@click.option("--no-int8", is_flag=True, help="Skip the INT8 export and evaluation.")
def ablate(data, lstm_layers, seeds, out, config_path, overrides, quick, no_int8):
    """The paper's Table 3: LSTM depth x level, several seeds, FP32 and INT8."""
    from pathlib import Path

    from edgetraj.train.ablate import QUICK, run_ablation

    try:
        depths = tuple(int(d) for d in lstm_layers.split(",") if d.strip())
    except ValueError:
        raise EdgetrajError(f"--lstm-layers {lstm_layers!r}: expected e.g. 1,2,3,4") from None
    overrides = list(overrides)
    if config_path:
        raise EdgetrajError("--config is not supported by ablate yet; use --set")
    if quick:
        depths, seeds = QUICK["lstm_layers"], QUICK["seeds"]
        overrides = QUICK["overrides"] + overrides
    levels = {}
    for d in data:
        name = Path(d).name if Path(d).is_dir() else Path(d).parent.name
        levels[name if name not in levels else f"{name}-{len(levels)}"] = [d]
    r = run_ablation(levels, out, depths, seeds, overrides, int8=not no_int8)
    from edgetraj.train.ablate import format_markdown

    click.echo(format_markdown(r))
    click.echo(f"wrote {Path(out) / 'ablation.md'}, ablation.json, ablation.png")


@cli.command()
@click.option("--run", "run", required=True, type=click.Path(), help="Run folder from train.")
@click.option("--data", "data", multiple=True, required=True, type=click.Path())
@click.option("--int8-model", type=click.Path(), help="Exported INT8 window model to compare.")
@click.option("--out", default="report", show_default=True, type=click.Path())
def report(run, data, int8_model, out):
    """Safety metrics per scenario tag and the results figures for one run."""
    from pathlib import Path

    from edgetraj.eval.report import format_safety
    from edgetraj.train.run_eval import make_report

    rep = make_report(run, list(data), out, int8_model)
    click.echo(format_safety(rep))
    written = sorted(p.name for p in Path(out).iterdir() if not p.name.startswith("."))
    click.echo(f"wrote {out}: {', '.join(written)}")
    if rep["speed_profile"] is None:
        click.echo("no speed profile: the test split has no window in which the ego stops",
                   err=True)


def main() -> None:
    cli(prog_name="edgetraj")
