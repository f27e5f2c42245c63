"""A corpus of bad inputs and faults, one row each, through the real CLI (click's CliRunner).

Each row is a command, the exit code it must give, and a regex its one message line must
match (naming the file, row or field); the same checks then run on every row:
- no traceback (exit 1 is a bug), and no numpy repr (`np.float64(...)`) in any message;
- a failing command prints exactly one `edgetraj: error:` line;
- the folder the command writes (`out`) is as it was before when the command failed: nothing
  half-written (a new folder is absent, an existing one unchanged);
- no temporary litter anywhere in the test's folders (edgetraj.atomic's names), except the
  stranger's files a row plants to show they are kept;
- the inputs (the shared recordings, runs and models, and the row's own copies) unchanged.

Faults of the machine are real: a read-only folder and a full disk are tmpfs mounts (root
only: those rows skip with the reason where mounting is not permitted).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import pytest
from click.testing import CliRunner
from conftest import TINY_OVERRIDES

from edgetraj.cli import cli
from edgetraj.testing import random_weight, save_graph, write_synthetic_recording

TEMP_NAME = re.compile(r"\.edgetraj-\d+-[^/]*\.tmp$|\.old-\d+$")
NUMPY_REPR = re.compile(r"np\.(float|int|uint|bool)\w*\(")
SIM = "--frames 3 --quiet --flat-road"


@dataclass
class Row:
    id: str
    args: str        # the command line; {name} are the world's and the row's paths
    code: int
    message: str     # regex (with {name} paths escaped) for the error line, or the output
    out: str | None = None   # what the command writes: unchanged when it fails
    setup: str | None = None  # the name of a damage function below
    check: str | None = None  # the name of an extra check below (after the command)
    cwd: str | None = None    # run from this folder
    marks: tuple = ()


# ---- the world: shared, read-only inputs made once --------------------------------------

def _tiny_args() -> list[str]:
    return [a for o in TINY_OVERRIDES + ["train.epochs=1"] for a in ("--set", o)]


def _invoke(args: list[str]):
    return CliRunner().invoke(cli, args, prog_name="edgetraj")


def _recording(path: Path, size=(800, 600), n=40) -> Path:
    write_synthetic_recording(path, n_frames=n, seed=0, image_size=size)
    return path


def _train_and_export(root: Path, rec: Path, name: str, *extra: str) -> tuple[Path, Path]:
    run, exp = root / name, root / f"{name}-export"
    r = _invoke(["train", "--data", str(rec), "--out", str(run), "--quiet", *_tiny_args(),
                 *extra])
    assert r.exit_code == 0, r.output
    r = _invoke(["export", "--run", str(run), "--out", str(exp), "--no-int8",
                 "--no-streaming-models"])
    assert r.exit_code == 0, r.output
    return run, exp / "model.fp32.onnx"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("corpus")
    old_cache = os.environ.get("EDGETRAJ_CACHE")
    os.environ["EDGETRAJ_CACHE"] = str(root / "cache")
    w = {"rec": _recording(root / "rec"), "rec640": _recording(root / "rec640", (640, 480)),
         "rec_not43": _recording(root / "rec_not43", (160, 100), n=12)}
    mixed = root / "rec_mixed"
    shutil.copytree(w["rec"], mixed)
    small = cv2.resize(cv2.imread(str(mixed / "7.png")), (640, 480))
    cv2.imwrite(str(mixed / "7.png"), small)
    w["rec_mixed"] = mixed
    w["run"], w["model"] = _train_and_export(root, w["rec"], "run")
    w["odo_run"], w["odo_model"] = _train_and_export(root, w["rec"], "odo_run",
                                                     "--set", "model.odometry=true")
    x = random_weight("w", 4, 3, 3, 3)
    from onnx import TensorProto, helper

    w["conv"] = save_graph(root / "conv.onnx", [helper.make_node("Conv", ["x", "w"], ["y"])],
                           [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 8, 8])],
                           [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], [x])
    yield {k: Path(v) for k, v in w.items()} | {"root": root}
    if old_cache is None:
        os.environ.pop("EDGETRAJ_CACHE", None)
    else:
        os.environ["EDGETRAJ_CACHE"] = old_cache


# ---- damage: each makes the row's input in its folder `ws` from the world --------------------

def _dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


def _copy(world, ws: Path, key: str, name: str | None = None) -> Path:
    src = world[key]
    dst = ws / (name or key)
    (shutil.copytree if src.is_dir() else shutil.copy)(src, dst)
    return dst


def _edit_cell(rec: Path, row: int, column: str, value: str) -> None:
    table = rec / "annotations.tsv"
    lines = table.read_text().splitlines()
    header = lines[0].split("\t")
    cells = lines[row + 1].split("\t")
    cells[header.index(column)] = value
    lines[row + 1] = "\t".join(cells)
    table.write_text("\n".join(lines) + "\n")


def nan_speed(world, ws):
    _edit_cell(_copy(world, ws, "rec", "bad"), 11, "speed_vehicle", "nan")


def inf_speed(world, ws):
    _edit_cell(_copy(world, ws, "rec", "bad"), 11, "speed_vehicle", "inf")


def time_backwards(world, ws):
    _edit_cell(_copy(world, ws, "rec", "bad"), 9, "Timestamp", "1658834923.6")


def short_row(world, ws):
    rec = _copy(world, ws, "rec", "bad")
    table = rec / "annotations.tsv"
    lines = table.read_text().splitlines()
    lines[6] = "\t".join(lines[6].split("\t")[:5])
    table.write_text("\n".join(lines) + "\n")


def not_utf8_table(world, ws):
    rec = _copy(world, ws, "rec", "bad")
    (rec / "annotations.tsv").write_bytes(b"\xff\xfe" + (rec / "annotations.tsv").read_bytes())


def missing_image(world, ws):
    (_copy(world, ws, "rec", "bad") / "5.png").unlink()


def corrupt_image(world, ws):
    (_copy(world, ws, "rec", "bad") / "5.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")


def a_file(world, ws):
    (ws / "afile").write_text("mine\n")


def a_folder(world, ws):
    (ws / "plots").mkdir()


def killed_in_epoch_1(world, ws):
    """What a train killed (SIGKILL) in its first epoch leaves: config.json, and a temporary
    metrics file of the dead process."""
    run = ws / "run"
    run.mkdir()
    shutil.copy(world["run"] / "config.json", run / "config.json")
    (run / f".metrics.csv.edgetraj-{_dead_pid()}-abcd.tmp").write_bytes(b"")


def copied_run(world, ws):
    _copy(world, ws, "run")


def truncated_last(world, ws):
    run = _copy(world, ws, "run")
    data = (run / "last.safetensors").read_bytes()
    (run / "last.safetensors").write_bytes(data[: len(data) // 3])


def truncated_model(world, ws):
    run = _copy(world, ws, "run")
    data = (run / "model.safetensors").read_bytes()
    (run / "model.safetensors").write_bytes(data[: len(data) // 3])


def corrupt_state(world, ws):
    run = _copy(world, ws, "run")
    (run / "state.json").write_text((run / "state.json").read_text()[:40])


def truncated_run_json(world, ws):
    run = _copy(world, ws, "run")
    (run / "run.json").write_text((run / "run.json").read_text()[:60])


def null_best_val_one_more_epoch(world, ws):
    """A state whose best score was not finite (strict JSON wrote it as null), continued by
    one more epoch."""
    run = _copy(world, ws, "run")
    st = json.loads((run / "state.json").read_text())
    (run / "state.json").write_text(json.dumps(st | {"best_val": None}))
    cfg = json.loads((run / "config.json").read_text())
    cfg["train"]["epochs"] = 2
    (run / "config.json").write_text(json.dumps(cfg))


def stranger_in_out(world, ws):
    (ws / "run").mkdir()
    (ws / "run" / "notes.txt").write_text("mine\n")


def stale_temps_beside_out(world, ws):
    """A killed writer's hidden temporary folder beside --out (ours: marker and a dead PID),
    and a stranger's look-alike that must be kept."""
    stale = ws / f".out.edgetraj-{_dead_pid()}-k1ll.tmp"
    stale.mkdir()
    (stale / "0.png").write_bytes(b"half")
    (ws / ".out.someone-else.tmp").write_text("not ours\n")


