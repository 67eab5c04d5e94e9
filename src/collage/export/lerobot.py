"""The mixture as a LeRobot v3.0 dataset with a per-frame `sampling_weight` column.

Layout (as LeRobot's `LeRobotDatasetMetadata` / `LeRobotDataset` read it):

  meta/info.json                      codebase_version "v3.0", fps, features, path templates
  meta/tasks.parquet                  task strings (the pandas index) -> task_index
  meta/episodes/chunk-000/file-000.parquet
                                      one row per episode: tasks, length, data and video
                                      locations, sampling_weight, anchor range, collage/*
                                      provenance
  meta/stats.json                     min / max / mean / std / count per feature
  data/chunk-000/file-000.parquet     one row per frame, episodes in the method's order
  videos/<key>/chunk-000/file-000.mp4 every episode's frames of one camera, back to back

Frame i of the data file is the method's global frame i; `sampling_weight` is its exact
probability p(t) (0 on a retrieved window's padding frames). Cameras are stored as
  "lossless"  H.264 RGB (libx264rgb, qp 0): decoded frames equal the source bytes
  "h264"      H.264 yuv420p, crf 18 (smaller, lossy: chroma subsampling and quantisation)
  "png"       PNG images in the data file (dtype "image": lossless, no video decoder needed)
Low-dim observations are stored flattened to [T, D] (`observation.<name>`), ee_pos as
`observation.ee_pos`, rewards and dones as `next.reward` / `next.done`; simulator states,
depth and segmentation are not part of a LeRobot dataset and are not exported.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator, Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from collage.data.episode import Episode
from collage.errors import UserError
from collage.export.formats import VIDEO_MODES
from collage.export.mixture import Mixture
from collage.export.provenance import EpisodeProvenance, ProvenanceBuilder

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
WEIGHT_KEY = "sampling_weight"
VideoMode = Literal["lossless", "h264", "png"]
GOP = 2  # LeRobot's own choice: random access decodes at most one extra frame
ROW_GROUP_FRAMES = 50_000


def camera_key(cam: str) -> str:
    return f"observation.images.{cam}"


class _Stats:
    """Per-dimension count / mean / M2 / min / max, merged batch by batch (Chan et al.)."""

    def __init__(self) -> None:
        self.n = 0
        self.mean: np.ndarray | None = None
        self.m2: np.ndarray | None = None
        self.lo: np.ndarray | None = None
        self.hi: np.ndarray | None = None

    def add(self, x: np.ndarray) -> None:
        """x: [N, ...] values; statistics over the first axis."""
        x = np.asarray(x, np.float64)
        n = x.shape[0]
        if n == 0:
            return
        mean = x.mean(0)
        m2 = ((x - mean) ** 2).sum(0)
        lo, hi = x.min(0), x.max(0)
        if self.mean is None:
            self.n, self.mean, self.m2, self.lo, self.hi = n, mean, m2, lo, hi
            return
        assert self.m2 is not None and self.lo is not None and self.hi is not None
        total = self.n + n
        delta = mean - self.mean
        self.mean = self.mean + delta * (n / total)
        self.m2 = self.m2 + m2 + delta**2 * (self.n * n / total)
        self.lo, self.hi = np.minimum(self.lo, lo), np.maximum(self.hi, hi)
        self.n = total

    def to_dict(self) -> dict[str, list[Any]]:
        assert self.mean is not None and self.m2 is not None
        std = np.sqrt(self.m2 / self.n)
        return {
            "min": np.asarray(self.lo).tolist(),
            "max": np.asarray(self.hi).tolist(),
            "mean": self.mean.tolist(),
            "std": std.tolist(),
            "count": [self.n],
        }


class _ImageStats:
    """Per-channel statistics of uint8 RGB frames, scaled to [0, 1] and shaped (3, 1, 1) as
    LeRobot keeps them: exact, from a 256-bin histogram per channel."""

    def __init__(self) -> None:
        self.hist = np.zeros((3, 256), np.int64)
        self.frames = 0

    def add(self, x: np.ndarray) -> None:
        self.frames += int(x.shape[0])
        f = np.ascontiguousarray(x, np.uint8).reshape(-1, 3)
        for c in range(3):
            self.hist[c] += np.bincount(f[:, c], minlength=256)

    def to_dict(self) -> dict[str, list[Any]]:
        levels = np.arange(256, dtype=np.float64) / 255.0
        n = self.hist.sum(1)
        mean = (self.hist * levels).sum(1) / n
        var = (self.hist * (levels[None, :] - mean[:, None]) ** 2).sum(1) / n
        seen = self.hist > 0
        lo = np.asarray([levels[s].min() for s in seen])
        hi = np.asarray([levels[s].max() for s in seen])

        def shaped(v: np.ndarray) -> list[Any]:
            return np.asarray(v, np.float64).reshape(3, 1, 1).tolist()

        return {
            "min": shaped(lo),
            "max": shaped(hi),
            "mean": shaped(mean),
            "std": shaped(np.sqrt(var)),
            "count": [self.frames],
        }


class _Video:
    """One camera's mp4: frames appended episode after episode, pts = global frame index."""

    def __init__(self, path: Path, fps: int, height: int, width: int, mode: str) -> None:
        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(path), "w")
        if mode == "lossless":
            # veryfast: half medium's time, 1% larger (lossless either way)
            codec, pix_fmt, options = "libx264rgb", "rgb24", {"qp": "0", "preset": "veryfast"}
        else:
            if height % 2 or width % 2:
                raise UserError(
                    f"video mode h264 needs even frame sizes, got {height}x{width} "
                    "(use lossless or png)"
                )
            codec, pix_fmt, options = "libx264", "yuv420p", {"crf": "18"}
        self.stream = self.container.add_stream(
            codec, rate=fps, options={**options, "g": str(GOP), "bf": "0"}
        )
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, pix_fmt
        self.stream.time_base = Fraction(1, fps)
        self.codec, self.pix_fmt = "h264", pix_fmt
        self.next_pts = 0

    def add(self, frames: np.ndarray) -> None:
        import av

        for img in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = self.next_pts
            self.next_pts += 1
            for packet in self.stream.encode(frame):
                self.container.mux(packet)

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def _png_cells(frames: np.ndarray) -> list[dict[str, Any]]:
    import cv2

    out = []
    for img in frames:
        ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR))
        if not ok:
            raise UserError("PNG encoding failed")
        out.append({"bytes": buf.tobytes(), "path": None})
    return out


