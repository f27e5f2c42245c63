"""The frame store (edgetraj.data.frame_store): memory-mapped entries, rebuilt when stale or
damaged, one builder at a time, and mined rows read out of the same entries."""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import tiny_config, write_synthetic_recording

from edgetraj.data import frame_store
from edgetraj.data.dataset import load_dataset
from edgetraj.data.frame_store import FrameStack, ensure_entry, open_frames, read_rows
from edgetraj.data.frames import read_frame
from edgetraj.data.recording import load_recording
from edgetraj.errors import EdgetrajError

W, H = 64, 48
ROOT = Path(__file__).resolve().parents[1]


def _entry_files(store: Path) -> tuple[Path, Path]:
    (npy,) = store.glob("*.npy")
    return npy, npy.with_suffix(".json")


def test_entry_is_a_read_only_memmap_of_the_decoded_frames(synthetic_recording, tmp_path):
    rec = load_recording(synthetic_recording)
    arr, built = ensure_entry(rec, W, H, root=tmp_path)
    assert built and isinstance(arr, np.memmap) and arr.mode == "r"
    assert arr.shape == (len(rec), H, W, 3) and arr.dtype == np.uint8
    for i in (0, len(rec) // 2, len(rec) - 1):
        np.testing.assert_array_equal(arr[i], read_frame(rec.image_path(i), W, H))
    again, built = ensure_entry(rec, W, H, root=tmp_path)
    assert not built and isinstance(again, np.memmap)
    np.testing.assert_array_equal(again, frame_store.decode_frames(rec, W, H))
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_each_resize_has_its_own_entry(synthetic_recording, tmp_path):
    """data.resize is part of the key: a bilinear entry is never read as the halvings' one,
    and a dataset of that config reads the bilinear bytes."""
    rec = load_recording(synthetic_recording)
    halvings, _ = ensure_entry(rec, W, H, root=tmp_path, resize="halvings")
    bilinear, built = ensure_entry(rec, W, H, root=tmp_path, resize="bilinear")
    assert built and len(list(tmp_path.glob("*.npy"))) == 2
    np.testing.assert_array_equal(bilinear[3], read_frame(rec.image_path(3), W, H,
                                                          resize="bilinear"))
    assert not np.array_equal(bilinear, halvings)
    ds = load_dataset([synthetic_recording], tiny_config("data.resize=halvings").data)
    np.testing.assert_array_equal(ds.frames[5], read_frame(rec.image_path(5), *ds_size(ds),
                                                           resize="halvings"))


def ds_size(ds) -> tuple[int, int]:
    return ds.frames[0].shape[1], ds.frames[0].shape[0]


def test_opening_an_entry_does_not_load_it(tmp_path):
    """RSS grows by the few blocks the check reads, not by the entry's size."""
    rec_dir = write_synthetic_recording(tmp_path / "big", n_frames=60, image_size=(800, 600))
    rec = load_recording(rec_dir)
    arr, _ = ensure_entry(rec, 800, 600, root=tmp_path / "store")
    size = arr.nbytes
    del arr
    probe = (
        "import sys; from edgetraj.data.frame_store import open_frames;"
        "from edgetraj.data.recording import load_recording;"
        "rss = lambda: int(next(l for l in open('/proc/self/status') if l.startswith('VmRSS'))"
        ".split()[1]) * 1024;"
        f"rec = load_recording({str(rec_dir)!r});"
        "from edgetraj.data.frame_store import entry_key; entry_key(rec, 800, 600);"  # imports
        "before = rss();"
        f"a = open_frames(rec, 800, 600, root={str(tmp_path / 'store')!r});"
        "rows = a[[3, 30]].copy(); print(type(a).__name__, rss() - before)")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         env=os.environ | {"PYTHONPATH": str(ROOT)}, check=True).stdout.split()
    assert out[0] == "memmap"
    assert int(out[1]) < 0.25 * size, f"RSS grew {int(out[1]) / 1e6:.1f} MB of {size / 1e6:.1f}"


@pytest.mark.parametrize("damage", ["flip a sampled byte", "truncate", "no sidecar",
                                    "other version", "other shape in the sidecar"])
def test_a_damaged_or_stale_entry_is_rebuilt_not_used(synthetic_recording, tmp_path, damage):
    rec = load_recording(synthetic_recording)
    good = np.array(ensure_entry(rec, W, H, root=tmp_path)[0])
    npy, meta = _entry_files(tmp_path)
    if damage == "flip a sampled byte":  # the first data block is always sampled
        offset = np.load(npy, mmap_mode="r").offset
        with open(npy, "r+b") as f:
            f.seek(offset + 10)
            b = f.read(1)
            f.seek(offset + 10)
            f.write(bytes([b[0] ^ 0xFF]))
    elif damage == "truncate":
        os.truncate(npy, npy.stat().st_size - 100)
    elif damage == "no sidecar":
        meta.unlink()
    else:
        info = json.loads(meta.read_text())
        if damage == "other version":
            info["version"] = "store-v1"
        else:
            info["shape"][0] -= 1
        meta.write_text(json.dumps(info))
    arr, built = ensure_entry(rec, W, H, root=tmp_path)
    assert built
    np.testing.assert_array_equal(arr, good)