def stale_sim_work_folder(world, ws):
    work = Path(tempfile.gettempdir()) / f".edgetraj-sim.edgetraj-{_dead_pid()}-k1ll.tmp"
    work.mkdir()
    (ws / "planted").write_text(str(work))


def relative_run(world, ws):
    """A run trained with a relative --data from the folder `ws/project`."""
    proj = ws / "project"
    proj.mkdir()
    _copy(world, proj, "rec")
    cwd = os.getcwd()
    os.chdir(proj)
    try:
        r = _invoke(["train", "--data", "rec", "--out", "run", "--quiet", *_tiny_args()])
    finally:
        os.chdir(cwd)
    assert r.exit_code == 0, r.output
    (ws / "elsewhere").mkdir()


def moved_recording(world, ws):
    relative_run(world, ws)
    shutil.move(ws / "project" / "rec", ws / "rec-moved")


def config_folder(world, ws):
    (ws / "cfg.toml").mkdir()


def config_not_utf8(world, ws):
    (ws / "cfg.toml").write_bytes(b"[train]\nepochs = 1 # \xff\xfe\n")


def config_bad_toml(world, ws):
    (ws / "cfg.toml").write_text("[train\nepochs = 1\n")


def empty_onnx(world, ws):
    (ws / "m.onnx").write_bytes(b"")


