"""Many drives on Ray (edgetraj.scale) and the datasets they make (edgetraj.data.manifest).

The manifest and "without Ray" tests always run; the Ray ones skip when the scale extra is
not installed (`make test-scale` installs it and runs them) and use 2 local workers on
tiny Level 2 drives (60 frames of 200x150)."""

from __future__ import annotations

import importlib.util
import json
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import tiny_config, write_synthetic_recording

from edgetraj.cli import cli
from edgetraj.data.dataset import load_dataset
from edgetraj.data.manifest import (
    MANIFEST_NAME,
    drive_entry,
    drive_name,
    expand_recordings,
    load_manifest,
    table_hash,
    write_manifest,
)
from edgetraj.errors import EdgetrajError
from edgetraj.scale import parse_seeds, ray_available, simulate_many

ROOT = Path(__file__).resolve().parents[1]
SCALE_HINT = "needs the scale extra: pip install 'edgetraj[scale]'"
needs_ray = pytest.mark.skipif(not ray_available(),
                               reason="ray is not installed (the scale extra: make test-scale)")
_HAS_SUMO = all(importlib.util.find_spec(m) for m in ("libsumo", "sumolib"))
needs_sim = pytest.mark.skipif(not _HAS_SUMO, reason="SUMO (the sim extra) is not installed")
TINY_DRIVE = {"frames": 60, "image_size": (200, 150)}


# --- datasets without Ray ------------------------------------------------------------------

def _fake_drive(root: Path, seed: int) -> dict:
    """A synthetic recording with the simulation.json a simulated drive has."""
    d = write_synthetic_recording(root / drive_name(seed, 1), n_frames=40, seed=seed).parent
    (d / "simulation.json").write_text(json.dumps({
        "level": 1, "seed": seed, "frames": 40, "frame_interval_s": 0.5, "network": "ring",
        "osm": None, "image_size": [800, 600], "camera_ahead_m": 0.0, "sensor_noise": False,
        "tags": {"cruising": 40}}))
    return drive_entry(d)


@pytest.fixture(scope="module")
def fake_dataset(tmp_path_factory) -> Path:
    """A dataset folder of three synthetic drives (read-only: copy it to change it)."""
    root = tmp_path_factory.mktemp("dataset") / "DATA"
    drives = [_fake_drive(root, s) for s in (0, 1, 2)]
    write_manifest(root, {"level": 1, "frames": 40}, drives)
    return root


@pytest.fixture
def dataset_copy(fake_dataset, tmp_path) -> Path:
    return Path(shutil.copytree(fake_dataset, tmp_path / "DATA"))


def test_parse_seeds():
    assert parse_seeds("0-3") == [0, 1, 2, 3]
    assert parse_seeds("5, 0-1,1,9-10") == [0, 1, 5, 9, 10]
    for bad in ("", "a", "3-1", "-2", "1-"):
        with pytest.raises(EdgetrajError):
            parse_seeds(bad)


def test_a_manifest_lists_its_drives_in_seed_order(fake_dataset):
    man = load_manifest(fake_dataset / MANIFEST_NAME)
    assert [d["seed"] for d in man.drives] == [0, 1, 2]
    assert man.recordings == [fake_dataset / drive_name(s, 1) for s in (0, 1, 2)]
    d = man.drives[1]
    assert d["table_sha256"] == table_hash(fake_dataset / d["name"] / d["table"])
    assert expand_recordings([fake_dataset, "elsewhere/rec"]) == man.recordings + [
        Path("elsewhere/rec")]


