"""Crash-safe episode store with a SQLite catalog.

Reading (what the guidance and policy code use)::

    from egoguide.workstation.store import Store, decode_jpeg

    store = Store("/var/lib/egoguide/store")          # or Store(root, readonly=True) from another process
    rows = store.catalog.episodes(task="pick cube", accepted=True)   # list[EpisodeRow], oldest first
    #   other filters: session=, rig=, scene=, status= ("pending"|"accepted"|"rejected"), guided=, partial=,
    #   recovered=; EpisodeRow fields: id, rig, task, session, scene, operator, partial, guided, status,
    #   accepted (True/False/None), reasons [{code, detail, frames}], end_reason, interrupted, recovered,
    #   note, frames, duration_s, first_t_ns, last_t_ns, started_at, ended_at, path, bytes, sha256,
    #   novelty_wrist/head/pose and novelty_at_start ({"wrist","head","pose"} or None), memory_frames
    with store.load_episode(rows[0].id) as ep:        # Episode
        ep.t_ns              # (N,) int64   wrist-image capture time, edge clock, ns (sorted)
        ep.wrist_pose        # (N, 7) float64 x y z qx qy qz qw (world frame), NaN rows where absent
        ep.head_pose         # (N, 7) float64
        ep.gripper_width     # (N,) float64 metres, NaN where absent
        ep.missing           # (N,) uint32 protocol.Missing bit masks (absent fields always flagged)
        ep.pairing_error_ns  # (N,) float64, NaN where unknown
        ep.recv_t_ns, ep.index, ep.head_image_t_ns, ep.clock_offset_ns, ep.encoder_raw, ep.buttons
        ep.wrist_jpeg(i), ep.head_jpeg(i)        # JPEG bytes exactly as they arrived, or None
        ep.wrist_image(i), ep.head_image(i)      # decoded (H, W, 3) uint8 RGB, or None (mode=, reduce=)
        ep.task, ep.session, ep.scene, ep.operator, ep.rig, ep.partial, ep.guided, ep.accepted,
        ep.reasons, ep.recovered, ep.interrupted, ep.novelty_at_start, ep.duration_s, ep.meta (dict)
        mem = ep.downsample(2.0)                 # a view of ~2 Hz; mem.frame_indices -> rows of ep
    decode_jpeg(data, mode="rgb"|"bgr"|"gray", reduce=1|2|4|8) -> ndarray | None

    store.catalog.set_novelty(episode_id, wrist=.., head=.., pose=..)   # guidance fills this in

Writing (the recorder does this; ``egoguide.workstation.recorder.Recorder`` wraps it with the state
machine, the filters and events, and needs no sockets)::

    w = store.open_episode({"id": store.new_episode_id(session, rig), "rig": rig, "task": ..., ...})
    w.append(edge_frame, recv_t_ns)           # every frame reaches the kernel at once; fsync <= 0.5 s
    row = store.finalize(w, {"reason": "stopped", "wall_time": time.time()})   # atomic; status pending

Files: see ``store.py``; the episode file format is in ``records.py``.
"""

from egoguide.workstation.store.catalog import SCHEMA_VERSION, Catalog, CatalogError, EpisodeRow
from egoguide.workstation.store.episode import NO_TIME, Episode, decode_jpeg, downsample_indices
from egoguide.workstation.store.records import RecordError
from egoguide.workstation.store.store import RecoveryReport, Store, StoreConfig, StoreStatus, safe_name
from egoguide.workstation.store.writer import EpisodeWriter, StoreFullError

__all__ = [
    "SCHEMA_VERSION", "Catalog", "CatalogError", "EpisodeRow", "NO_TIME", "Episode", "decode_jpeg",
    "downsample_indices", "RecordError", "RecoveryReport", "Store", "StoreConfig", "StoreStatus",
    "safe_name", "EpisodeWriter", "StoreFullError",
]