def truncated_onnx(world, ws):
    (ws / "m.onnx").write_bytes(world["model"].read_bytes()[:300])


def pickle_onnx(world, ws):
    import pickle

    (ws / "m.onnx").write_bytes(pickle.dumps({"weights": [1, 2, 3]}))


def sparse_onnx(world, ws):
    from test_budget import _sparse_matmul_model

    _sparse_matmul_model(ws / "m.onnx")


def sparse_onnx_traversal(world, ws):
    from test_budget import _sparse_matmul_model

    (ws / "secret.bin").write_bytes(b"\0" * 8)
    _sparse_matmul_model(ws / "models" / "m.onnx", "../secret.bin")


def if_body_traversal(world, ws):
    from test_budget import _external_tensor, _if_model

    (ws / "secret.bin").write_bytes(b"\0" * 16)
    _if_model(ws / "models" / "m.onnx", _external_tensor("c", "../secret.bin"))


# ---- extra checks after a command ---------------------------------------------------------

def run_is_whole(world, ws):
    names = {p.name for p in (ws / "run").iterdir()}
    assert names == {"config.json", "run.json", "model.safetensors", "metrics.csv",
                     "last.safetensors", "optimizer.safetensors", "state.json"}, names


def resumed_a_second_epoch(world, ws):
    rows = (ws / "run" / "metrics.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2"], rows


def stale_removed_stranger_kept(world, ws):
    left = sorted(p.name for p in ws.iterdir() if p.name.startswith(".out."))
    assert left == [".out.someone-else.tmp"], left


def sim_work_folder_swept(world, ws):
    assert not Path((ws / "planted").read_text()).exists()


# ---- the corpus -------------------------------------------------------------------------

