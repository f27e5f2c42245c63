import csv
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from conftest import TINY_OVERRIDES, tiny_config, train_tiny

from edgetraj.cli import cli
from edgetraj.data.dataset import load_dataset
from edgetraj.data.stops import stopping_windows
from edgetraj.errors import EdgetrajError
from edgetraj.train.loop import batch_tensors, load_run, predict
from edgetraj.train.model import build_model


def _metrics(run):
    return list(csv.DictReader((run / "metrics.csv").open()))


def _without_seconds(rows):
    return [{k: v for k, v in r.items() if k not in ("seconds", "elapsed_s")} for r in rows]


def test_run_folder_has_everything_and_no_pickle(trained_run):
    for name in ("config.json", "run.json", "model.safetensors", "metrics.csv", "state.json",
                 "last.safetensors", "optimizer.safetensors"):
        assert (trained_run / name).is_file(), name
    assert not list(trained_run.glob("*.pt")) and not list(trained_run.glob("*.pkl"))
    assert (trained_run / "model.safetensors").read_bytes()[8:9] == b"{"  # safetensors header
    run = json.loads((trained_run / "run.json").read_text())
    assert run["windows"]["train"] > run["windows"]["val"] > 0
    assert len(_metrics(trained_run)) == 3


@pytest.fixture(scope="module")
def simulated_recording(tmp_path_factory):
    """A short real scenario-engine run (SUMO + renderer), frames at a quarter size."""
    from edgetraj.sim import simulate

    out = tmp_path_factory.mktemp("sim") / "level1"
    simulate(out, level=1, seed=3, frames=360, image_size=(200, 150))
    return out


def test_training_lowers_the_validation_loss(simulated_recording, tmp_path):
    run = tmp_path / "run"
    train_tiny(simulated_recording, run, "train.epochs=4", "train.lr=0.003")
    rows = _metrics(run)
    tr = [float(r["train_loss"]) for r in rows]
    va = [float(r["val_loss"]) for r in rows]
    assert tr[-1] < 0.85 * tr[0], tr  # it learns
    assert min(va[1:]) < va[0], va    # and that carries over to held-out windows
    best = json.loads((run / "run.json").read_text())
    assert best["best_val_loss"] == pytest.approx(min(va), rel=1e-5)
    assert best["best_epoch"] == 1 + int(np.argmin(va))


