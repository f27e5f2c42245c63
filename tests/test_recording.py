import numpy as np
import pytest

from edgetraj.data.recording import (
    REQUIRED_COLUMNS,
    find_table,
    heading_from_motion,
    load_recording,
    write_recording,
)
from edgetraj.errors import EdgetrajError


def test_reads_the_published_sample(reference_table):
    rec = load_recording(reference_table)
    assert len(rec) == 60
    assert rec.frame[0] == 3587 and rec.image_names[0] == "0.png"
    assert rec.x[0] == pytest.approx(109.50276184082031)
    assert rec.imu[0, 0] == pytest.approx(21016.33203125)
    kinds = {p.kind for p in rec.problems}
    assert "outlier" in kinds  # the spawn artefact of row 0
    assert not [p for p in rec.problems if p.fatal]
    # the car drives towards -y in CARLA (left-handed), i.e. +y in the map frame
    assert rec.map_xy[-1, 1] > rec.map_xy[0, 1]


def test_comma_separated_copy_reads_the_same(reference_table, tmp_path):
    text = reference_table.read_text().replace("\t", ",")
    csv = tmp_path / "new_data200_2.csv"
    csv.write_text(text)
    a, b = load_recording(reference_table), load_recording(csv)
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.map_xy, b.map_xy)
    assert find_table(tmp_path) == csv


def test_heading_is_held_while_standing():
    xy = np.array([[0, 0], [0, 0], [1, 0], [2, 0], [2, 0], [2, 0], [2, 1], [2, 2.0]])
    h = heading_from_motion(xy)
    np.testing.assert_allclose(h[:6], 0.0)
    np.testing.assert_allclose(h[6:], np.pi / 2)


def test_round_trip_is_exact(tmp_path, synthetic_recording):
    rec = load_recording(synthetic_recording)
    assert len(rec) == 80 and not rec.missing_images()
    cols = {c: getattr(rec, a) for c, a in [("Timestamp", "t")]}
    cols |= {
        "Frame": rec.frame, "x_vehicle_coordinates": rec.x, "y_vehicle_coordinates": rec.y,
        "z_vehicle_coordinates": rec.z, "speed_vehicle": rec.speed_kmh,
        "steering_angle": rec.steering, "ImageName": rec.image_names,
        "yaw_deg": np.zeros(len(rec)), "tags": [{"bend", "braking"}] * len(rec),
    }
    for k, a in enumerate("XYZ"):
        cols[f"imu_{a}"] = rec.imu[:, k]
        cols[f"gyr_{a}"] = rec.gyro[:, k]
    write_recording(tmp_path, cols)
    back = load_recording(tmp_path / "annotations.tsv")
    for a in ("frame", "t", "x", "y", "z", "speed_kmh", "steering", "imu", "gyro"):
        np.testing.assert_array_equal(getattr(back, a), getattr(rec, a), err_msg=a)
    assert back.image_names == rec.image_names
    np.testing.assert_array_equal(back.yaw_deg, np.zeros(len(rec)))
    assert back.tags == [frozenset({"bend", "braking"})] * len(rec)


def _table(tmp_path, mutate):
    lines = (tmp_path.parent / "src.tsv").read_text().splitlines()
    lines = mutate(lines)
    p = tmp_path / "bad.tsv"
    p.write_text("\n".join(lines) + "\n")
    return p


@pytest.fixture
def src(tmp_path, reference_table):
    (tmp_path.parent / "src.tsv").write_text(reference_table.read_text())
    return tmp_path


def test_missing_column_is_named(src):
    p = _table(src, lambda ls: [ls[0].replace("speed_vehicle", "speed")] + ls[1:])
    with pytest.raises(EdgetrajError, match="missing column.*speed_vehicle"):
        load_recording(p)


def test_nan_position_names_row_and_field(src):
    def mutate(ls):
        cells = ls[5].split("\t")
        cells[3] = "nan"
        return ls[:5] + ["\t".join(cells)] + ls[6:]

    with pytest.raises(EdgetrajError, match=r"row 4: NaN: x_vehicle_coordinates"):
        load_recording(_table(src, mutate))


def test_time_going_backwards_is_fatal(src):
    with pytest.raises(EdgetrajError, match="time not increasing"):
        load_recording(_table(src, lambda ls: [ls[0], ls[2], ls[1]] + ls[3:]))


def test_non_numeric_cell(src):
    with pytest.raises(EdgetrajError, match="not a number: speed_vehicle='fast'"):
        load_recording(_table(src, lambda ls: ls[:3] + [ls[3].replace(
            ls[3].split("\t")[6], "fast")] + ls[4:]))


def test_folder_with_two_tables_is_ambiguous(tmp_path, reference_table):
    (tmp_path / "a.tsv").write_text(reference_table.read_text())
    (tmp_path / "b.csv").write_text(reference_table.read_text())
    with pytest.raises(EdgetrajError, match="several annotation tables"):
        find_table(tmp_path)


def test_required_columns_match_the_paper():
    assert REQUIRED_COLUMNS[0] == "Frame" and REQUIRED_COLUMNS[-1] == "ImageName"


def test_written_files_get_the_usual_permissions(tmp_path):
    import os

    from edgetraj.atomic import atomic_directory, write_text

    old = os.umask(0o022)
    try:
        write_text(tmp_path / "a.txt", "x")
        with atomic_directory(tmp_path / "d") as d:
            (d / "f").write_text("y")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "d").stat().st_mode & 0o777 == 0o755
