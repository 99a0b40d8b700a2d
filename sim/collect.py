"""``egoguide sim collect``: datasets from the simulated world, fast, through the real recording path.

    egoguide sim collect --task pick_cube --mode guided --episodes 100 --out data/guided
    egoguide sim collect --task sort --mode unguided --partial 0.3 --episodes 50 --out data/sort
    egoguide dataset stats --store data/guided

The scripted demonstrator (``sim.Collector``) runs in simulated time. Each step becomes an
``EdgeFrame`` as the edge would send it — wrist and head images JPEG-encoded, T^W and T^H as poses,
the gripper width and its encoder reading, the recording/partial/task flags of the headset — and is fed
straight into the workstation's ``Recorder`` (the same state machine, store, filters and catalog as
``egoguide workstation run``; only the network is skipped). Guided collection scores every candidate
start the demonstrator tries with the real ``GuidanceEngine`` (built-in encoder unless told otherwise):
the candidate is rendered, encoded and scored as a live frame would be (``score_frame``), and every
episode the filters accept enters the memories through the recorder's accepted-episode hook, downsampled
as in the daemon. So the guidance a guided collector sees grows with its own dataset, as in the paper.

What lands in ``--out`` (the store root; run it again to add another session):
- ``catalog.sqlite``, ``episodes/`` ...: the store (``egoguide dataset list|stats|export --store OUT``);
  the catalog marks every episode ``guided`` or not and ``partial`` or not, and its filter decision;
- ``guidance/``: the guided collector's memories (guided mode), reused by the next guided run;
- ``sim/episodes.jsonl``: the simulator's ground truth per stored episode (seed, start stage, success,
  task progress, the candidate starts' novelty and which one was chosen, injected faults).

``--camera-dropouts P`` makes that share of episodes lose the wrist image for ``DROPOUT_S`` seconds
mid-episode (a loose camera cable), which the static filters must reject.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

RIG = "sim"
DROPOUT_S = 1.0  # a wrist-camera dropout lasts this long (filters: max_missing_gap_s 0.5 s by default)
RECV_LATENCY_NS = 3_000_000  # what the frames would take over the network, for the receive stamps


@dataclass
class CollectConfig:
    task: str = "pick_cube"
    mode: str = "unguided"  # unguided | guided
    episodes: int = 10
    out: str = ""
    seed: int = 0
    partial: float = 0.0  # probability that an episode starts mid-task
    image_size: tuple[int, int] = (96, 96)  # (width, height) of both views
    jpeg_quality: int = 80
    rate_hz: float = 20.0
    session: str = ""  # "" = sim-<mode>-<date>-<time>
    camera_dropouts: float = 0.0  # share of episodes whose wrist camera drops out for DROPOUT_S
    # guided mode (paper: about 4.3 s per sample; the simulated person tries one start per second)
    budget_s: float = 4.3
    seconds_per_candidate: float = 1.0
    encoder: str = "builtin"
    encoder_model: str = ""
    memory_dir: str = ""  # "" = OUT/guidance
    filters: dict[str, Any] = field(default_factory=dict)  # FilterConfig overrides
    # "habit": the demonstrator's own starts; "trials": episode i is evaluation trial i's layout, started
    # where trials start (label replay, sim/replay.py)
    layouts: str = "habit"


@dataclass
class EpisodeTruth:
    """What the simulator knows about one episode (sim/episodes.jsonl)."""

    episode_id: str
    index: int
    seed: int
    task: str
    mode: str
    partial: bool
    start_stage: int
    success: bool
    progress: float
    termination: str
    recorded_steps: int  # steps the simulator recorded (the frames the recorder should have stored)
    frames: int  # frames in the store
    status: str
    reasons: list[str]
    adjusted: list[str]
    scores: list[list[float | None]]
    choice: int
    dropout: list[int] | None  # [first, last] recorded-frame positions without a wrist image


@dataclass
class CollectResult:
    out: Path
    session: str
    episodes: list[EpisodeTruth]
    seconds: float
    frames: int  # every frame made (streamed to the recorder or scored as a candidate start)

    @property
    def stored_frames(self) -> int:
        """Frames in the store (and its catalog, and an export of every episode)."""
        return sum(e.frames for e in self.episodes)

    @property
    def recorded_frames(self) -> int:
        """Frames made while recording (the recorder should store every one)."""
        return sum(e.recorded_steps for e in self.episodes)

    @property
    def accepted(self) -> int:
        return sum(e.status == "accepted" for e in self.episodes)

    @property
    def rejected(self) -> int:
        return sum(e.status == "rejected" for e in self.episodes)

    @property
    def episodes_per_min(self) -> float:
        return 60.0 * len(self.episodes) / self.seconds if self.seconds > 0 else 0.0


class EngineScorer:
    """Scores a candidate start as the live guidance service scores a frame: render both views, JPEG
    them, build the EdgeFrame and ``engine.score_frame`` it. ``last`` keeps the scores' status."""

    def __init__(self, engine: Any, frames: FrameMaker, session: str) -> None:
        self.engine = engine
        self.frames = frames
        self.session = session
        self.last_status = ""

    def __call__(self, world: Any, cand: Any) -> tuple[float | None, float | None, float | None]:
        w, h = self.frames.size
        f = self.frames.frame(world.tool, world.head_pose(), world.width, world.render("wrist", (w, h)),
                              world.render("head", (w, h)), recording=False, partial=False,
                              task=world.task.name, advance=False)
        s = self.engine.score_frame(f, session=self.session)
        self.last_status = s.status
        return (s.wrist, s.head, s.pose)


