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


def main() -> None:
    cli(prog_name="edgetraj")
