"""The `edgetraj` command line: one thin click command per verb over a library function.

Heavy imports (torch, onnxruntime, cv2) happen inside the commands so `edgetraj --help` is
fast and the runtime commands never import torch. A user mistake raises EdgetrajError, which
`main` prints as one line with exit code 2.
"""

from __future__ import annotations

import json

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
    from edgetraj.atomic import _json_default

    click.echo(json.dumps(obj, indent=2, default=_json_default))


@cli.command()
@click.argument("recording", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
def inspect(recording, as_json):
    """Summarise a recording and list every problem found, with its row."""
    from edgetraj.inspect_recording import format_report, inspect_recording

    report = inspect_recording(recording)
    if as_json:
        _echo_json(report)
    else:
        click.echo(format_report(report))
    if not report["usable"]:
        raise EdgetrajError(f"{report['table']}: not usable: {report['fatal'][0]}")


# --- commands of later stages are added below this line, one block each ------------------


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
@_config_options
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last epoch.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def train(data, out, config_path, overrides, resume, quiet):
    """Train the CNN-LSTM on the recordings' train split."""
    from edgetraj.config import load_config
    from edgetraj.train import train as train_run

    cfg = load_config(config_path, list(overrides))
    run = train_run(list(data), out, cfg, resume=resume, progress=not quiet,
                    log=lambda m: click.echo(m, err=True))
    click.echo(f"run {out}: best epoch {run['best_epoch']} (val loss {run['best_val_loss']:.4f}), "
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
    from edgetraj.evaluate import evaluate_run, format_evaluation

    r = evaluate_run(run, list(data), split, plot=plot)
    click.echo(json.dumps(r, indent=2) if as_json else format_evaluation(r))


def main() -> None:
    cli(prog_name="edgetraj")