def _vec(values: np.ndarray, dtype: pa.DataType) -> pa.Array:
    v = np.ascontiguousarray(values)
    d = v.shape[1]
    return pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1), type=dtype), d)


class _Layout:
    """The features of the export, fixed by its first episode; later ones must match."""

    def __init__(self, ep: Episode, cameras: Sequence[str] | None, where: str) -> None:
        self.action_dim = int(np.asarray(ep.actions).reshape(len(ep), -1).shape[1])
        self.low_dim = {
            k: int(np.prod(np.asarray(v).shape[1:], dtype=np.int64))
            for k, v in sorted(ep.low_dim.items())
            if k != "ee_pos"
        }
        have = sorted(c for c, cam in ep.cameras.items() if cam.rgb is not None)
        if cameras is None:
            cameras = have
        missing = [c for c in cameras if c not in have]
        if missing:
            raise UserError(
                f"{where}: episode {ep.key!r} has no RGB camera "
                f"{', '.join(missing)} (has: {', '.join(have) or 'none'})"
            )
        self.cameras = {
            c: tuple(int(s) for s in ep.cameras[c].rgb.shape[1:3])  # type: ignore[union-attr]
            for c in cameras
        }

    def check(self, ep: Episode, where: str) -> None:
        name = f"{where}: episode {ep.key!r}"
        a = int(np.asarray(ep.actions).reshape(len(ep), -1).shape[1])
        if a != self.action_dim:
            raise UserError(
                f"{name} has {a}-d actions, the first exported episode "
                f"{self.action_dim} (one LeRobot dataset has one action shape)"
            )
        keys = {
            k: int(np.prod(np.asarray(v).shape[1:], dtype=np.int64))
            for k, v in ep.low_dim.items()
            if k != "ee_pos"
        }
        if keys != self.low_dim:
            raise UserError(
                f"{name}: low-dim observations {keys} differ from the first "
                f"exported episode's {self.low_dim}"
            )
        for c, hw in self.cameras.items():
            cam = ep.cameras.get(c)
            if cam is None or cam.rgb is None:
                raise UserError(
                    f"{name} has no RGB camera {c!r}; pick cameras every exported episode has"
                )
            got = tuple(int(s) for s in cam.rgb.shape[1:3])
            if got != hw:
                raise UserError(f"{name}: camera {c!r} frames are {got}, others {hw}")


