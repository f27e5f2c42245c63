"""`edgetraj.scale.sweep`: a 4-trial sweep on Ray Tune + Optuna on the synthetic drive (two
trials at a time), its table, infeasible trials, the resume and best.toml; and the space
files and options refused in one line before Ray starts."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("ray.tune", reason="the sweep extra is not installed: "
                    "pip install 'edgetraj[sweep]'")
pytest.importorskip("optuna", reason="the sweep extra is not installed: "
                    "pip install 'edgetraj[sweep]'")

from edgetraj.config import config_from_json, load_config  # noqa: E402
from edgetraj.errors import EdgetrajError  # noqa: E402
from edgetraj.scale.space import config_toml, load_space  # noqa: E402
from edgetraj.scale.sweep import make_searcher, run_sweep  # noqa: E402
from edgetraj.scale.sweep_results import pareto_front  # noqa: E402

# tests/conftest.py's TINY_OVERRIDES as a space's [fixed] table, and four parameters: the
# widths decide the weights (and so flash), the prior pair and standstill_speed make an
# invalid combination possible (standstill needs a prior), which a trial must report
TINY_SPACE = """
[space.widths]
fields = ["model.lstm_hidden", "model.enc_fc1"]
choice = [[16, 32], [16, 256], [32, 256]]

[space.prior]
fields = ["model.odometry", "model.prior"]
choice = [[false, "none"], [true, "cca"]]

[space."model.standstill_speed"]
choice = [0.0, 1.0]

[space."train.lr"]
loguniform = [5e-4, 2e-3]

