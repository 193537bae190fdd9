"""The simulated 177 deg fisheye: Kannala-Brandt projection and the cube-map renderer."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pybullet as p
import pytest

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.sim import fisheye, world
from dexvitac_lib.sim.fisheye import FisheyeCamera, project, unproject
from dexvitac_lib.io.streams import FisheyeIntrinsics

DISTORTED = FisheyeIntrinsics(224, 200, 70.0, 72.0, 110.0, 97.0, (0.05, -0.02, 0.01, -0.002))


def _random_points(rng, n, max_deg):
    th = rng.uniform(0.0, math.radians(max_deg), n)
    ph = rng.uniform(0.0, 2 * math.pi, n)
    d = rng.uniform(0.05, 3.0, n)
    return np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=1) * d[:, None]


@pytest.mark.parametrize("intr", [DISTORTED, FisheyeIntrinsics.equidistant(224, 224)])
def test_project_agrees_with_opencv_fisheye(intr):
    pts = _random_points(np.random.default_rng(0), 2000, 89.5)
    ours = project(pts, intr)
    cv, _ = cv2.fisheye.projectPoints(pts[None], np.zeros(3), np.zeros(3), intr.K, intr.D)
    assert np.abs(ours - cv[0]).max() < 0.5


def test_unproject_inverts_project_beyond_90_degrees():
    pts = _random_points(np.random.default_rng(1), 500, 100.0)  # some behind the image plane
    rays = unproject(project(pts, DISTORTED), DISTORTED)
    unit = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    assert np.abs(rays - unit).max() < 1e-6
    assert np.allclose(project(np.array([[0.0, 0.0, 2.0]]), DISTORTED), [[DISTORTED.cx, DISTORTED.cy]])


def test_equidistant_fov_fills_the_shorter_side():
    intr = FisheyeIntrinsics.equidistant(224, 224)
    edge = project(np.array([[math.sin(math.radians(88.5)), 0.0, math.cos(math.radians(88.5))]]), intr)
    assert edge[0, 0] == pytest.approx(224.0, abs=1e-6)


@pytest.fixture
def scene():
    """Coloured boxes right, below, ahead and up-left of a camera at the origin that looks
    along world +x (camera +x = world -y, camera +y = world -z)."""
    c = world.connect()

    def box(pos, rgba):
        v = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.06] * 3, rgbaColor=rgba, physicsClientId=c)
        p.createMultiBody(0, -1, v, basePosition=pos, physicsClientId=c)

    box([1.0, 0.0, 0.0], [0, 1, 0, 1])      # ahead: green
    box([0.3, -0.6, 0.0], [1, 0, 0, 1])     # right: red (about 63 deg off axis)
    box([0.3, 0.0, -0.6], [0, 0, 1, 1])     # below: blue
    box([0.05, 0.5, 0.5], [1, 1, 0, 1])     # up-left, 86 deg off axis: yellow
    R = np.column_stack([[0, -1, 0], [0, 0, -1], [1, 0, 0]])  # camera axes in the world
    from scipy.spatial.transform import Rotation

    yield c, R, Rotation.from_matrix(R).as_quat()
    world.disconnect(c)


def test_render_puts_objects_where_project_says(scene):
    c, R, q = scene
    cam = FisheyeCamera()
    img = cam.render(c, [0, 0, 0], q)
    assert img.shape == (224, 224, 3) and img.dtype == np.uint8
    expect = {"green": ([1.0, 0, 0], 1), "red": ([0.3, -0.6, 0], 0), "blue": ([0.3, 0, -0.6], 2)}
    for name, (world_pt, channel) in expect.items():
        u, v = project((R.T @ np.asarray(world_pt))[None], cam.intr)[0]
        px = img[int(round(v)), int(round(u))].astype(int)
        assert px[channel] > 100 and px[channel] > 2 * max(np.delete(px, channel)), (name, px)
    u, v = project((R.T @ np.array([0.05, 0.5, 0.5]))[None], cam.intr)[0]
    px = img[int(round(v)), int(round(u))].astype(int)
    assert px[0] > 100 and px[1] > 100 and px[2] < 60, px  # yellow, seen at 86 deg
    assert (img[0, 0] == 0).all() and (img[-1, -1] == 0).all()  # outside the 177 deg circle


def test_renderer_skips_what_the_lens_never_sees_and_has_no_seams(scene):
    c, R, q = scene
    cam = FisheyeCamera()
    assert 5 not in cam.faces_rendered  # the back face
    assert cam.rendered_pixels < 5 * cam.face_size ** 2 * 0.7  # side faces rendered only in part
    img = cam.render(c, [0, 0, 0], q).astype(int)
    inside = cam._inside
    assert (img[~inside] == 0).all()  # black outside the image circle, every pixel (no mask: the maps say so)
    # the background is uniform: no black seams between cube faces inside the circle
    yy, xx = np.nonzero(inside)
    r = np.hypot(xx - cam.intr.cx, yy - cam.intr.cy)
    ring = img[yy[r < 100], xx[r < 100]]
    dark = (ring.sum(axis=1) < 60).mean()
    assert dark < 0.002


def test_camera_config_errors():
    with pytest.raises(ConfigError):
        FisheyeCamera(face_size=4)
    with pytest.raises(ConfigError):
        FisheyeCamera(near_m=1.0, far_m=0.5)


def test_culling_the_arm_meshes_changes_no_pixel():
    """The robot's wrist camera hides the xArm's link meshes from the face renders they lie
    outside: over arm postures that put links in and out of view the frames are identical to
    rendering everything, and culling did hide links (so the check is not vacuous)."""
    from dexvitac_lib.sim.env import EnvConfig, RobotEnv

    env = RobotEnv(EnvConfig(task="insertion", camera_size=(64, 64)))
    try:
        env.reset(seed=1_000_000)
        plat = env.platform
        cam, c = plat._camera, env.client
        culled = list(cam._culled)
        assert len(culled) == 7  # base + 6 links, each one mesh of one colour
        q0 = np.array([p.getJointState(plat.arm, j, physicsClientId=c)[0] for j in plat.joints])
        rng = np.random.default_rng(0)
        hidden = 0
        for k in range(6):
            q = q0 if k == 0 else np.clip(q0 + rng.normal(0.0, 0.3, q0.shape), plat.lower, plat.upper)
            for j, v in zip(plat.joints, q):
                p.resetJointState(plat.arm, j, v, physicsClientId=c)
            pos, quat = plat.camera_pose()
            cam._culled = culled
            fast = cam.render(c, pos, quat)
            hidden += int(cam._out_of_view(culled, np.asarray(pos, float), fisheye._quat_to_matrix(np.asarray(quat))).sum())
            cam._culled = []
            np.testing.assert_array_equal(fast, cam.render(c, pos, quat))
        cam._culled = culled
        assert hidden > 0
        # colours are restored after every frame
        assert [v[7] for v in p.getVisualShapeData(plat.arm, physicsClientId=c)] == [l.rgba for l in culled]
        # a recoloured link, registered again, keeps its new colour after a culled frame
        red = (1.0, 0.0, 0.0, 1.0)
        p.changeVisualShape(plat.arm, culled[-1].link, rgbaColor=red, physicsClientId=c)
        assert cam.cull_meshes_of(c, plat.arm) == len(culled) and len(cam._culled) == len(culled)
        cam.render(c, pos, quat)
        assert p.getVisualShapeData(plat.arm, physicsClientId=c)[-1][7] == red
    finally:
        env.close()