def _features(layout: _Layout, fps: int, mode: str, video: dict[str, _Video]) -> dict[str, Any]:
    def vec(n: int, dtype: str = "float32") -> dict[str, Any]:
        return {"dtype": dtype, "shape": [n], "names": None}

    feats: dict[str, Any] = {"action": vec(layout.action_dim), "observation.ee_pos": vec(3)}
    for k, d in layout.low_dim.items():
        feats[f"observation.{k}"] = vec(d)
    for c, (h, w) in layout.cameras.items():
        ft: dict[str, Any] = {
            "dtype": "image" if mode == "png" else "video",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
        }
        if mode != "png":
            v = video[c]
            ft["info"] = {
                "video.height": h,
                "video.width": w,
                "video.codec": v.codec,
                "video.pix_fmt": v.pix_fmt,
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
            }
        feats[camera_key(c)] = ft
    feats["next.reward"] = vec(1)
    feats["next.done"] = vec(1, "bool")
    feats[WEIGHT_KEY] = vec(1, "float64")
    for k in ("timestamp",):
        feats[k] = vec(1)
    for k in ("frame_index", "episode_index", "index", "task_index"):
        feats[k] = vec(1, "int64")
    return feats


def _tasks_table(tasks: dict[str, int]) -> pa.Table:
    """meta/tasks.parquet as pandas writes a DataFrame indexed by task (LeRobot's reader
    uses `tasks.iloc[i].name`): the index column and pandas metadata naming it."""
    names = sorted(tasks, key=tasks.__getitem__)
    table = pa.table(
        {
            "task_index": pa.array([tasks[n] for n in names], pa.int64()),
            "task": pa.array(names, pa.string()),
        }
    )
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _fps(fps: float) -> int:
    if not math.isfinite(fps) or fps <= 0 or abs(fps - round(fps)) > 1e-9:
        raise UserError(
            f"fps {fps!r}: a LeRobot dataset needs a positive whole number of "
            "frames per second (pass fps=)"
        )
    return round(fps)


def _reward_done(ep: Episode) -> tuple[np.ndarray, np.ndarray]:
    t = len(ep)
    rewards = (
        np.zeros(t, np.float32)
        if ep.rewards is None
        else np.asarray(ep.rewards, np.float32).reshape(t)
    )
    if ep.dones is None:  # the robomimic writer's convention: done at the last step
        dones = np.zeros(t, bool)
        dones[-1] = True
    else:
        dones = np.asarray(ep.dones).reshape(t) != 0
    return rewards, dones