[fixed]
"data.n_past" = 3
"data.horizon" = 3
"data.image_width" = 64
"data.image_height" = 48
"model.stem_channels" = 16
"model.conv_channels" = [32, 32, 64]
"model.squeeze_channels" = 8
"model.enc_fc2" = 32
"model.head_fc1" = 32
"model.head_fc2" = 32
"train.epochs" = 3
"train.batch_size" = 16
"train.patience" = 10
"""
# 76 kB of flash: the INT8 weights of widths (16, 32) take ~50 kB (feasible); (16, 256)
# ~79 kB, though its FP32 bound (a quarter of 74k parameters' bytes) passes: trained, then
# over budget; (32, 256) ~86 kB even at the bound: pruned before training
TINY_DEVICE = """
name = "tiny-test"
description = "a test device with 76 kB of flash"
[accelerator]
peak_int8_tops = 0.01
utilisation = 0.5
supported_ops = ["Conv", "Relu", "QuantizeLinear", "DequantizeLinear"]
[host_cpu]
gops = 0.5
[memory]
sram_bytes = 1000000
flash_bytes = 76000
"""
FIRST_TRIALS = [
    {"widths": [16, 32], "prior": [True, "cca"], "model.standstill_speed": 0.0,
     "train.lr": 1e-3},                                   # feasible
    {"widths": [16, 256], "prior": [False, "none"], "model.standstill_speed": 0.0,
     "train.lr": 1e-3},                                   # trained, over budget (flash)
    {"widths": [32, 256], "prior": [False, "none"], "model.standstill_speed": 0.0,
     "train.lr": 1e-3},                                   # pruned by the cheap check
    {"widths": [16, 32], "prior": [False, "none"], "model.standstill_speed": 1.0,
     "train.lr": 1e-3},                                   # an invalid config: failed
]


@pytest.fixture(scope="module")
def sweep_inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep_inputs")
    (root / "space.toml").write_text(TINY_SPACE)
    (root / "device.toml").write_text(TINY_DEVICE)
    return root


def _sweep(rec, inputs: Path, out: Path, **kw) -> dict:
    lines: list[str] = []
    summary = run_sweep([rec], inputs / "space.toml", 4, str(inputs / "device.toml"), fps=10,
                        out=out, max_concurrent=2, seed=0, grace_epochs=3,
                        first_trials=FIRST_TRIALS, log=lines.append, **kw)
    return summary | {"lines": lines}


@pytest.fixture(scope="module")
def swept(synthetic_recording, sweep_inputs, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "sweep"
    return out, _sweep(synthetic_recording, sweep_inputs, out)


def _rows(out: Path) -> dict:
    return {json.dumps(r["searched"], sort_keys=True): r
            for r in json.loads((out / "trials.json").read_text())}


def _row(rows: dict, first: int) -> dict:
    """The row of FIRST_TRIALS[first] (list choices travel as their JSON text)."""
    drawn = {k: json.dumps(v) if isinstance(v, list) else v
             for k, v in FIRST_TRIALS[first].items()}
    return rows[json.dumps(drawn, sort_keys=True)]


def test_sweep_table_statuses_and_files(swept):
    out, summary = swept
    rows = _rows(out)
    assert len(rows) == 4
    header = (out / "trials.csv").read_text().splitlines()[0].split(",")
    assert len((out / "trials.csv").read_text().splitlines()) == 5
    assert {"trial", "status", "feasible", "val_ade_m", "missed_stop_rate", "macs",
            "device_time_ms", "weight_bytes", "error", "widths", "train.lr"} <= set(header)
    feasible, over, pruned, failed = (_row(rows, i) for i in range(4))
    assert feasible["status"] == "completed" and feasible["feasible"] is True
    assert 0 < feasible["val_ade_m"] < 20 and feasible["epoch"] == 3
    assert 0 < feasible["device_time_ms"] < 100 and feasible["weight_bytes"] <= 76000
    assert feasible["macs"] > 1e6 and feasible["params"] > 1e4
    # the cheap check's bound never beats the real INT8 model
    assert feasible["est_device_time_ms"] <= feasible["device_time_ms"]
    assert over["status"] == "completed" and over["feasible"] is False
    assert over["weight_bytes"] > 76000 and "flash" in over["over_budget"]
    assert pruned["status"] == "pruned" and pruned["feasible"] is False
    assert pruned["val_ade_m"] is None and "lower bound: flash" in pruned["over_budget"]
    assert failed["status"] == "failed" and "standstill_speed" in failed["error"]
    assert "\n" not in failed["error"]
    assert summary["by_status"] == {"completed": 2, "pruned": 1, "stopped": 0, "failed": 1,
                                    "not run": 0}
    assert summary["best"]["trial"] == feasible["trial"]
    assert (out / "pareto.png").stat().st_size > 1000
    assert len(summary["lines"]) == 5 and "best feasible" in summary["lines"][-1]
    test = json.loads((out / "test.json").read_text())
    assert test["trial"] == feasible["trial"] and test["windows"] > 0
    assert test["fp32"]["ade_m"] > 0 and test["int8"]["ade_m"] > 0


def test_best_toml_round_trips_through_load_config(swept):
    out, summary = swept
    best = load_config(out / "best.toml")
    trained = config_from_json(out / "trials" / summary["best"]["trial"] / "run" /
                               "config.json")
    assert best.to_dict() == trained.to_dict()
    assert best.model.odometry and best.model.prior == "cca" and best.model.lstm_hidden == 16


def test_resume_reruns_no_finished_trial(swept, synthetic_recording, sweep_inputs):
    out, _ = swept
    before = _rows(out)
    stamps = {p: p.stat().st_mtime_ns for p in (out / "trials").glob("*/run/run.json")}
    again = _sweep(synthetic_recording, sweep_inputs, out, resume=True)
    after = _rows(out)
    assert {k: (r["trial"], r["started"], r["status"]) for k, r in after.items()} == \
        {k: (r["trial"], r["started"], r["status"]) for k, r in before.items()}
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert again["best"]["trial"] == _row(before, 0)["trial"]
    assert not any(line.startswith("trial ") for line in again["lines"])


def test_resume_refuses_other_options_and_a_full_folder(swept, synthetic_recording,
                                                        sweep_inputs):
    out, _ = swept
    with pytest.raises(EdgetrajError, match="another fps"):
        run_sweep([synthetic_recording], sweep_inputs / "space.toml", 4,
                  str(sweep_inputs / "device.toml"), fps=20, out=out, grace_epochs=3,
                  first_trials=FIRST_TRIALS, resume=True)
    with pytest.raises(EdgetrajError, match="not empty"):
        run_sweep([synthetic_recording], sweep_inputs / "space.toml", 4,
                  str(sweep_inputs / "device.toml"), out=out)


def test_the_same_seed_proposes_the_same_configs(sweep_inputs):
    space = load_space(sweep_inputs / "space.toml")

    def proposals(seed):
        searcher = make_searcher(space, seed)
        return [searcher.suggest(f"t{i}") for i in range(4)]

    assert proposals(0) == proposals(0)
    assert proposals(0) != proposals(1)


BAD_SPACES = [
    ('[space."model.lstm_layer"]\nchoice = [1, 2]\n', "unknown field 'model.lstm_layer'"),
    ('[space."model.lstm_layers"]\nchoice = []\n', "choice is empty"),
    ('[space."train.lr"]\nloguniform = [1e-3, 1e-4]\n', "empty range"),
    ('[space."model.lstm_hidden"]\nuniform = [10, 20]\n', "integer field"),
    ('[space."model.lstm_layers"]\nint = [0, 2]\n', "model.lstm_layers must be >= 1"),
    ('[space."model.prior"]\nchoice = ["none", "kalman"]\n', "'kalman'"),
    ('[space."model.lstm_layers"]\nchoice = [1]\n[fixed]\n"model.lstm_layers" = 2\n',
     "set twice"),
    ('[fixed]\n"train.epochs" = 3\n', "no parameters"),
    ('[space."train.lr"]\nloguniform = [1e-4, 1e-3]\n[fixd]\n', "unknown table"),
    ("[space\n", "not a valid TOML"),
]


@pytest.mark.parametrize("text,message", BAD_SPACES)
def test_bad_space_files_are_one_line_before_ray(tmp_path, synthetic_recording, text, message):
    import ray

    (tmp_path / "bad.toml").write_text(text)
    with pytest.raises(EdgetrajError, match=message) as err:
        run_sweep([synthetic_recording], tmp_path / "bad.toml", 2, "k210-kpu",
                  out=tmp_path / "out")
    assert "\n" not in str(err.value)
    assert not ray.is_initialized() and not (tmp_path / "out").exists()


def test_a_combination_valid_only_with_another_parameter_passes(tmp_path):
    (tmp_path / "s.toml").write_text('[space.odo]\nfields = ["model.odometry"]\n'
                                     'choice = [false, true]\n'
                                     '[space."model.prior"]\nchoice = ["none", "cca"]\n')
    assert [p.name for p in load_space(tmp_path / "s.toml").params] == ["odo", "model.prior"]


@pytest.mark.parametrize("kwargs,message", [
    ({"device": "no-such-npu"}, "unknown device 'no-such-npu'"),
    ({"fps": 0}, "--fps: must be positive"),
    ({"trials": 0}, "--trials: must be an integer >= 1"),
    ({"space": "nope"}, "unknown space 'nope'"),
    ({"data": "no/such/rec"}, "no such recording or dataset"),
    ({"first_trials": [{"model.lstm_layers": 7}]}, "outside the space"),
])
def test_bad_options_are_one_line_before_ray(tmp_path, synthetic_recording, kwargs, message):
    import ray

    args = {"data": [synthetic_recording], "space": "paper", "trials": 2,
            "device": "k210-kpu"} | kwargs
    with pytest.raises(EdgetrajError, match=message):
        run_sweep(out=tmp_path / "out", **args)
    assert not ray.is_initialized() and not (tmp_path / "out").exists()


def test_paper_space_maps_the_papers_ranges():
    space = load_space("paper")
    ranges = {p.name: (p.kind, p.values) for p in space.params}
    assert ranges["train.batch_size"] == ("choice", (50, 75, 100))
    assert ranges["model.lstm_layers"] == ("int", (1, 4))
    assert ranges["model.enc_fc1"] == ranges["model.enc_fc2"] == ("int", (256, 1024))
    assert ranges["model.head_fc1"] == ranges["model.head_fc2"] == ("int", (64, 512))
    assert ranges["model.lstm_dropout"] == ("uniform", (0.25, 0.4))
    assert space.max_of("train.epochs") == 40


def test_config_toml_round_trip_of_every_field(tmp_path):
    cfg = load_config(None, ["train.lr=1e-05", "model.conv_channels=16,32",
                             "model.conv_strides=1,2", "model.odometry=true",
                             "model.prior=ctrv", "data.dt=0.25"])
    (tmp_path / "c.toml").write_text(config_toml(cfg, "a header\nof two lines"))
    assert load_config(tmp_path / "c.toml").to_dict() == cfg.to_dict()


def test_pareto_front_keeps_the_points_nothing_beats():
    pts = [(1.0, 0.9), (2.0, 0.5), (3.0, 0.6), (4.0, 0.4), (0.5, 1.2)]
    assert pareto_front(pts) == [(0.5, 1.2), (1.0, 0.9), (2.0, 0.5), (4.0, 0.4)]


def test_a_row_without_its_final_report_was_stopped_by_asha(sweep_inputs):
    from edgetraj.scale.sweep_results import trial_row

    space = load_space(sweep_inputs / "space.toml")
    drawn = space.encode_point(FIRST_TRIALS[0])
    epoch_report = {"status": "training", "final": False, "epoch": 1, "val_ade_m": 0.5,
                    "macs": 10, "objective": 0.5}
    row = trial_row("t1", drawn, epoch_report, None, space)
    assert row["status"] == "stopped" and row["val_ade_m"] == 0.5 and row["feasible"] is None
    assert row["config"]["model"]["prior"] == "cca"
    lost = trial_row("t2", drawn, None, "RayActorError: the actor died", space)
    assert lost["status"] == "failed" and lost["error"] == "RayActorError: the actor died"
