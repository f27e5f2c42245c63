import csv
import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import TINY_OVERRIDES, tiny_config

from edgetraj.cli import cli
from edgetraj.errors import EdgetrajError
from edgetraj.train.loop import load_run, train


def _metrics(run):
    return list(csv.DictReader((run / "metrics.csv").open()))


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
    train([simulated_recording], run, tiny_config("train.epochs=4", "train.lr=0.003"),
          progress=False, log=lambda m: None)
    rows = _metrics(run)
    tr = [float(r["train_loss"]) for r in rows]
    va = [float(r["val_loss"]) for r in rows]
    assert tr[-1] < 0.85 * tr[0], tr  # it learns
    assert min(va[1:]) < va[0], va    # and that carries over to held-out windows
    best = json.loads((run / "run.json").read_text())
    assert best["best_val_loss"] == pytest.approx(min(va), rel=1e-5)
    assert best["best_epoch"] == 1 + int(np.argmin(va))


def test_same_seed_same_metrics(synthetic_recording, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        train([synthetic_recording], out, tiny_config("train.epochs=2"), progress=False,
              log=lambda m: None)
    va = [float(r["val_loss"]) for r in _metrics(a)]
    vb = [float(r["val_loss"]) for r in _metrics(b)]
    np.testing.assert_allclose(va, vb, rtol=1e-4)


def test_resume_continues_where_it_stopped(synthetic_recording, tmp_path):
    full, part = tmp_path / "full", tmp_path / "part"
    train([synthetic_recording], full, tiny_config("train.epochs=3"), progress=False,
          log=lambda m: None)
    train([synthetic_recording], part, tiny_config("train.epochs=2"), progress=False,
          log=lambda m: None)
    # continue the 2-epoch run up to 3 epochs with the same stream of batches
    cfg = json.loads((part / "config.json").read_text())
    cfg["train"]["epochs"] = 3
    (part / "config.json").write_text(json.dumps(cfg))
    train([synthetic_recording], part, tiny_config("train.epochs=3"), resume=True,
          progress=False, log=lambda m: None)
    vf = [float(r["val_loss"]) for r in _metrics(full)]
    vp = [float(r["val_loss"]) for r in _metrics(part)]
    assert len(vp) == 3
    np.testing.assert_allclose(vp, vf, rtol=1e-3)


def test_refuses_to_overwrite_a_run(trained_run, synthetic_recording):
    with pytest.raises(EdgetrajError, match="not empty"):
        train([synthetic_recording], trained_run, tiny_config(), progress=False)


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
    assert out["windows"] > 0 and out["ade_m"] > 0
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


def test_bad_config_and_paths_exit_2(tmp_path, synthetic_recording):
    runner = CliRunner()
    r = runner.invoke(cli, ["train", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "r")])
    assert r.exit_code == 2 and "no such file or folder" in r.output
    r = runner.invoke(cli, ["train", "--data", str(synthetic_recording), "--out",
                            str(tmp_path / "r"), "--set", "model.lstm_layers=many"])
    assert r.exit_code == 2 and "model.lstm_layers" in r.output
    bad = tmp_path / "c.toml"
    bad.write_text("[model]\nwidth = 3\n")
    r = runner.invoke(cli, ["train", "--data", str(synthetic_recording), "--out",
                            str(tmp_path / "r"), "--config", str(bad)])
    assert r.exit_code == 2 and "unknown field model.width" in r.output
    r = runner.invoke(cli, ["evaluate", "--run", str(tmp_path / "none"), "--data",
                            str(synthetic_recording)])
    assert r.exit_code == 2 and "no such run folder" in r.output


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


def test_shared_frames_forward_equals_plain_forward(trained_run, synthetic_recording):
    import torch

    from edgetraj.data.dataset import load_dataset
    from edgetraj.train.loop import batch_tensors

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
    import numpy as np
    import torch
    from conftest import tiny_config

    from edgetraj.train.model import build_model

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
    import numpy as np
    import torch
    from conftest import tiny_config

    from edgetraj.eval.baselines import constant_curvature_acceleration_odometry
    from edgetraj.train.model import build_model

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


