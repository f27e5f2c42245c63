"""`train --workers N`: data-parallel training on Ray Train (edgetraj.scale.ddp_train) on the
tiny config and the synthetic drive. Two workers give one worker's validation curve at the
same global batch and seed (dropout off: each rank draws its own masks), the run folder is
the single-process format, a run stopped mid-training and resumed equals the uninterrupted
run, and the user's mistakes are one line before Ray starts."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

pytest.importorskip("ray.train.torch", reason="the ddp extra is not installed: "
                    "pip install 'edgetraj[ddp]'")

from conftest import tiny_config, train_tiny  # noqa: E402
from safetensors.numpy import load_file  # noqa: E402

from edgetraj.cli import cli  # noqa: E402
from edgetraj.scale.ddp_train import train_ddp  # noqa: E402
from edgetraj.train.loop import load_run  # noqa: E402

# Dropout off (its masks are per rank); 2-pixel shifts on (one numpy draw per global batch,
# the same on every rank); batches of 15 split 8/7 (the loss scaling), and windows of one
# batch share frames across the ranks (the weighted BN statistics).
SAME_CURVE = ("model.fc_dropout=0", "model.lstm_dropout=0", "train.augment_shift_px=2",
              "train.threads=1", "train.epochs=3", "train.batch_size=15")
# What "the same curve" means: float reduction order (gloo's all-reduce of the gradients,
# the BN statistics summed over ranks) moves the losses in the 6th digit after 3 epochs.
REL_TOL = 1e-4


def _metrics(run) -> list[dict]:
    with open(run / "metrics.csv") as f:
        # wall-clock columns differ between any two runs
        return [{k: float(v) for k, v in r.items() if k not in ("seconds", "elapsed_s")}
                for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def one_and_two(synthetic_recording, tmp_path_factory):
    base = tmp_path_factory.mktemp("ddp")
    train_tiny(synthetic_recording, base / "one", *SAME_CURVE)
    epochs = []
    # relative --data and --out, as a user types them: the Ray workers run in another cwd
    cwd = os.getcwd()
    os.chdir(base)
    try:
        run = train_ddp([os.path.relpath(synthetic_recording, base)], "two",
                        tiny_config(*SAME_CURVE), workers=2, log=lambda m: None,
                        on_epoch=epochs.append)
    finally:
        os.chdir(cwd)
    return base / "one", base / "two", run, epochs


def test_two_workers_give_one_workers_validation_curve(one_and_two):
    one, two, run, epochs = one_and_two
    a, b = _metrics(one), _metrics(two)
    assert [r["epoch"] for r in b] == [1, 2, 3]
    for ra, rb in zip(a, b, strict=True):
        for key in ("train_loss", "val_loss", "val_ade_m"):
            assert rb[key] == pytest.approx(ra[key], rel=REL_TOL), (ra["epoch"], key)
    # the curve moves (a test that trained nothing would pass the comparison above)
    assert a[0]["train_loss"] != a[-1]["train_loss"]
    wa, wb = load_file(str(one / "model.safetensors")), load_file(str(two / "model.safetensors"))
    assert wa.keys() == wb.keys()
    # Adam's first steps move every weight by about +-lr whatever its gradient's size, so
    # the rounding of a near-zero gradient shows as up to ~lr per step in the weights
    for k in wa:  # the BN running statistics too: the ranks' are the global batch's
        np.testing.assert_allclose(wb[k], wa[k], rtol=0, atol=5e-3, err_msg=k)
    # the driver saw every epoch as it finished, with the numbers of metrics.csv
    assert [e["epoch"] for e in epochs] == [1, 2, 3]
    assert epochs[-1]["val_ade_m"] == pytest.approx(b[-1]["val_ade_m"])
    assert run["workers"] == 2


def test_the_run_folder_is_the_single_process_format(one_and_two):
    one, two, _, _ = one_and_two
    assert sorted(p.name for p in two.iterdir()) == sorted(p.name for p in one.iterdir())
    model, cfg, meta = load_run(two)  # what export, evaluate and report read
    assert cfg.to_dict() == tiny_config(*SAME_CURVE).to_dict()
    one_meta = json.loads((one / "run.json").read_text())
    assert meta["best_epoch"] == one_meta["best_epoch"]
    assert meta["sources"] == one_meta["sources"]
    assert type(model.encoder.stem_act[0]).__name__ == "BatchNorm2d"


# dropout on: a mask per rank, seeded per (seed, epoch, rank). A tiny epoch takes ~0.2 s and
# the driver sees a row up to POLL_S late, then needs seconds to stop Ray: with 3 epochs the
# workers sometimes finished the run before the stop (a fresh-clone CI failed so); 30 leave
# the stop well inside the run.
WITH_DROPOUT = ("train.threads=1", "train.epochs=30")


@pytest.fixture(scope="module")
def uninterrupted(synthetic_recording, tmp_path_factory):
    full = tmp_path_factory.mktemp("ddp_full") / "full"
    train_ddp([synthetic_recording], full, tiny_config(*WITH_DROPOUT), workers=2,
              log=lambda m: None)
    return full


def _same_run(part, full):
    assert _metrics(part) == _metrics(full)
    for name in ("model.safetensors", "last.safetensors", "optimizer.safetensors"):
        assert (part / name).read_bytes() == (full / name).read_bytes(), name


def test_stopped_and_resumed_equals_uninterrupted(synthetic_recording, uninterrupted,
                                                  tmp_path):
    """The driver is interrupted at the first epoch it sees, which shuts Ray down with the
    workers mid-run; --resume finishes the run."""
    part = tmp_path / "part"

    def stop(row):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_ddp([synthetic_recording], part, tiny_config(*WITH_DROPOUT), workers=2,
                  log=lambda m: None, on_epoch=stop)
    stopped_at = json.loads((part / "state.json").read_text())["epoch"]
    assert 1 <= stopped_at < 30
    train_ddp([synthetic_recording], part, tiny_config(*WITH_DROPOUT), workers=2,
              resume=True, log=lambda m: None)
    _same_run(part, uninterrupted)


def _our_train_workers() -> list[int]:
    """Ray Train worker processes that descend from this process (its embedded Ray's)."""
    def parent(pid: int) -> int:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])

    found = []
    for name in filter(str.isdigit, os.listdir("/proc")):
        pid = int(name)
        try:
            if not Path(f"/proc/{pid}/cmdline").read_bytes().startswith(b"ray::RayTrainWorker"):
                continue
            p = pid
            while p > 1 and p != os.getpid():
                p = parent(p)
        except OSError:
            continue
        if p == os.getpid():
            found.append(pid)
    return found


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="needs /proc")
def test_a_lost_worker_restarts_the_group_which_resumes(synthetic_recording, uninterrupted,
                                                        tmp_path):
    """SIGKILL of one rank after epoch 1: Ray Train restarts the worker group, which resumes
    from the run folder's last epoch; the run ends as the uninterrupted one."""
    import signal

    part, killed = tmp_path / "part", []

    def kill_once(row):
        if not killed:
            pids = _our_train_workers()
            assert len(pids) == 2, pids
            os.kill(pids[0], signal.SIGKILL)
            killed.append(pids[0])

    train_ddp([synthetic_recording], part, tiny_config(*WITH_DROPOUT), workers=2,
              log=lambda m: None, on_epoch=kill_once)
    assert killed
    _same_run(part, uninterrupted)