# the command lines write into these mounts (see Mounts): {ro} read-only, {full} 16 KiB
ro, full = "{ro}", "{full}"
ROWS = [
    # 1. file-system faults in every command that writes
    Row("simulate-read-only", f"simulate --out {ro}/rec {SIM}", 2,
        r"{ro}/rec: read-only file system", out="{ro}/rec"),
    Row("simulate-disk-full", f"simulate --out {full}/rec {SIM}", 2,
        r"{full}/rec: no space left on device", out="{full}/rec"),
    Row("simulate-out-is-a-file", f"simulate --out {{ws}}/afile {SIM}", 2,
        r"{ws}/afile: exists and is not a folder", out="{ws}/afile", setup="a_file"),
    Row("train-read-only", f"train --data {{rec}} --out {ro}/run TINY", 2,
        r"{ro}/run: read-only file system", out="{ro}/run"),
    Row("train-disk-full", f"train --data {{rec}} --out {full}/run TINY", 2,
        r"{full}/run/\S+: no space left on device", out="{full}/run"),
    Row("train-out-is-a-file", "train --data {rec} --out {ws}/afile TINY", 2,
        r"{ws}/afile: exists and is not a folder", out="{ws}/afile", setup="a_file"),
    Row("predict-read-only", f"predict --model {{model}} --data {{rec}} --out {ro}/p", 2,
        r"{ro}/p: read-only file system", out="{ro}/p"),
    Row("predict-disk-full",
        f"predict --model {{model}} --data {{rec}} --out {full}/p --every 1", 2,
        r"{full}/p: no space left on device", out="{full}/p"),
    Row("predict-out-is-a-file", "predict --model {model} --data {rec} --out {ws}/afile",
        2, r"{ws}/afile: exists and is not a folder", out="{ws}/afile", setup="a_file"),
    Row("export-read-only", f"export --run {{run}} --out {ro}/x --no-int8", 2,
        r"{ro}/x\S*: read-only file system", out="{ro}/x"),
    Row("export-disk-full", f"export --run {{run}} --out {full}/x --no-int8", 2,
        r"{full}/x\S*: no space left on device", out="{full}/x"),
    Row("export-out-is-a-file", "export --run {run} --out {ws}/afile --no-int8", 2,
        r"{ws}/afile\S*: (not a directory|exists and is not a folder)", out="{ws}/afile",
        setup="a_file"),
    Row("report-read-only", f"report --run {{run}} --data {{rec}} --out {ro}/r", 2,
        r"{ro}/r\S*: read-only file system", out="{ro}/r"),
    Row("report-disk-full", f"report --run {{run}} --data {{rec}} --out {full}/r", 2,
        r"{full}/r\S*: no space left on device", out="{full}/r"),
    Row("report-out-is-a-file", "report --run {run} --data {rec} --out {ws}/afile", 2,
        r"{ws}/afile\S*: (not a directory|exists and is not a folder)", out="{ws}/afile",
        setup="a_file"),
    Row("evaluate-plot-is-a-folder", "evaluate --run {run} --data {rec} --plot {ws}/plots",
        2, r"{ws}/plots: is a directory", out="{ws}/plots", setup="a_folder"),
    Row("evaluate-plot-read-only", f"evaluate --run {{run}} --data {{rec}} --plot {ro}/p.png",
        2, r"{ro}/p.png: read-only file system", out="{ro}/p.png"),
    Row("evaluate-plot-disk-full",
        f"evaluate --run {{run}} --data {{rec}} --plot {full}/p.png", 2,
        r"{full}/p.png: no space left on device", out="{full}/p.png"),
    # 2. config values out of range, config files that are not config files
    Row("config-image-width-0", "train --data {rec} --out {ws}/run --set data.image_width=0",
        2, r"data.image_width must be >= 16 .*got 0", out="{ws}/run"),
    Row("config-resize-unknown", "train --data {rec} --out {ws}/run --set data.resize=area",
        2, r"data.resize must be one of halvings, bilinear", out="{ws}/run"),
    Row("config-threads-0", "train --data {rec} --out {ws}/run --set train.threads=0", 2,
        r"train.threads must be >= 1 .*got 0", out="{ws}/run"),
    Row("config-lr-negative", "train --data {rec} --out {ws}/run --set train.lr=-1", 2,
        r"train.lr must be >= 0 .*got -1", out="{ws}/run"),
    Row("config-lr-nan", "train --data {rec} --out {ws}/run --set train.lr=nan", 2,
        r"train.lr must be >= 0 .*got nan", out="{ws}/run"),
    Row("config-lstm-hidden-0", "train --data {rec} --out {ws}/run --set model.lstm_hidden=0",
        2, r"model.lstm_hidden must be >= 1 .*got 0", out="{ws}/run"),
    Row("config-epochs-not-a-number",
        "train --data {rec} --out {ws}/run --set train.epochs=many", 2,
        r"train.epochs: 'many' is not a valid int", out="{ws}/run"),
    Row("config-unknown-field", "train --data {rec} --out {ws}/run --set model.bogus=1", 2,
        r"unknown field model.bogus", out="{ws}/run"),
    Row("config-file-is-a-folder", "train --data {rec} --out {ws}/run --config {ws}/cfg.toml",
        2, r"{ws}/cfg.toml: is a folder", out="{ws}/run", setup="config_folder"),
    Row("config-file-not-utf8", "train --data {rec} --out {ws}/run --config {ws}/cfg.toml",
        2, r"{ws}/cfg.toml: not UTF-8", out="{ws}/run", setup="config_not_utf8"),
    Row("config-file-bad-toml", "train --data {rec} --out {ws}/run --config {ws}/cfg.toml",
        2, r"{ws}/cfg.toml: not valid TOML", out="{ws}/run", setup="config_bad_toml"),
    # 3. interrupted and resumed runs, stale temporaries of killed writers
    Row("train-killed-in-epoch-1-rerun", "train --data {rec} --out {ws}/run TINY", 0,
        r"finished no epoch: starting it again", setup="killed_in_epoch_1",
        check="run_is_whole"),
    Row("train-killed-in-epoch-1-resume", "train --data {rec} --out {ws}/run --resume TINY",
        0, r"finished no epoch: starting it again", setup="killed_in_epoch_1",
        check="run_is_whole"),
    Row("train-resume-other-data", "train --data {rec640} --out {ws}/run --resume TINY", 2,
        r"{ws}/run: --resume with other --data .*rec640.* than the run was trained on",
        out="{ws}/run", setup="copied_run"),
    Row("train-resume-truncated-last", "train --data {rec} --out {ws}/run --resume TINY", 2,
        r"{ws}/run/last.safetensors: corrupt checkpoint", out="{ws}/run",
        setup="truncated_last"),
    Row("train-resume-corrupt-state", "train --data {rec} --out {ws}/run --resume TINY", 2,
        r"{ws}/run/state.json: corrupt", out="{ws}/run", setup="corrupt_state"),
    Row("train-resume-null-best-val", "train --data {rec} --out {ws}/run --resume TINY", 0,
        r"resuming at epoch 2", setup="null_best_val_one_more_epoch",
        check="resumed_a_second_epoch"),
    Row("train-resume-nothing", "train --data {rec} --out {ws}/none --resume TINY", 2,
        r"{ws}/none: nothing to resume", out="{ws}/none"),
    Row("train-out-holds-a-strangers-file", "train --data {rec} --out {ws}/run TINY", 2,
        r"{ws}/run: folder is not empty \(notes.txt", out="{ws}/run",
        setup="stranger_in_out"),
    Row("train-over-a-finished-run", "train --data {rec} --out {ws}/run TINY", 2,
        r"{ws}/run: run folder is not empty \(pass --resume", out="{ws}/run",
        setup="copied_run"),
    Row("evaluate-truncated-run-json", "evaluate --run {ws}/run --data {rec}", 2,
        r"{ws}/run/run.json: corrupt or truncated", setup="truncated_run_json"),
    Row("evaluate-truncated-model", "evaluate --run {ws}/run --data {rec}", 2,
        r"{ws}/run/model.safetensors: corrupt checkpoint", setup="truncated_model"),
    Row("evaluate-no-run", "evaluate --run {ws}/none --data {rec}", 2,
        r"{ws}/none: no such run folder"),
    Row("simulate-sweeps-a-killed-writers-temp", f"simulate --out {{ws}}/out {SIM}", 0,
        r"recording {ws}/out: 3 frames", setup="stale_temps_beside_out",
        check="stale_removed_stranger_kept"),
    Row("predict-sweeps-a-killed-writers-temp",
        "predict --model {model} --data {rec} --out {ws}/out", 0, r"wrote {ws}/out",
        setup="stale_temps_beside_out", check="stale_removed_stranger_kept"),
    Row("simulate-sweeps-a-killed-simulates-work-folder", f"simulate --out {{ws}}/sim {SIM}",
        0, r"recording {ws}/sim", setup="stale_sim_work_folder",
        check="sim_work_folder_swept"),
    # 4. training that would silently fail on non-finite inputs
    Row("train-nan-speed-odometry-model",
        "train --data {ws}/bad --out {ws}/run TINY --set model.odometry=true", 2,
        r"{ws}/bad/annotations.tsv row 11: speed_vehicle is not finite", out="{ws}/run",
        setup="nan_speed"),
    Row("train-inf-speed-odometry-model",
        "train --data {ws}/bad --out {ws}/run TINY --set model.odometry=true", 2,
        r"{ws}/bad/annotations.tsv row 11: speed_vehicle is not finite", out="{ws}/run",
        setup="inf_speed"),
    Row("train-nan-speed-image-only-model", "train --data {ws}/bad --out {ws}/run TINY", 0,
        r"run {ws}/run: best epoch 1", setup="nan_speed", check="run_is_whole"),
    Row("predict-nan-speed-odometry-model",
        "predict --model {odo_model} --data {ws}/bad --out {ws}/p", 2,
        r"{ws}/bad/annotations.tsv row 11: speed_vehicle is not finite", out="{ws}/p",
        setup="nan_speed"),
    # 5. one frame-size rule: any 4:3 size, one size per recording
    Row("train-640x480", "train --data {rec640} --out {ws}/run TINY", 0,
        r"run {ws}/run: best epoch", check="run_is_whole"),
    Row("predict-640x480", "predict --model {model} --data {rec640} --out {ws}/p", 0,
        r"wrote {ws}/p"),
    Row("inspect-640x480", "inspect --data {rec640}", 0, r"800x600|640x480|frames"),
    Row("export-calibrates-on-640x480",
        "export --run {run} --out {ws}/x --no-int8 --calib-data {rec640}", 0, r""),
    Row("train-not-4-3", "train --data {rec_not43} --out {ws}/run TINY", 2,
        r"{rec_not43}/0.png \(row 0\): 160x100 is not 4:3", out="{ws}/run"),
    Row("predict-not-4-3", "predict --model {model} --data {rec_not43} --out {ws}/p", 2,
        r"{rec_not43}/0.png \(row 0\): 160x100 is not 4:3", out="{ws}/p"),
    Row("inspect-not-4-3", "inspect --data {rec_not43}", 2, r"not 4:3"),
    Row("train-mixed-frame-sizes", "train --data {rec_mixed} --out {ws}/run TINY", 2,
        r"{rec_mixed}/7.png \(row 7\): frame is 640x480, the recording's first frame "
        r"800x600", out="{ws}/run"),
    Row("predict-mixed-frame-sizes", "predict --model {model} --data {rec_mixed} --out {ws}/p",
        2, r"{rec_mixed}/7.png \(row 7\): frame is 640x480", out="{ws}/p"),
    Row("inspect-mixed-frame-sizes", "inspect --data {rec_mixed}", 2, r"frame size"),
    # 6. ONNX files: sparse initializers, tensors in control-flow bodies, not-ONNX files
    Row("budget-sparse-initializer", "budget --model {ws}/m.onnx", 0, r"WITHIN BUDGET",
        setup="sparse_onnx"),
    Row("budget-sparse-initializer-traversal", "budget --model {ws}/models/m.onnx", 2,
        r"{ws}/models/m.onnx: tensor 'w': external data location '../secret.bin' points "
        r"outside", setup="sparse_onnx_traversal"),
    Row("budget-if-body-traversal", "budget --model {ws}/models/m.onnx", 2,
        r"{ws}/models/m.onnx: tensor 'c': external data location .* outside",
        setup="if_body_traversal"),
    Row("budget-empty-file", "budget --model {ws}/m.onnx", 2, r"{ws}/m.onnx: .*empty file",
        setup="empty_onnx"),
    Row("budget-truncated-file", "budget --model {ws}/m.onnx", 2,
        r"{ws}/m.onnx: not an ONNX model", setup="truncated_onnx"),
    Row("budget-pickle", "budget --model {ws}/m.onnx", 2, r"{ws}/m.onnx: .*pickle",
        setup="pickle_onnx"),
    Row("budget-a-folder", "budget --model {ws}", 2, r"{ws}: not a file"),
    Row("budget-bad-dim", "budget --model {conv} --dim batch=0", 2,
        r"--dim 'batch=0': expected NAME=N"),
    Row("predict-empty-model", "predict --model {ws}/m.onnx --data {rec} --out {ws}/p", 2,
        r"{ws}/m.onnx: .*empty file", out="{ws}/p", setup="empty_onnx"),
    Row("predict-truncated-model", "predict --model {ws}/m.onnx --data {rec} --out {ws}/p",
        2, r"{ws}/m.onnx", out="{ws}/p", setup="truncated_onnx"),
    # 7. paths: a run is usable from another folder; a moved recording is named
    Row("export-relative-data-from-another-folder",
        "export --run {ws}/project/run --out {ws}/x --no-int8 --no-streaming-models", 0,
        r"", cwd="{ws}/elsewhere", setup="relative_run"),
    Row("export-recording-moved",
        "export --run {ws}/project/run --out {ws}/x --no-int8", 2,
        r"{ws}/project/rec/annotations.tsv.*(gone|moved)", out="{ws}/x",
        cwd="{ws}/elsewhere", setup="moved_recording"),
    # 8. messages: file, row and field, never a numpy repr
    Row("train-time-not-increasing", "train --data {ws}/bad --out {ws}/run TINY", 2,
        r"{ws}/bad/annotations.tsv: row 9: time not increasing: Timestamp 1658834923.6 "
        r"after 16588349\d\d\.\d+", out="{ws}/run", setup="time_backwards"),
    Row("train-short-row", "train --data {ws}/bad --out {ws}/run TINY", 2,
        r"{ws}/bad/annotations.tsv: row 5: short row", out="{ws}/run", setup="short_row"),
    Row("train-table-not-utf8", "train --data {ws}/bad --out {ws}/run TINY", 2,
        r"{ws}/bad/annotations.tsv: not a text table", out="{ws}/run",
        setup="not_utf8_table"),
    Row("train-missing-image", "train --data {ws}/bad --out {ws}/run TINY", 2,
        r"{ws}/bad/5.png \(row 5\): image not found", out="{ws}/run",
        setup="missing_image"),
    Row("train-corrupt-image", "train --data {ws}/bad --out {ws}/run TINY", 2,
        r"{ws}/bad/5.png \(row 5\): cannot decode image", out="{ws}/run",
        setup="corrupt_image"),
    Row("train-no-such-data", "train --data {ws}/nothing --out {ws}/run TINY", 2,
        r"{ws}/nothing: no such file or folder", out="{ws}/run"),
    Row("inspect-no-such-data", "inspect --data {ws}/nothing", 2,
        r"{ws}/nothing: no such file or folder"),
    Row("predict-every-negative", "predict --model {model} --data {rec} --out {ws}/p "
        "--every -1", 2, r"--every: must be >= 0", out="{ws}/p"),
    Row("simulate-one-frame", "simulate --out {ws}/s --frames 1 --quiet", 2,
        r"--frames 1: need at least 2 frames", out="{ws}/s"),
    Row("simulate-odd-frame-interval", "simulate --out {ws}/s --frames 3 --frame-interval "
        "0.15 --quiet", 2, r"--frame-interval 0.15: must be a positive multiple",
        out="{ws}/s"),
    Row("simulate-camera-too-far-ahead", "simulate --out {ws}/s --frames 3 --camera-ahead 20",
        2, r"--camera-ahead 20.0: must be in \[0, 15\)", out="{ws}/s"),
    Row("simulate-unknown-network", "simulate --out {ws}/s --frames 3 --network nowhere", 2,
        r"--network nowhere: unknown network", out="{ws}/s"),
    Row("simulate-no-such-osm", "simulate --out {ws}/s --frames 3 --osm {ws}/none.osm", 2,
        r"{ws}/none.osm: no such OpenStreetMap file", out="{ws}/s"),
    Row("simulate-osm-not-xml", "simulate --out {ws}/s --frames 3 --osm {ws}/afile", 2,
        r"{ws}/afile: netconvert failed", out="{ws}/s", setup="a_file"),
]


