"""`edgetraj predict` and its overlay: truth as training defines it, outputs that agree with
each other and with the Predictor, pictures where the boxes are where the numbers say, and
bad input that leaves nothing behind."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner
from test_runtime import expected_rb, make_window_model

from edgetraj.data.camera import ego_to_pixel
from edgetraj.errors import EdgetrajError


def test_future_truth_and_odometry_are_make_windows_definitions(synthetic_recording):
    from edgetraj.config import DataConfig
    from edgetraj.data.recording import load_recording
    from edgetraj.data.windows import make_windows
    from edgetraj.runtime.predict import future_truth, recording_odometry

    rec = load_recording(synthetic_recording)
    cfg = DataConfig(n_past=3, horizon=4, dt=0.5)
    w = make_windows(rec, cfg)
    truth, has = future_truth(rec, cfg.horizon, cfg.dt)
    last = w.frame_idx[:, -1]
    assert has[last].all()
    np.testing.assert_allclose(truth[last], w.target, atol=1e-5)
    np.testing.assert_allclose(recording_odometry(rec)[w.frame_idx], w.odometry, atol=1e-6)
    # rows whose future runs past the recording's end have no truth, and exactly those
    t = rec.t - rec.t[0]
    assert np.array_equal(has, t + 2.0 <= t[-1] + 1e-9)
    assert np.isnan(truth[~has]).all() and (~has).sum() >= 1


@pytest.fixture(scope="module")
def prediction(exported_dir, synthetic_recording, tmp_path_factory):
    from edgetraj.runtime.predict import predict_recording

    out = tmp_path_factory.mktemp("predict") / "out"
    r = predict_recording(exported_dir / "model.int8.onnx", synthetic_recording, out,
                          video=True, every=20)
    return r, out


def test_outputs_agree_with_the_predictor_and_each_other(prediction, exported_dir,
                                                         synthetic_recording):
    import cv2

    from edgetraj.data.recording import load_recording
    from edgetraj.runtime.predictor import Predictor

    r, out = prediction
    saved = json.loads((out / "predictions.json").read_text())
    rows = saved["per_frame"]
    assert r["predicted"] == len(rows) == 80 - 2  # n_past = 3: rows 2..79
    assert [x["row"] for x in rows] == list(range(2, 80))
    rec = load_recording(synthetic_recording)
    p = Predictor(exported_dir / "model.int8.onnx")
    for x in (rows[0], rows[40], rows[-1]):  # streaming push == a fresh window
        frames = [cv2.imread(str(rec.image_path(i))) for i in range(x["row"] - 2, x["row"] + 1)]
        np.testing.assert_allclose(x["pred"], p.predict_window(frames), atol=1e-3)
        assert x["frame"] == int(rec.frame[x["row"]])
    with_truth = [x for x in rows if x["truth"] is not None]
    assert r["with_truth"] == len(with_truth) and rows[-1]["truth"] is None
    ade = np.mean([np.hypot(*(np.array(x["pred"]) - x["truth"]).T).mean() for x in with_truth])
    assert r["metrics"]["ade_m"] == pytest.approx(ade, abs=1e-3)
    with open(out / "predictions.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert len(table) == len(rows) * 3
    first = [t for t in table if int(t["row"]) == rows[0]["row"]]
    assert [float(t["offset_s"]) for t in first] == [0.5, 1.0, 1.5]
    assert [[float(t["x"]), float(t["y"])] for t in first] == rows[0]["pred"]
    assert [[float(t["x_true"]), float(t["y_true"])] for t in first] == rows[0]["truth"]
    assert all(t["x_true"] == "" for t in table if int(t["row"]) == 79)
    pngs = sorted((out / "frames").glob("*.png"))
    assert [q.name for q in pngs] == [f"frame_{rows[k]['frame']:06d}.png" for k in (0, 20, 40, 60)]
    cap = cv2.VideoCapture(str(out / "predictions.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == len(rows)
    ok, frame = cap.read()
    cap.release()
    png = cv2.imread(str(pngs[0]))
    assert ok and frame.shape == png.shape  # the video frame is the PNG (lossy codec aside)
    assert np.mean(np.abs(frame.astype(int) - png)) < 12


def _colour_near(img, uv, colour, radius=4, tol=60) -> bool:
    u, v = (int(round(c)) for c in uv)
    patch = img[max(v - radius, 0):v + radius + 1, max(u - radius, 0):u + radius + 1].astype(int)
    return bool((np.abs(patch - colour).sum(axis=-1) < tol).any())


def test_overlay_draws_boxes_where_the_numbers_say():
    from edgetraj.runtime.overlay import PREDICTED, TRUTH, compose

    frame = np.full((600, 800, 3), 128, np.uint8)
    truth = np.array([[4.0, 0.0], [8.0, 1.0], [12.0, 3.0]])
    pred = np.array([[4.0, -3.0], [8.0, -5.0], [20.0, -6.0]])  # the last one past the image
    img = compose(frame, pred, truth, np.array([0.5, 1.0, 1.5]), ("line one", "line two"))
    assert img.shape[0] % 2 == 0 and img.shape[1] % 2 == 0 and img.shape[1] > 800
    for xy in truth:
        assert _colour_near(img, ego_to_pixel(xy), TRUTH)
        assert not _colour_near(img, ego_to_pixel(xy), PREDICTED, radius=2)
    for xy in pred:  # 20 m ahead lands in the padding, still at scale
        assert _colour_near(img, ego_to_pixel(xy), PREDICTED)
    assert ego_to_pixel(pred[-1])[0] > 800
    # nothing red or blue where no path goes (the scene behind the ego)
    assert not _colour_near(img, ego_to_pixel([-8.0, 0.0]), PREDICTED, radius=10)
    assert not _colour_near(img, ego_to_pixel([-8.0, 0.0]), TRUTH, radius=10)
    # same size with or without truth (video frames must not change size)
    assert compose(frame, pred).shape == img.shape


def test_predict_feeds_the_recordings_odometry(synthetic_recording, tmp_path):
    import cv2

    from edgetraj.data.recording import load_recording
    from edgetraj.runtime.predict import predict_recording, recording_odometry

    model = make_window_model(tmp_path / "odo.onnx", odometry=True)
    r = predict_recording(model, synthetic_recording, tmp_path / "out", every=0)
    rec = load_recording(synthetic_recording)
    odo = recording_odometry(rec)
    rows = json.loads((tmp_path / "out" / "predictions.json").read_text())["per_frame"]
    x = rows[10]
    i = x["row"]
    frames = [cv2.imread(str(rec.image_path(k))) for k in range(i - 2, i + 1)]
    np.testing.assert_allclose(x["pred"], expected_rb(frames) + odo[i - 2:i + 1], atol=1e-3)
    assert r["pngs"] == 0 and not (tmp_path / "out" / "frames").exists()


def test_bad_input_names_the_row_and_leaves_nothing(synthetic_recording, tmp_path, handmade_model):
    from edgetraj.runtime.predict import predict_recording

    rec = tmp_path / "rec"
    shutil.copytree(synthetic_recording, rec)
    (rec / "7.png").unlink()
    out = tmp_path / "out"
    with pytest.raises(EdgetrajError, match=r"7\.png \(row 7\): image not found"):
        predict_recording(handmade_model, rec, out)
    assert not out.exists()
    import cv2
    cv2.imwrite(str(rec / "7.png"), np.zeros((480, 640, 3), np.uint8))
    # any 4:3 size is a camera frame, but one recording's frames share its first one's size
    with pytest.raises(EdgetrajError, match=r"7\.png \(row 7\): frame is 640x480, the "
                                            r"recording's first frame 800x600"):
        predict_recording(handmade_model, rec, out, video=True)
    assert not out.exists() and not list(tmp_path.glob(".out.*"))
    (rec / "7.png").write_bytes(b"not a png")
    with pytest.raises(EdgetrajError, match=r"7\.png \(row 7\): cannot decode"):
        predict_recording(handmade_model, rec, out)
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(EdgetrajError, match="not empty"):
        predict_recording(handmade_model, synthetic_recording, out)
    assert (out / "keep.txt").read_text() == "mine"
    with pytest.raises(EdgetrajError, match="--every"):
        predict_recording(handmade_model, synthetic_recording, tmp_path / "o2", every=-1)


@pytest.fixture
def handmade_model(tmp_path):
    return make_window_model(tmp_path / "window.onnx")


def test_cli_predict(synthetic_recording, tmp_path, handmade_model):
    from edgetraj.cli import cli

    runner = CliRunner()
    r = runner.invoke(cli, ["predict", "--model", str(handmade_model), "--data",
                            str(synthetic_recording), "--out", str(tmp_path / "o"), "--json",
                            "--every", "0"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["predicted"] == 78
    r = runner.invoke(cli, ["predict", "--data", str(synthetic_recording)])
    assert r.exit_code == 2 and "either --model" in r.output
    r = runner.invoke(cli, ["predict", "--model", str(handmade_model), "--data",
                            str(synthetic_recording), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "not empty" in r.output and "Traceback" not in r.output
    r = runner.invoke(cli, ["predict", "--model", str(handmade_model), "--data",
                            str(synthetic_recording), "--out", str(tmp_path / "o"),
                            "--overwrite", "--every", "5"])
    assert r.exit_code == 0 and "16 PNGs" in r.output


def test_prefetch_gives_the_same_output_and_the_same_error_row(exported_dir, recording_copy,
                                                              tmp_path):
    """Decoding ahead on a second thread changes nothing a user sees: the same files, byte
    for byte, and a corrupt frame is the same one-line error at its own row."""
    from edgetraj.errors import EdgetrajError
    from edgetraj.runtime.predict import predict_recording

    model = exported_dir / "model.int8.onnx"
    outs = {}
    for ahead in (0, 8):
        out = tmp_path / f"p{ahead}"
        predict_recording(model, recording_copy, out, every=5, prefetch=ahead)
        outs[ahead] = {f.name: f.read_bytes() for f in sorted(out.rglob("*")) if f.is_file()}
        outs[ahead]["predictions.json"] = json.loads(outs[ahead]["predictions.json"])
        assert outs[ahead]["predictions.json"].pop("out") == str(out)
    assert outs[0] == outs[8] and len(outs[0]["predictions.json"]["per_frame"]) > 10
    (recording_copy / "30.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    messages = []
    for ahead in (0, 8):
        with pytest.raises(EdgetrajError) as e:
            predict_recording(model, recording_copy, tmp_path / f"bad{ahead}", prefetch=ahead)
        messages.append(str(e.value))
        assert not (tmp_path / f"bad{ahead}").exists()
    assert messages[0] == messages[1] and "(row 30)" in messages[0]
