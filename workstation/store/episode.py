"""Reading a finalised episode: low-dim arrays in memory, JPEGs on demand from a memory map.

    ep = Episode.open("episodes/edge-01-....egep")
    ep.t_ns, ep.wrist_pose, ep.gripper_width, ep.missing   # numpy arrays, one row per frame
    ep.wrist_jpeg(10)                                       # bytes exactly as they arrived, or None
    ep.wrist_image(10)                                      # decoded (H, W, 3) uint8 RGB, or None
    mem = ep.downsample(2.0)                                # a view at ~2 Hz (same file, no copy)
"""

from __future__ import annotations

import mmap
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.protocol import Missing
from egoguide.workstation.store import records as R

NO_TIME = R.NONE_I64  # value of an absent optional integer time (head_image_t_ns, pose_t_ns, ...)

_DECODE_FLAGS: dict[tuple[str, int], int] = {}


def _flags(mode: str, reduce: int) -> int:
    import cv2

    if not _DECODE_FLAGS:
        _DECODE_FLAGS.update({
            ("rgb", 1): cv2.IMREAD_COLOR, ("bgr", 1): cv2.IMREAD_COLOR, ("gray", 1): cv2.IMREAD_GRAYSCALE,
            ("rgb", 2): cv2.IMREAD_REDUCED_COLOR_2, ("bgr", 2): cv2.IMREAD_REDUCED_COLOR_2,
            ("gray", 2): cv2.IMREAD_REDUCED_GRAYSCALE_2,
            ("rgb", 4): cv2.IMREAD_REDUCED_COLOR_4, ("bgr", 4): cv2.IMREAD_REDUCED_COLOR_4,
            ("gray", 4): cv2.IMREAD_REDUCED_GRAYSCALE_4,
            ("rgb", 8): cv2.IMREAD_REDUCED_COLOR_8, ("bgr", 8): cv2.IMREAD_REDUCED_COLOR_8,
            ("gray", 8): cv2.IMREAD_REDUCED_GRAYSCALE_8,
        })
    try:
        return _DECODE_FLAGS[(mode, reduce)]
    except KeyError:
        raise ValueError(f"decode mode must be rgb/bgr/gray and reduce 1/2/4/8, not {mode!r}/{reduce}") from None


def decode_jpeg(data: bytes | memoryview | None, mode: str = "rgb", reduce: int = 1) -> np.ndarray | None:
    """Decode JPEG bytes to uint8 pixels: (H, W, 3) RGB/BGR or (H, W) grey; ``reduce`` 2/4/8 decodes
    at that fraction of the size (much faster, libjpeg's DCT scaling). None when the bytes are absent
    or cannot be decoded."""
    if data is None or len(data) == 0:
        return None
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), _flags(mode, reduce))
    if img is None:
        return None
    if mode == "rgb":
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