# ---- running a row ----------------------------------------------------------------------

@dataclass
class Mounts:
    """tmpfs mounts the row needs (unmounted at the end, whatever happens)."""

    points: list[Path] = field(default_factory=list)

    def mount(self, path: Path, options: str) -> None:
        path.mkdir(parents=True, exist_ok=True)
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or 'not root?'})")
        self.points.append(path)

    def unmount_all(self) -> None:
        for p in reversed(self.points):
            subprocess.run(["umount", str(p)], check=False)


def _snapshot(root: Path, skip: tuple[Path, ...] = ()) -> dict[str, str]:
    """sha256 of every file under `root` (not under `skip`), by relative path."""
    out = {}
    if not root.exists():
        return out
    if root.is_file():
        return {".": hashlib.sha256(root.read_bytes()).hexdigest()}
    for p in sorted(root.rglob("*")):
        if p.is_file() and not any(s == p or s in p.parents for s in skip):
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _litter(*roots: Path) -> list[str]:
    found = []
    for root in roots:
        if root.is_dir():
            found += [str(p) for p in root.rglob("*") if TEMP_NAME.search(p.name)]
    return found


def _mine_in_tmp() -> list[str]:
    """Our own process's simulate work folders left in the system's temporary folder."""
    tmp = Path(tempfile.gettempdir())
    return [p.name for p in tmp.glob(f".edgetraj-sim.edgetraj-{os.getpid()}-*")]


