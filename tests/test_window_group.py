"""The cost columns of metrics.csv (encoder passes, elapsed seconds): what the window-group
study (docs/results.md, "Window groups") compares settings at."""

import csv

import numpy as np
import pytest
from conftest import tiny_config, train_tiny

from edgetraj.data.dataset import load_dataset
from edgetraj.errors import EdgetrajError
from edgetraj.train.loop import batch_order


def _metrics(run):
    return list(csv.DictReader((run / "metrics.csv").open()))


def _expected_passes(recording, group: int, epochs: int) -> list[int]:
    """Frames encoded per epoch, replayed: the shuffle is the run's only random draw before
    the batches (no augmentation), and each batch encodes its unique frames once."""
    cfg = tiny_config(f"train.window_group={group}")
    tr = load_dataset([recording], cfg.data, progress=False).split("train")
    rng = np.random.default_rng(cfg.train.seed)
    out = []
    for _ in range(epochs):
        batches = batch_order(len(tr), cfg.train.batch_size, group, rng)
        out.append(sum(len(np.unique(tr.frame_idx[b])) for b in batches if len(b) >= 2))
    return out


@pytest.mark.parametrize("group", [1, 4])
def test_encoder_passes_add_up_the_unique_frames_of_every_batch(synthetic_recording, tmp_path,
                                                                group):
    run = tmp_path / "run"
    train_tiny(synthetic_recording, run, "train.epochs=2", f"train.window_group={group}")
    rows = _metrics(run)
    per_epoch = _expected_passes(synthetic_recording, group, 2)
    assert [int(r["encoder_passes"]) for r in rows] == np.cumsum(per_epoch).tolist()
    elapsed = np.cumsum([float(r["seconds"]) for r in rows])
    assert [float(r["elapsed_s"]) for r in rows] == pytest.approx(elapsed, abs=0.02)


def test_window_groups_encode_fewer_frames_per_epoch(synthetic_recording):
    # consecutive windows share n-1 frames: a group of 4 encodes at most 4 + n - 1 frames,
    # against up to 4n for 4 windows of a plain shuffle
    cfg = tiny_config()
    n_train = len(load_dataset([synthetic_recording], cfg.data).split("train"))
    plain, grouped = (_expected_passes(synthetic_recording, g, 1)[0] for g in (1, 4))
    assert grouped <= -(-n_train // 4) * (4 + cfg.data.n_past - 1) < plain


def test_the_pass_budget_stops_after_the_epoch_that_reaches_it(synthetic_recording, tmp_path):
    first = _expected_passes(synthetic_recording, 1, 1)[0]
    run = tmp_path / "run"
    summary = train_tiny(synthetic_recording, run, "train.epochs=5",
                         f"train.encoder_pass_budget={first + 1}")
    rows = _metrics(run)
    assert len(rows) == summary["epochs_run"] == 2  # epoch 1 is 1 pass short, epoch 2 is over
    assert int(rows[0]["encoder_passes"]) == first


def test_a_negative_budget_is_refused():
    with pytest.raises(EdgetrajError, match="train.encoder_pass_budget must be >= 0"):
        tiny_config("train.encoder_pass_budget=-1")
