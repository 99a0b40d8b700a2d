"""The ray caster agrees with the camera models: what it draws lands where ``project`` says."""

from __future__ import annotations

import math

import numpy as np
import pytest

from egoguide.common.camera_model import look_at
from egoguide.sim import World, default_head_camera, default_wrist_camera
from egoguide.sim.render import BOX, CYLINDER, HOLLOW, Renderer, Scene
from egoguide.sim.world import pose, rot_z

CAMERAS = {
    "fisheye": default_wrist_camera().resized(96, 96),
    "pinhole": default_head_camera().resized(96, 96),
}


def scene_of(*prims) -> Scene:
    """prims: (kind, 4×4 pose, half extents, label[, wall])"""
    return Scene(kinds=np.array([p[0] for p in prims]), poses=np.array([p[1] for p in prims]),
                 half=np.array([p[2] for p in prims], dtype=float),
                 colors=np.full((len(prims), 3), 200.0), walls=np.array([p[4] if len(p) > 4 else 0.0 for p in prims]),
                 labels=np.array([p[3] for p in prims]))


def box_surface(T, half, n=80):
    """Points densely covering the surface of a box (all six faces)."""
    g = np.linspace(-1, 1, n)
    a, b = np.meshgrid(g, g)
    a, b = a.ravel(), b.ravel()
    pts = []
    for axis in range(3):
        for s in (-1.0, 1.0):
            p = np.zeros((a.size, 3))
            o = [i for i in range(3) if i != axis]
            p[:, axis] = s
            p[:, o[0]] = a
            p[:, o[1]] = b
            pts.append(p * half)
    P = np.concatenate(pts)
    return P @ T[:3, :3].T + T[:3, 3]