@pytest.mark.parametrize("damage, says", [
    ("remove", "drive drive-0001-level1 (seed 1) is missing"),
    ("edit", "drive drive-0001-level1 (seed 1) annotations.tsv changed"),
    ("pending", "1 drive(s) not finished (seeds 7)"),
    ("garbage", "not readable as a dataset manifest"),
])
def test_a_broken_dataset_is_one_line_and_exit_2(dataset_copy, tmp_path, damage, says):
    drive = dataset_copy / drive_name(1, 1)
    if damage == "remove":
        shutil.rmtree(drive)
    elif damage == "edit":
        with open(drive / "annotations.tsv", "a") as f:
            f.write("\n")
    elif damage == "pending":
        man = json.loads((dataset_copy / MANIFEST_NAME).read_text())
        write_manifest(dataset_copy, man["settings"], man["drives"], pending=[7])
    else:
        (dataset_copy / MANIFEST_NAME).write_text("{not json")
    with pytest.raises(EdgetrajError) as e:
        load_manifest(dataset_copy)
    assert says in str(e.value) and "\n" not in str(e.value)
    r = CliRunner().invoke(cli, ["train", "--data", str(dataset_copy), "--out",
                                 str(tmp_path / "run"), "--quiet"])
    assert r.exit_code == 2 and says in r.output
    assert "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1


def test_a_dataset_trains_like_its_drives_each_split_on_its_own(fake_dataset, tmp_path,
                                                                monkeypatch, synthetic_recording):
    monkeypatch.setenv("EDGETRAJ_CACHE", str(tmp_path / "cache"))
    cfg = tiny_config().data
    drives = load_manifest(fake_dataset).recordings
    as_dataset = load_dataset([fake_dataset], cfg)
    as_drives = load_dataset(drives, cfg)
    np.testing.assert_array_equal(as_dataset.windows.frame_idx, as_drives.windows.frame_idx)
    np.testing.assert_array_equal(as_dataset.windows.split, as_drives.windows.split)
    assert [s["table"] for s in as_dataset.sources] == [str(d / "annotations.tsv")
                                                        for d in drives]
    alone = load_dataset([drives[1]], cfg).windows  # drive 1's windows keep their own split
    n0 = int(np.sum([s["windows"] for s in as_dataset.sources[:1]]))
    np.testing.assert_array_equal(as_dataset.windows.split[n0:n0 + len(alone)], alone.split)
    # a dataset is accepted by --mine too, and refused when it overlaps --data
    plain = load_dataset([synthetic_recording], cfg, with_frames=False)
    mined = load_dataset([synthetic_recording], cfg, mine=[fake_dataset / MANIFEST_NAME],
                         with_frames=False)
    with_drives = load_dataset([synthetic_recording], cfg, mine=drives, with_frames=False)
    assert len(mined.windows) == len(with_drives.windows) > len(plain.windows)
    assert [s.get("mined") for s in mined.sources] == [None, True, True, True]


def test_a_dataset_as_mine_must_not_overlap_data(fake_dataset):
    with pytest.raises(EdgetrajError, match="also given as --data"):
        load_dataset([fake_dataset], tiny_config().data, mine=[fake_dataset],
                     with_frames=False)


def test_without_ray_one_machine_works_and_ray_is_asked_for_in_one_line(tmp_path):
    """edgetraj.data and edgetraj.scale import without ray; asking for Ray says what to
    install (ray hidden from the import system, in a fresh interpreter)."""
    probe = (
        "import sys; sys.modules['ray'] = None\n"
        "import edgetraj.data.dataset, edgetraj.data.frame_store, edgetraj.data.manifest\n"
        "import edgetraj.scale\n"
        "from edgetraj.errors import EdgetrajError\n"
        "try:\n"
        f"    edgetraj.scale.simulate_many({str(tmp_path / 'D')!r}, 1, [0], frames=4)\n"
        "except EdgetrajError as e:\n"
        "    print(e)\n")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                       env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"simulate on Ray {SCALE_HINT}"
    assert not (tmp_path / "D").exists()
    plain = subprocess.run(
        [sys.executable, "-c", "import sys, edgetraj.data.dataset, edgetraj.scale, "
                               "edgetraj.cli; print('ray' in sys.modules)"],
        capture_output=True, text=True, env={"PYTHONPATH": str(ROOT)}, check=True)
    assert plain.stdout.strip() == "False"  # ray is imported only when a Ray feature runs