# One global batch's gradient through edgetraj.train.ddp on `world` gloo ranks started by
# hand (no Ray): rank 0 writes its gradients (DDP's average, equal on every rank).
_GRADIENT = """
import os, sys
import numpy as np, torch, torch.distributed as dist
from safetensors.numpy import save_file
sys.path.insert(0, sys.argv[5])
from conftest import tiny_config
from edgetraj.data.dataset import load_dataset
from edgetraj.train.ddp import DataParallel
from edgetraj.train.loop import _normalise_targets, batch_loss, batch_tensors
from edgetraj.train.model import build_model
rank, world, rec, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
batchnorm = sys.argv[6]
dist.init_process_group("gloo", rank=rank, world_size=world)
cfg = tiny_config("model.fc_dropout=0", "model.lstm_dropout=0", "train.threads=1")
torch.manual_seed(0)
torch.set_num_threads(1)
ds = load_dataset([rec], cfg.data, progress=False)
tr = ds.split("train")
model = build_model(cfg)
_normalise_targets(model, tr, cfg)
rng = np.random.default_rng(1)
idx = rng.permutation(len(tr))[:15]             # 8/7 windows on two ranks
weights = rng.uniform(0.5, 2.0, len(tr)).astype(np.float32)  # stop-weighted windows
ddp = DataParallel(rank, world)
net = ddp.wrap(model, batchnorm)
assert {type(m).__name__ for m in model.modules() if "BatchNorm" in type(m).__name__} == (
    {"SyncedBatchNorm2d"} if batchnorm == "synced" else {"BatchNorm2d"})
model.train()
mine, scale = ddp.prepare_batch(tr.frame_idx, idx, weights)
frames, index, odo, target = batch_tensors(ds, tr, mine)
loss = batch_loss(model, net(frames, index, odo), target, 1.0, torch.from_numpy(weights[mine]))
(loss * scale).backward()
if rank == 0:
    save_file({k: p.grad.numpy() for k, p in model.named_parameters()}
              | {k: b.numpy() for k, b in model.named_buffers() if "running" in k}, out)
dist.destroy_process_group()
"""


