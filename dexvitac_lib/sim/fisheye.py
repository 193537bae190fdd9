"""The simulated first-person fisheye camera (GoPro + Max Lens Mod, 177 deg).

Lens model: Kannala-Brandt, exactly as OpenCV's ``cv2.fisheye`` (see
:class:`dexvitac_lib.io.streams.FisheyeIntrinsics`). Camera frame (OpenCV): +z optical axis,
+x right, +y down in the image.

A perspective renderer cannot show a 177 deg field of view, so :class:`FisheyeCamera`
renders the scene onto the faces of a cube around the lens (PyBullet's TinyRenderer,
90 deg per face) and resamples those faces into the fisheye image with ``cv2.remap``.
Everything geometric (which face each output pixel samples, where) is computed once per
camera; a frame then costs the face renders plus one remap. Only the part of each face
that the fisheye image actually samples is rendered (an off-axis frustum), so the back
face is never rendered and the side faces are rendered only near the front face.

TinyRenderer transforms every triangle of the scene for every face it renders, so a
detailed mesh costs time even when it is out of view (the xArm's link meshes: ~9 ms per face
call of the ~10 ms). :meth:`FisheyeCamera.cull_meshes_of` registers a body whose mesh visuals
are hidden from each face render whose window their bounding box lies wholly outside; such a
shape covers no pixel of that face, so the frame is the same image, pixel for pixel (tested),
for a fraction of the cost.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.io.streams import CAMERA_FOV_DEG, SIM_CAMERA_SIZE, FisheyeIntrinsics

_NEWTON_ITERS = 12


def _distort(theta: np.ndarray, k: tuple[float, float, float, float]) -> np.ndarray:
    """theta_d = theta (1 + k1 th^2 + k2 th^4 + k3 th^6 + k4 th^8)."""
    t2 = theta * theta
    return theta * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))


def project(points_cam: np.ndarray, intr: FisheyeIntrinsics) -> np.ndarray:
    """Project camera-frame points to pixels (Kannala-Brandt, as ``cv2.fisheye``).

    Unlike ``cv2.fisheye.projectPoints`` (which uses atan(r/z)), the angle is taken with
    atan2, so points behind the image plane (angles over 90 deg) still project correctly.

    Args:
        points_cam: (N, 3) points in the camera frame (m; any unit works).
        intr: the lens intrinsics.
    Returns:
        (N, 2) pixel coordinates (u right, v down), float64. The optical axis itself
        projects to (cx, cy).
    """
    pts = np.asarray(points_cam, dtype=float).reshape(-1, 3)
    rho = np.hypot(pts[:, 0], pts[:, 1])
    theta = np.arctan2(rho, pts[:, 2])
    theta_d = _distort(theta, intr.k)
    # r(theta)/rho, with the limit 1/z on the axis (theta_d ~ theta ~ rho/z)
    scale = np.where(rho > 1e-12, theta_d / np.maximum(rho, 1e-300), 1.0 / np.maximum(pts[:, 2], 1e-300))
    u = intr.fx * scale * pts[:, 0] + intr.cx
    v = intr.fy * scale * pts[:, 1] + intr.cy
    return np.stack([u, v], axis=1)


def unproject(uv: np.ndarray, intr: FisheyeIntrinsics) -> np.ndarray:
    """Unit rays (camera frame) through pixels: the inverse of :func:`project`.

    Args:
        uv: (N, 2) pixel coordinates.
        intr: the lens intrinsics.
    Returns:
        (N, 3) unit vectors. theta is recovered from theta_d by Newton's method, which
        converges for any monotonic distortion polynomial.
    """
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    x = (uv[:, 0] - intr.cx) / intr.fx
    y = (uv[:, 1] - intr.cy) / intr.fy
    theta_d = np.hypot(x, y)
    theta = theta_d.copy()
    k1, k2, k3, k4 = intr.k
    for _ in range(_NEWTON_ITERS):
        t2 = theta * theta
        f = _distort(theta, intr.k) - theta_d
        df = 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        theta = theta - f / df
    phi = np.arctan2(y, x)
    s = np.sin(theta)
    return np.stack([s * np.cos(phi), s * np.sin(phi), np.cos(theta)], axis=1)


# The six cube faces in the camera frame: (forward, right, down), each right-handed like
# an OpenCV camera (right x down = forward).
_FACES: tuple[tuple[tuple[int, int, int], ...], ...] = (
    ((0, 0, 1), (1, 0, 0), (0, 1, 0)),     # front (+z)
    ((1, 0, 0), (0, 0, -1), (0, 1, 0)),    # right (+x)
    ((-1, 0, 0), (0, 0, 1), (0, 1, 0)),    # left (-x)
    ((0, 1, 0), (1, 0, 0), (0, 0, -1)),    # down (+y)
    ((0, -1, 0), (1, 0, 0), (0, 0, 1)),    # up (-y)
    ((0, 0, -1), (-1, 0, 0), (0, 1, 0)),   # back (-z)
)


@dataclass(frozen=True)
class _FaceTile:
    """One rendered part of a cube face: face-plane window and its place in the atlas."""

    face: int
    a0: float  # face-plane window (tan of the angle), right coordinate
    a1: float
    b0: float  # down coordinate
    b1: float
    width: int  # rendered pixels
    height: int
    row0: int  # top row of the tile in the atlas


@dataclass(frozen=True, eq=False)
class _CulledLink:
    """A link whose mesh visuals may be hidden while out of view."""

    client: int
    body: int
    link: int  # -1: the base
    corners: np.ndarray  # (K, 3) m: the corners of its visuals' bounding boxes in the link's frame
    rgba: tuple[float, float, float, float]
    inertial: tuple  # (pos, quat) of the link's inertial frame in its link frame (constant)


def _mesh_vertices(path: str) -> np.ndarray | None:
    """(V, 3) vertices of a binary/ASCII STL or an OBJ file, in its own units; None if unreadable."""
    try:
        data = Path(path).read_bytes()
    except OSError:
        return None
    low = path.lower()
    if low.endswith(".stl"):
        if len(data) >= 84:
            n = int(np.frombuffer(data, "<u4", 1, 80)[0])
            if len(data) == 84 + 50 * n:  # binary: 12 floats + 2 bytes per triangle
                tri = np.frombuffer(data, np.dtype([("f", "<f4", (12,)), ("a", "<u2")]), n, 84)["f"]
                return tri[:, 3:].reshape(-1, 3).astype(float)
        lines = data.decode("ascii", "replace").split("\n")
        v = [ln.split()[1:4] for ln in lines if ln.strip().startswith("vertex")]
    elif low.endswith(".obj"):
        v = [parts[1:4] for ln in data.decode("ascii", "replace").split("\n")
             if (parts := ln.split()) and parts[0] == "v"]  # indented or tab-separated too, as tinyobjloader reads them
    else:
        return None
    try:
        out = np.asarray(v, float)
    except ValueError:
        return None
    return out if out.ndim == 2 and out.shape[1] == 3 and len(out) else None


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


class FisheyeCamera:
    """A first-person fisheye camera rendered through a cube map.

    Args:
        intr: lens intrinsics; default ``FisheyeIntrinsics.equidistant(*SIM_CAMERA_SIZE)``
            (224x224, 177 deg).
        face_size: pixels across a full 90 deg cube face. Default: the smallest size
            whose sampling density at a face's centre (its sparsest point, face_size/2
            px per radian) matches the lens' densest (the largest d r / d theta), so no
            output pixel is upsampled from the faces.
        near_m, far_m: clip planes of the face renders (m); the fingers are a few cm from
            the lens, so near is small.
        fov_deg: the lens' field of view: rays beyond half this angle from the axis are
            outside the image circle and stay black (None: up to 180 deg).
        light_direction: TinyRenderer's light direction (world frame).
    """

    def __init__(
        self,
        intr: FisheyeIntrinsics | None = None,
        face_size: int | None = None,
        *,
        near_m: float = 0.004,
        far_m: float = 6.0,
        fov_deg: float | None = CAMERA_FOV_DEG,
        light_direction: tuple[float, float, float] = (0.4, -0.3, 1.0),
    ):
        self.intr = intr or FisheyeIntrinsics.equidistant(*SIM_CAMERA_SIZE)
        if not 0 < near_m < far_m:
            raise ConfigError(f"FisheyeCamera: need 0 < near_m < far_m, got {near_m}, {far_m}")
        self.near_m, self.far_m = near_m, far_m
        self.light_direction = list(light_direction)
        self.face_size = int(face_size) if face_size is not None else self._auto_face_size()
        if self.face_size < 8:
            raise ConfigError(f"FisheyeCamera: face_size must be >= 8 px, got {self.face_size}")
        max_theta = math.radians(fov_deg / 2.0) if fov_deg is not None else math.pi / 2.0
        self._build_maps(max_theta)
        self._planes = self._tile_planes()
        self._projections = [self._projection(t) for t in self._tiles]  # fixed per tile
        self._culled: list[_CulledLink] = []

    # ------------------------------------------------------------------ geometry (once)
    def _auto_face_size(self) -> int:
        theta = np.linspace(0.0, math.pi / 2, 200)
        dr = np.gradient(_distort(theta, self.intr.k), theta) * max(self.intr.fx, self.intr.fy)
        return int(math.ceil(2.0 * float(dr.max())))

    def _build_maps(self, max_theta: float) -> None:
        w, h = self.intr.width, self.intr.height
        uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        rays = unproject(np.stack([uu.ravel(), vv.ravel()], axis=1), self.intr)
        theta = np.arccos(np.clip(rays[:, 2], -1.0, 1.0))
        inside = theta <= max_theta
        axes = np.array(_FACES, dtype=float)  # (6, 3, 3): forward, right, down
        comp = rays @ axes[:, 0].T  # (N, 6): component along each face's forward
        face = np.argmax(comp, axis=1)
        s = float(self.face_size)
        tiles: list[_FaceTile] = []
        # pixels outside the image circle sample far off the atlas: the remap's constant
        # border makes them black, with no mask to apply per frame
        map_x = np.full(w * h, -16.0, dtype=np.float32)
        map_y = np.full(w * h, -16.0, dtype=np.float32)
        row0 = 0
        atlas_w = 0
        pending: list[tuple[_FaceTile, np.ndarray, np.ndarray, np.ndarray]] = []
        for f in range(6):
            sel = np.nonzero(inside & (face == f))[0]
            if sel.size == 0:
                continue  # this face is never sampled: never render it
            fwd = rays[sel] @ axes[f, 0]
            a = (rays[sel] @ axes[f, 1]) / fwd
            b = (rays[sel] @ axes[f, 2]) / fwd
            # face pixel coordinates on the full face (pixel centres at +0.5)
            px = (a + 1.0) * 0.5 * s
            py = (b + 1.0) * 0.5 * s
            # the window of whole face pixels needed, with a one-pixel margin (which may
            # reach past the face's edge) so bilinear sampling never reads a blank pixel
            c0 = int(math.floor(px.min() - 1.0))
            c1 = int(math.ceil(px.max() + 1.0))
            r0 = int(math.floor(py.min() - 1.0))
            r1 = int(math.ceil(py.max() + 1.0))
            tile = _FaceTile(f, 2 * c0 / s - 1, 2 * c1 / s - 1, 2 * r0 / s - 1, 2 * r1 / s - 1,
                             c1 - c0, r1 - r0, row0)
            tiles.append(tile)
            pending.append((tile, sel, px - c0 - 0.5, py - r0 - 0.5 + row0))
            row0 += tile.height + 1  # a blank row between tiles stops bilinear bleeding
            atlas_w = max(atlas_w, tile.width)
        for _tile, sel, x, y in pending:
            map_x[sel] = x
            map_y[sel] = y
        self._tiles = tiles
        self._atlas_shape = (max(row0 - 1, 1), max(atlas_w, 1), 3)
        self._map_x = map_x.reshape(h, w)
        self._map_y = map_y.reshape(h, w)
        self._map1, self._map2 = cv2.convertMaps(self._map_x, self._map_y, cv2.CV_16SC2)
        self._inside = inside.reshape(h, w)

    def _tile_planes(self) -> np.ndarray:
        """(T, 6, 4) per rendered tile, its frustum's planes in the camera frame as unit normal
        n and offset o: a point x is outside the window where n . x - o > 0."""
        out = []
        for t in self._tiles:
            fwd, right, down = (np.asarray(v, float) for v in _FACES[t.face])
            planes = [(right - t.a1 * fwd, 0.0), (t.a0 * fwd - right, 0.0), (down - t.b1 * fwd, 0.0),
                      (t.b0 * fwd - down, 0.0), (-fwd, -self.near_m), (fwd, self.far_m)]
            out.append([[*(n / np.linalg.norm(n)), o / np.linalg.norm(n)] for n, o in planes])
        return np.asarray(out, float)

    def cull_meshes_of(self, client: int, body: int) -> int:
        """Hide ``body``'s mesh visuals in the frames where they are out of view (module doc).

        Each link with mesh visuals of one colour is bounded by the corners of its meshes'
        bounding boxes, placed both in the link frame and in its inertial frame (PyBullet
        reports the visual origin relative to one of them; taking both keeps the test
        conservative). Returns how many links are registered (links with primitive shapes,
        several colours or an unreadable mesh are always drawn).

        A culled link is shown again in the colour read here: after recolouring a link of
        ``body``, call this again (it replaces the body's earlier registration).
        """
        import pybullet as p

        self._culled = [c for c in self._culled if (c.client, c.body) != (client, body)]

        links: dict[int, list] = {}
        for v in p.getVisualShapeData(body, physicsClientId=client):
            links.setdefault(v[1], []).append(v)
        box = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float)
        added = 0
        for link, shapes in links.items():
            corners, colours = [], {tuple(v[7]) for v in shapes}
            for v in shapes:
                verts = _mesh_vertices(v[4].decode()) if v[2] == p.GEOM_MESH and v[4] else None
                if verts is None:
                    break
                verts = verts * np.asarray(v[3], float)
                lo, hi = verts.min(axis=0), verts.max(axis=0)
                corners.append((lo + box * (hi - lo)) @ _quat_to_matrix(np.asarray(v[6], float)).T + np.asarray(v[5]))
            else:
                if len(colours) == 1:
                    inertial = tuple(p.getDynamicsInfo(body, link, physicsClientId=client)[3:5])
                    self._culled.append(_CulledLink(client, body, link, np.concatenate(corners),
                                                    tuple(float(c) for c in colours.pop()), inertial))
                    added += 1
        return added

    def _culled_of(self, client: int) -> list[_CulledLink]:
        return [c for c in self._culled if c.client == client]

    def _out_of_view(self, culled: list[_CulledLink], pos: np.ndarray, R: np.ndarray) -> np.ndarray:
        """(T, L) bool: link l of ``culled`` (one client's) lies wholly outside some plane of
        tile t's frustum, so it covers no pixel of that tile."""
        import pybullet as p

        out = np.zeros((len(self._tiles), len(culled)), bool)
        for i, c in enumerate(culled):
            client = c.client
            if c.link < 0:
                com = p.getBasePositionAndOrientation(c.body, physicsClientId=client)
                frames = [com, p.multiplyTransforms(*com, *p.invertTransform(*c.inertial))]
            else:
                st = p.getLinkState(c.body, c.link, computeForwardKinematics=True, physicsClientId=client)
                frames = [st[0:2], st[4:6]]
            world = np.concatenate([c.corners @ _quat_to_matrix(np.asarray(q, float)).T + np.asarray(t, float)
                                    for t, q in frames])
            x = (world - pos) @ R  # (K, 3) camera frame
            dist = np.einsum("tpk,nk->tpn", self._planes[:, :, :3], x) - self._planes[:, :, 3:]  # (T, 6, K)
            out[:, i] = (dist > 0).all(axis=2).any(axis=1)
        return out

    def _projection(self, tile: _FaceTile) -> list[float]:
        """OpenGL off-axis frustum for a face window (column-major, as PyBullet wants)."""
        n, fa = self.near_m, self.far_m
        left, right = tile.a0 * n, tile.a1 * n
        bottom, top = -tile.b1 * n, -tile.b0 * n  # image down = -GL up
        m = np.zeros((4, 4))
        m[0, 0] = 2 * n / (right - left)
        m[0, 2] = (right + left) / (right - left)
        m[1, 1] = 2 * n / (top - bottom)
        m[1, 2] = (top + bottom) / (top - bottom)
        m[2, 2] = -(fa + n) / (fa - n)
        m[2, 3] = -2 * fa * n / (fa - n)
        m[3, 2] = -1.0
        return m.T.ravel().tolist()

    @property
    def rendered_pixels(self) -> int:
        """Face pixels rendered per frame (the cost driver)."""
        return sum(t.width * t.height for t in self._tiles)

    @property
    def faces_rendered(self) -> tuple[int, ...]:
        """Indices (into front, right, left, down, up, back) of the faces rendered."""
        return tuple(t.face for t in self._tiles)

    # ------------------------------------------------------------------ per frame
    def render(self, client: int, pos, quat_xyzw) -> np.ndarray:
        """Render one fisheye frame.

        Args:
            client: PyBullet client id.
            pos: (3,) camera centre in the world (m).
            quat_xyzw: (4,) camera orientation in the world (camera frame: +z optical
                axis, +x right, +y down).
        Returns:
            (H, W, 3) uint8 RGB image; pixels outside the image circle are black.
        """
        import pybullet as p

        pos = np.asarray(pos, dtype=float)
        R = _quat_to_matrix(np.asarray(quat_xyzw, dtype=float))
        atlas = np.zeros(self._atlas_shape, dtype=np.uint8)
        culled = self._culled_of(client)
        hide = self._out_of_view(culled, pos, R) if culled else np.zeros((len(self._tiles), 0), bool)
        shown = np.ones(len(culled), bool)

        def show(want: np.ndarray) -> None:  # TinyRenderer skips a fully transparent shape entirely
            for k in np.nonzero(want != shown)[0]:
                c = culled[k]
                p.changeVisualShape(c.body, c.link, rgbaColor=[*c.rgba[:3], c.rgba[3] if want[k] else 0.0],
                                    physicsClientId=client)
                shown[k] = want[k]

        try:
            for tile, proj, hidden in zip(self._tiles, self._projections, hide):
                show(~hidden)
                self._render_tile(client, pos, R, tile, atlas, proj)
        finally:
            show(np.ones(len(culled), bool))
        out = cv2.remap(atlas, self._map1, self._map2, interpolation=cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return out

    def _render_tile(self, client: int, pos: np.ndarray, R: np.ndarray, tile: _FaceTile, atlas: np.ndarray,
                     projection: list[float]) -> None:
        import pybullet as p

        fwd, _right, down = (R @ np.asarray(v, dtype=float) for v in _FACES[tile.face])
        view = p.computeViewMatrix(pos.tolist(), (pos + fwd).tolist(), (-down).tolist(), physicsClientId=client)
        _, _, rgba, _, _ = p.getCameraImage(
            tile.width, tile.height, viewMatrix=view,
            projectionMatrix=projection,
            renderer=p.ER_TINY_RENDERER, shadow=0, lightDirection=self.light_direction,
            flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=client)
        img = np.asarray(rgba, dtype=np.uint8).reshape(tile.height, tile.width, 4)
        atlas[tile.row0:tile.row0 + tile.height, :tile.width] = img[:, :, :3]