class FrameMaker:
    """StepRecords -> EdgeFrames on one running edge clock (the world's own clock restarts per episode)."""

    def __init__(self, size: tuple[int, int], quality: int, rate_hz: float, t0_ns: int) -> None:
        from egoguide.hw.camera.jpeg import JpegEncoder

        self.size = size
        self.jpeg = JpegEncoder(quality)
        self.dt_ns = int(round(1e9 / rate_hz))
        self.t_ns = t0_ns
        self.index = 0
        from egoguide.sim.devices import SimRotary

        # The encoder reading the edge's sim:// encoder would report (the emulated rig's calibration);
        # constructing it opens no socket.
        self._rotary = SimRotary()

    def frame(self, tool: Any, head: Any, width: float, wrist_rgb: Any, head_rgb: Any, *, recording: bool,
              partial: bool, task: str, drop_wrist: bool = False, advance: bool = True) -> Any:
        import numpy as np

        from egoguide.common.geometry import matrix_to_pose
        from egoguide.protocol import EdgeFrame, Missing

        t = self.t_ns
        missing = 0
        wi = None
        if wrist_rgb is not None and not drop_wrist:
            wi = self.jpeg.encode(np.ascontiguousarray(wrist_rgb[..., ::-1]))  # the encoder takes BGR
        else:
            missing |= Missing.WRIST_IMAGE
        hi = self.jpeg.encode(np.ascontiguousarray(head_rgb[..., ::-1])) if head_rgb is not None else None
        if hi is None:
            missing |= Missing.HEAD_IMAGE
        f = EdgeFrame(index=self.index, t_ns=t, wrist_image=wi, head_image=hi,
                      head_image_t_ns=t if hi is not None else None, wrist_pose=matrix_to_pose(tool),
                      head_pose=matrix_to_pose(head), pose_t_ns=t, pairing_error_ns=0,
                      gripper_width_m=float(width), encoder_raw=int(self._rotary.raw_for_width(float(width))),
                      recording=recording, partial=partial, task=task, missing=int(missing))
        if advance:
            self.index += 1
            self.t_ns += self.dt_ns
        return f


