"""`edgetraj predict`: run the deployed predictor over a recording, as the car would.

Every frame of the recording is pushed in time order through `Predictor.push` (the streaming
loop a car runs); from the n-th frame on each push yields the future positions. Where the
recording goes on long enough, the true future positions are computed with the same
definitions training used (`edgetraj.data.windows`: time-interpolated track, ego frame of the
last past frame), so predictions and truth compare like for like.

Output folder (written whole or not at all, see `edgetraj.atomic.atomic_directory`):
    predictions.json   settings, summary metrics, and per frame: pred / truth (metres)
    predictions.csv    one row per frame and offset: frame, row, t_s, offset_s, x, y,
                       x_true, y_true (empty where the recording ends before that future)
    frames/frame_NNNNNN.png   every `every`-th predicted frame drawn (edgetraj.runtime.overlay)
    predictions.mp4    with video=True: every predicted frame, real time by default

The error figures cover every frame of the recording, training frames included if this is
a training recording; `edgetraj evaluate` is the place for the test-split figures.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from edgetraj.data.frames import check_same_size, decode_frame
from edgetraj.data.recording import Recording, load_recording
from edgetraj.data.windows import interpolate_track, to_ego, yaw_rate_from_heading
from edgetraj.errors import EdgetrajError

VIDEO_NAME = "predictions.mp4"


def future_truth(rec: Recording, horizon: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """True future positions (N, H, 2) in the ego frame of each row, NaN where the recording
    ends before t + H*dt; and the (N,) mask of rows that have them. Same definitions and
    reach condition as `edgetraj.data.windows.make_windows`."""
    t = rec.t - rec.t[0]
    xy, heading = rec.map_xy, rec.heading
    offsets = dt * np.arange(1, horizon + 1)
    has = t + offsets[-1] <= t[-1] + 1e-9
    future = interpolate_track(t, xy, t[:, None] + offsets[None, :])
    truth = to_ego(future, xy[:, None, :], heading[:, None])
    truth[~has] = np.nan
    return truth, has


def recording_odometry(rec: Recording) -> np.ndarray:
    """(N, 2) float32 [speed m/s, yaw rate rad/s] per row, as make_windows computes them."""
    t = rec.t - rec.t[0]
    return np.stack([rec.speed_kmh / 3.6, yaw_rate_from_heading(t, rec.heading)],
                    axis=-1).astype(np.float32)


def _avg_speed_kmh(xy: np.ndarray, horizon_s: float) -> float:
    steps = np.diff(np.vstack([[0.0, 0.0], xy]), axis=0)
    return float(np.hypot(steps[:, 0], steps[:, 1]).sum() / horizon_s * 3.6)


def _describe(model) -> str:
    if isinstance(model, (str, os.PathLike)):
        return str(model)
    return " + ".join(str(p) for p in model)


# Frames decoded ahead of the one being predicted, on a second thread: the PNG decode
# (OpenCV releases the GIL) overlaps the model's run, in order, errors at their own row.
PREFETCH_FRAMES = 8


def decoded_frames(rec: Recording, ahead: int = PREFETCH_FRAMES) -> Iterator[np.ndarray]:
    """Every frame of `rec` as BGR, in row order, decoded up to `ahead` frames in advance
    (0: on the calling thread); a frame that cannot be decoded raises at its own row."""
    def decode(i: int) -> np.ndarray:
        return decode_frame(rec.image_path(i), row=i)

    if ahead <= 0:
        yield from (decode(i) for i in range(len(rec)))
        return
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="edgetraj-decode")
    try:
        pending = deque(pool.submit(decode, i) for i in range(min(ahead, len(rec))))
        for i in range(len(rec)):
            img = pending.popleft().result()
            if i + ahead < len(rec):
                pending.append(pool.submit(decode, i + ahead))
            yield img
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def predict_recording(model, data, out, video: bool = False, every: int = 10,
                      threads: int = 2, fps: float | None = None, overwrite: bool = False,
                      progress: Callable[[int, int], None] | None = None,
                      prefetch: int = PREFETCH_FRAMES, runtime: str = "ort") -> dict:
    """Predict every frame of recording `data` with `model` (a window model path or an
    (encoder, temporal) pair) into folder `out`; returns the summary (also in the JSON).
    `progress(done, total)` is called after each frame; `prefetch` frames are decoded ahead
    on a second thread (0: none); `runtime` is the Predictor's (ort or openvino)."""
    from edgetraj.atomic import atomic_directory

    if every < 0:
        raise EdgetrajError(f"--every: must be >= 0 (0: no PNGs), got {every}")
    if fps is not None and not fps > 0:
        raise EdgetrajError(f"--fps: must be > 0, got {fps}")
    rec = load_recording(data)
    job = _Job.open(model, rec, threads, runtime)
    if fps is None:  # real time: one video frame per recorded frame at its median spacing
        fps = 1.0 / float(np.median(np.diff(rec.t))) if len(rec) > 1 else 1.0
    rows: list[dict] = []
    with atomic_directory(out, overwrite=overwrite) as tmp:
        drawings = _Drawings(tmp, every, fps if video else None, out)
        first_size = None
        for i, img in enumerate(decoded_frames(rec, prefetch)):
            first_size = first_size or (img.shape[1], img.shape[0])
            check_same_size(img, first_size, f"{rec.image_path(i)} (row {i})")
            row = job.predict(i, img)
            if progress is not None:
                progress(i + 1, len(rec))
            if row is not None:
                rows.append(row)
                drawings.add(len(rows) - 1, img, row, job)
        drawings.close()
        result = _write_results(tmp, job, rows, out, fps, video, every)
    return result


