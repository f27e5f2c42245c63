import json

import pytest
from click.testing import CliRunner
from conftest import TINY_OVERRIDES

from edgetraj.cli import cli


def test_ablation_table_and_json(synthetic_recording, tmp_path):
    sets = [a for o in TINY_OVERRIDES + ["train.epochs=1"] for a in ("--set", o)]
    out = tmp_path / "abl"
    r = CliRunner().invoke(cli, ["ablate", "--data", str(synthetic_recording), "--lstm-layers",
                                 "1,2", "--seeds", "2", "--out", str(out), "--no-int8", *sets])
    assert r.exit_code == 0, r.output
    res = json.loads((out / "ablation.json").read_text())
    lv = res["levels"]["synthetic"]
    assert set(lv["variants"]) == {"1", "2"}
    v = lv["variants"]["2"]
    assert v["seeds"] == 2 and v["ade_m"] > 0
    seeds = [x["ade_m"] for x in v["per_seed"]]
    assert len(seeds) == 2 and abs(sum(seeds) / 2 - v["ade_m"]) < 1e-9
    assert v["ade_m_std"] == pytest.approx(abs(seeds[0] - seeds[1]) / 2)  # over the seeds
    assert lv["variants"]["1"]["parameters"] < v["parameters"]  # one LSTM layer fewer
    assert set(lv["baselines"]) == {"constant_velocity", "constant_turn_rate", "constant_turn_rate_odometry",
                                 "constant_curvature_acceleration_odometry"}
    md = (out / "ablation.md").read_text()
    assert "CNN-LSTM, 2 LSTM layers" in md and "constant_velocity" in md
    # the synthetic test split holds no stop: the stopping-window ADE is n/a, not 0
    assert [x["stopping_ade_m"] for x in v["per_seed"]] == [None, None]
    assert v["stopping_ade_m"] is None and "stopping ADE m" in md
    assert (out / "ablation.png").read_bytes()[:4] == b"\x89PNG"
    # the four runs exist, each a complete run folder
    assert len(list((out / "runs").glob("*/model.safetensors"))) == 4


def test_bad_depth_list():
    r = CliRunner().invoke(cli, ["ablate", "--data", "x", "--lstm-layers", "one"])
    assert r.exit_code == 2 and "--lstm-layers" in r.output


def test_ablation_int8_column(trained_run, synthetic_recording, tmp_path):
    """One variant, one seed, through export: INT8 metrics and the MAC count are filled in."""
    from edgetraj.train.ablate import run_ablation

    r = run_ablation({"syn": [synthetic_recording]}, tmp_path / "abl", lstm_layers=(1,),
                     seeds=1, overrides=TINY_OVERRIDES + ["train.epochs=1"], progress=False)
    v = r["levels"]["syn"]["variants"]["1"]
    assert v["int8_ade_m"] is not None and v["int8_ade_m"] > 0
    assert v["window_macs"] > 0
    assert "INT8 ADE m" in (tmp_path / "abl" / "ablation.md").read_text()


def test_aggregate_averages_the_stopping_windows_ade_over_seeds():
    from edgetraj.train.ablate import _aggregate

    def run(ade, stop_ade, missed):
        return {"armse": ade, "amape": 1.0, "aed": ade, "ade_m": ade, "fde_m": 2 * ade,
                "stops": {"missed_stop_rate": missed, "false_stop_rate": 0.01,
                          "stop_position_error_m": 3.0,
                          "ade_m": stop_ade}}

    a = _aggregate([run(0.4, 1.0, 0.5), run(0.6, 2.0, 0.25)])
    assert a["stopping_ade_m"] == 1.5 and a["stopping_ade_m_std"] == 0.5
    assert [x["stopping_ade_m"] for x in a["per_seed"]] == [1.0, 2.0]
    assert a["missed_stop_rate"] == 0.375
    # a seed whose split has no stop does not count as 0
    assert _aggregate([run(0.4, None, None), run(0.6, 2.0, 0.5)])["stopping_ade_m"] == 2.0