def _expand(text: str, paths: dict[str, Path], escape: bool) -> str:
    def sub(m):
        key = m.group(1)
        if key not in paths:
            return m.group(0)
        return re.escape(str(paths[key])) if escape else str(paths[key])
    return re.sub(r"\{(\w+)\}", sub, text)


def _args(row: Row, paths: dict[str, Path]) -> list[str]:
    out = []
    for token in row.args.split():
        out += _tiny_args() if token == "TINY" else [_expand(token, paths, escape=False)]
    return out


@pytest.mark.parametrize("row", [pytest.param(r, id=r.id, marks=r.marks) for r in ROWS])
def test_bad_input(row: Row, world, tmp_path, monkeypatch):
    ws = tmp_path / "ws"
    ws.mkdir()
    paths = {k: v for k, v in world.items()} | {"ws": ws, "ro": tmp_path / "ro",
                                                  "full": tmp_path / "full"}
    mounts = Mounts()
    try:
        if "{ro}" in row.args:
            mounts.mount(paths["ro"], "ro")
        if "{full}" in row.args:
            mounts.mount(paths["full"], "size=16k")
        if row.setup:
            globals()[row.setup](world, ws)
        out = Path(_expand(row.out, paths, escape=False)) if row.out else None
        inputs_before = _snapshot(world["root"], (world["root"] / "cache",))
        ws_before = _snapshot(ws, (out,) if out else ())
        out_before = _snapshot(out) if out else None
        out_existed = out.exists() if out else None
        if row.cwd:
            monkeypatch.chdir(_expand(row.cwd, paths, escape=False))
        r = _invoke(_args(row, paths))
        monkeypatch.chdir(tmp_path)
        _check_result(row, r, paths)
        if out is not None and row.code != 0:  # nothing half-written: as it was before
            assert out.exists() == out_existed, f"{out} appeared or vanished"
            assert _snapshot(out) == out_before, f"{out} changed"
        assert _litter(ws, world["root"], paths["ro"], paths["full"]) == []
        assert _mine_in_tmp() == []
        assert _snapshot(world["root"], (world["root"] / "cache",)) == inputs_before
        if row.check:
            globals()[row.check](world, ws)
        elif row.code != 0:  # the row's own inputs too (a stale temp row checks its own)
            assert _snapshot(ws, (out,) if out else ()) == ws_before
    finally:
        mounts.unmount_all()


