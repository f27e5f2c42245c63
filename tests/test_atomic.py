"""Atomic writes leave nothing half-written, and a killed writer's leftovers are swept."""

import os
import subprocess
import sys

import pytest

from edgetraj.atomic import atomic_directory, atomic_path, sweep_stale_temps, write_text


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid  # reaped: no process has it (PIDs are not reused this fast)


def test_failed_write_leaves_the_old_file_and_no_temp(tmp_path):
    target = tmp_path / "a.json"
    write_text(target, "old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_stale_temps_of_dead_writers_are_swept_and_nothing_else(tmp_path):
    dead, live = _dead_pid(), os.getppid()
    stale_file = tmp_path / f".a.json.edgetraj-{dead}-x1.tmp"
    stale_dir = tmp_path / f".out.edgetraj-{dead}-x2.tmp"
    live_file = tmp_path / f".a.json.edgetraj-{live}-x3.tmp"
    foreign = [tmp_path / ".a.json.x4.tmp", tmp_path / f".b.json.edgetraj-{dead}-x5.tmp",
               tmp_path / "a.json.tmp"]
    stale_file.write_text("")
    stale_dir.mkdir()
    (stale_dir / "model.onnx").write_bytes(b"x" * 100)
    for p in [live_file, *foreign]:
        p.write_text("")
    write_text(tmp_path / "a.json", "{}")
    assert not stale_file.exists()
    assert stale_dir.exists()  # another name's leftovers wait for a write to that name
    with atomic_directory(tmp_path / "out") as d:
        (d / "f").write_text("1")
    assert not stale_dir.exists() and (tmp_path / "out" / "f").read_text() == "1"
    assert live_file.exists() and all(p.exists() for p in foreign)
    assert sweep_stale_temps(tmp_path / "a.json") == []