def cylinder_surface(T, r, hh, n=120):
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    z = np.linspace(-hh, hh, n // 2)
    A, Z = np.meshgrid(ang, z)
    side = np.stack([r * np.cos(A).ravel(), r * np.sin(A).ravel(), Z.ravel()], axis=1)
    rr, aa = np.meshgrid(np.linspace(0, r, n // 4), ang)
    cap = np.stack([(rr * np.cos(aa)).ravel(), (rr * np.sin(aa)).ravel(), np.full(rr.size, hh)], axis=1)
    P = np.concatenate([side, cap, cap * [1, 1, -1]])
    return P @ T[:3, :3].T + T[:3, 3]


def check_silhouette(cam, T_cam, scene, surface, label):
    """Every drawn pixel is within 1 px of a projected surface point and vice versa."""
    fr = Renderer(cam).render_frame(T_cam, scene, labels=True)
    drawn = fr.labels == label
    assert drawn.sum() > 20, "object not in view"
    uv, ok = cam.project_world(surface, T_cam)
    uv = uv[ok & cam.in_image(uv)]
    proj = np.zeros_like(drawn)
    iu = np.clip(np.round(uv).astype(int), 0, [cam.width - 1, cam.height - 1])
    proj[iu[:, 1], iu[:, 0]] = True

    def grow(m):  # 1-pixel dilation (8-neighbourhood)
        p = np.pad(m, 1)
        out = np.zeros_like(m)
        for dy in (0, 1, 2):
            for dx in (0, 1, 2):
                out |= p[dy:dy + m.shape[0], dx:dx + m.shape[1]]
        return out

    assert not (drawn & ~grow(proj)).any(), "drawn pixels where no surface point projects"
    assert not (proj & ~grow(drawn)).any(), "surface points project where nothing was drawn"


@pytest.mark.parametrize("cam_name", list(CAMERAS))
@pytest.mark.parametrize("where", [(0.0, 0.0), (0.09, 0.04), (-0.07, -0.08)])
def test_box_silhouette_matches_projection(cam_name, where):
    cam = CAMERAS[cam_name]
    T_cam = look_at(np.array([0.40, -0.05, 0.25]), np.array([0.45, 0.0, 0.0]))
    half = np.array([0.03, 0.02, 0.025])
    T = pose(rot_z(0.4), np.array([0.45 + where[0], where[1], 0.025]))
    check_silhouette(cam, T_cam, scene_of((BOX, T, half, 7)), box_surface(T, half), 7)


@pytest.mark.parametrize("cam_name", list(CAMERAS))
def test_cylinder_silhouette_matches_projection(cam_name):
    cam = CAMERAS[cam_name]
    T_cam = look_at(np.array([0.30, 0.10, 0.22]), np.array([0.45, 0.0, 0.0]))
    T = pose(rot_z(0.7) @ np.array([[0, 0, 1.0], [0, 1, 0], [-1, 0, 0]]), np.array([0.47, 0.02, 0.03]))
    check_silhouette(cam, T_cam, scene_of((CYLINDER, T, (0.03, 0.03, 0.05), 3)),
                     cylinder_surface(T, 0.03, 0.05), 3)


@pytest.mark.parametrize("off_axis_deg", [0.0, 25.0, 45.0, 60.0])
def test_small_object_lands_where_the_fisheye_projects_it(off_axis_deg):
    cam = default_wrist_camera().resized(224, 224)
    T_cam = look_at(np.array([0.0, 0.0, 0.5]), np.array([0.0, 0.0, 0.0]), up=np.array([1.0, 0, 0]))
    for az in (0.3, 2.0, 4.1):
        a = math.radians(off_axis_deg)
        ray_cam = np.array([math.sin(a) * math.cos(az), math.sin(a) * math.sin(az), math.cos(a)])
        centre = T_cam[:3, :3] @ (ray_cam * 0.3) + T_cam[:3, 3]
        fr = Renderer(cam).render_frame(T_cam, scene_of((BOX, pose(np.eye(3), centre), (0.002,) * 3, 9)),
                                        labels=True)
        vs, us = np.nonzero(fr.labels == 9)
        assert us.size > 0
        uv, ok = cam.project_world(centre, T_cam)
        assert ok
        assert math.hypot(us.mean() - uv[0], vs.mean() - uv[1]) < 1.0


@pytest.mark.parametrize("cam_name", list(CAMERAS))
def test_corners_land_on_the_silhouette(cam_name):
    # Seen from above, so the projected corners are close to right angles: a corner's projection then
    # lies within a pixel of a drawn pixel centre (a very acute wedge may contain none).
    cam = CAMERAS[cam_name]
    T_cam = look_at(np.array([0.40, -0.03, 0.25]), np.array([0.40, -0.03, 0.0]), up=np.array([1.0, 0, 0]))
    half = np.array([0.04, 0.03, 0.02])
    T = pose(rot_z(0.3), np.array([0.46, 0.01, 0.02]))
    fr = Renderer(cam).render_frame(T_cam, scene_of((BOX, T, half, 4)), labels=True)
    vs, us = np.nonzero(fr.labels == 4)
    for sx in (-1, 1):
        for sy in (-1, 1):
            corner = T[:3, :3] @ (half * [sx, sy, 1]) + T[:3, 3]
            uv, ok = cam.project_world(corner, T_cam)
            d = np.hypot(us - uv[0], vs - uv[1]).min()
            assert ok and d <= 1.0


def test_culling_changes_nothing():
    """The tile culling is only an optimisation: with one tile (no culling) every pixel is the same."""
    for task, mode in (("pick_cube", "hand"), ("sort", "hand"), ("occluded", "hand"), ("sort", "robot")):
        w = World(task, seed=11, mode=mode)
        T = w.tool.copy()
        T[:3, 3] = w.body(w.task.objects[0].name).pose[:3, 3] + [0.0, 0.0, 0.06]
        w.step(T, 0.07, 0.05)
        for cam in World.CAMERAS:
            model = w.camera_model(cam).resized(64, 48)
            a = Renderer(model).render_frame(w.camera_pose(cam), w.scene(), labels=True, depth=True)
            b = Renderer(model, tile=1000).render_frame(w.camera_pose(cam), w.scene(), labels=True, depth=True)
            assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.labels, b.labels)


def test_depth_is_the_distance_to_the_surface():
    w = World("pick_cube", seed=2)
    for cam in World.CAMERAS:
        r = w.renderer(cam, 48)
        fr = r.render_frame(w.camera_pose(cam), w.scene(), labels=True, depth=True)
        rays, _ = r.camera.pixel_rays()
        T = w.camera_pose(cam)
        table = (fr.labels == 0) & np.isfinite(fr.depth)
        pts = (rays[table] * fr.depth[table][:, None]) @ T[:3, :3].T + T[:3, 3]
        z = pts[:, 2]
        on_table = z > -0.1  # the floor below the table is also label 0
        assert on_table.sum() > 100
        assert np.abs(z[on_table]).max() < 1e-4


def test_container_hides_what_is_inside_from_the_side():
    box_T = pose(np.eye(3), np.array([0.45, 0.0, 0.03]))
    cube_T = pose(np.eye(3), np.array([0.45, 0.0, 0.006 + 0.02]))
    scene = scene_of((HOLLOW, box_T, (0.07, 0.07, 0.03), 1, 0.006), (BOX, cube_T, (0.02, 0.02, 0.02), 2))
    cam = CAMERAS["pinhole"]
    above = Renderer(cam).render_frame(look_at(np.array([0.45, 0.001, 0.4]), np.array([0.45, 0.0, 0.0])),
                                       scene, labels=True)
    assert (above.labels == 2).sum() > 30  # seen through the open top
    # The cavity floor is drawn darker than the rim (both face up).
    lut, _ = scene.colour_table()
    assert lut[6 + 4].sum() < lut[5].sum()
    side = Renderer(cam).render_frame(look_at(np.array([0.1, 0.0, 0.03]), np.array([0.45, 0.0, 0.03])),
                                      scene, labels=True)
    assert (side.labels == 1).sum() > 30 and (side.labels == 2).sum() == 0


def test_images_are_deterministic_rgb():
    a = World("sort", seed=4)
    b = World("sort", seed=4)
    for cam in World.CAMERAS:
        ia, ib = a.render(cam, (80, 60)), b.render(cam, (80, 60))
        assert ia.shape == (60, 80, 3) and ia.dtype == np.uint8
        assert np.array_equal(ia, ib)
        assert ia.std() > 10  # a textured scene, not a blank frame