class _Job:
    """The predictor and what it is compared with, for one recording."""

    def __init__(self, model, rec: Recording, p, ahead_m: float):
        self.model, self.rec, self.p, self.ahead_m = model, rec, p, ahead_m
        self.truth, self.has_truth = future_truth(rec, p.horizon, p.dt)
        self.odometry = recording_odometry(rec)
        self.t0 = float(rec.t[0])
        name = Path(_describe(model)).name if p.kind in ("window", "step") else "streaming pair"
        self.label = f"{name} ({p.precision}, {p.kind})"

    @classmethod
    def open(cls, model, rec: Recording, threads: int, runtime: str = "ort") -> _Job:
        """Every check that can fail before a frame is decoded, each one line."""
        from edgetraj.data.camera import recording_camera_ahead_m
        from edgetraj.runtime.predictor import Predictor

        missing = rec.missing_images()
        if missing:
            raise EdgetrajError(f"{rec.image_path(missing[0])} (row {missing[0]}): image not "
                                "found" + (f" ({len(missing)} of {len(rec)} images missing)"
                                           if len(missing) > 1 else ""))
        # any 4:3 frame, resized as in training (edgetraj.data.frames: one rule everywhere)
        p = Predictor(model, threads=threads, source_size=None, runtime=runtime)
        ahead_m = recording_camera_ahead_m(rec.root)  # where the camera was, for the drawings
        # the model's camera (a streaming pair: the encoder's, which sees the frames; 0 for
        # files exported before the key existed)
        trained = p.spec.camera_ahead_m
        if abs(trained - ahead_m) > 1e-9:  # the model would predict from frames it never saw
            raise EdgetrajError(f"{rec.root}: frames from a camera {ahead_m:g} m ahead of the "
                                f"ego, but {_describe(model)} was trained on a camera "
                                f"{trained:g} m ahead (edgetraj.camera_ahead_m)")
        if len(rec) < p.n_past:
            raise EdgetrajError(f"{rec.table_path}: {len(rec)} frames, the model needs "
                                f"{p.n_past} past frames")
        job = cls(model, rec, p, ahead_m)
        if p.uses_odometry:
            _check_odometry(rec, job.odometry)
        return job

    def predict(self, i: int, img: np.ndarray) -> dict | None:
        """Push row `i`'s frame; its result row once the predictor has n frames, else None."""
        rec = self.rec
        pred = self.p.push(img, float(rec.t[i]), self.odometry[i],
                           source=f"{rec.image_path(i)} (row {i})")
        if pred is None:
            return None
        pred = pred.astype(np.float64)
        tr = self.truth[i] if self.has_truth[i] else None
        err = None if tr is None else np.hypot(*(pred - tr).T)
        return {"frame": int(rec.frame[i]), "row": i, "t_s": round(float(rec.t[i]) - self.t0, 6),
                "image": rec.image_names[i], "speed_kmh": float(rec.speed_kmh[i]),
                "pred": pred.round(4).tolist(),
                "truth": None if tr is None else tr.round(4).tolist(),
                "ade_m": None if err is None else round(float(err.mean()), 4),
                "fde_m": None if err is None else round(float(err[-1]), 4),
                "_pred": pred, "_truth": tr}

    def caption(self, row: dict) -> tuple[str, str]:
        pred, tr, horizon_s = row["_pred"], row["_truth"], self.p.offsets_s[-1]
        return (f"frame {row['frame']}  (row {row['row']}, t +{row['t_s']:.2f} s)   "
                f"speed {row['speed_kmh']:.1f} km/h   "
                f"next {horizon_s:g} s: predicted avg {_avg_speed_kmh(pred, horizon_s):.1f} km/h"
                + ("" if tr is None else f", true {_avg_speed_kmh(tr, horizon_s):.1f}"),
                (f"ADE {row['ade_m']:.2f} m   FDE {row['fde_m']:.2f} m   " if tr is not None
                 else "no ground truth: the recording ends before this future   ")
                + self.label)


