"""``egoguide dataset export --format lerobot``: a LeRobotDataset v3.0 folder.

The layout and every metadata field follow LeRobot's own writer (``lerobot.datasets`` at
codebase_version v3.0)::

    meta/info.json                                   codebase_version, fps, features, totals, paths
    meta/stats.json                                  per feature: min max mean std count q01 q10 q50 q90 q99
    meta/tasks.parquet                               task (index) -> task_index
    meta/episodes/chunk-000/file-000.parquet         one row per episode: lengths, file indices, video
                                                     time ranges, flattened per-episode stats
    data/chunk-000/file-000.parquet                  one row per frame (many episodes per file)
    videos/observation.images.wrist/chunk-000/file-000.mp4   (many episodes per file, back to back)
    videos/observation.images.head/chunk-000/file-000.mp4
    meta/egoguide.json                               provenance: store, episode ids, filter decisions

Features (all float32 vectors with a name per column, as LeRobot's ``hw_to_dataset_features`` writes
them):

    observation.state      [8]  wrist.x wrist.y wrist.z wrist.qx wrist.qy wrist.qz wrist.qw gripper.width_m
    observation.head_pose  [7]  head.x head.y head.z head.qx head.qy head.qz head.qw
    action                 [8]  the next frame's wrist pose and gripper width (absolute targets;
                                the last frame repeats itself), names prefixed "target."
    observation.images.wrist / .head   video, [H, W, 3]
    egoguide.missing       [1]  int64 protocol.Missing bit mask of the frame (filled-in values are flagged)
    egoguide.capture_t_ns  [1]  int64 wrist-image capture time, edge clock

The two ``egoguide.*`` columns are bookkeeping, not observations: LeRobot's
``dataset_to_policy_features`` hands every key that starts with ``observation`` (or ``action``) to a
policy as input, so they stay outside that namespace (exports before this named them
``observation.missing`` / ``observation.capture_t_ns``; ``policy/sources/lerobot.py`` reads both).
The wrist pose is the gripper's tool point when the store's episodes were recorded with a hand-eye
calibration (``egoguide/tool_calibration_sha256`` and ``_created`` per episode; "" = the Quest
controller's pose, uncalibrated; the full transform in ``meta/egoguide.json``).

Poses and widths missing in a frame are held from the nearest frame that has them, images likewise
(the video needs a picture for every frame); ``egoguide.missing`` says which. Videos are encoded
with PyAV: AV1 (libsvtav1, LeRobot's default: g=2, crf=30, preset 12, yuv420p) where PyAV has it,
else H.264 (libx264); the codec used is written in each video feature's ``info``.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, cast

import numpy as np

from egoguide.workstation.store import Episode, EpisodeRow, Store

log = logging.getLogger(__name__)

CODEBASE_VERSION = "v3.0"
DEFAULT_CHUNK_SIZE = 1000
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200
CHUNK_FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE_PATTERN + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE_PATTERN + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE_PATTERN + ".parquet"
# Bookkeeping columns, outside the observation.* / action* keys a LeRobot policy takes as input.
MISSING_KEY = "egoguide.missing"
CAPTURE_T_KEY = "egoguide.capture_t_ns"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QKEYS = tuple(f"q{int(q * 100):02d}" for q in QUANTILES)

VIDEO_KEYS = {"observation.images.wrist": "wrist", "observation.images.head": "head"}
POSE = ("x", "y", "z", "qx", "qy", "qz", "qw")
STATE_NAMES = [f"wrist.{a}" for a in POSE] + ["gripper.width_m"]
HEAD_NAMES = [f"head.{a}" for a in POSE]
ACTION_NAMES = [f"target.{n}" for n in STATE_NAMES]


@dataclass
class ExportConfig:
    fps: int = 20
    vcodec: str = "auto"  # auto = libsvtav1 if PyAV has it, else libx264
    pix_fmt: str = "yuv420p"
    crf: int = 30
    g: int = 2
    preset: int | str | None = None  # None: 12 for libsvtav1 (LeRobot's default), "veryfast" for libx264
    robot_type: str = "egoguide_umi"
    image_size: tuple[int, int] | None = None  # (width, height); None = the first episode's
    chunks_size: int = DEFAULT_CHUNK_SIZE
    data_files_size_in_mb: float = DEFAULT_DATA_FILE_SIZE_IN_MB
    video_files_size_in_mb: float = DEFAULT_VIDEO_FILE_SIZE_IN_MB
    default_task: str = "unspecified task"
    # Fragments (the recorder did not see them start; EpisodeRow.fragment) are left out unless asked
    # for: a LeRobot trainer knows nothing of our flags and would take them as whole demonstrations.
    # Taken in, each carries egoguide/fragment and egoguide/start in its episode metadata.
    include_fragments: bool = False


@dataclass
class ExportResult:
    root: Path
    episodes: int
    frames: int
    tasks: list[str]
    vcodec: str
    episode_ids: list[str] = field(default_factory=list)
    seconds: float = 0.0
    fragments_left_out: list[str] = field(default_factory=list)


def pick_codec(name: str) -> str:
    import av

    def ok(c: str) -> bool:
        try:
            av.codec.Codec(c, "w")
            return True
        except Exception:
            return False

    if name in ("auto", "av1"):
        for c in ("libsvtav1", "libx264"):
            if ok(c):
                return c
        raise RuntimeError("PyAV has neither libsvtav1 nor libx264")
    if name == "h264":
        name = "libx264"
    if not ok(name):
        raise RuntimeError(f"PyAV here cannot encode with {name!r}")
    return name


def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    file += 1
    if file >= chunks_size:
        return chunk + 1, 0
    return chunk, file


class _Video:
    """One episode's frames encoded to a file of its own, pts = frame number (as LeRobot encodes each
    episode before appending it to the shared file)."""

    def __init__(self, path: Path, codec: str, cfg: ExportConfig, w: int, h: int) -> None:
        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        preset = cfg.preset if cfg.preset is not None else (12 if codec == "libsvtav1" else "veryfast")
        self.preset = preset
        self.opts = {"g": str(cfg.g), "crf": str(cfg.crf), "preset": str(preset)}
        self.c = av.open(str(path), "w", options={"movflags": "faststart"})
        self.s = cast("av.VideoStream", self.c.add_stream(codec, rate=cfg.fps, options=self.opts))  # a video codec
        self.s.width, self.s.height, self.s.pix_fmt = w, h, cfg.pix_fmt
        self.n = 0

    def add(self, rgb: np.ndarray) -> None:
        import av

        fr = av.VideoFrame.from_ndarray(rgb, format="rgb24")
        fr.pts = self.n
        for p in self.s.encode(fr):
            self.c.mux(p)
        self.n += 1

    def close(self) -> None:
        for p in self.s.encode():
            self.c.mux(p)
        self.c.close()


class _VideoFiles:
    """The shared mp4 files of one video key: episode parts are appended (stream copy, pts shifted)
    until the next would pass ``video_files_size_in_mb``; then a new file starts (LeRobot's rule)."""

    def __init__(self, root: Path, key: str, fps: int, limit_mb: float, chunks_size: int) -> None:
        self.root, self.key, self.fps = root, key, fps
        self.limit = limit_mb * 1024 * 1024
        self.chunks_size = chunks_size
        self.chunk = self.file = 0
        self.parts: list[tuple[Path, int]] = []
        self.bytes = 0
        self.frames = 0  # in the current file
        self.written: list[Path] = []

    def path(self) -> Path:
        return self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=self.chunk, file_index=self.file)

    def add(self, part: Path, n: int) -> tuple[int, int, float]:
        """Append an encoded episode; returns (chunk, file, from_timestamp) of where it went."""
        size = part.stat().st_size
        if self.parts and self.bytes + size >= self.limit:
            self.flush()
            self.chunk, self.file = _next_file(self.chunk, self.file, self.chunks_size)
        start = self.frames
        self.parts.append((part, n))
        self.bytes += size
        self.frames += n
        return self.chunk, self.file, start / self.fps

    def flush(self) -> None:
        if not self.parts:
            return
        import av

        out = self.path()
        out.parent.mkdir(parents=True, exist_ok=True)
        with av.open(str(out), "w", options={"movflags": "faststart"}) as oc:
            ost = None
            frames = 0
            for part, n in self.parts:
                with av.open(str(part)) as ic:
                    ist = ic.streams.video[0]
                    if ost is None:
                        ost = oc.add_stream_from_template(ist, opaque=True)
                    assert ist.time_base is not None  # a demuxed video stream has one
                    off = int(round(Fraction(frames, self.fps) / ist.time_base))
                    for pkt in ic.demux(ist):
                        if pkt.dts is None:  # the demuxer's end-of-stream marker
                            continue
                        assert pkt.pts is not None  # our own encoder's parts: every packet has both
                        pkt.pts += off
                        pkt.dts += off
                        pkt.stream = ost
                        oc.mux(pkt)
                frames += n
                part.unlink()
        self.written.append(out)
        self.parts, self.bytes, self.frames = [], 0, 0


