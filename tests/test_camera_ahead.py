"""A camera centred ahead of the ego (`simulate --camera-ahead`): the recordings say where the
camera was, every drawing follows it, and one data set never mixes two cameras."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import write_synthetic_recording

from edgetraj.config import DataConfig
from edgetraj.data.camera import PX_PER_M, ego_to_pixel, recording_camera_ahead_m
from edgetraj.data.dataset import load_dataset
from edgetraj.errors import EdgetrajError
from edgetraj.runtime.overlay import PREDICTED, compose


def _with_camera(folder, ahead):
    (folder / "simulation.json").write_text(json.dumps({"camera_ahead_m": ahead}))
    return folder


def test_ego_to_pixel_moves_by_the_offset():
    assert np.allclose(ego_to_pixel([8.0, 0.0], ahead_m=8.0), [400, 300])
    assert np.allclose(ego_to_pixel([0.0, 0.0], ahead_m=8.0), [400 - 8 * PX_PER_M, 300])


def test_recording_camera_ahead_reads_simulation_json(tmp_path):
    assert recording_camera_ahead_m(tmp_path) == 0.0  # the paper's data has no such file
    assert recording_camera_ahead_m(_with_camera(tmp_path, 8.0)) == 8.0
    (tmp_path / "simulation.json").write_text("{not json")
    with pytest.raises(EdgetrajError, match="simulation.json"):
        recording_camera_ahead_m(tmp_path)
    _with_camera(tmp_path, 20.0)
    with pytest.raises(EdgetrajError, match="camera_ahead_m 20"):
        recording_camera_ahead_m(tmp_path)


# a prediction standing 8 m ahead: under the camera when it is 8 m ahead
@pytest.mark.parametrize("ahead, u", [(0.0, 400 + 8 * PX_PER_M), (8.0, 400)])
def test_overlay_draws_the_prediction_where_the_camera_sees_it(ahead, u):
    frame = np.zeros((600, 800, 3), np.uint8)
    img = compose(frame, np.array([[8.0, 0.0]] * 5), ahead_m=ahead)
    red = np.all(img[:600, :800].astype(int) == PREDICTED, axis=2)
    assert red[295:306, int(u) - 5:int(u) + 6].any()


def test_one_data_set_one_camera(tmp_path):
    a = write_synthetic_recording(tmp_path / "a", n_frames=30).parent
    b = write_synthetic_recording(tmp_path / "b", n_frames=30, seed=1).parent
    cfg = DataConfig()
    ds = load_dataset([_with_camera(a, 8.0)], cfg, with_frames=False)
    assert ds.camera_ahead_m == 8.0 and ds.sources[0]["camera_ahead_m"] == 8.0
    with pytest.raises(EdgetrajError, match="different cameras"):
        load_dataset([a, b], cfg, with_frames=False)
    assert load_dataset([a, _with_camera(b, 8.0)], cfg, with_frames=False).camera_ahead_m == 8.0


def test_models_carry_their_camera_and_refuse_frames_of_another(exported_dir, trained_run,
                                                                recording_copy, tmp_path):
    from edgetraj.export.pipeline import export_run
    from edgetraj.runtime.onnx_metadata import read_metadata
    from edgetraj.runtime.predict import predict_recording

    model = exported_dir / "model.int8.onnx"
    assert read_metadata(model)["edgetraj.camera_ahead_m"] == 0.0
    rec = _with_camera(recording_copy, 8.0)
    with pytest.raises(EdgetrajError, match="camera 8 m ahead.*trained on a camera 0 m"):
        predict_recording(str(model), rec, tmp_path / "pred")
    assert not (tmp_path / "pred").exists()
    with pytest.raises(EdgetrajError, match="camera 8 m ahead, but the run was trained on"):
        export_run(trained_run, tmp_path / "exp", int8=True, calib_data=rec)