def _episode_row(
    i: int,
    ep: Episode,
    start: int,
    rec: EpisodeProvenance,
    fps: int,
    cameras: Sequence[str],
    mode: str,
) -> dict[str, Any]:
    t = len(ep)
    row: dict[str, Any] = {
        "episode_index": i,
        "tasks": [ep.instruction],
        "length": t,
        "data/chunk_index": 0,
        "data/file_index": 0,
        "dataset_from_index": start,
        "dataset_to_index": start + t,
    }
    if mode != "png":
        for c in cameras:
            key = camera_key(c)
            row[f"videos/{key}/chunk_index"] = 0
            row[f"videos/{key}/file_index"] = 0
            row[f"videos/{key}/from_timestamp"] = start / fps
            row[f"videos/{key}/to_timestamp"] = (start + t) / fps
    row["meta/episodes/chunk_index"] = 0
    row["meta/episodes/file_index"] = 0
    row[WEIGHT_KEY] = rec.weight
    for k, v in rec.to_dict().items():
        if k not in ("weight",):
            row[f"collage/{k}"] = v
    return row


EPISODE_SCHEMA_EXTRA = {
    "collage/cost": pa.float64(),
    "collage/rank": pa.int64(),
    "collage/target_episode": pa.string(),
    "collage/seg_start": pa.int64(),
    "collage/seg_end": pa.int64(),
}


def _frame_columns(
    ep: Episode,
    i: int,
    start: int,
    weight: np.ndarray,
    task: int,
    layout: _Layout,
    rate: int,
    mode: str,
    videos: dict[str, _Video],
    stat: Callable[..., None],
) -> dict[str, pa.Array]:
    """Episode `i`'s data-file columns (its frames start at global index `start`); camera
    frames go to `videos` (or into the columns as PNG), every column to `stat`."""
    t = len(ep)
    actions = np.asarray(ep.actions, np.float32).reshape(t, -1)
    ee = np.asarray(ep.ee_pos, np.float32).reshape(t, 3)
    rewards, dones = _reward_done(ep)
    frame = np.arange(t, dtype=np.int64)
    cols: dict[str, pa.Array] = {
        "action": _vec(actions, pa.float32()),
        "observation.ee_pos": _vec(ee, pa.float32()),
    }
    stat("action", actions)
    stat("observation.ee_pos", ee)
    for k in layout.low_dim:
        v = np.asarray(ep.low_dim[k], np.float32).reshape(t, -1)
        cols[f"observation.{k}"] = _vec(v, pa.float32())
        stat(f"observation.{k}", v)
    for c in layout.cameras:
        rgb = np.asarray(ep.cameras[c].rgb, np.uint8)  # type: ignore[arg-type]
        stat(camera_key(c), rgb, image=True)
        if mode == "png":
            cols[camera_key(c)] = pa.array(
                _png_cells(rgb), pa.struct([("bytes", pa.binary()), ("path", pa.string())])
            )
        else:
            videos[c].add(rgb)
    ts = (frame / rate).astype(np.float32)
    scalars = {
        "next.reward": pa.array(rewards, pa.float32()),
        "next.done": pa.array(dones, pa.bool_()),
        WEIGHT_KEY: pa.array(weight, pa.float64()),
        "timestamp": pa.array(ts, pa.float32()),
        "frame_index": pa.array(frame),
        "episode_index": pa.array(np.full(t, i, np.int64)),
        "index": pa.array(start + frame),
        "task_index": pa.array(np.full(t, task, np.int64)),
    }
    cols.update(scalars)
    for k, col in scalars.items():
        stat(k, np.asarray(col.to_numpy(zero_copy_only=False), np.float64).reshape(t, 1))
    return cols