def _fill(a: np.ndarray) -> np.ndarray:
    """Rows with NaN get the nearest earlier valid row (later at the start); all-NaN stays 0."""
    a = a.copy()
    ok = np.isfinite(a).all(axis=1) if a.ndim == 2 else np.isfinite(a)
    if ok.all():
        return a
    if not ok.any():
        a[:] = 0.0
        if a.ndim == 2 and a.shape[1] == 7:
            a[:, 6] = 1.0  # identity rotation
        return a
    idx = np.where(ok, np.arange(len(a)), -1)
    np.maximum.accumulate(idx, out=idx)
    first = int(np.argmax(ok))
    idx[idx < 0] = first
    return a[idx]


def _stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's per-feature statistics of an (N, D) array (count has shape (1,))."""
    x = x.astype(np.float64).reshape(len(x), -1)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    qs = np.quantile(x, QUANTILES, axis=0)
    for k, q in zip(QKEYS, qs, strict=True):
        out[k] = q
    return out


def _image_stats(imgs: list[np.ndarray]) -> dict[str, np.ndarray]:
    """Per-channel stats of sampled (H, W, 3) uint8 images in [0, 1], shaped (3, 1, 1) as LeRobot."""
    small = []
    for im in imgs:
        h, w = im.shape[:2]
        if max(w, h) >= 300:  # LeRobot's auto_downsample_height_width
            f = int(w / 150) if w > h else int(h / 150)
            im = im[::f, ::f]
        small.append(im.reshape(-1, 3))
    px = np.concatenate(small).astype(np.float64) / 255.0
    s = _stats(px)
    s = {k: (v if k == "count" else v.reshape(3, 1, 1)) for k, v in s.items()}
    s["count"] = np.array([len(imgs)])
    return s


