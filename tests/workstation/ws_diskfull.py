"""The full-disk scenario of test_ws_recorder.py, run inside a private mount namespace where argv[1]
is a 3 MiB tmpfs. Asserts as it goes; prints a JSON summary as its last line."""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

from egoguide.hw.testing import FRAME_NS, Scene, SceneConfig
from egoguide.workstation.filters import FilterConfig
from egoguide.workstation.recorder import Recorder, RecorderConfig
from egoguide.workstation.store import Store, StoreConfig


def main(mnt: Path) -> dict:
    events = []
    cfg = StoreConfig(reserve_mb=0.25, min_free_mb=0.3)
    store = Store(mnt / "store", cfg)
    rec = Recorder(store, RecorderConfig(session="s"), FilterConfig(min_frames=5, min_duration_s=0.2),
                   on_event=lambda rig, ev: events.append(ev), background=False)
    frames = list(Scene(SceneConfig(width=320, height=240)).frames(300))  # ~30 kB a frame

    def run(fs, on, t0):
        for k, f in enumerate(fs):
            rec.feed("e", replace(f, recording=on), recv_t_ns=t0 + k * FRAME_NS)

    run(frames[:20], True, 0)  # a first episode, finished normally
    run(frames[20:22], False, 20 * FRAME_NS)
    run(frames[22:], True, 22 * FRAME_NS)  # the disk fills during this one
    assert store.status.disk_full
    rows = store.catalog.episodes()
    full = rows[1]
    assert full.interrupted and full.status in ("accepted", "rejected")
    verified = all(store.verify(r.id)[0] for r in rows)
    with store.load_episode(full.id) as ep:  # every frame that was stored is whole
        assert [ep.wrist_jpeg(i) for i in range(len(ep))] == [f.wrist_image.data for f in frames[22:22 + len(ep)]]
    kinds = [e.event for e in events]
    assert kinds[:3] == ["started", "stopped", "accepted"] and kinds[3:5] == ["started", "interrupted"], kinds
    assert "disk full" in [e for e in events if e.event == "interrupted"][0].detail
    assert not list((mnt / "store" / "recording").iterdir())
    # a new press of the button is refused with a clear event, not a crash
    n = len(events)
    rec.feed("e", replace(frames[0], recording=False, t_ns=frames[-1].t_ns + FRAME_NS, index=9999))
    rec.feed("e", replace(frames[0], recording=True, t_ns=frames[-1].t_ns + 2 * FRAME_NS, index=10000))
    later = [e for e in events[n:]]
    refused = [e.event for e in later] == ["interrupted"] and "not recording" in later[0].detail
    assert rec.state("e")[0] != "recording"
    store.close()
    again = Store(mnt / "store", cfg)  # nothing to recover, nothing lost from the catalog
    assert again.status.recovered == [] and again.catalog.count() == 2
    return {"end_reasons": [r.end_reason for r in rows], "disk_full": True, "frames_when_full": full.frames,
            "all_verified": verified, "refused_event": refused}


if __name__ == "__main__":
    print(json.dumps(main(Path(sys.argv[1]))))
