"""Frame consumers: optional services the workstation daemon hosts next to the recorder.

The guidance service (novelty scoring) is one. The contract keeps recording safe from them:

- ``offer_frame`` is called on the ingest thread for every EdgeFrame and must return at once; a
  consumer that cannot keep up drops frames, never the recorder. ``LatestFrameConsumer`` below does
  this for you: it keeps only the newest frame per rig and scores it on its own thread.
- ``episode_accepted`` is called on the finalising thread, after the filters accepted an episode,
  with the episode already downsampled to ``FilterConfig.memory_rate_hz`` (``episode.frame_indices``
  are the rows of the full episode). The view stays readable after the call returns.
- ``publish(rig, msg)`` (from the context given to ``start``) sends a ``Guidance`` (or any protocol
  message) to the edge of ``rig`` and to the LCM bus; the daemon fills in ``recorder_state`` and
  ``episode_id`` of a Guidance from the recorder.

A consumer is named in the config (``[[consumers]] factory = "module:callable"``) and built by
calling the factory with its table of options (and the ConsumerContext arrives in ``start``).
"""

from __future__ import annotations

import abc
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from egoguide.protocol import EdgeFrame

if TYPE_CHECKING:
    from egoguide.workstation.store import Episode, Store

log = logging.getLogger(__name__)

PublishFn = Callable[[str, Any], None]


@dataclass
class ConsumerContext:
    publish: PublishFn  # publish(rig, message): to that rig's edge and to the bus
    store: Store  # the episode store (catalog.set_novelty(...) etc.)
    recorder_state: Callable[[str], tuple[str, str]]  # rig -> (state, episode_id)


class FrameConsumer(abc.ABC):
    """A service fed from the ingest path. Implement ``offer_frame`` without blocking."""

    name: str = "consumer"
    ctx: ConsumerContext | None  # set by start (a consumer may also run without one)

    def start(self, ctx: ConsumerContext) -> None:
        """Called once before the first frame."""
        self.ctx = ctx

    @abc.abstractmethod
    def offer_frame(self, rig: str, frame: EdgeFrame) -> None:
        """A new frame from ``rig``. Must return immediately (queue it, or drop it)."""

    def episode_started(self, rig: str, episode_id: str, meta: dict[str, Any]) -> None:  # noqa: B027 (optional hook)
        """A recording started (on the ingest thread: keep it quick)."""

    def episode_accepted(self, episode: Episode) -> None:  # noqa: B027 (optional hook)
        """An accepted episode, downsampled for the memory (on the finalising thread)."""

    def guided(self, rig: str) -> bool:
        """True when this consumer is showing guidance to ``rig``'s demonstrator (sets the episode's
        ``guided`` flag)."""
        return False

    def status(self) -> str:
        """One short line for STATUS= and the logs."""
        return ""

    def stop(self) -> None:  # noqa: B027 (optional hook)
        """Called once at shutdown."""


class LatestFrameConsumer(FrameConsumer):
    """Keeps the newest frame per rig and calls ``process(rig, frame)`` on its own thread, so slow
    scoring skips frames instead of delaying anything. Subclasses implement ``process``."""

    def __init__(self, max_rate_hz: float = 0.0) -> None:
        self.max_rate_hz = max_rate_hz
        self._slots: dict[str, EdgeFrame] = {}
        self._cv = threading.Condition()
        self._stopped = False
        self._thread: threading.Thread | None = None
        self.offered = 0
        self.processed = 0
        self.skipped = 0
        self.errors = 0

    def start(self, ctx: ConsumerContext) -> None:
        super().start(ctx)
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-worker", daemon=True)
        self._thread.start()

    def offer_frame(self, rig: str, frame: EdgeFrame) -> None:
        with self._cv:
            if rig in self._slots:
                self.skipped += 1
            self._slots[rig] = frame
            self.offered += 1
            self._cv.notify()

    @abc.abstractmethod
    def process(self, rig: str, frame: EdgeFrame) -> None: ...

    def _run(self) -> None:
        period = 1.0 / self.max_rate_hz if self.max_rate_hz > 0 else 0.0
        while True:
            with self._cv:
                while not self._slots and not self._stopped:
                    self._cv.wait()
                if self._stopped:
                    return
                rig = next(iter(self._slots))
                frame = self._slots.pop(rig)
            t0 = time.monotonic()
            try:
                self.process(rig, frame)
                self.processed += 1
            except Exception:  # a scoring bug must not stop the daemon; it is counted and logged
                self.errors += 1
                log.exception("%s failed on a frame from %s", self.name, rig)
            if period:
                time.sleep(max(0.0, period - (time.monotonic() - t0)))

    def stop(self) -> None:
        with self._cv:
            self._stopped = True
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=5)


def load_consumer(spec: str, options: dict[str, Any] | None = None) -> FrameConsumer:
    """Build a consumer from ``"package.module:factory"`` and its options."""
    import importlib

    mod_name, sep, attr = spec.partition(":")
    if not sep:
        raise ValueError(f"consumer factory must be 'module:callable', got {spec!r}")
    factory = getattr(importlib.import_module(mod_name), attr)
    c = factory(**(options or {}))
    if not isinstance(c, FrameConsumer):
        raise TypeError(f"{spec} did not return a FrameConsumer")
    return c