def _gradient(rec, out: Path, world: int, port: int, batchnorm: str = "synced") -> dict:
    env = os.environ | {"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port),
                        "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    procs = [subprocess.Popen([sys.executable, "-c", _GRADIENT, str(r), str(world), str(rec),
                               str(out), str(Path(__file__).parent), batchnorm], env=env,
                              stderr=subprocess.PIPE, text=True) for r in range(world)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    return load_file(str(out))


def test_a_global_batch_on_two_ranks_has_one_ranks_gradient(synthetic_recording, tmp_path):
    """The sharding, the loss scaling (uneven shards, weighted windows) and the BN
    statistics over ranks (frames shared by both ranks weighted 1/2) against the same code
    on one rank: equal to float rounding. (Against torch's own BatchNorm2d the early convs'
    gradients differ by up to ~3 % relative: BN's backward cancels to ~1e-5 of the later
    layers' gradients, where the two kernels' 1e-7 rounding shows.)"""
    port = 29500 + os.getpid() % 400
    one = _gradient(synthetic_recording, tmp_path / "one.safetensors", 1, port)
    two = _gradient(synthetic_recording, tmp_path / "two.safetensors", 2, port + 1)
    # the stem's bias feeds a BatchNorm, which removes it: its gradient is 0 up to rounding
    bad = {k: float(np.abs(two[k] - one[k]).max() / np.abs(one[k]).max()) for k in one
           if k != "encoder.stem.bias"
           and not np.allclose(two[k], one[k], rtol=1e-4, atol=1e-4 * np.abs(one[k]).max())}
    assert not bad, bad


def test_local_batchnorm_normalises_each_rank_on_its_own_windows(synthetic_recording,
                                                                  tmp_path):
    """train.ddp_batchnorm = local (the faster DDP, docs/scale.md): plain BatchNorm2d on each
    rank (the script asserts the module types), whose statistics are its own half of the
    global batch's: rank 0's running means after one step are its half's, not the batch's
    (~0.5 % apart on these homogeneous frames), while on one rank they are the synced
    layer's to rounding (the two kernels, ~5e-5 apart)."""
    from edgetraj.config import load_config

    port = 29900 + os.getpid() % 50
    one = _gradient(synthetic_recording, tmp_path / "one.safetensors", 1, port, "local")
    two = _gradient(synthetic_recording, tmp_path / "two.safetensors", 2, port + 1, "local")
    synced = _gradient(synthetic_recording, tmp_path / "s.safetensors", 1, port + 2)
    means = [k for k in one if k.endswith("running_mean")]

    def rel(a):  # the largest difference to one rank's, relative to the layer's scale
        return max(float(np.abs(a[k] - one[k]).max() / np.abs(one[k]).max()) for k in means)

    assert means and rel(synced) < 1e-3
    assert rel(two) > 20 * rel(synced), (rel(two), rel(synced))
    with pytest.raises(Exception, match="train.ddp_batchnorm must be synced or local"):
        load_config(None, ["train.ddp_batchnorm=global"])


def test_synced_batchnorm_is_batchnorm_on_one_rank(tmp_path):
    """Output, input and parameter gradients and running statistics against torch's own
    BatchNorm2d, in float64 (to rounding), channels-last as in the encoder; and a sample
    weighted 2 counts as that sample twice."""
    import torch
    import torch.distributed as dist
    from torch import nn

    from edgetraj.train.ddp import SyncedBatchNorm2d, _FrameWeights

    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'pg'}", rank=0,
                            world_size=1)
    try:
        gen = torch.Generator().manual_seed(0)
        x = (torch.randn(6, 8, 5, 7, generator=gen, dtype=torch.float64) * 3 + 1)
        dy = torch.randn(6, 8, 5, 7, generator=gen, dtype=torch.float64)

        def run(inputs, grads, weights):
            bn = nn.BatchNorm2d(8).double()
            with torch.no_grad():
                bn.weight.uniform_(0.5, 1.5, generator=torch.Generator().manual_seed(1))
                bn.bias.uniform_(-1, 1, generator=torch.Generator().manual_seed(2))
            if weights is not None:
                bn.__class__ = SyncedBatchNorm2d
                bn.frame_weights = _FrameWeights(weights)
            xi = inputs.contiguous(memory_format=torch.channels_last).requires_grad_()
            (bn(xi) * grads).sum().backward()
            return xi.grad, bn.weight.grad, bn.bias.grad, bn.running_mean, bn.running_var

        for a, b in zip(run(x, dy, None), run(x, dy, torch.ones(6, dtype=torch.float64)),
                        strict=True):
            torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-12)
        # sample 0 twice, unweighted, against once with weight 2 (the y of both copies)
        twice = run(torch.cat([x[:1], x]), torch.cat([dy[:1], dy]), None)
        weighted = run(x, dy + torch.cat([dy[:1], torch.zeros_like(dy[1:])]),
                       torch.tensor([2.0, 1, 1, 1, 1, 1], dtype=torch.float64))
        for a, b in zip(twice[1:], weighted[1:], strict=True):
            torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-12)
    finally:
        dist.destroy_process_group()


