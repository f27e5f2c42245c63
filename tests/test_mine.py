"""`edgetraj train --mine REC`: more drives, of which only the zebra-approach windows train."""

import json

import numpy as np
from click.testing import CliRunner
from conftest import TINY_OVERRIDES, tiny_config, train_tiny, write_synthetic_recording

from edgetraj.cli import cli
from edgetraj.data.dataset import load_dataset, zebra_approach
from edgetraj.data.stops import stopping_windows
from edgetraj.data.windows import TRAIN


def test_zebra_approach_keeps_a_pedestrian_ahead_or_a_stop_while_moving(synthetic_recording):
    w = load_dataset([synthetic_recording], tiny_config().data, with_frames=False).windows
    stops = stopping_windows(w)[0]
    moving = w.odometry[:, -1, 0] > 1.0
    # the synthetic drive has no tags: its stops are what is kept
    np.testing.assert_array_equal(zebra_approach(w), stops & moving)
    assert stops.any() and (~stops & moving).any() and (~moving).any()
    going = int(np.flatnonzero(~stops & moving)[0])    # a look-alike: pedestrian, no stop
    standing = int(np.flatnonzero(~moving)[0])          # waiting at the zebra: not mined
    w.tags = [frozenset({"ped_on_crossing_ahead"}) if i in (going, standing) else t
              for i, t in enumerate(w.tags)]
    m = zebra_approach(w)
    assert m[going] and not m[standing]


def test_mined_drive_adds_its_windows_to_training_with_their_frames(synthetic_recording, tmp_path):
    other = write_synthetic_recording(tmp_path / "other", n_frames=80, seed=1)
    cfg = tiny_config().data
    plain = load_dataset([synthetic_recording], cfg)
    both = load_dataset([synthetic_recording], cfg, mine=[other])
    whole = load_dataset([other], cfg)
    want = whole.windows.select(zebra_approach(whole.windows))
    assert 0 < len(want) < len(whole.windows)

    n0 = len(plain.windows)
    added = both.windows.select(np.arange(len(both.windows)) >= n0)
    assert len(added) == len(want)
    assert (added.split == TRAIN).all()  # every split of a mined drive trains
    np.testing.assert_array_equal(added.target, want.target)
    np.testing.assert_array_equal(added.odometry, want.odometry)
    # each window reads the same pixels as in the full load, and only those frames are held
    np.testing.assert_array_equal(both.frames[added.frame_idx], whole.frames[want.frame_idx])
    assert len(both.frames) - len(plain.frames) == len(np.unique(want.frame_idx))
    # the --data drives' splits are untouched
    for name in ("train", "val", "test"):
        np.testing.assert_array_equal(both.split(name).target[:len(plain.split(name))],
                                      plain.split(name).target)
    assert len(both.split("val")) == len(plain.split("val"))
    assert len(both.split("test")) == len(plain.split("test"))
    assert both.sources[-1]["mined"] is True and both.sources[-1]["windows"] == len(want)


def test_cli_train_with_mine_records_it_and_refuses_a_data_drive(synthetic_recording, tmp_path):
    other = write_synthetic_recording(tmp_path / "other", n_frames=80, seed=1)
    sets = [a for o in TINY_OVERRIDES + ["train.epochs=1"] for a in ("--set", o)]
    runner = CliRunner()
    r = runner.invoke(cli, ["train", "--data", str(synthetic_recording), "--mine", str(other),
                            "--out", str(tmp_path / "run"), "--quiet", *sets])
    assert r.exit_code == 0, r.output
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert [s.get("mined", False) for s in run["sources"]] == [False, True]
    plain = load_dataset([synthetic_recording], tiny_config().data, with_frames=False)
    assert run["windows"]["train"] == len(plain.split("train")) + run["sources"][1]["windows"]

    r = runner.invoke(cli, ["train", "--data", str(synthetic_recording), "--mine",
                            str(synthetic_recording), "--out", str(tmp_path / "run2"), "--quiet"])
    assert r.exit_code == 2
    assert "--mine" in r.output and "also given as --data" in r.output
    assert "Traceback" not in r.output and not (tmp_path / "run2").exists()


def test_export_loads_a_mined_drive_as_mined(synthetic_recording, tmp_path):
    """Calibration and the INT8 check read the run's recordings again: a mined drive must
    come back as mined (zebra-approach windows only), not as a whole drive tested on."""
    from edgetraj.export.pipeline import _data_paths

    other = write_synthetic_recording(tmp_path / "other", n_frames=80, seed=1)
    run = tmp_path / "run"
    meta = train_tiny(synthetic_recording, run, "train.epochs=1", mine=[other])
    data, mined = _data_paths(run, meta, None)  # table paths, as run.json records them
    assert [p.parent.resolve() for p in data] == [synthetic_recording.resolve()]
    assert [p.resolve() for p in mined] == [other.resolve()]
    assert _data_paths(run, meta, [other]) == ([other], [])  # --calib-data: as given