def write_lerobot_mixture(
    folder: Path,
    mixture: Mixture,
    prov: ProvenanceBuilder,
    episodes: Iterator[tuple[int, Episode]],
    *,
    fps: float,
    mode: str,
    cameras: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Write the LeRobot v3.0 folder into `folder` (which exists and is empty)."""
    if mode not in VIDEO_MODES:
        raise UserError(f"video mode {mode!r}: unknown (choices: {', '.join(VIDEO_MODES)})")
    rate = _fps(fps)
    where = "export"
    layout: _Layout | None = None
    videos: dict[str, _Video] = {}
    stats: dict[str, _Stats | _ImageStats] = {}
    tasks: dict[str, int] = {}
    rows: list[dict[str, Any]] = []
    writer: pq.ParquetWriter | None = None
    pending: list[pa.Table] = []
    pending_rows = 0
    data_path = folder / DATA_PATH.format(chunk_index=0, file_index=0)
    data_path.parent.mkdir(parents=True)
    weights = mixture.frame_weights()

    def flush() -> None:
        nonlocal writer, pending, pending_rows
        if not pending:
            return
        table = pa.concat_tables(pending)
        if writer is None:
            writer = pq.ParquetWriter(data_path, table.schema)
        writer.write_table(table)
        pending, pending_rows = [], 0

    def stat(key: str, values: np.ndarray, image: bool = False) -> None:
        if key not in stats:
            stats[key] = _ImageStats() if image else _Stats()
        stats[key].add(values)

    try:
        for i, ep in episodes:
            e = mixture.episodes[i]
            src = mixture.datasets[e.dataset]
            if layout is None:
                layout = _Layout(ep, cameras, src.path or where)
                if mode != "png":
                    videos = {
                        c: _Video(
                            folder
                            / VIDEO_PATH.format(
                                video_key=camera_key(c), chunk_index=0, file_index=0
                            ),
                            rate,
                            h,
                            w,
                            mode,
                        )
                        for c, (h, w) in layout.cameras.items()
                    }
            layout.check(ep, src.path or where)
            rec = prov.add(i, ep)
            task = tasks.setdefault(ep.instruction, len(tasks))
            cols = _frame_columns(
                ep,
                i,
                e.start,
                weights[e.start : e.start + len(ep)],
                task,
                layout,
                rate,
                mode,
                videos,
                stat,
            )
            pending.append(pa.table(cols))
            pending_rows += len(ep)
            if pending_rows >= ROW_GROUP_FRAMES:
                flush()
            rows.append(_episode_row(i, ep, e.start, rec, rate, list(layout.cameras), mode))
        flush()
    finally:
        if writer is not None:
            writer.close()
        for v in videos.values():
            v.close()
    assert layout is not None
    _write_meta(folder, mixture, layout, rate, mode, videos, stats, tasks, rows)
    return {"fps": rate, "cameras": list(layout.cameras), "video": mode, "tasks": len(tasks)}


def _write_meta(
    folder: Path,
    mixture: Mixture,
    layout: _Layout,
    fps: int,
    mode: str,
    videos: dict[str, _Video],
    stats: dict[str, _Stats | _ImageStats],
    tasks: dict[str, int],
    rows: list[dict[str, Any]],
) -> None:
    meta = folder / "meta"
    (meta / "episodes" / "chunk-000").mkdir(parents=True)
    features = _features(layout, fps, mode, videos)
    n = mixture.n_frames
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": None,
        "total_episodes": len(rows),
        "total_frames": n,
        "total_tasks": len(tasks),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": f"0:{len(rows)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if mode != "png" and layout.cameras else None,
        "features": features,
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4) + "\n")
    pq.write_table(_tasks_table(tasks), meta / "tasks.parquet")
    table = pa.Table.from_pylist(rows)
    for name, typ in EPISODE_SCHEMA_EXTRA.items():  # all-null columns keep their type
        if name in table.column_names:
            i = table.column_names.index(name)
            table = table.set_column(i, name, table.column(name).cast(typ))
    pq.write_table(table, folder / EPISODES_PATH)
    out = {k: s.to_dict() for k, s in stats.items()}
    (meta / "stats.json").write_text(json.dumps(out, indent=1) + "\n")


def read_lerobot_weights(folder: Path) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """Per-frame weights (data order) and the episode metadata rows, from an export."""
    data = pq.read_table(
        folder / DATA_PATH.format(chunk_index=0, file_index=0), columns=["index", WEIGHT_KEY]
    )
    order = np.argsort(data.column("index").to_numpy())
    w = data.column(WEIGHT_KEY).to_numpy()[order]
    rows = pq.read_table(folder / EPISODES_PATH).to_pylist()
    return w, sorted(rows, key=lambda r: r["episode_index"])