def test_prior_needs_odometry():
    import pytest
    from conftest import tiny_config

    from edgetraj.errors import EdgetrajError

    with pytest.raises(EdgetrajError, match="needs model.odometry"):
        tiny_config("model.prior=ctrv")
    with pytest.raises(EdgetrajError, match="none, ctrv or cca"):
        tiny_config("model.odometry=true", "model.prior=cv")


def test_cosine_schedule_falls_from_lr_to_a_hundredth():
    from conftest import tiny_config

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
    import torch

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
    import json

    import numpy as np
    from conftest import tiny_config

    from edgetraj.train.loop import train

    run = tmp_path / "run"
    train([synthetic_recording], run, tiny_config("train.epochs=4", "train.select=val_ade"),
          progress=False, log=lambda m: None)
    rows = _metrics(run)
    ade = [float(r["val_ade_m"]) for r in rows]
    best = json.loads((run / "run.json").read_text())
    assert best["selected_on"] == "val_ade"
    assert best["best_epoch"] == 1 + int(np.argmin(ade))
    assert best["best_val_ade"] == pytest.approx(min(ade), abs=1e-4)


def test_standstill_gate_outputs_the_prior_below_the_speed_and_survives_the_fold():
    """model.standstill_speed: a standing car (last speed below it) gets exactly the prior
    (no motion) whatever the network says; a moving one gets prior + correction."""
    import numpy as np
    import torch
    from conftest import tiny_config

    from edgetraj.train.model import build_model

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


def test_standstill_gate_needs_the_prior():
    import pytest
    from conftest import tiny_config

    from edgetraj.errors import EdgetrajError

    with pytest.raises(EdgetrajError, match="standstill_speed needs model.prior"):
        tiny_config("model.standstill_speed=0.1")


def test_stop_weight_weighs_the_stopping_windows(synthetic_recording, tmp_path):
    """train.stop_weight: the stopping windows of the train split count more in the loss (the
    synthetic drive has a stop); 1 is exactly the plain MSE run."""
    from conftest import tiny_config

    from edgetraj.config import DataConfig
    from edgetraj.data.dataset import load_dataset
    from edgetraj.data.stops import stopping_windows
    from edgetraj.errors import EdgetrajError
    from edgetraj.train.loop import train

    tr = load_dataset([synthetic_recording], DataConfig(), with_frames=False).split("train")
    assert 0 < stopping_windows(tr)[0].sum() < len(tr)  # something to weigh, not everything
    runs = {}
    for name, extra in (("plain", ()), ("one", ("train.stop_weight=1",)),
                        ("heavy", ("train.stop_weight=20",))):
        runs[name] = tmp_path / name
        train([synthetic_recording], runs[name], tiny_config("train.epochs=1", *extra),
              progress=False, log=lambda m: None)
    loss = {k: float(_metrics(p)[0]["train_loss"]) for k, p in runs.items()}
    assert loss["one"] == pytest.approx(loss["plain"], rel=1e-6)
    assert abs(loss["heavy"] - loss["plain"]) > 1e-3 * loss["plain"]
    with pytest.raises(EdgetrajError, match="stop_weight must be > 0"):
        tiny_config("train.stop_weight=0")


def test_stop_weight_from_epoch_trains_plain_until_then(synthetic_recording, tmp_path):
    """train.stop_weight_from_epoch = 2: epoch 1 is the plain MSE run's epoch 1 exactly, epoch
    2 weighs the stops (and differs from plain)."""
    from conftest import tiny_config

    from edgetraj.errors import EdgetrajError
    from edgetraj.train.loop import train

    rows = {}
    for name, extra in (("plain", ()), ("late", ("train.stop_weight=20",
                                                 "train.stop_weight_from_epoch=2"))):
        run = tmp_path / name
        train([synthetic_recording], run, tiny_config("train.epochs=2", *extra),
              progress=False, log=lambda m: None)
        rows[name] = _metrics(run)
    first = [float(rows[k][0]["train_loss"]) for k in ("plain", "late")]
    second = [float(rows[k][1]["train_loss"]) for k in ("plain", "late")]
    assert first[1] == pytest.approx(first[0], rel=1e-6)
    assert abs(second[1] - second[0]) > 1e-3 * second[0]
    with pytest.raises(EdgetrajError, match="stop_weight_from_epoch must be >= 1"):
        tiny_config("train.stop_weight_from_epoch=0")


