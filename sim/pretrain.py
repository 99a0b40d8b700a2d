"""Pretraining data for the policy's frozen vision encoder: labelled wrist-camera images of random
simulated scenes that belong to no collection and no evaluation (``egoguide sim pretrain-encoder``).

The stand-in for internet pre-training. Each image is an independent scene: a task drawn from
pick_cube / sort / occluded, the world in hand or robot mode (what collection and evaluation render),
a layout drawn uniformly over the task's ranges, a tool pose near an object (65 %: the close-ups a
grasp sees) or anywhere over the working area, a random yaw, tilt and gripper opening, now and then an
object already held (a partial start), and random lighting (light direction, table and background
colour). Rendered at the collection's size, JPEG-compressed as the store does, cropped a little at
random and colour-jittered.

**Seeds.** Scene ``i`` uses world seed ``PRETRAIN_SEED_BASE + i`` with ``PRETRAIN_SEED_BASE = 2**33``:
collection episode seeds are ``SeedSequence([seed, i]).generate_state(1)[0]`` (below 2**32) and
evaluation trial seeds ``trial_seed`` (below 2**31), so no pretraining scene shares a layout seed with
any demonstration or trial; the poses, lighting and crops come from a generator seeded with
(``--seed``, i, a tag of this module).

**Objective** (supervised on the simulator's privileged ground truth, all in the wrist camera's frame,
i.e. gripper-relative): for each object of the three tasks (cube, box, green_pepper, chili, green_tray,
red_tray) its position (x, y, z in the camera frame, m), whether it is in view, and where (the centroid
of its visible pixels, in [-1, 1] image coordinates; defined only when in view); plus the gripper's
opening, the tool's height above the table, gravity's direction in the camera frame, whether an object
is held and whether the occluder is in view. Why this and not a self-supervised objective: what a
grasping policy must read off the wrist image is where the target is relative to the fingers and
whether the fingers hold it; regressing that directly puts it into the feature in a few CPU minutes,
where reconstruction or contrastive objectives spend their capacity on texture and lighting (and need
far more data and compute to find geometry). It is privileged only at pretraining: the policy never
sees these labels, only the frozen encoder's features of its own images.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np

from egoguide.sim.render import TableSpec
from egoguide.sim.tasks import TASKS
from egoguide.sim.world import MAX_WIDTH, WORK_AREA, World, pose, tool_rotation

PRETRAIN_SEED_BASE = 2**33
_TAG = 0x5C3E
SLOTS = ("cube", "box", "green_pepper", "chili", "green_tray", "red_tray")
SLOT_FIELDS = ("x", "y", "z", "in_view", "u", "v")
GLOBAL_FIELDS = ("width", "tool_z", "g_x", "g_y", "g_z", "held", "occluder_in_view")
TARGET_NAMES = tuple(f"{s}.{f}" for s in SLOTS for f in SLOT_FIELDS) + GLOBAL_FIELDS
DEFAULT_TASKS = ("pick_cube", "sort", "occluded")


@dataclasses.dataclass
class PretrainDataConfig:
    images: int = 12000
    image_size: int = 64  # the encoder's input (the policy's --image-size)
    render_size: int = 96  # what collection records (sim collect --size)
    crop_frac: float = 0.95  # the policy's crop; pretraining draws the window at random
    jpeg_quality: int = 80
    tasks: tuple[str, ...] = DEFAULT_TASKS
    seed: int = 0
    near_object: float = 0.65
    held: float = 0.2


def _rng(seed: int, i: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(i), _TAG])


def _tool_pose(rng: np.random.Generator, w: World, held: bool) -> np.ndarray:
    (x0, x1), (y0, y1), _ = WORK_AREA
    if rng.random() < 0.65 and not held:
        b = w.bodies[int(rng.integers(len(w.bodies)))]
        xy = b.pose[:2, 3] + rng.normal(0, 0.05, 2)
        z = 0.012 + 0.30 * rng.random() ** 1.7
    else:
        xy = np.array([rng.uniform(max(x0, 0.15), min(x1, 0.78)), rng.uniform(max(y0, -0.38), min(y1, 0.38))])
        z = rng.uniform(0.05, 0.36)
    if held:
        z = max(z, 0.07)
    psi = rng.uniform(-math.pi, math.pi) if rng.random() < 0.5 else math.pi / 2 + rng.normal(0, 0.5)
    tilt = math.radians(rng.uniform(0, 35))
    return pose(tool_rotation(psi, tilt), np.array([xy[0], xy[1], z]))


def _jitter_colour(rng: np.random.Generator, c: tuple[int, int, int], s: float) -> tuple[int, int, int]:
    g = rng.uniform(1 - s, 1 + s)
    # tuple() of a generator is typed tuple[int, ...]; c has three items, so this one has too
    return tuple(int(np.clip(v * g * rng.uniform(0.95, 1.05), 0, 255)) for v in c)  # type: ignore[return-value]


def scene_sample(worlds: dict[tuple[str, str], World], cfg: PretrainDataConfig, i: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scene i -> (image (S,S,3) uint8, targets (T,), mask (T,) bool)."""
    rng = _rng(cfg.seed, i)
    task = cfg.tasks[int(rng.integers(len(cfg.tasks)))]
    mode = "hand" if rng.random() < 0.5 else "robot"
    key = (task, mode)
    if key not in worlds:
        worlds[key] = World(task, seed=PRETRAIN_SEED_BASE, mode=mode)
    w = worlds[key]
    spec = TASKS[task]
    seed = PRETRAIN_SEED_BASE + i
    stage = 0
    if rng.random() < cfg.held and spec.subgoals[0].kind == "pick":
        picks = [k for k, sg in enumerate(spec.subgoals) if sg.kind == "pick"]
        stage = int(rng.choice(picks)) + 1
        stage = min(stage, spec.n_subgoals - 1)
    w.reset(seed, start_stage=stage)
    held = w.held is not None
    T = _tool_pose(rng, w, held)
    w.reset(seed, start_stage=stage, tool_pose=T,
            gripper_width=None if held else float(rng.uniform(0.025, MAX_WIDTH)))
    held = w.held is not None
    base = w.scene()
    light = np.array([rng.normal(0.35, 0.35), rng.normal(0.45, 0.35), rng.uniform(0.45, 1.0)])
    t = TableSpec()
    table = dataclasses.replace(t, color0=_jitter_colour(rng, t.color0, 0.15), color1=_jitter_colour(rng, t.color1, 0.15),
                                background=_jitter_colour(rng, t.background, 0.15))
    scene = dataclasses.replace(base, light=light, table=table, _lut=None, _label_lut=None)
    r = w.renderer("wrist", cfg.render_size)
    T_cam = w.camera_pose("wrist")
    fr = r.render_frame(T_cam, scene, labels=True)
    rgb, lab = fr.rgb, fr.labels
    assert lab is not None
    ok, enc = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
    rgb = cast(np.ndarray, cv2.imdecode(enc, cv2.IMREAD_COLOR))[..., ::-1]  # None only for undecodable bytes
    # random crop window of the policy's crop fraction (the policy uses its centre), then resize + jitter
    h = rgb.shape[0]
    c = max(1, round(h * cfg.crop_frac))
    y0, x0 = int(rng.integers(0, h - c + 1)), int(rng.integers(0, h - c + 1))
    rgb, lab = rgb[y0:y0 + c, x0:x0 + c], lab[y0:y0 + c, x0:x0 + c]
    from egoguide.workstation.policy.images import ImageAug, prepare_image

    img = prepare_image(np.ascontiguousarray(rgb), cfg.image_size, "pad", ImageAug(1.0, 0.2, 0.2, 0.2, 0.02), rng)
    tg = np.zeros(len(TARGET_NAMES))
    mk = np.zeros(len(TARGET_NAMES), bool)
    inv = np.linalg.inv(T_cam)
    ys, xs = np.mgrid[0:c, 0:c]
    k = 0
    names = {b.spec.name: b for b in w.bodies}
    for s in SLOTS:
        b = names.get(s)
        if b is not None:
            p = inv[:3, :3] @ b.pose[:3, 3] + inv[:3, 3]
            sel = lab == b.label
            n = int(sel.sum())
            tg[k:k + 4] = (*p, float(n >= 3))
            mk[k:k + 4] = True
            if n >= 3:
                tg[k + 4] = xs[sel].mean() / (c - 1) * 2 - 1
                tg[k + 5] = ys[sel].mean() / (c - 1) * 2 - 1
                mk[k + 4:k + 6] = True
        k += len(SLOT_FIELDS)
    g = inv[:3, :3] @ np.array([0.0, 0.0, -1.0])
    tg[k:] = (w.width, w.tool[2, 3], *g, float(held), float((lab == w.label_of("occluder")).sum() >= 3))
    mk[k:] = True
    return img, tg, mk