def _engine(cfg: CollectConfig, out: Path) -> Any:
    from egoguide.workstation.guidance.config import EncoderSpec, GuidanceConfig
    from egoguide.workstation.guidance.engine import GuidanceEngine

    gc = GuidanceConfig(encoders=[EncoderSpec(cfg.encoder, model=cfg.encoder_model)],
                        memory_dir=cfg.memory_dir or str(out / "guidance"), persist=True)
    return GuidanceEngine(gc)


def collect(cfg: CollectConfig, progress: Callable[[EpisodeTruth, CollectResult], None] | None = None
            ) -> CollectResult:
    """Run ``cfg.episodes`` simulated demonstrations into the store at ``cfg.out``."""
    import numpy as np

    from egoguide.sim import TASKS, Collector
    from egoguide.sim.demonstrator import Episode, GuidedStarts
    from egoguide.workstation.filters import FilterConfig
    from egoguide.workstation.recorder import Recorder, RecorderConfig
    from egoguide.workstation.store import Store

    if cfg.task not in TASKS:
        raise ValueError(f"unknown task {cfg.task!r}; tasks: {', '.join(TASKS)}")
    if cfg.mode not in ("guided", "unguided"):
        raise ValueError("mode must be 'guided' or 'unguided'")
    if cfg.episodes < 1:
        raise ValueError("episodes must be >= 1")
    if not 0.0 <= cfg.partial <= 1.0 or not 0.0 <= cfg.camera_dropouts <= 1.0:
        raise ValueError("--partial and --camera-dropouts are probabilities in [0, 1]")
    if not cfg.out:
        raise ValueError("an output folder is needed")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    session = cfg.session or f"sim-{cfg.mode}-{time.strftime('%Y%m%d-%H%M%S')}"
    filters = FilterConfig.from_dict(cfg.filters)
    store = Store(out)
    t_start = time.perf_counter()
    frames = FrameMaker(cfg.image_size, cfg.jpeg_quality, cfg.rate_hz, time.monotonic_ns())
    wall0 = time.time()
    # The recorder runs on the simulated clock: receive stamps are capture time + network latency.
    now = {"ns": frames.t_ns}

    def clock_ns() -> int:
        return now["ns"]

    def wall() -> float:
        return wall0 + (now["ns"] - frames_t0) / 1e9

    frames_t0 = frames.t_ns
    engine = scorer = None
    hooks = []
    if cfg.mode == "guided":
        engine = _engine(cfg, out)
        scorer = EngineScorer(engine, frames, session)
        # Accepted episodes enter the memories as the daemon's guidance consumer adds them: downsampled by
        # the recorder (filters.memory_rate_hz), encoded and committed. Inline here, so the next start is
        # chosen against everything accepted so far (the live system has the idle time between episodes).
        hooks.append(lambda mem: engine.commit(engine.prepare_episode(mem, rate_hz=0.0), save=False))
        _sync_memory(engine, store, cfg.task)
    rec = Recorder(store, RecorderConfig(session=session, scene=f"sim:{cfg.task}",
                                         operator="scripted demonstrator", guided=cfg.mode == "guided"),
                   filters, on_episode_accepted=hooks,
                   background=False, clock_ns=clock_ns, wall=wall)
    starts = GuidedStarts(scorer, budget_s=cfg.budget_s, seconds_per_candidate=cfg.seconds_per_candidate) \
        if scorer is not None else None
    if cfg.layouts == "trials":
        if cfg.mode != "unguided" or cfg.partial:
            raise ValueError("--layouts trials collects full unguided demonstrations of the evaluation layouts")
        from egoguide.sim.replay import TrialCollector

        sim: Collector = TrialCollector(cfg.task, seed=cfg.seed, rate_hz=cfg.rate_hz, image_size=cfg.image_size)
    elif cfg.layouts != "habit":
        raise ValueError("layouts must be 'habit' or 'trials'")
    else:
        sim = Collector(cfg.task, cfg.mode, seed=cfg.seed, partial=cfg.partial, rate_hz=cfg.rate_hz, images=True,
                        image_size=cfg.image_size, starts=starts)
    truth_path = out / "sim" / "episodes.jsonl"
    truth_path.parent.mkdir(exist_ok=True)
    result = CollectResult(out, session, [], 0.0, 0)
    first = _next_index(truth_path)
    try:
        with open(truth_path, "a") as truth_file:
            for i in range(first, first + cfg.episodes):
                rng = np.random.default_rng([cfg.seed, i, 99])
                faulty = bool(rng.random() < cfg.camera_dropouts)
                k_rec, dropout, eid, ep = 0, None, "", None
                n_drop = max(1, int(round(DROPOUT_S * cfg.rate_hz)))
                for item in sim.stream(i):
                    if isinstance(item, Episode):
                        ep = item
                        break
                    drop = False
                    if item.recording:
                        if faulty and dropout is None and k_rec >= 10:
                            dropout = [k_rec, k_rec + n_drop - 1]
                        drop = dropout is not None and dropout[0] <= k_rec <= dropout[1]
                        k_rec += 1
                    f = frames.frame(item.wrist_pose, item.head_pose, item.gripper_width, item.wrist_image,
                                     item.head_image, recording=item.recording, partial=item.partial,
                                     task=item.task, drop_wrist=drop)
                    now["ns"] = f.t_ns + RECV_LATENCY_NS
                    was = rec.state(RIG)[0]
                    rec.feed(RIG, f, recv_t_ns=now["ns"])
                    state, cur = rec.state(RIG)
                    if state == "recording" and was != "recording":
                        eid = cur
                        if engine is not None:  # the start's novelty goes to the catalog, as live
                            s = engine.score_frame(f, session=session)
                            store.catalog.set_novelty(eid, wrist=s.wrist, head=s.head, pose=s.pose)
                assert ep is not None
                if dropout is not None and dropout[1] >= k_rec:  # the episode ended inside the dropout
                    dropout[1] = k_rec - 1
                row = store.catalog.get(eid) if eid else None
                t = EpisodeTruth(
                    episode_id=eid, index=i, seed=ep.seed, task=ep.task, mode=ep.mode, partial=ep.partial,
                    start_stage=ep.start_stage, success=bool(ep.success), progress=float(ep.progress),
                    termination=str(ep.termination), recorded_steps=len(ep.recorded), frames=row.frames if row else 0,
                    status=row.status if row else "missing", reasons=row.reason_codes if row else [],
                    adjusted=list(ep.start.adjusted), scores=[list(s) for s in ep.scores], choice=int(ep.choice),
                    dropout=dropout)
                truth_file.write(json.dumps({**asdict(t), "session": session}) + "\n")
                truth_file.flush()
                result.episodes.append(t)
                result.seconds = time.perf_counter() - t_start
                if progress is not None:
                    progress(t, result)
    finally:
        rec.close("shutdown")
        if engine is not None:
            engine.save_all()
            engine.close()
        store.close()
    result.frames = frames.index
    result.seconds = time.perf_counter() - t_start
    return result