def test_shared_target_norm_scales_every_output_alike(synthetic_recording, tmp_path):
    """train.target_norm = shared: one std for all 2H outputs (the loss is the MSE in metres,
    scaled), the root of the mean of the per-output variances; per_output keeps one each."""
    import numpy as np
    from conftest import tiny_config
    from safetensors.numpy import load_file

    from edgetraj.errors import EdgetrajError
    from edgetraj.train.loop import train

    std = {}
    for norm in ("per_output", "shared"):
        run = tmp_path / norm
        train([synthetic_recording], run, tiny_config("train.epochs=1", f"train.target_norm={norm}"),
              progress=False, log=lambda m: None)
        std[norm] = load_file(str(run / "model.safetensors"))["target_std"]
    per, shared = std["per_output"], std["shared"]
    assert per.std() > 0.1 * per.mean()  # the far offsets spread more than the near ones
    np.testing.assert_allclose(shared, np.sqrt(np.mean(per ** 2)), rtol=1e-5)
    with pytest.raises(EdgetrajError, match="target_norm must be"):
        tiny_config("train.target_norm=global")


def test_overshoot_weight_makes_the_loss_an_expectile_one():
    """window_losses: an offset predicted further from the ego than the truth costs
    overshoot_weight times an equally large error short of it; numpy and torch agree; and
    fitting one travel to futures of which 2 in 10 stop short gives the mean at weight 1 and
    the expectile (short of the mean, toward the stops) at weight 9."""
    import torch

    from edgetraj.train.loop import window_losses

    target = np.array([[[10.0, 0.0]], [[10.0, 0.0]]])
    pred = np.array([[[11.0, 0.0]], [[9.0, 0.0]]])  # 1 m past the truth, 1 m short of it
    err = pred - target
    assert window_losses(err, pred, target).tolist() == [0.5, 0.5]  # the plain MSE
    assert window_losses(err, pred, target, 4.0).tolist() == [2.0, 0.5]
    as_torch = window_losses(*(torch.from_numpy(a) for a in (err, pred, target)), 4.0)
    assert as_torch.tolist() == [2.0, 0.5]

    truth = torch.tensor([[[20.0, 0.0]]] * 8 + [[[10.0, 0.0]]] * 2)  # 2 in 10 stop at 10 m
    for weight, expected in ((1.0, 18.0), (9.0, 34 / 2.6)):
        # the expectile e solves 0.8 (20 - e) = 9 * 0.2 (e - 10)
        travel = torch.tensor(15.0, requires_grad=True)
        opt = torch.optim.SGD([travel], lr=0.5)
        for _ in range(300):
            pred_t = torch.stack([travel, torch.tensor(0.0)]).expand(10, 1, 2)
            loss = window_losses(pred_t - truth, pred_t, truth, weight).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        assert travel.item() == pytest.approx(expected, abs=1e-3)


def test_overshoot_weight_changes_training_and_1_is_the_plain_mse(synthetic_recording, tmp_path):
    runs = {}
    for name, extra in (("plain", ()), ("one", ("train.overshoot_weight=1",)),
                        ("heavy", ("train.overshoot_weight=10",))):
        runs[name] = tmp_path / name
        train([synthetic_recording], runs[name], tiny_config("train.epochs=1", *extra),
              progress=False, log=lambda m: None)
    rows = {k: _metrics(p)[0] for k, p in runs.items()}
    for col in ("train_loss", "val_loss"):
        assert float(rows["one"][col]) == pytest.approx(float(rows["plain"][col]), rel=1e-6)
        # the validation loss is weighted alike, so selection judges what training optimises
        assert abs(float(rows["heavy"][col]) - float(rows["plain"][col])) > 1e-3 * float(rows["plain"][col])
    with pytest.raises(EdgetrajError, match="overshoot_weight must be > 0"):
        tiny_config("train.overshoot_weight=0")