# --- on Ray ------------------------------------------------------------------------------

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@needs_ray
def test_an_unreachable_cluster_is_one_line_quickly(tmp_path, monkeypatch):
    address = f"127.0.0.1:{_free_port()}"  # nothing listens there
    for kwargs, env in (({"address": address}, None), ({}, address)):
        if env:
            monkeypatch.setenv("RAY_ADDRESS", env)
        t0 = time.perf_counter()
        with pytest.raises(EdgetrajError) as e:
            simulate_many(tmp_path / "DATA", 1, [0], frames=4, progress=False, **kwargs)
        assert time.perf_counter() - t0 < 15
        msg = str(e.value)
        assert msg.startswith(f"ray cluster at {address}: not reachable") and "\n" not in msg
        assert e.value.exit_code == 2 and not (tmp_path / "DATA").exists()


def _killing_simulate(marker: str, victim: str):
    """simulate(), except that the first attempt at drive `victim` kills its own worker
    process half-way through the drive (SIGKILL: no cleanup, as the OOM killer would). A
    closure, so Ray ships it by value to workers that cannot import this test module."""

    def simulate_or_die(out, **kwargs):
        import os
        import signal
        from pathlib import Path

        from edgetraj.sim import simulate

        def die_half_way(done, total):
            if done == total // 2:
                Path(marker).write_text(str(os.getpid()))
                os.kill(os.getpid(), signal.SIGKILL)

        first = Path(out).name == victim and not Path(marker).exists()
        return simulate(out, on_frame=die_half_way if first else None, **kwargs)

    return simulate_or_die