def _sample_indices(n: int) -> list[int]:
    """LeRobot's sample_indices: ~n^0.75 frames, at least 100 (or all), at most 10,000."""
    k = max(min(100, n), min(int(n ** 0.75), 10_000))
    return sorted(set(np.round(np.linspace(0, n - 1, k)).astype(int).tolist()))


def _aggregate(stats_list: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """LeRobot's aggregate_feature_stats: weighted mean/variance, min/max, quantile envelopes."""
    means = np.stack([s["mean"] for s in stats_list])
    var = np.stack([s["std"] ** 2 for s in stats_list])
    counts = np.stack([s["count"] for s in stats_list]).astype(np.float64)
    total = counts.sum(axis=0)
    c = counts
    while c.ndim < means.ndim:
        c = c[..., None]
    mean = (means * c).sum(0) / total
    variance = ((var + (means - mean) ** 2) * c).sum(0) / total
    out = {"min": np.min(np.stack([s["min"] for s in stats_list]), 0),
           "max": np.max(np.stack([s["max"] for s in stats_list]), 0),
           "mean": mean, "std": np.sqrt(variance), "count": total.astype(np.int64)}
    for k in QKEYS:
        qv = np.stack([s[k] for s in stats_list])
        out[k] = qv.min(0) if int(k[1:]) <= 50 else qv.max(0)
    return out


def _features(w: int, h: int) -> dict[str, dict[str, Any]]:
    feats: dict[str, dict[str, Any]] = {}
    for key in VIDEO_KEYS:
        feats[key] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"]}
    feats["observation.state"] = {"dtype": "float32", "shape": [8], "names": STATE_NAMES}
    feats["observation.head_pose"] = {"dtype": "float32", "shape": [7], "names": HEAD_NAMES}
    feats["action"] = {"dtype": "float32", "shape": [8], "names": ACTION_NAMES}
    feats[MISSING_KEY] = {"dtype": "int64", "shape": [1], "names": ["missing_mask"]}
    feats[CAPTURE_T_KEY] = {"dtype": "int64", "shape": [1], "names": ["edge_clock_ns"]}
    for k, dt in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                  ("index", "int64"), ("task_index", "int64")):
        feats[k] = {"dtype": dt, "shape": [1], "names": None}
    return feats