def make_pretrain_data(cfg: PretrainDataConfig, progress: Callable[[int], None] | None = None
                       ) -> dict[str, np.ndarray]:
    worlds: dict[tuple[str, str], World] = {}
    imgs = np.zeros((cfg.images, cfg.image_size, cfg.image_size, 3), np.uint8)
    tgs = np.zeros((cfg.images, len(TARGET_NAMES)))
    mks = np.zeros((cfg.images, len(TARGET_NAMES)), bool)
    for i in range(cfg.images):
        imgs[i], tgs[i], mks[i] = scene_sample(worlds, cfg, i)
        if progress and (i + 1) % 1000 == 0:
            progress(i + 1)
    return {"images": imgs, "targets": tgs, "mask": mks}


def pretrain_encoder(out: str | Path, cfg: PretrainDataConfig, *, steps: int = 3000, batch_size: int = 64,
                     channels: tuple[int, ...] = (32, 64, 128), keypoints: int = 32, lr: float = 2e-3,
                     log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Generate the data, pretrain the encoder, write it to ``out`` (a folder ``encoder = "pretrained"``,
    ``encoder_path = out`` loads). Returns the report (also in ``out/config.json``)."""
    from egoguide.workstation.policy.models.scene_encoder import pretrain, save_scene_encoder

    c0, t0 = time.process_time(), time.perf_counter()
    data = make_pretrain_data(cfg, (lambda n: log(f"rendered {n}/{cfg.images} scenes")) if log else None)
    gen_cpu = time.process_time() - c0
    model, rep = pretrain(data["images"], data["targets"], data["mask"], channels=channels, keypoints=keypoints,
                          image_size=cfg.image_size, steps=steps, batch_size=batch_size, lr=lr, seed=cfg.seed, log=log)
    info: dict[str, Any] = {"targets": list(TARGET_NAMES), "objective": "supervised: privileged scene ground truth in the wrist "
            "camera frame (sim/pretrain.py)",
            "data": {**dataclasses.asdict(cfg), "tasks": list(cfg.tasks), "seed_base": PRETRAIN_SEED_BASE,
                     "world_seeds": [PRETRAIN_SEED_BASE, PRETRAIN_SEED_BASE + cfg.images - 1]},
            "report": {**rep, "val_mae": dict(zip(TARGET_NAMES, rep.get("val_mae", []), strict=False)),
                       "render_cpu_s": round(gen_cpu, 1), "wall_s": round(time.perf_counter() - t0, 1)}}
    info["report"].pop("target_mean", None)
    info["report"]["target_stats"] = {n: [m, s] for n, m, s in zip(TARGET_NAMES, rep["target_mean"],
                                                                      rep["target_std"], strict=True)}
    save_scene_encoder(out, model, info)
    return info