@pytest.fixture(scope="module")
def ray_dataset(tmp_path_factory):
    """Drives 0 and 1 of Level 2 simulated on 2 local Ray workers, with their store entries."""
    if not ray_available() or not _HAS_SUMO:
        pytest.skip("needs ray (the scale extra) and SUMO")
    cache = tmp_path_factory.mktemp("cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("EDGETRAJ_CACHE", str(cache))
    out = tmp_path_factory.mktemp("ray") / "DATA"
    summary = simulate_many(out, 2, [0, 1], workers=2, progress=False,
                            frame_store_size=(64, 48), **TINY_DRIVE)
    yield out, summary
    mp.undo()


def _mtimes(root: Path) -> dict[str, int]:
    return {p.name: (p / "annotations.tsv").stat().st_mtime_ns
            for p in root.iterdir() if p.name.startswith("drive-")}


@needs_ray
@needs_sim
def test_drives_on_ray_make_a_manifest_of_what_they_are(ray_dataset):
    out, summary = ray_dataset
    assert summary["simulated"] == [0, 1] and summary["skipped"] == [] and summary["retried"] == {}
    raw = json.loads((out / MANIFEST_NAME).read_text())
    assert raw["settings"] == {"level": 2, "frames": 60, "frame_interval_s": 0.5,
                               "network": "ring", "osm": None, "image_size": [200, 150],
                               "camera_ahead_m": 0.0, "sensor_noise": False,
                               "road_texture": True}
    assert raw["pending"] == []
    for seed, d in zip((0, 1), raw["drives"], strict=True):
        sim = json.loads((out / d["name"] / "simulation.json").read_text())
        assert d["name"] == f"drive-000{seed}-level2" and d["seed"] == seed == sim["seed"]
        assert (d["level"], d["frames"], d["image_size"], d["camera_ahead_m"]) == (
            2, 60, [200, 150], 0.0)
        assert d["tags"] == sim["tags"] and sum(d["tags"].values()) >= 60
        assert d["table_sha256"] == table_hash(out / d["name"] / "annotations.tsv")
    assert len(load_manifest(out).recordings) == 2
    assert sorted(p.name for p in out.iterdir()) == [  # no half drive, no leftovers
        ".dataset.lock", MANIFEST_NAME, "drive-0000-level2", "drive-0001-level2"]
    # the frame store entries were built on Ray right after each drive
    from edgetraj.data.frame_store import ensure_entry
    from edgetraj.data.recording import load_recording

    for rec in load_manifest(out).recordings:
        arr, built = ensure_entry(load_recording(rec), 64, 48)
        assert not built and arr.shape == (60, 48, 64, 3)


@needs_ray
@needs_sim
def test_a_rerun_skips_complete_drives_and_a_killed_drive_is_retried(ray_dataset, tmp_path):
    out, _ = ray_dataset
    data = Path(shutil.copytree(out, tmp_path / "DATA", symlinks=True))
    before = _mtimes(data)
    again = simulate_many(data, 2, [0, 1], workers=2, progress=False, **TINY_DRIVE)
    assert again["simulated"] == [] and again["skipped"] == [0, 1]
    assert again["ray_start_s"] == 0.0 and _mtimes(data) == before  # nothing re-simulated

    with open(data / "drive-0001-level2" / "annotations.tsv", "a") as f:
        f.write("\n")  # no longer the table the manifest vouches for: made again
    marker = tmp_path / "killed-once"
    grown = simulate_many(data, 2, [0, 1, 2], workers=2, progress=False, max_retries=2,
                          simulate_fn=_killing_simulate(str(marker), "drive-0002-level2"),
                          **TINY_DRIVE)
    assert marker.is_file()  # the first attempt at drive 2 died half-way
    assert grown["simulated"] == [1, 2] and grown["skipped"] == [0]
    assert grown["retried"] == {2: 2}
    after = _mtimes(data)
    assert after["drive-0000-level2"] == before["drive-0000-level2"]
    assert after["drive-0001-level2"] != before["drive-0001-level2"]
    man = load_manifest(data)  # every hash matches again
    assert [d["seed"] for d in man.drives] == [0, 1, 2] and man.pending == []
    assert not [p.name for p in data.iterdir() if p.name.endswith((".tmp", ".attempts"))]


@needs_ray
@needs_sim
def test_a_user_error_in_a_drive_is_not_retried_and_is_one_line(tmp_path):
    with pytest.raises(EdgetrajError) as e:
        simulate_many(tmp_path / "DATA", 1, [0], workers=1, progress=False, frames=8,
                      image_size=(200, 150), camera_ahead_m=20.0)
    msg = str(e.value)
    assert "1 of 1 drives failed (seed 0: --camera-ahead 20.0: must be in [0, 15)" in msg
    assert "\n" not in msg
    man = json.loads((tmp_path / "DATA" / MANIFEST_NAME).read_text())
    assert man["drives"] == [] and man["pending"] == [0]
    assert not [p for p in (tmp_path / "DATA").iterdir() if p.name.startswith("drive-")]
    with pytest.raises(EdgetrajError, match="not finished"):
        load_manifest(tmp_path / "DATA")


@needs_ray
@needs_sim
def test_the_cli_makes_a_dataset_with_the_road_it_was_asked_for(tmp_path):
    """`simulate --seeds` passes every drive option on (--flat-road once failed there with a
    TypeError: simulate_many did not know road_texture), and the manifest records it."""
    for flat, name in ((True, "FLAT"), (False, "TEXTURED")):
        r = CliRunner().invoke(cli, ["simulate", "--level", "1", "--seeds", "0", "--frames", "6",
                                     "--out", str(tmp_path / name), "--quiet",
                                     *(["--flat-road"] if flat else [])])
        assert r.exit_code == 0, r.output
        raw = json.loads((tmp_path / name / MANIFEST_NAME).read_text())
        assert raw["settings"]["road_texture"] is (not flat)
        sim = json.loads((tmp_path / name / raw["drives"][0]["name"] / "simulation.json")
                         .read_text())
        assert (sim["road_texture"] is None) is flat
        assert raw["drives"][0]["road_texture"] is (not flat)