def test_a_changed_image_is_a_new_entry(recording_copy, tmp_path):
    rec = load_recording(recording_copy)
    first, _ = ensure_entry(rec, W, H, root=tmp_path)
    img = recording_copy / rec.image_names[5]
    img.write_bytes((recording_copy / rec.image_names[6]).read_bytes())  # size or mtime
    arr, built = ensure_entry(load_recording(recording_copy), W, H, root=tmp_path)
    assert built and len(list(tmp_path.glob("*.npy"))) == 2
    np.testing.assert_array_equal(arr[5], read_frame(img, W, H))


def test_the_threaded_decode_is_the_loop_and_names_the_first_bad_row(recording_copy,
                                                                     tmp_path, monkeypatch):
    """Frames decode on several threads: every frame lands in its own row, and of two
    corrupt frames the error names the earlier one, with no entry left behind."""
    monkeypatch.setattr("edgetraj.data.frames.decode_threads", lambda: 3)
    rec = load_recording(recording_copy)
    arr, _ = ensure_entry(rec, W, H, root=tmp_path / "store")
    loop = np.stack([read_frame(rec.image_path(i), W, H) for i in range(len(rec))])
    np.testing.assert_array_equal(arr, loop)
    for row in (9, 3):
        (recording_copy / rec.image_names[row]).write_bytes(b"not a png")
    with pytest.raises(EdgetrajError, match=rf"{rec.image_names[3]} \(row 3\): cannot decode"):
        ensure_entry(load_recording(recording_copy), W, H, root=tmp_path / "store2")
    assert not [p.name for p in (tmp_path / "store2").iterdir() if ".npy" in p.name]


def _build_after(barrier, rec_dir: str, root: str, results) -> None:
    rec = load_recording(rec_dir)
    barrier.wait()  # both ask for the entry at the same moment
    arr, built = ensure_entry(rec, W, H, root=root)
    results.put((built, hashlib.sha256(np.asarray(arr).tobytes()).hexdigest(), arr.shape))


def test_two_processes_building_one_entry_give_one_whole_entry(synthetic_recording, tmp_path):
    ctx = mp.get_context("spawn")
    barrier, results = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=_build_after,
                         args=(barrier, str(synthetic_recording), str(tmp_path), results))
             for _ in range(2)]
    for p in procs:
        p.start()
    got = [results.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    assert sorted(b for b, _, _ in got) == [False, True]  # one built, the other waited
    assert got[0][1:] == got[1][1:]
    names = sorted(p.name for p in tmp_path.iterdir())
    assert [n.rsplit(".", 1)[1] for n in names] == ["json", "lock", "npy"]  # nothing torn
    rec = load_recording(synthetic_recording)
    arr, built = ensure_entry(rec, W, H, root=tmp_path)
    assert not built
    np.testing.assert_array_equal(arr, frame_store.decode_frames(rec, W, H))


def test_mined_rows_are_the_full_load_rows(synthetic_recording, tmp_path):
    rec = load_recording(synthetic_recording)
    rows = np.array([7, 3, 3, 41, len(rec) - 1])
    got = read_rows(rec, rows, W, H, root=tmp_path)
    assert type(got) is np.ndarray and got.flags.writeable
    np.testing.assert_array_equal(got, open_frames(rec, W, H, root=tmp_path)[rows])
    np.testing.assert_array_equal(got[3], read_frame(rec.image_path(41), W, H))


def test_an_unwritable_store_decodes_in_memory(synthetic_recording, tmp_path):
    rec = load_recording(synthetic_recording)
    blocked = tmp_path / "a-file"
    blocked.write_text("not a folder")
    arr = open_frames(rec, W, H, root=blocked)
    assert type(arr) is np.ndarray
    np.testing.assert_array_equal(read_rows(rec, [2, 9], W, H, root=blocked), arr[[2, 9]])


def test_dataset_frames_are_memory_mapped_and_index_like_an_array(synthetic_recording, tmp_path,
                                                                  monkeypatch):
    monkeypatch.setenv("EDGETRAJ_CACHE", str(tmp_path / "cache"))
    other = write_synthetic_recording(tmp_path / "other", n_frames=40, seed=1)
    cfg = tiny_config().data
    ds = load_dataset([synthetic_recording, other], cfg)
    assert isinstance(ds.frames, FrameStack)
    assert all(isinstance(p, np.memmap) for p in ds.frames.parts)
    whole = np.concatenate([np.asarray(p) for p in ds.frames.parts])
    assert ds.frames.shape == whole.shape and len(ds.frames) == 120
    idx = ds.windows.frame_idx[:7]
    np.testing.assert_array_equal(ds.frames[idx], whole[idx])  # (B, n) -> (B, n, H, W, 3)
    for key in (0, -1, 79, 80, slice(75, 85), slice(None, None, 17), [119, 0, 80]):
        np.testing.assert_array_equal(ds.frames[key], whole[key])
    mask = np.zeros(len(whole), bool)
    mask[[1, 90]] = True
    np.testing.assert_array_equal(ds.frames[mask], whole[mask])
    np.testing.assert_array_equal(ds.frames[[1, 90], :, :, 0], whole[[1, 90], :, :, 0])
    assert ds.frames[[5]].flags.writeable  # a copy: batches may be changed in place
    with pytest.raises(IndexError):
        ds.frames[120]