def _next_index(truth: Path) -> int:
    """Episode numbers continue across runs into the same folder, so a rerun with the same seed does not
    repeat the same demonstrations."""
    if not truth.exists():
        return 0
    n = 0
    for line in truth.read_text().splitlines():
        try:
            n = max(n, int(json.loads(line)["index"]) + 1)
        except (ValueError, KeyError, TypeError):
            continue
    return n


def _sync_memory(engine: Any, store: Any, task: str) -> None:
    """Accepted episodes of the store that the memories lack (an earlier unguided run into the same
    folder, a crash) go in first, as the daemon's guidance service does at start."""
    n = 0
    for row in store.catalog.episodes(task=task, accepted=True):
        if engine.has_episode(row.task, row.id, row.session or ""):
            continue
        with store.load_episode(row.id) as ep:
            engine.commit(engine.prepare_episode(ep.downsample(engine.config.memory_rate_hz), rate_hz=0.0),
                          save=False)
        n += 1
    if n:
        log.info("guidance: added %d stored episode(s) the memories lacked", n)


# ---- command line ------------------------------------------------------------------------------------

def _size(text: str) -> tuple[int, int]:
    w, sep, h = text.lower().partition("x")
    if not sep:
        h = w
    if not (w.isdigit() and h.isdigit()) or not (16 <= int(w) <= 1024 and 16 <= int(h) <= 1024):
        raise argparse.ArgumentTypeError(f"expected a size like 96 or 160x120 (16..1024), got {text!r}")
    return int(w), int(h)