def test_synced_batchnorm_keeps_bf16_statistics_in_fp32(tmp_path):
    """train.precision = bf16: a bf16 activation is normalised with fp32 statistics, as the
    same values in fp32 would be, and the parameter gradients are fp32."""
    import torch
    import torch.distributed as dist
    from torch import nn

    from edgetraj.train.ddp import SyncedBatchNorm2d, _FrameWeights

    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'pg'}", rank=0,
                            world_size=1)
    try:
        x = (torch.randn(4, 8, 6, 6, generator=torch.Generator().manual_seed(0)) * 3 + 200)
        x = x.bfloat16()
        outs = []
        for value in (x, x.float()):
            bn = nn.BatchNorm2d(8)
            bn.__class__ = SyncedBatchNorm2d
            bn.frame_weights = _FrameWeights(torch.ones(4))
            with torch.autocast("cpu", torch.bfloat16):
                y = bn(value)
            y.sum().backward()
            outs.append((y, bn.weight.grad, bn.running_mean))
        (y_bf16, grad, mean), (y_fp32, _, mean_fp32) = outs
        assert y_bf16.dtype == grad.dtype == torch.float32
        torch.testing.assert_close(y_bf16, y_fp32)
        torch.testing.assert_close(mean, mean_fp32)
    finally:
        dist.destroy_process_group()


def _train_args(rec, out, *extra):
    return ["train", "--data", str(rec), "--out", str(out), "--quiet", *extra]


def test_unreachable_address_is_one_line(synthetic_recording, tmp_path):
    out = tmp_path / "run"
    res = CliRunner().invoke(cli, _train_args(synthetic_recording, out, "--workers", "2",
                                              "--address", "127.0.0.1:9"))
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and "127.0.0.1:9: not reachable" in lines[0], res.output
    assert not out.exists()


def test_without_ray_train_workers_2_names_the_extra(synthetic_recording, tmp_path,
                                                    monkeypatch):
    monkeypatch.setitem(sys.modules, "ray.train", None)
    monkeypatch.setitem(sys.modules, "ray.train.torch", None)
    out = tmp_path / "run"
    res = CliRunner().invoke(cli, _train_args(synthetic_recording, out, "--workers", "2"))
    assert res.exit_code == 2, res.output
    assert res.output.strip() == ("edgetraj: error: train --workers 2 needs the ddp extra "
                                  "(Ray Train): pip install 'edgetraj[ddp]'"), res.output
    assert not out.exists()


@pytest.mark.parametrize("args, message", [
    (("--address", "127.0.0.1:9"), "--address: only with --workers 2 or more"),
    (("--workers", "17"), "--workers 17: more than train.batch_size (16)"),
])
def test_options_refused_before_ray_starts(synthetic_recording, tmp_path, args, message):
    res = CliRunner().invoke(cli, _train_args(synthetic_recording, tmp_path / "run", *args,
                                              *[a for o in ("train.batch_size=16",)
                                                for a in ("--set", o)]))
    assert res.exit_code == 2, res.output
    assert message in res.output, res.output


# tests/conftest.py's tiny config as a one-point space
_ONE_POINT_SPACE = """
[space."train.lr"]
choice = [0.001]

[fixed]
"data.n_past" = 3
"data.horizon" = 3
"data.image_width" = 64
"data.image_height" = 48
"model.stem_channels" = 16
"model.conv_channels" = [32, 32, 64]
"model.squeeze_channels" = 8
"model.enc_fc1" = 64
"model.enc_fc2" = 32
"model.lstm_hidden" = 32
"model.head_fc1" = 32
"model.head_fc2" = 32
"train.epochs" = 2
"train.batch_size" = 16
"""


def test_a_sweep_trial_trains_on_two_workers(synthetic_recording, tmp_path):
    pytest.importorskip("optuna", reason="the sweep extra is not installed")
    from edgetraj.scale.sweep import run_sweep

    (tmp_path / "space.toml").write_text(_ONE_POINT_SPACE)
    out = tmp_path / "sweep"
    summary = run_sweep([synthetic_recording], tmp_path / "space.toml", 1, "k210-kpu",
                        out=out, max_concurrent=1, grace_epochs=2, workers_per_trial=2,
                        log=lambda m: None)
    (row,) = json.loads((out / "trials.json").read_text())
    assert row["status"] == "completed", row["error"]
    assert row["epoch"] == 2  # ASHA heard the epochs the workers trained
    run = json.loads((out / "trials" / row["trial"] / "run" / "run.json").read_text())
    assert run["workers"] == 2 and run["epochs_run"] == 2
    assert summary["by_status"]["completed"] == 1
