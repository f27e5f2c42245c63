"""Shared fixtures: small recordings in the paper's format that the tests write themselves
(the writer itself is edgetraj.testing, which the benchmarks use too)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from edgetraj.testing import write_synthetic_recording

REFERENCE = Path(__file__).resolve().parents[1].parent / "shared" / "reference"
REFERENCE_TABLE = REFERENCE / "carla_level1_annotations_head60.tsv"


@pytest.fixture(scope="session")
def synthetic_recording(tmp_path_factory) -> Path:
    """A read-only 80-frame recording shared by the tests (copy it before changing it)."""
    out = tmp_path_factory.mktemp("rec") / "synthetic"
    write_synthetic_recording(out, n_frames=80, seed=0)
    return out


@pytest.fixture
def recording_copy(synthetic_recording, tmp_path) -> Path:
    dst = tmp_path / "rec"
    shutil.copytree(synthetic_recording, dst)
    return dst


@pytest.fixture
def reference_table() -> Path:
    if not REFERENCE_TABLE.is_file():
        # CI always has ../shared beside the checkout: there the real sample must be read
        if os.environ.get("CI"):
            pytest.fail(f"reference sample not found at {REFERENCE_TABLE} (CI must have it)")
        pytest.skip(f"reference sample not found at {REFERENCE_TABLE}")
    return REFERENCE_TABLE


__all__ = ["write_synthetic_recording", "REFERENCE_TABLE", "TINY_OVERRIDES", "tiny_config",
           "train_tiny"]


# A tiny but complete configuration: every stage runs for real, in seconds.
TINY_OVERRIDES = [
    "data.n_past=3", "data.horizon=3", "data.image_width=64", "data.image_height=48",
    "model.stem_channels=16", "model.conv_channels=32,32,64", "model.squeeze_channels=8",
    "model.enc_fc1=64", "model.enc_fc2=32", "model.lstm_hidden=32", "model.head_fc1=32",
    "model.head_fc2=32", "train.epochs=3", "train.batch_size=16", "train.patience=10",
]


def tiny_config(*extra: str):
    from edgetraj.config import load_config

    return load_config(None, TINY_OVERRIDES + list(extra))


def train_tiny(data, out: Path, *extra: str, **kwargs) -> dict:
    """`train` on recording `data` (or a list of them) into `out` with the tiny config plus
    `extra` overrides, quietly; `kwargs` go to train (resume, mine). Returns run.json."""
    from edgetraj.train.loop import train

    paths = list(data) if isinstance(data, list | tuple) else [data]
    return train(paths, out, tiny_config(*extra), progress=False, log=lambda m: None, **kwargs)


@pytest.fixture(scope="session")
def trained_run(synthetic_recording, tmp_path_factory) -> Path:
    """A run folder trained for 3 epochs with the tiny config (read-only: copy to change)."""
    out = tmp_path_factory.mktemp("run") / "run"
    train_tiny(synthetic_recording, out)
    return out


# --- export (owned by the export engineer): the tiny run exported once per session ---------
@pytest.fixture(scope="session")
def exported_dir(trained_run, tmp_path_factory) -> Path:
    """`export_run(trained_run, ...)` with INT8 and streaming models (read-only: copy it
    before changing it). Holds model/encoder/temporal .{fp32,int8}.onnx and export.json."""
    from edgetraj.export.pipeline import export_run

    out = tmp_path_factory.mktemp("export") / "export"
    export_run(trained_run, out, int8=True, streaming=True, calib_samples=16)
    return out


@pytest.fixture(scope="session")
def openvino_exported_dir(trained_run, tmp_path_factory) -> Path:
    """The same run exported through the CLI with `--runtime openvino` (read-only)."""
    from click.testing import CliRunner

    from edgetraj.cli import cli

    out = tmp_path_factory.mktemp("export-openvino") / "export"
    res = CliRunner().invoke(cli, ["export", "--run", str(trained_run), "--out", str(out),
                                   "--calib-samples", "16", "--runtime", "openvino"])
    assert res.exit_code == 0, res.output
    return out