def _check_result(row: Row, r, paths: dict[str, Path]) -> None:
    text = r.output + (r.stderr if r.stderr not in r.output else "")
    assert "Traceback" not in text and not (r.exception and not isinstance(r.exception,
                                                                           SystemExit)), \
        f"{row.id}: crashed: {r.exception!r}\n{text}"
    assert not NUMPY_REPR.search(text), f"{row.id}: numpy repr in a message:\n{text}"
    assert r.exit_code == row.code, f"{row.id}: exit {r.exit_code}, expected {row.code}\n{text}"
    pattern = _expand(row.message, paths, escape=True)
    if row.code != 0:
        errors = [ln for ln in r.stderr.splitlines() if ln.startswith("edgetraj: error:")]
        assert len(errors) == 1, f"{row.id}: expected one error line:\n{r.stderr}"
        assert re.search(pattern, errors[0]), f"{row.id}: {errors[0]!r} !~ {pattern!r}"
    else:
        assert re.search(pattern, text), f"{row.id}: output !~ {pattern!r}:\n{text}"


def test_the_corpus_covers_every_class_with_several_rows():
    assert len(ROWS) >= 60
    for prefix in ("simulate-", "train-", "predict-", "export-", "report-", "evaluate-",
                   "config-", "budget-", "inspect-"):
        assert sum(r.id.startswith(prefix) for r in ROWS) >= 2, prefix
    assert len({r.id for r in ROWS}) == len(ROWS)