class _Drawings:
    """The overlay PNGs (every `every`-th prediction) and the video (when `fps` is given)."""

    def __init__(self, tmp: Path, every: int, fps: float | None, out):
        self.tmp, self.every, self.fps, self.out = tmp, every, fps, out
        self.writer = None

    def add(self, k: int, img: np.ndarray, row: dict, job: _Job) -> None:
        import cv2

        from edgetraj.runtime.overlay import compose

        want_png = self.every > 0 and k % self.every == 0
        if not (want_png or self.fps):
            return
        pic = compose(img, row["_pred"], row["_truth"], job.p.offsets_s, job.caption(row),
                      ahead_m=job.ahead_m)
        if want_png:
            ok, buf = cv2.imencode(".png", pic)
            (self.tmp / "frames").mkdir(exist_ok=True)
            (self.tmp / "frames" / f"frame_{row['frame']:06d}.png").write_bytes(buf.tobytes())
        if self.fps:
            if self.writer is None:
                # the container is chosen from the file name: the final name, in the
                # temporary folder (renamed into place whole at the end)
                self.writer = cv2.VideoWriter(str(self.tmp / VIDEO_NAME),
                                              cv2.VideoWriter_fourcc(*"mp4v"), float(self.fps),
                                              (pic.shape[1], pic.shape[0]))
                if not self.writer.isOpened():
                    raise EdgetrajError(f"{self.out}: this OpenCV build cannot write MP4 (mp4v)")
            self.writer.write(pic)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.release()


def _write_results(tmp: Path, job: _Job, rows: list[dict], out, fps: float, video: bool,
                   every: int) -> dict:
    """predictions.json and predictions.csv into the temporary folder; the summary."""
    from edgetraj.atomic import write_json, write_text
    from edgetraj.eval.metrics import summary

    p = job.p
    for r in rows:
        del r["_pred"], r["_truth"]
    known = [r for r in rows if r["truth"] is not None]
    metrics = summary(np.array([r["pred"] for r in known]).reshape(-1, p.horizon, 2),
                      np.array([r["truth"] for r in known]).reshape(-1, p.horizon, 2))
    result = {
        "model": _describe(job.model), "kind": p.kind, "precision": p.precision,
        "runtime": p.runtime,
        "recording": str(job.rec.table_path), "frames": len(job.rec), "predicted": len(rows),
        "with_truth": len(known), "n_past": p.n_past, "horizon": p.horizon, "dt": p.dt,
        "offsets_s": p.offsets_s.tolist(),
        "units": "metres; ego frame at the frame predicted from: x forward, y left",
        "metrics": metrics, "out": str(out),
        "pngs": sum(1 for k in range(len(rows)) if every > 0 and k % every == 0),
        "video": VIDEO_NAME if video and rows else None, "video_fps": fps if video else None,
    }
    write_json(tmp / "predictions.json", result | {"per_frame": rows})
    lines = ["frame,row,t_s,offset_s,x,y,x_true,y_true"]
    for r in rows:
        for k, off in enumerate(p.offsets_s):
            x, y = r["pred"][k]
            xt, yt = r["truth"][k] if r["truth"] is not None else ("", "")
            lines.append(f"{r['frame']},{r['row']},{r['t_s']},{off:g},{x},{y},{xt},{yt}")
    write_text(tmp / "predictions.csv", "\n".join(lines) + "\n")
    return result


def _check_odometry(rec: Recording, odometry: np.ndarray) -> None:
    """A model that reads odometry needs it finite on every row: name the first that is not."""
    bad = np.argwhere(~np.isfinite(odometry))
    if len(bad):
        row, k = (int(v) for v in bad[0])
        what = "speed_vehicle" if k == 0 else "the yaw rate (from yaw_deg or the positions)"
        raise EdgetrajError(f"{rec.table_path} row {row}: {what} is not finite, and the model "
                            "reads odometry (fix the row, or use a model without odometry)")


def format_result(r: dict) -> str:
    m = r["metrics"]
    err = (f"ADE {m['ade_m']:.3f} m, FDE {m['fde_m']:.3f} m over {r['with_truth']} frames with "
           "ground truth" if m["windows"] else "no frame has ground truth")
    parts = [f"{r['predicted']} of {r['frames']} frames predicted ({r['kind']}, "
             f"{r['precision']}); {err}", f"wrote {r['out']}: predictions.json, predictions.csv"]
    if r["pngs"]:
        parts.append(f"{r['pngs']} PNGs in frames/")
    if r["video"]:
        parts.append(f"{r['video']} ({r['video_fps']:.3g} fps)")
    return "\n".join([parts[0], ", ".join(parts[1:])])