def _hf_features(feats: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The ``datasets.Features.to_dict()`` of the data parquet (stored in its schema metadata)."""
    out: dict[str, Any] = {}
    for k, f in feats.items():
        if f["dtype"] == "video":
            continue
        if f["shape"] == [1]:
            out[k] = {"dtype": f["dtype"], "_type": "Value"}
        else:
            out[k] = {"feature": {"dtype": f["dtype"], "_type": "Value"}, "length": f["shape"][0], "_type": "List"}
    return out


def _arrow_schema(feats: dict[str, dict[str, Any]]) -> Any:
    import pyarrow as pa

    fields_ = []
    for k, f in feats.items():
        if f["dtype"] == "video":
            continue
        t = pa.float32() if f["dtype"] == "float32" else pa.int64()
        fields_.append(pa.field(k, t if f["shape"] == [1] else pa.list_(t, f["shape"][0])))
    meta = {"huggingface": json.dumps({"info": {"features": _hf_features(feats)}})}
    return pa.schema(fields_, metadata=meta)


def _to_list(v: np.ndarray) -> Any:
    return v.tolist()


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """tasks.parquet as pandas writes ``DataFrame({"task_index": ...}, index=Index(tasks, name="task"))``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    schema = pa.schema([pa.field("task_index", pa.int64()), pa.field("task", pa.string())],
                       metadata={"pandas": json.dumps(pandas_meta)})
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())},
                     schema=schema)
    pq.write_table(table, path)


def _video_info(path: Path, codec: str, cfg: ExportConfig, preset: Any) -> dict[str, Any]:
    """The ``info`` block LeRobot's get_video_info writes: from the stream, then the encoder settings."""
    import av

    with av.open(str(path)) as c:
        s = c.streams.video[0]
        assert s.base_rate is not None  # the frame rate of a file that was just written
        info: dict[str, Any] = {
            "video.height": s.height, "video.width": s.width, "video.codec": s.codec.canonical_name,
            "video.pix_fmt": s.pix_fmt, "video.fps": int(s.base_rate), "video.channels": 3,
        }
        has_audio = bool(c.streams.audio)
    info["has_audio"] = has_audio
    info.update({"video.g": cfg.g, "video.crf": cfg.crf, "video.preset": preset, "video.fast_decode": 0,
                 "video.video_backend": "pyav", "video.extra_options": {}})
    info["is_depth_map"] = False
    return info


