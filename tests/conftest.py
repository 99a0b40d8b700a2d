"""Shared fixtures. Everything runs on loopback; LCM udpm only inside the private namespace that
``scripts/netns`` (called by ``make test``) creates."""

from __future__ import annotations

import os
import random

import numpy as np
import pytest

IN_NETNS = os.environ.get("EGOGUIDE_IN_NETNS") == "1"


def pytest_collection_modifyitems(config, items):
    if IN_NETNS:
        return
    why = ("LCM udpm tests run only inside a private network namespace, never on the host network: "
           "run them through `make test` / `scripts/netns pytest`")
    if os.environ.get("EGOGUIDE_NO_NETNS"):
        why = "no private network namespace could be made here (unshare -rn failed), so LCM udpm is skipped"
    for item in items:
        if "lcm" in item.keywords:
            item.add_marker(pytest.mark.skip(reason=why))


@pytest.fixture(autouse=True)
def _seed():
    random.seed(1234)
    np.random.seed(1234)
    yield


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture
def jpeg():
    """A factory for real JPEG bytes of a given size (a smooth, compressible test pattern)."""
    import cv2

    def make(w: int = 640, h: int = 480, seed: int = 0, quality: int = 80) -> bytes:
        g = np.random.default_rng(seed)
        small = (g.random((max(h // 8, 1), max(w // 8, 1), 3)) * 255).astype(np.uint8)
        img = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
        assert ok
        return buf.tobytes()

    return make