class Episode:
    """One stored episode (or a view of some of its frames). Close it, or use it as a context manager."""

    def __init__(self, path: Path, meta: dict[str, Any], arrays: dict[str, np.ndarray],
                 mm: mmap.mmap | None, frame_indices: np.ndarray | None = None,
                 row: Any | None = None) -> None:
        self.path = Path(path)
        self.meta = meta
        self._a = arrays
        self._mm = mm
        n = len(arrays["t_ns"])
        self.frame_indices = np.arange(n, dtype=np.int64) if frame_indices is None else frame_indices
        self.row = row  # the catalog row (accept/reject, reasons, novelty) when loaded through a Store

    # -- opening --------------------------------------------------------------------------------
    @classmethod
    def open(cls, path: str | os.PathLike[str], row: Any | None = None) -> Episode:
        path = Path(path)
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            if size == 0:
                raise R.RecordError(f"{path}: empty file")
            mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            meta, arrays = R.read_index(mm)
        except R.RecordError as e:
            mm.close()
            raise R.RecordError(f"{path}: {e}") from None
        except BaseException:
            mm.close()
            raise
        return cls(path, meta, arrays, mm, row=row)

    def close(self) -> None:
        mm, self._mm = self._mm, None
        if mm is not None and not getattr(self, "_shared", False):
            try:
                mm.close()
            except BufferError:  # a caller still holds a memoryview into it; the GC will close it
                pass

    def __enter__(self) -> Episode:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- metadata -------------------------------------------------------------------------------
    @property
    def id(self) -> str:
        return str(self.meta.get("id", self.path.stem))

    def _m(self, key: str, default: Any = "") -> Any:
        if self.row is not None and hasattr(self.row, key):
            return getattr(self.row, key)
        return self.meta.get(key, default)

    task = property(lambda self: self._m("task"))
    session = property(lambda self: self._m("session"))
    scene = property(lambda self: self._m("scene"))
    operator = property(lambda self: self._m("operator"))
    rig = property(lambda self: self._m("rig"))
    partial = property(lambda self: bool(self._m("partial", False)))
    guided = property(lambda self: bool(self._m("guided", False)))
    recovered = property(lambda self: bool(self._m("recovered", False)))

    @property
    def interrupted(self) -> bool:
        if self.row is not None:
            return bool(self.row.interrupted)
        return self.meta.get("end", {}).get("reason", "stopped") != "stopped"

    @property
    def accepted(self) -> bool | None:
        """True/False once the filters ran (catalog), None when unknown."""
        return None if self.row is None else self.row.accepted

    @property
    def reasons(self) -> list[dict[str, Any]]:
        return [] if self.row is None else list(self.row.reasons)

    @property
    def novelty_at_start(self) -> dict[str, float | None] | None:
        return None if self.row is None else self.row.novelty_at_start

    @property
    def duration_s(self) -> float:
        return float(self.meta.get("duration_s", 0.0))

    # -- arrays ---------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._a["t_ns"])

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        return self._a

    t_ns = property(lambda self: self._a["t_ns"])  # capture time of the wrist image, edge clock
    index = property(lambda self: self._a["index"])  # the edge's frame counter
    recv_t_ns = property(lambda self: self._a["recv_t_ns"])  # arrival, workstation clock
    wrist_pose = property(lambda self: self._a["wrist_pose"])  # (N, 7) x y z qx qy qz qw, NaN if absent
    head_pose = property(lambda self: self._a["head_pose"])
    gripper_width = property(lambda self: self._a["gripper_width"])  # metres, NaN if absent
    missing = property(lambda self: self._a["missing"])  # Missing bit masks
    buttons = property(lambda self: self._a["buttons"])
    head_image_t_ns = property(lambda self: self._a["head_image_t_ns"])  # NO_TIME if absent
    pose_t_ns = property(lambda self: self._a["pose_t_ns"])
    clock_offset_ns = property(lambda self: self._a["clock_offset_ns"])
    clock_uncertainty_ns = property(lambda self: self._a["clock_uncertainty_ns"])
    encoder_raw = property(lambda self: self._a["encoder_raw"])

    @property
    def pairing_error_ns(self) -> np.ndarray:
        """Headset-to-wrist pairing error per frame, float64 ns, NaN where unknown."""
        p = self._a["pairing_error_ns"].astype(np.float64)
        p[self._a["pairing_error_ns"] == NO_TIME] = np.nan
        return p

    @property
    def recording(self) -> np.ndarray:
        return (self._a["flags"] & R.FLAG_RECORDING) != 0

    def has(self, bit: Missing) -> np.ndarray:
        """Per frame: True where modality ``bit`` is present."""
        return (self._a["missing"] & int(bit)) == 0

    # -- images ---------------------------------------------------------------------------------
    def _jpeg(self, view: str, i: int) -> bytes | None:
        n = int(self._a[f"{view}_len"][i])
        if n == 0:
            return None
        if self._mm is None:
            raise ValueError("episode is closed")
        off = int(self._a[f"{view}_off"][i])
        return self._mm[off:off + n]

    def wrist_jpeg(self, i: int) -> bytes | None:
        return self._jpeg("wrist", i)

    def head_jpeg(self, i: int) -> bytes | None:
        return self._jpeg("head", i)

    def jpeg(self, view: str, i: int) -> bytes | None:
        if view not in ("wrist", "head"):
            raise ValueError(f"view must be 'wrist' or 'head', not {view!r}")
        return self._jpeg(view, i)

    def wrist_image(self, i: int, mode: str = "rgb", reduce: int = 1) -> np.ndarray | None:
        return decode_jpeg(self._jpeg("wrist", i), mode, reduce)

    def head_image(self, i: int, mode: str = "rgb", reduce: int = 1) -> np.ndarray | None:
        return decode_jpeg(self._jpeg("head", i), mode, reduce)

    def jpegs(self, view: str) -> Iterator[bytes | None]:
        for i in range(len(self)):
            yield self.jpeg(view, i)

    # -- views ----------------------------------------------------------------------------------
    def subset(self, indices: np.ndarray | list[int]) -> Episode:
        """A view of some frames (positions in this episode), sharing the file mapping."""
        idx = np.asarray(indices, dtype=np.int64)
        arrays = {k: v[idx] for k, v in self._a.items()}
        ep = Episode(self.path, self.meta, arrays, self._mm, self.frame_indices[idx], self.row)
        ep._shared = True  # type: ignore[attr-defined]  # the parent owns the mapping
        return ep

    def downsample(self, rate_hz: float) -> Episode:
        return self.subset(downsample_indices(self.t_ns, rate_hz))

    def __repr__(self) -> str:
        return f"Episode({self.id!r}, frames={len(self)}, task={self.task!r})"


def downsample_indices(t_ns: np.ndarray, rate_hz: float) -> np.ndarray:
    """Positions of the first frame in each 1/rate_hz window (all frames when rate_hz <= 0)."""
    n = len(t_ns)
    if n == 0 or rate_hz <= 0:
        return np.arange(n, dtype=np.int64)
    period = int(round(1e9 / rate_hz))
    slot = (np.asarray(t_ns, np.int64) - int(t_ns[0])) // period
    keep = np.ones(n, dtype=bool)
    keep[1:] = slot[1:] != slot[:-1]
    return np.nonzero(keep)[0].astype(np.int64)