def _prob(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a probability, got {text!r}") from None
    if not 0.0 <= v <= 1.0 or math.isnan(v):
        raise argparse.ArgumentTypeError(f"a probability is in [0, 1], not {v:g}")
    return v


# ---- coverage of collected datasets ------------------------------------------------------------------

def dataset_coverage(stores: dict[str, str | Path], encoder: str = "builtin", encoder_model: str = "",
                     task: str | None = None) -> dict[str, Any]:
    """The guidance package's coverage analysis of accepted episodes in each store, all measured by one
    fresh engine (same encoder, same feature space): per view the feature covariance trace and the wrist
    pose spread over the memory-rate frames (``coverage_rows``), and the spread of the start poses (the
    first frame of every episode, ``pose_spread``). The first store is the baseline for the changes."""
    import numpy as np

    from egoguide.workstation.guidance.config import EncoderSpec, GuidanceConfig
    from egoguide.workstation.guidance.coverage import (
        coverage_rows,
        dataset_features,
        format_table,
        pose_spread,
    )
    from egoguide.workstation.guidance.engine import GuidanceEngine
    from egoguide.workstation.store import Store

    meter = GuidanceEngine(GuidanceConfig(encoders=[EncoderSpec(encoder, model=encoder_model)], persist=False))
    feats, poses, starts, counts = {}, {}, {}, {}
    try:
        for name, root in stores.items():
            store = Store(root, readonly=True)
            try:
                found = store.catalog.episodes(task=task, accepted=True)
                eps = [store.load_episode(r.id) for r in found]
                try:
                    feats[name], poses[name] = dataset_features(eps, meter)
                    first = [np.asarray(ep.wrist_pose[0], dtype=float) for ep in eps if len(ep)]
                    starts[name] = pose_spread(np.array(first) if first else np.zeros((0, 7)))
                    counts[name] = len(eps)
                finally:
                    for ep in eps:
                        ep.close()
            finally:
                store.close()
    finally:
        meter.close()
    rows = coverage_rows(feats, poses)
    names = list(stores)
    base = starts[names[0]]["translation_trace_m2"] if names else float("nan")
    for n in names[1:]:
        tr = starts[n]["translation_trace_m2"]
        if base > 0 and math.isfinite(base):
            starts[n]["change_pct"] = 100.0 * (tr / base - 1.0)
    lines = [format_table(rows), "", f"{'start poses':<20} {'dataset':<24} {'episodes':>8} {'trans. trace':>13} "
             f"{'RMS':>8} {'rot. RMS':>9}"]
    for n in names:
        s = starts[n]
        lines.append(f"{'':<20} {n[:24]:<24} {counts[n]:>8} {s['translation_trace_m2']:>10.4g} m2 "
                     f"{100 * math.sqrt(max(s['translation_trace_m2'], 0.0)):>5.1f} cm {s['rotation_rms_deg']:>5.1f} deg"
                     + (f"  {s['change_pct']:+.0f}%" if "change_pct" in s else ""))
    return {"rows": rows, "start_pose": starts, "episodes": counts, "table": "\n".join(lines)}