def test_same_seed_same_weights_and_metrics(synthetic_recording, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        train_tiny(synthetic_recording, out, "train.epochs=2")
    assert (a / "model.safetensors").read_bytes() == (b / "model.safetensors").read_bytes()
    assert _without_seconds(_metrics(a)) == _without_seconds(_metrics(b))


def test_resume_continues_where_it_stopped(synthetic_recording, tmp_path):
    full, part = tmp_path / "full", tmp_path / "part"
    train_tiny(synthetic_recording, full, "train.epochs=3")
    train_tiny(synthetic_recording, part, "train.epochs=2")
    # continue the 2-epoch run up to 3 epochs: the random state (shuffle, dropout) is
    # restored with the epoch, so the third epoch is the uninterrupted run's, bit for bit
    cfg = json.loads((part / "config.json").read_text())
    cfg["train"]["epochs"] = 3
    (part / "config.json").write_text(json.dumps(cfg))
    train_tiny(synthetic_recording, part, "train.epochs=3", resume=True)
    assert _without_seconds(_metrics(part)) == _without_seconds(_metrics(full))
    assert (part / "model.safetensors").read_bytes() == (full / "model.safetensors").read_bytes()


# A training process that kills itself: SIGKILL (or SIGINT, ctrl-C) after `calls` batches.
_KILLER = """
import os, signal, sys
import edgetraj.train.loop as loop
from edgetraj.cli import main
calls, sig = int(sys.argv[1]), getattr(signal, sys.argv[2])
# a ctrl-C in a terminal: a shell without job control starts background jobs with SIGINT
# ignored, and Python then installs no KeyboardInterrupt handler (a CI run started with &)
signal.signal(signal.SIGINT, signal.default_int_handler)
original, seen = loop.batch_loss, [0]
def batch_loss(*a, **k):
    seen[0] += 1
    if seen[0] > calls:
        os.kill(os.getpid(), sig)
    return original(*a, **k)
loop.batch_loss = batch_loss
sys.argv = ["edgetraj"] + sys.argv[3:]
main()
"""


def _train_cli_args(data, out, *extra: str) -> list[str]:
    return (["train", "--data", str(data), "--out", str(out), "--quiet"]
            + [a for o in TINY_OVERRIDES + list(extra) for a in ("--set", o)])


def _killed_train(calls: int, sig: str, args: list[str]) -> subprocess.CompletedProcess:
    env = os.environ | {"PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    return subprocess.run([sys.executable, "-c", _KILLER, str(calls), sig, *args], env=env,
                          capture_output=True, text=True, timeout=600)


def test_a_run_killed_mid_epoch_and_resumed_equals_the_uninterrupted_run(synthetic_recording,
                                                                         tmp_path):
    """SIGKILL in the middle of epoch 2 (augmentation and dropout on: every random draw
    counts), then --resume: the same weights and metrics as a run never interrupted."""
    extra = ("train.epochs=3", "train.augment_shift_px=2", "train.batch_size=8")
    full, part = tmp_path / "full", tmp_path / "part"
    train_tiny(synthetic_recording, full, *extra)
    batches = len(_epoch_batches_of(synthetic_recording, extra))
    r = _killed_train(batches + batches // 2, "SIGKILL", _train_cli_args(synthetic_recording,
                                                                         part, *extra))
    assert r.returncode == -signal.SIGKILL, r.stderr
    assert json.loads((part / "state.json").read_text())["epoch"] == 1
    res = CliRunner().invoke(cli, _train_cli_args(synthetic_recording, part, *extra)
                             + ["--resume"])
    assert res.exit_code == 0, res.output
    assert _without_seconds(_metrics(part)) == _without_seconds(_metrics(full))
    for name in ("model.safetensors", "last.safetensors", "optimizer.safetensors"):
        assert (part / name).read_bytes() == (full / name).read_bytes(), name
    assert sorted(p.name for p in part.iterdir()) == sorted(p.name for p in full.iterdir())


def _epoch_batches_of(data, extra) -> list:
    from edgetraj.train.loop import _epoch_batches

    cfg = tiny_config(*extra)
    tr = load_dataset([data], cfg.data, with_frames=False).split("train")
    return [b for b in _epoch_batches(tr, cfg, np.random.default_rng(0)) if len(b) >= 2]


@pytest.mark.parametrize("sig, code", [("SIGKILL", -signal.SIGKILL), ("SIGINT", 130)])
def test_a_run_killed_in_epoch_1_can_simply_be_run_again(synthetic_recording, tmp_path, sig,
                                                         code):
    """Killed before its first epoch ended: ctrl-C removes the folder it made; SIGKILL
    leaves only config.json, and the same command (no --resume, no deleting) starts over."""
    run = tmp_path / "run"
    r = _killed_train(0, sig, _train_cli_args(synthetic_recording, run, "train.epochs=1"))
    assert r.returncode == code, r.stderr
    if sig == "SIGINT":
        assert "edgetraj: interrupted" in r.stderr and "Traceback" not in r.stderr
        assert not run.exists()
    else:
        assert [p.name for p in run.iterdir()] == ["config.json"]
    res = CliRunner().invoke(cli, _train_cli_args(synthetic_recording, run, "train.epochs=1"))
    assert res.exit_code == 0, res.output
    assert not [p for p in run.iterdir() if p.name.startswith(".")]  # no temporary litter


def test_refuses_to_overwrite_a_run(trained_run, synthetic_recording):
    with pytest.raises(EdgetrajError, match="not empty"):
        train_tiny(synthetic_recording, trained_run)