def export_lerobot(store: Store, out: str | Path, rows: Sequence[EpisodeRow] | None = None,
                   cfg: ExportConfig | None = None, *, overwrite: bool = False,
                   progress: Callable[[int, int], None] | None = None) -> ExportResult:
    """Write ``rows`` (default: every accepted episode) as a LeRobotDataset v3.0 at ``out``."""
    import cv2
    import pyarrow as pa
    import pyarrow.parquet as pq

    cfg = cfg or ExportConfig()
    t_start = time.monotonic()
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{out} exists and is not empty (use --overwrite)")
    rows = list(rows) if rows is not None else store.catalog.episodes(accepted=True)
    left_out = [] if cfg.include_fragments else [r.id for r in rows if r.fragment]
    rows = [r for r in rows if r.id not in set(left_out)]
    if not rows:
        raise ValueError("no episodes to export" + (f" ({len(left_out)} fragments left out: "
                                                     "--include-fragments takes them)" if left_out else ""))
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole config at info level otherwise
    codec = pick_codec(cfg.vcodec)
    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "meta" / "episodes" / "chunk-000").mkdir(parents=True)

    size = cfg.image_size
    if size is None:
        with store.load_episode(rows[0].id) as ep0:
            has = np.nonzero(ep0.arrays["wrist_len"] > 0)[0]
            if len(has) == 0:
                raise ValueError(f"episode {rows[0].id} has no wrist image to take the video size from")
            size = (int(ep0.arrays["wrist_wh"][has[0], 0]), int(ep0.arrays["wrist_wh"][has[0], 1]))
    w, h = size
    if w % 2 or h % 2:
        raise ValueError(f"video size {w}x{h} must be even for {cfg.pix_fmt}")
    feats = _features(w, h)
    schema = _arrow_schema(feats)

    tasks: list[str] = []
    task_index: dict[str, int] = {}
    data_ci = data_fi = 0
    data_path = tmp / DATA_PATH.format(chunk_index=0, file_index=0)
    data_path.parent.mkdir(parents=True, exist_ok=True)
    writer = pq.ParquetWriter(str(data_path), schema, compression="snappy", use_dictionary=True)
    data_bytes = 0
    vfiles = {k: _VideoFiles(tmp, k, cfg.fps, cfg.video_files_size_in_mb, cfg.chunks_size) for k in VIDEO_KEYS}
    parts_dir = tmp / ".parts"
    preset_used: Any = None
    ep_rows: list[dict[str, Any]] = []
    all_stats: dict[str, list[dict[str, np.ndarray]]] = {}
    total = 0
    ids: list[str] = []
    exported: list[EpisodeRow] = []
    try:
        for ei, row in enumerate(rows):
            with store.load_episode(row.id) as ep:
                n = len(ep)
                if n == 0:
                    continue
                task = row.task or cfg.default_task
                if task not in task_index:
                    task_index[task] = len(tasks)
                    tasks.append(task)
                cols, ep_stats = _episode_columns(ep, ei, total, task_index[task], cfg.fps)
                table = pa.table(cols, schema=schema)
                # A new data file when this one would pass its size limit (LeRobot's rule).
                if data_bytes and data_bytes + table.nbytes >= cfg.data_files_size_in_mb * 1024 * 1024:
                    writer.close()
                    data_ci, data_fi = _next_file(data_ci, data_fi, cfg.chunks_size)
                    data_path = tmp / DATA_PATH.format(chunk_index=data_ci, file_index=data_fi)
                    data_path.parent.mkdir(parents=True, exist_ok=True)
                    writer = pq.ParquetWriter(str(data_path), schema, compression="snappy", use_dictionary=True)
                    data_bytes = 0
                from_index = total
                writer.write_table(table)
                data_bytes += table.nbytes
                meta: dict[str, Any] = {
                    "episode_index": ei, "tasks": [task], "length": n,
                    "data/chunk_index": data_ci, "data/file_index": data_fi,
                    "dataset_from_index": from_index, "dataset_to_index": from_index + n,
                }
                for key, view in VIDEO_KEYS.items():
                    v = _Video(parts_dir / f"{key}-{ei:06d}.mp4", codec, cfg, w, h)
                    preset_used = v.preset
                    sample = set(_sample_indices(n))
                    sampled: list[np.ndarray] = []
                    try:
                        for rgb, i in _frames(ep, view, w, h, cv2):
                            v.add(rgb)
                            if i in sample:
                                sampled.append(rgb)
                    finally:
                        v.close()
                    ep_stats[key] = _image_stats(sampled)
                    ci, fi, t0 = vfiles[key].add(v.path, n)
                    meta[f"videos/{key}/chunk_index"], meta[f"videos/{key}/file_index"] = ci, fi
                    meta[f"videos/{key}/from_timestamp"] = t0
                    meta[f"videos/{key}/to_timestamp"] = t0 + n / cfg.fps
                for k, s in ep_stats.items():
                    all_stats.setdefault(k, []).append(s)
                    for sk, sv in s.items():
                        meta[f"stats/{k}/{sk}"] = _to_list(sv)
                meta["meta/episodes/chunk_index"], meta["meta/episodes/file_index"] = 0, 0
                meta["egoguide/episode_id"] = row.id
                meta["egoguide/session"] = row.session
                meta["egoguide/scene"] = row.scene
                meta["egoguide/partial"] = bool(row.partial)
                meta["egoguide/guided"] = bool(row.guided)
                meta["egoguide/fragment"] = bool(row.fragment)
                meta["egoguide/start"] = row.start
                meta["egoguide/tool_calibration_sha256"] = str(row.tool_calibration.get("sha256", ""))
                meta["egoguide/tool_calibration_created"] = str(row.tool_calibration.get("created", ""))
                ep_rows.append(meta)
                ids.append(row.id)
                exported.append(row)
                total += n
            if progress is not None:
                progress(ei + 1, len(rows))
    finally:
        writer.close()
    for vf in vfiles.values():
        vf.flush()
    shutil.rmtree(parts_dir, ignore_errors=True)
    if not ep_rows:
        shutil.rmtree(tmp)
        raise ValueError("the selected episodes have no frames")

    cols = {k: [r[k] for r in ep_rows] for k in ep_rows[0]}
    pq.write_table(pa.Table.from_pydict(cols), tmp / EPISODES_PATH.format(chunk_index=0, file_index=0),
                   compression="snappy")
    _write_tasks(tmp / "meta" / "tasks.parquet", tasks)
    for key in VIDEO_KEYS:
        feats[key]["info"] = _video_info(vfiles[key].written[0], codec, cfg, preset_used)
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": cfg.robot_type, "total_episodes": len(ep_rows),
        "total_frames": total, "total_tasks": len(tasks), "chunks_size": cfg.chunks_size,
        "data_files_size_in_mb": cfg.data_files_size_in_mb, "video_files_size_in_mb": cfg.video_files_size_in_mb,
        "fps": cfg.fps, "splits": {"train": f"0:{len(ep_rows)}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH,
        "features": feats,
    }
    (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    stats = {k: {sk: _to_list(sv) for sk, sv in _aggregate(v).items()} for k, v in all_stats.items()}
    (tmp / "meta" / "stats.json").write_text(json.dumps(stats, indent=4))
    prov = {
        "exported_by": "egoguide", "store": str(store.root), "exported_at": time.time(),
        "export_config": {**asdict(cfg), "vcodec": codec},
        "episodes": [{"episode_index": r["episode_index"], "id": r["egoguide/episode_id"],
                      "status": row.status, "reasons": row.reasons, "task": row.task, "partial": row.partial,
                      "guided": row.guided, "session": row.session, "scene": row.scene, "operator": row.operator,
                      "recovered": row.recovered, "interrupted": row.interrupted, "fragment": row.fragment,
                      "start": row.start, "tool_calibration": row.tool_calibration}
                     for r, row in zip(ep_rows, exported, strict=True)],
        "fragments_left_out": left_out,
    }
    (tmp / "meta" / "egoguide.json").write_text(json.dumps(prov, indent=2, default=str))
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    return ExportResult(out, len(ep_rows), total, tasks, codec, ids, time.monotonic() - t_start, left_out)


def _episode_columns(ep: Episode, ei: int, start: int, tidx: int, fps: int
                     ) -> tuple[dict[str, Any], dict[str, dict[str, np.ndarray]]]:
    n = len(ep)
    wrist = _fill(ep.wrist_pose)
    head = _fill(ep.head_pose)
    grip = _fill(ep.gripper_width)
    state = np.concatenate([wrist, grip[:, None]], axis=1).astype(np.float32)
    action = np.concatenate([state[1:], state[-1:]], axis=0)
    headp = head.astype(np.float32)
    missing = ep.missing.astype(np.int64)
    t_ns = ep.t_ns.astype(np.int64)
    frame_index = np.arange(n, dtype=np.int64)
    timestamp = (frame_index / fps).astype(np.float32)
    cols = {
        "observation.state": state.tolist(), "observation.head_pose": headp.tolist(), "action": action.tolist(),
        MISSING_KEY: missing, CAPTURE_T_KEY: t_ns, "timestamp": timestamp,
        "frame_index": frame_index, "episode_index": np.full(n, ei, np.int64),
        "index": np.arange(start, start + n, dtype=np.int64), "task_index": np.full(n, tidx, np.int64),
    }
    stats = {
        "observation.state": _stats(state), "observation.head_pose": _stats(headp), "action": _stats(action),
        MISSING_KEY: _stats(missing[:, None]), CAPTURE_T_KEY: _stats(t_ns[:, None]),
        "timestamp": _stats(timestamp[:, None]), "frame_index": _stats(frame_index[:, None]),
        "episode_index": _stats(np.full((n, 1), ei)), "index": _stats(cols["index"][:, None]),
        "task_index": _stats(np.full((n, 1), tidx)),
    }
    return cols, stats


def _frames(ep: Episode, view: str, w: int, h: int, cv2: Any):
    """Decoded RGB frames for the video, holding the nearest good image where one is missing or
    undecodable (the first good image stands in for any before it). One frame in memory at a time."""
    n = len(ep)

    def get(i: int) -> np.ndarray | None:
        img = ep.wrist_image(i) if view == "wrist" else ep.head_image(i)
        if img is not None and (img.shape[1], img.shape[0]) != (w, h):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        return img

    first_i, first = n, None
    for i in range(n):
        first = get(i)
        if first is not None:
            first_i = i
            break
    last = first if first is not None else np.zeros((h, w, 3), np.uint8)
    for i in range(n):
        if i < first_i:
            yield last, i
            continue
        im = first if i == first_i else get(i)
        if im is not None:
            last = im
        yield last, i