def test_incompatible_run_folder_is_one_line(trained_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    cfg = json.loads((run / "config.json").read_text())
    cfg["model"]["lstm_hidden"] = 48
    (run / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(EdgetrajError, match="does not match"):
        load_run(run)
    cfg["model"]["bogus"] = 1
    (run / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(EdgetrajError, match="unknown field model.bogus"):
        load_run(run)
    (run / "model.safetensors").write_bytes(b"\x00garbage")
    del cfg["model"]["bogus"]
    cfg["model"]["lstm_hidden"] = 32
    (run / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(EdgetrajError, match="corrupt checkpoint"):
        load_run(run)


def test_cli_train_evaluate_end_to_end(synthetic_recording, tmp_path):
    runner = CliRunner()
    run = tmp_path / "run"
    sets = [a for o in TINY_OVERRIDES + ["train.epochs=2"] for a in ("--set", o)]
    r = runner.invoke(cli, ["train", "--data", str(synthetic_recording), "--out", str(run),
                            "--quiet", *sets])
    assert r.exit_code == 0, r.output
    plot = tmp_path / "paths.png"
    r = runner.invoke(cli, ["evaluate", "--run", str(run), "--data", str(synthetic_recording),
                            "--json", "--plot", str(plot)])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    for key in ("armse", "amape", "aed", "ade_m", "fde_m", "windows", "baselines"):
        assert key in out
    assert set(out["baselines"]) == {"constant_velocity", "constant_turn_rate", "constant_turn_rate_odometry",
                                 "constant_curvature_acceleration_odometry"}
    model, cfg, _ = load_run(run)  # the test split's ADE, computed here
    ds = load_dataset([synthetic_recording], cfg.data)
    w = ds.split("test")
    err = np.linalg.norm(predict(model, ds, w).astype(np.float64) - w.target, axis=-1)
    assert out["windows"] == len(w) > 0 and out["ade_m"] == pytest.approx(float(err.mean()))
    import cv2

    assert cv2.imread(str(plot)) is not None


@pytest.mark.parametrize("damage", ["missing", "corrupt"])
def test_bad_image_names_file_and_row(recording_copy, tmp_path, damage):
    img = recording_copy / "7.png"
    if damage == "missing":
        img.unlink()
    else:
        img.write_bytes(b"not a png")
    r = CliRunner().invoke(cli, ["train", "--data", str(recording_copy), "--out",
                                 str(tmp_path / "run"), "--quiet"])
    assert r.exit_code == 2
    assert "7.png" in r.output and "row 7" in r.output
    assert "Traceback" not in r.output
    assert not (tmp_path / "run").exists() or not (tmp_path / "run" / "model.safetensors").exists()


@pytest.mark.parametrize("args, message", [
    (["train", "--data", "{tmp}/nope", "--out", "{tmp}/r"], "no such file or folder"),
    (["train", "--data", "{rec}", "--out", "{tmp}/r", "--set", "model.lstm_layers=many"],
     "model.lstm_layers"),
    (["train", "--data", "{rec}", "--out", "{tmp}/r", "--config", "{tmp}/bad.toml"],
     "unknown field model.width"),
    (["evaluate", "--run", "{tmp}/none", "--data", "{rec}"], "no such run folder"),
], ids=["missing-data", "bad-set", "bad-config-field", "missing-run"])
def test_bad_config_and_paths_exit_2(tmp_path, synthetic_recording, args, message):
    (tmp_path / "bad.toml").write_text("[model]\nwidth = 3\n")
    r = CliRunner().invoke(cli, [a.format(tmp=tmp_path, rec=synthetic_recording) for a in args])
    assert r.exit_code == 2 and message in r.output
    assert len(r.output.strip().splitlines()) == 1, r.output


def test_inspect_cli(reference_table, synthetic_recording, tmp_path):
    runner = CliRunner()
    r = runner.invoke(cli, ["inspect", "--data", str(reference_table), "--json"])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.output)
    assert rep["frames"] == 60 and rep["images_present"] == 0 and rep["usable"]
    assert any("outlier" in p for p in rep["problems"])
    r = runner.invoke(cli, ["inspect", "--data", str(synthetic_recording)])
    assert r.exit_code == 0 and "80 present" in r.output
    bad = tmp_path / "bad.tsv"
    lines = reference_table.read_text().splitlines()
    bad.write_text("\n".join([lines[0], lines[2], lines[1]] + lines[3:]) + "\n")
    r = runner.invoke(cli, ["inspect", "--data", str(bad)])
    assert r.exit_code == 2 and "time not increasing" in r.output
    # repeated --data: every recording is inspected (click would otherwise keep the last)
    r = runner.invoke(cli, ["inspect", "--data", str(reference_table), "--data",
                            str(synthetic_recording), "--json"])
    assert r.exit_code == 0, r.output
    assert [rep["frames"] for rep in json.loads(r.output)] == [60, 80]
    r = runner.invoke(cli, ["inspect", "--data", str(synthetic_recording), "--data", str(bad)])
    assert r.exit_code == 2 and "1 of 2 drives not usable" in r.output
    assert "time not increasing" in r.output.strip().splitlines()[-1]


def test_shared_frames_forward_equals_plain_forward(trained_run, synthetic_recording):
    model, cfg, _ = load_run(trained_run)
    ds = load_dataset([synthetic_recording], cfg.data)
    w = ds.split("train")
    idx = np.arange(0, 6)
    frames, index, odo, _ = batch_tensors(ds, w, idx)
    assert len(frames) < index.numel()  # overlapping windows share frames
    with torch.no_grad():
        shared = model.forward_shared(frames, index, odo)
        plain = model.forward_normalised(torch.from_numpy(ds.frames[w.frame_idx[idx]]), odo)
    torch.testing.assert_close(shared, plain, rtol=1e-5, atol=1e-5)


def test_batch_order_covers_every_window_once():
    from edgetraj.train.loop import batch_order

    batches = batch_order(23, 10, 5, np.random.default_rng(0))
    flat = np.concatenate(batches)
    assert sorted(flat.tolist()) == list(range(23))
    assert [len(b) for b in batches] == [10, 10, 3]


def test_kinematic_prior_is_constant_turn_rate_and_the_network_learns_a_correction():
    """model.prior = ctrv: with a zero correction the model outputs the CTRV extrapolation of
    the last odometry sample; straight driving (w ~ 0) is continuous with turning."""
    cfg = tiny_config("model.odometry=true", "model.prior=ctrv")
    net = build_model(cfg).eval()
    v, w = 8.0, 0.3
    odo = torch.tensor([[[5.0, 0.0]] * (cfg.data.n_past - 1) + [[v, w]],
                        [[0.0, 0.0]] * (cfg.data.n_past - 1) + [[v, 1e-6]]])
    prior = net.temporal.kinematic_prior(odo).numpy().reshape(2, -1, 2)
    t = cfg.data.dt * np.arange(1, cfg.data.horizon + 1)
    np.testing.assert_allclose(prior[0, :, 0], v / w * np.sin(w * t), rtol=1e-5)
    np.testing.assert_allclose(prior[0, :, 1], v / w * (1 - np.cos(w * t)), rtol=1e-5)
    np.testing.assert_allclose(prior[1, :, 0], v * t, rtol=1e-5)
    assert np.all(np.abs(prior[1, :, 1]) < 1e-4)
    # the same formula as the odometry CTRV baseline the reports compare against
    from edgetraj.eval.baselines import constant_turn_rate_odometry

    np.testing.assert_allclose(constant_turn_rate_odometry(odo.numpy(), t), prior, atol=1e-5)

    # zero correction -> the prior itself, in metres, before and after folding for export
    with torch.no_grad():
        net.temporal.head[-1].weight.zero_()
        net.temporal.head[-1].bias.zero_()
    net.set_target_normalisation_(torch.zeros(2 * cfg.data.horizon),
                                  torch.full((2 * cfg.data.horizon,), 0.5))
    n, h, wd = cfg.data.n_past, cfg.data.image_height, cfg.data.image_width
    frames = torch.randint(0, 255, (2, n, h, wd, 3), dtype=torch.uint8)
    with torch.no_grad():
        np.testing.assert_allclose(net(frames, odo).numpy().reshape(2, -1, 2), prior, atol=1e-5)
        net.fold_denormalisation_()
        np.testing.assert_allclose(net(frames, odo).numpy().reshape(2, -1, 2), prior, atol=1e-5)


def test_cca_prior_is_the_cca_baseline_and_stops_a_braking_car():
    """model.prior = cca: the same formula as the CCA-odo baseline (acceleration from the last
    two speeds, dt apart; no reversing), so a zero correction predicts the stop."""
    from edgetraj.eval.baselines import constant_curvature_acceleration_odometry

    cfg = tiny_config("model.odometry=true", "model.prior=cca")
    net = build_model(cfg).eval()
    n = cfg.data.n_past
    rng = np.random.default_rng(0)
    odo = np.concatenate([rng.uniform(0, 12, (64, n, 1)), rng.uniform(-0.5, 0.5, (64, n, 1))], -1)
    odo[:8, -1, 1] = 0.0  # straight
    odo[8:16, -1, 0] = 0.0  # standing
    odo = odo.astype(np.float32)
    t = cfg.data.dt * np.arange(1, cfg.data.horizon + 1)
    prior = net.temporal.kinematic_prior(torch.from_numpy(odo)).numpy().reshape(64, -1, 2)
    want = constant_curvature_acceleration_odometry(odo, t)
    np.testing.assert_allclose(prior, want, atol=1e-4)
    braking = np.array([[[8.0, 0.0]] * (n - 1) + [[6.0, 0.0]]], np.float32)  # -4 m/s^2
    stop = net.temporal.kinematic_prior(torch.from_numpy(braking)).numpy().reshape(-1, 2)
    np.testing.assert_allclose(stop[-1], [6.0 * 6.0 / 8.0, 0.0], atol=1e-5)  # v^2 / 2|a|


@pytest.mark.parametrize("overrides, message", [
    (["model.prior=ctrv"], "needs model.odometry"),
    (["model.odometry=true", "model.prior=cv"], "none, ctrv or cca"),
    (["model.standstill_speed=0.1"], "standstill_speed needs model.prior"),
    (["train.stop_weight=0"], "stop_weight must be > 0"),
    (["train.stop_weight_from_epoch=0"], "stop_weight_from_epoch must be >= 1"),
    (["train.overshoot_weight=0"], "overshoot_weight must be > 0"),
    (["train.target_norm=global"], "target_norm must be"),
    (["train.precision=fp16"], "precision must be fp32 or bf16"),
])
def test_bad_settings_are_refused(overrides, message):
    with pytest.raises(EdgetrajError, match=message):
        tiny_config(*overrides)


def test_cosine_schedule_falls_from_lr_to_a_hundredth():
    from edgetraj.train.loop import epoch_lr

    cfg = tiny_config("train.lr_schedule=cosine", "train.epochs=5", "train.lr=0.01")
    lrs = [epoch_lr(cfg, e) for e in range(1, 6)]
    assert lrs[0] == 0.01 and abs(lrs[-1] - 1e-4) < 1e-12
    assert all(a > b for a, b in zip(lrs, lrs[1:], strict=False))
    assert epoch_lr(tiny_config("train.lr=0.01"), 4) == 0.01


@pytest.mark.parametrize("optimizer", ["adam", "nadam"])
def test_coupled_weight_decay_shrinks_a_weight_without_gradient_at_full_lr(optimizer):
    """Why train.decoupled_weight_decay exists: with a zero loss gradient, Adam's L2 term is
    normalised to a step of ~lr per update; decoupled decay takes lr * wd * w."""
    from edgetraj.train.loop import make_optimizer

    def after_steps(decoupled: bool) -> float:
        model = torch.nn.Module()
        model.w = w = torch.nn.Parameter(torch.tensor([0.05]))
        cfg = tiny_config(f"train.optimizer={optimizer}", "train.lr=0.001",
                          "train.weight_decay=0.0001", f"train.decoupled_weight_decay={decoupled}")
        opt = make_optimizer(model, cfg)
        for _ in range(20):
            opt.zero_grad()
            (0.0 * w).sum().backward()
            opt.step()
        return float(w.detach())

    assert after_steps(False) < 0.05 - 0.01  # ~20 * lr gone: Adam's normalised L2 step
    assert abs(after_steps(True) - 0.05) < 1e-6  # 20 * lr * wd * w: nothing


def test_select_on_val_ade_keeps_the_epoch_with_the_lowest_val_ade(synthetic_recording, tmp_path):
    run = tmp_path / "run"
    train_tiny(synthetic_recording, run, "train.epochs=4", "train.select=val_ade")
    rows = _metrics(run)
    ade = [float(r["val_ade_m"]) for r in rows]
    best = json.loads((run / "run.json").read_text())
    assert best["selected_on"] == "val_ade"
    assert best["best_epoch"] == 1 + int(np.argmin(ade))
    assert best["best_val_ade"] == pytest.approx(min(ade), abs=1e-4)


def test_standstill_gate_outputs_the_prior_below_the_speed_and_survives_the_fold():
    """model.standstill_speed: a standing car (last speed below it) gets exactly the prior
    (no motion) whatever the network says; a moving one gets prior + correction."""
    cfg = tiny_config("model.odometry=true", "model.prior=ctrv", "model.standstill_speed=0.1")
    net = build_model(cfg).eval()
    h2 = 2 * cfg.data.horizon
    net.set_target_normalisation_(torch.linspace(0.5, 2.0, h2), torch.full((h2,), 0.5))
    n = cfg.data.n_past
    odo = torch.tensor([[[3.0, 0.0]] * (n - 1) + [[0.05, 0.0]],   # standing (0.05 m/s)
                        [[3.0, 0.0]] * (n - 1) + [[3.0, 0.1]]])   # moving
    frames = torch.randint(0, 255, (2, n, cfg.data.image_height, cfg.data.image_width, 3),
                           dtype=torch.uint8)
    prior = net.temporal.kinematic_prior(odo)
    with torch.no_grad():
        before = net(frames, odo)
        np.testing.assert_allclose(before[0].numpy(), prior[0].numpy(), atol=1e-6)
        assert (before[1] - prior[1]).abs().max() > 1e-3  # the correction is on when moving
        net.fold_denormalisation_()
        np.testing.assert_allclose(net(frames, odo).numpy(), before.numpy(), atol=1e-5)


# A learning rate far below float32's resolution of the weights (0 is refused: config
# ranges) and no dropout: training leaves the weights as they start, so the loss it reports
# can be recomputed from the saved model; one batch holds the whole train split.
FROZEN = ("train.lr=1e-30", "model.fc_dropout=0", "model.lstm_dropout=0",
          "train.batch_size=1000")


def _frozen_errors(run, recording, split: str):
    """What a FROZEN run's loss is made of on `split`, recomputed from its saved model in the
    mode the run used there (train: BatchNorm on the batch; val: eval mode): the windows, the
    squared normalised error per window and offset (N, H, 2), and whether the prediction lies
    further from the ego than the truth (N, H)."""
    model, cfg, _ = load_run(run)
    ds = load_dataset([recording], cfg.data)
    w = ds.split(split)
    std = model.target_std.numpy().reshape(-1, 2)
    mean = model.target_mean.numpy().reshape(-1, 2)
    model.train(split == "train")
    with torch.no_grad():
        frames, index, odo, _ = batch_tensors(ds, w, np.arange(len(w)))
        out_n = model.forward_shared(frames, index, odo).numpy().reshape(len(w), -1, 2)
    pred = out_n * std + mean
    past = (pred ** 2).sum(-1) > (w.target ** 2).sum(-1)
    return w, ((pred - w.target) / std) ** 2, past


def _window_weighted(sq, weights) -> float:
    per_window = sq.mean((1, 2))
    return float(np.sum(per_window * weights) / np.sum(weights))


@pytest.fixture(scope="module")
def plain_one_epoch(synthetic_recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("plain") / "run"
    train_tiny(synthetic_recording, out, "train.epochs=1")
    return out


@pytest.mark.parametrize("setting", ["train.stop_weight=1", "train.overshoot_weight=1"])
def test_a_weight_of_1_is_exactly_the_plain_mse_run(plain_one_epoch, synthetic_recording,
                                                    tmp_path, setting):
    """Weight 1 trains through torch's own MSE kernel, as before the weights came in: the
    same bytes, so docs/results.md's seeds stay reproducible."""
    train_tiny(synthetic_recording, tmp_path / "one", "train.epochs=1", setting)
    assert (tmp_path / "one" / "model.safetensors").read_bytes() \
        == (plain_one_epoch / "model.safetensors").read_bytes()
    assert _without_seconds(_metrics(tmp_path / "one")) == _without_seconds(_metrics(plain_one_epoch))


def test_bf16_trains_the_same_run_in_other_arithmetic(plain_one_epoch, synthetic_recording,
                                                     tmp_path):
    """train.precision = bf16: the step runs under bf16 autocast, so the epoch's loss is not
    the fp32 run's bytes but stays close to it; the weights saved are fp32 all the same."""
    from safetensors.numpy import load_file

    train_tiny(synthetic_recording, tmp_path / "bf16", "train.epochs=1", "train.precision=bf16")
    loss = float(_metrics(tmp_path / "bf16")[0]["train_loss"])
    plain = float(_metrics(plain_one_epoch)[0]["train_loss"])
    assert loss != plain
    assert loss == pytest.approx(plain, rel=0.05)
    weights = load_file(str(tmp_path / "bf16" / "model.safetensors"))
    assert {str(v.dtype) for v in weights.values()} <= {"float32", "int64"}


def test_bf16_warning_reads_the_cpu_flags(tmp_path):
    """train warns about bf16 only where the flags say the CPU has no native bf16."""
    from edgetraj.train.loop import cpu_has_bf16

    def cpuinfo(flags: str) -> str:
        f = tmp_path / flags.replace(" ", "_")
        f.write_text(f"processor\t: 0\nmodel name\t: x\nflags\t\t: fpu {flags} sse2\n")
        return str(f)

    assert not cpu_has_bf16(cpuinfo("avx2 fma"))
    assert not cpu_has_bf16(cpuinfo("avx512f avx512_vnni"))
    assert cpu_has_bf16(cpuinfo("avx512f avx512_bf16"))
    assert cpu_has_bf16(cpuinfo("amx_tile amx_bf16"))
    assert cpu_has_bf16(str(tmp_path / "no-such-file"))


def test_stop_weight_weighs_the_stopping_windows(synthetic_recording, tmp_path):
    """train.stop_weight: the loss is the mean over the train windows weighted stop_weight
    where the ego stops within the horizon (data/stops.py) and 1 elsewhere."""
    run = tmp_path / "run"
    train_tiny(synthetic_recording, run, "train.epochs=1", "train.stop_weight=20", *FROZEN)
    tr, sq, _ = _frozen_errors(run, synthetic_recording, "train")
    stops = stopping_windows(tr)[0]
    assert 0 < stops.sum() < len(tr)  # something to weigh, not everything
    want = _window_weighted(sq, np.where(stops, 20.0, 1.0))
    assert float(_metrics(run)[0]["train_loss"]) == pytest.approx(want, rel=1e-5)
    # what the weight on no window or on the other windows would give is far from it
    for wrong in (np.ones(len(tr)), np.where(stops, 1.0, 20.0)):
        assert abs(_window_weighted(sq, wrong) - want) > 0.05 * want


def test_stop_weight_from_epoch_trains_plain_until_then(synthetic_recording, tmp_path):
    """train.stop_weight_from_epoch = 2: epoch 1's loss is the plain mean, epoch 2's the
    stop-weighted one."""
    run = tmp_path / "run"
    train_tiny(synthetic_recording, run, "train.epochs=2", "train.stop_weight=20",
               "train.stop_weight_from_epoch=2", *FROZEN)
    tr, sq, _ = _frozen_errors(run, synthetic_recording, "train")
    plain = _window_weighted(sq, np.ones(len(tr)))
    weighted = _window_weighted(sq, np.where(stopping_windows(tr)[0], 20.0, 1.0))
    assert abs(weighted - plain) > 0.05 * plain
    losses = [float(r["train_loss"]) for r in _metrics(run)]
    assert losses == pytest.approx([plain, weighted], rel=1e-5)


def test_shared_target_norm_scales_every_output_alike(synthetic_recording, tmp_path):
    """train.target_norm = shared: one std for all 2H outputs (the loss is the MSE in metres,
    scaled), the root of the mean of the per-output variances; per_output keeps one each."""
    from safetensors.numpy import load_file

    std = {}
    for norm in ("per_output", "shared"):
        run = tmp_path / norm
        train_tiny(synthetic_recording, run, "train.epochs=1", f"train.target_norm={norm}")
        std[norm] = load_file(str(run / "model.safetensors"))["target_std"]
    per, shared = std["per_output"], std["shared"]
    assert per.std() > 0.1 * per.mean()  # the far offsets spread more than the near ones
    np.testing.assert_allclose(shared, np.sqrt(np.mean(per ** 2)), rtol=1e-5)


def test_window_losses_weighs_the_offsets_past_the_truth():
    """window_losses: an offset predicted further from the ego than the truth costs
    overshoot_weight times an equally large error short of it; numpy and torch agree."""
    from edgetraj.train.loop import window_losses

    target = np.array([[[10.0, 0.0]], [[10.0, 0.0]]])
    pred = np.array([[[11.0, 0.0]], [[9.0, 0.0]]])  # 1 m past the truth, 1 m short of it
    err = pred - target
    assert window_losses(err, pred, target).tolist() == [0.5, 0.5]  # the plain MSE
    assert window_losses(err, pred, target, 4.0).tolist() == [2.0, 0.5]
    as_torch = window_losses(*(torch.from_numpy(a) for a in (err, pred, target)), 4.0)
    assert as_torch.tolist() == [2.0, 0.5]


# the expectile e solves 0.8 (20 - e) = w * 0.2 (e - 10); at w = 1 it is the mean
@pytest.mark.parametrize("weight, expected", [(1.0, 18.0), (9.0, 34 / 2.6)])
def test_overshoot_weight_makes_the_loss_an_expectile_one(weight, expected):
    """Fitting one travel to futures of which 2 in 10 stop short gives the mean at weight 1
    and the expectile (short of the mean, toward the stops) above it."""
    from edgetraj.train.loop import window_losses

    truth = torch.tensor([[[20.0, 0.0]]] * 8 + [[[10.0, 0.0]]] * 2)  # 2 in 10 stop at 10 m
    travel = torch.tensor(15.0, requires_grad=True)
    opt = torch.optim.SGD([travel], lr=0.5)
    for _ in range(300):
        pred_t = torch.stack([travel, torch.tensor(0.0)]).expand(10, 1, 2)
        loss = window_losses(pred_t - truth, pred_t, truth, weight).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert travel.item() == pytest.approx(expected, abs=1e-3)


def test_overshoot_weight_weighs_the_offsets_predicted_past_the_truth(synthetic_recording,
                                                                     tmp_path):
    """train.overshoot_weight: training's loss is the squared error with the offsets
    predicted past the truth weighted overshoot_weight, 1 elsewhere; validation's alike, so
    selection judges what training optimises."""
    run = tmp_path / "run"
    train_tiny(synthetic_recording, run, "train.epochs=1", "train.overshoot_weight=10", *FROZEN)
    row = _metrics(run)[0]
    for split, column in (("train", "train_loss"), ("val", "val_loss")):
        _, sq, past = _frozen_errors(run, synthetic_recording, split)
        want = (sq * np.where(past, 10.0, 1.0)[..., None]).mean()
        assert float(row[column]) == pytest.approx(want, rel=1e-5), split
        # the weight on no offset, on all or on the short ones gives another number (on val
        # every offset of this untrained model lies past the truth: "all" is right there)
        for wrong in (np.zeros_like(past), np.ones_like(past), ~past):
            if (wrong != past).any():
                assert abs((sq * np.where(wrong, 10.0, 1.0)[..., None]).mean() - want) \
                    > 0.05 * want, split
        if split == "train":
            assert 0 < past.mean() < 1  # offsets on both sides of the truth
