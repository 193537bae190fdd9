"""Marker insertion: pick a marker lying on a rack, turn it upright in the hand and insert
it into a tight holder.

Scene: a marker (cylinder, 14 mm x 110 mm, 15 g) lying across two rack blocks, a round
holder tube (23 mm inside, 40 mm deep) on the table. Seen per episode: the marker's
position along and across the rack and its yaw. Hidden per episode (``invisible``): how
deep the marker sits between the fingers, ``grasp_depth_m``: the person reaches down
around the marker under their own hand, which covers it, so where along the fingers it
ends up is felt, not seen. It places no object (the start view does not change with
it; the start pose is planned from what the person sees), and after the marker is turned upright it is where the marker stands
horizontally relative to the hand, i.e. where its tip will meet the holder.

Touch: the load centroid along the 16 taxel columns of the thumb and index pads (the
LongLin-96's long axis runs along the finger) gives where the marker's axis lies in the
hand; the person shifts the hand so the tip comes down over the hole. Blind: the marker is
assumed to sit where it sits at the prior mean depth. Over the holder the upright marker
is under the hand, so its tip is not servoed by sight.

Success = at the end the marker has been inserted for at least ``SETTLE_S``: its axis
within ``MAX_TILT_DEG`` of vertical, its lower end inside the tube's opening and at least
``MIN_DEPTH_M`` below the rim.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import pybullet as p

from dexvitac_lib.bodies.human_hand import HandParams
from dexvitac_lib.sim.tasks.base import (CAMERA_SIZE_ERROR_M, TABLE_TOP_Z, GraspModel, HandCommand, PinchFamily, PinchPose, Squeeze, Task, Tremor, make_box, make_compound, phase_at, pinch_prediction, quat_from_euler, quat_to_matrix)

# a slim permanent marker: 14 mm barrel, 110 mm long, 15 g (plastic barrel and felt
# tip with ink; such markers weigh 10-20 g)
MARKER_RADIUS_M = 0.007
MARKER_LENGTH_M = 0.11
MARKER_MASS_KG = 0.015
RACK_HEIGHT_M = 0.04
HOLE_HALF_M = 0.0115
"""Radius of the holder's hole: 23 mm across, 4.5 mm of radial clearance around the
marker, the size of a desk pen cup's holes for markers."""
HOLDER_DEPTH_M = 0.04
"""Deep enough to stand a 110 mm marker upright (the success check needs 25 mm in)."""
WALL_M = 0.006
MIN_DEPTH_M = 0.025
MAX_TILT_DEG = 15.0
SETTLE_S = 0.3
GRASP_DEPTH_RANGE_M = (-0.004, 0.004)
"""Where the marker's axis sits along the fingers (m from the pads' centres, + towards
the fingertips): anywhere on the middle half of the 16.7 mm pad (``PAD_SIZE_M``), as a
reach under one's own hand places it. Further out this hand's narrow pinch (its thumb
and index pads meet at an angle, ``PinchFamily(narrow=True)``) squeezes the marker out
towards the fingertips or holds it on the pad's rim, and the grasp fails (measured at
+-5.5 and +-7 mm), so a person would regrasp; the range is where one grasp holds."""
_CHECK_EVERY = 10  # steps between pose checks (the marker moves slowly)


class Insertion(Task):
    """Insert the marker into the holder within depth and tilt tolerances."""

    name = "insertion"
    default_duration_s = 11.5  # paper, Fig. 7
    scene_attributes = ("rack_xy", "holder_xy")
    # hidden, (low, high) of a uniform draw: where the marker lies, in plain sight
    seen = {"marker_along_m": (-0.012, 0.012), "marker_across_m": (-0.006, 0.006), "marker_yaw_rad": (-0.35, 0.35)}
    # the marker's axis from the pads' centres along the finger (+ towards the
    # fingertips), m: see GRASP_DEPTH_RANGE_M
    invisible = {"grasp_depth_m": GRASP_DEPTH_RANGE_M}

    def __init__(self, rng: np.random.Generator, **kw: Any):
        super().__init__(rng, **kw)
        self.hidden = {key: float(rng.uniform(*self.seen[key]))
                       for key in ("marker_along_m", "marker_across_m", "marker_yaw_rad")}
        self.rack_xy = np.array([0.30, 0.06])
        self.holder_xy = np.array([0.33 + rng.uniform(-0.01, 0.01), -0.08 + rng.uniform(-0.01, 0.01)])
        self.inserted_s = 0.0
        self.best_depth_m = -1.0
        self.last_tilt_deg = 90.0
        self._step = 0
        self._dt = 1e-3
        self.grasp: GraspModel | None = None
        self.hidden["grasp_depth_m"] = float(rng.uniform(*self.invisible["grasp_depth_m"]))
        self.felt_axis: np.ndarray | None = None  # (3,) a point on the marker's axis, wrist frame, m

    def build_scene(self, client: int) -> None:
        h = self.hidden
        # rack: two blocks across the marker's nominal axis (world y), 9 cm apart
        for dy in (-0.045, 0.045):
            make_box(client, (0.03, 0.005, RACK_HEIGHT_M / 2),
                     (self.rack_xy[0], self.rack_xy[1] + dy, TABLE_TOP_Z + RACK_HEIGHT_M / 2),
                     rgba=(0.35, 0.35, 0.4, 1))
        # the marker lies along world y (yawed), its axis = local z of the cylinder
        yaw = h["marker_yaw_rad"]
        axis = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        across = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        centre = np.array([self.rack_xy[0], self.rack_xy[1], TABLE_TOP_Z + RACK_HEIGHT_M + MARKER_RADIUS_M])
        centre = centre + h["marker_along_m"] * axis + h["marker_across_m"] * across
        q = p.multiplyTransforms([0, 0, 0], quat_from_euler(0, 0, yaw).tolist(), [0, 0, 0],
                                 quat_from_euler(-math.pi / 2, 0, 0).tolist())[1]
        col = p.createCollisionShape(p.GEOM_CYLINDER, radius=MARKER_RADIUS_M, height=MARKER_LENGTH_M,
                                     physicsClientId=client)
        vis = p.createVisualShape(p.GEOM_CYLINDER, radius=MARKER_RADIUS_M, length=MARKER_LENGTH_M,
                                  rgbaColor=[0.1, 0.1, 0.12, 1], physicsClientId=client)
        self.marker = p.createMultiBody(MARKER_MASS_KG, col, vis, centre.tolist(), q, physicsClientId=client)
        p.changeDynamics(self.marker, -1, lateralFriction=1.0, rollingFriction=1e-4, spinningFriction=1e-3,
                         physicsClientId=client)
        # holder: a round tube on the table (16 wall staves around the hole)
        a, w, d, n = HOLE_HALF_M, WALL_M, HOLDER_DEPTH_M, 16
        half_t = (a + w) * math.tan(math.pi / n)
        boxes = [((w / 2, half_t, d / 2), ((a + w / 2) * math.cos(f), (a + w / 2) * math.sin(f), d / 2),
                  quat_from_euler(0, 0, f).tolist()) for f in np.arange(n) * 2 * math.pi / n]
        self.holder = make_compound(client, boxes, (self.holder_xy[0], self.holder_xy[1], TABLE_TOP_Z),
                                    rgba=(0.2, 0.55, 0.3, 1))
        self.marker_start = (centre, axis)
        self._dt = float(p.getPhysicsEngineParameters(physicsClientId=client)["fixedTimeStep"])

    def set_gripper(self, body: int) -> None:
        """Give the marker a friction-limited grasp model against ``body`` (the hand)."""
        self.grasp = GraspModel(self.client, self.marker, body)

    # ------------------------------------------------------------------ check
    def marker_ends(self, client: int) -> tuple[np.ndarray, np.ndarray]:
        """(lower end (3,), unit axis pointing up (3,)) of the marker, world."""
        pos, quat = p.getBasePositionAndOrientation(self.marker, physicsClientId=client)
        ax = quat_to_matrix(quat)[:, 2]
        if ax[2] < 0:
            ax = -ax
        return np.asarray(pos) - ax * MARKER_LENGTH_M / 2, ax

    def inserted_now(self, client: int) -> bool:
        low, ax = self.marker_ends(client)
        self.last_tilt_deg = math.degrees(math.acos(min(1.0, float(ax[2]))))
        inside = bool(np.hypot(*(low[:2] - self.holder_xy)) < HOLE_HALF_M)
        depth = TABLE_TOP_Z + HOLDER_DEPTH_M - float(low[2])
        if inside:
            self.best_depth_m = max(self.best_depth_m, depth)
        return inside and depth >= MIN_DEPTH_M and self.last_tilt_deg <= MAX_TILT_DEG

    def on_step(self, client: int, t_s: float) -> None:
        if self.grasp is not None:
            self.grasp.update()
        self._step += 1
        if self._step % _CHECK_EVERY:
            return
        if self.inserted_now(client):
            self.inserted_s += _CHECK_EVERY * self._dt
        else:
            self.inserted_s = 0.0

    def outcome(self) -> tuple[bool, str]:
        if self.inserted_s >= SETTLE_S:
            return True, f"inserted (tilt {self.last_tilt_deg:.1f} deg, depth {self.best_depth_m * 1000:.0f} mm)"
        if self.best_depth_m < 0:
            return False, f"missed the hole (tilt {self.last_tilt_deg:.1f} deg)"
        return False, (f"not inserted: depth {self.best_depth_m * 1000:.0f} mm (need {MIN_DEPTH_M * 1000:.0f}), "
                       f"tilt {self.last_tilt_deg:.1f} deg (max {MAX_TILT_DEG:.0f})")

    # ------------------------------------------------------------------ demonstrator
    def plan(self, hand) -> None:
        """The person: pinch the marker from above about its middle (where they see it),
        reaching down around it to a depth they do not see (``grasp_depth_m``), lift it,
        turn the hand so the marker stands upright below the fingers, bring it over the
        hole where they feel it sits in the hand (blind: where it would sit at the mean
        depth), lower it in and let go."""
        rng, op = self.rng, self.operator
        self.set_gripper(hand.body)
        self._pose = PinchPose(PinchFamily.for_hand(hand, ("index",), (0.006, 0.01, 0.014, 0.018, 0.024, 0.03, 0.04),
                                                    narrow=True))
        centre, axis = self.marker_start
        seen_yaw = self.hidden["marker_yaw_rad"] + rng.normal(0.0, 0.04)
        self._m_axis = np.array([-math.sin(seen_yaw), math.cos(seen_yaw), 0.0])
        self._axis = np.array([math.cos(seen_yaw), math.sin(seen_yaw), 0.0])  # pinch across the marker
        self._forward = np.array([0.0, 0.0, -1.0]) + 0.3 * np.array([1.0, 0.0, 0.0])
        along_finger = self._forward - (self._forward @ self._axis) * self._axis  # towards the fingertips
        along_finger /= np.linalg.norm(along_finger)
        self._hold_along = rng.uniform(-0.004, 0.012)  # where along the marker the fingers close
        seen_aim = centre + self._hold_along * axis + rng.normal(0.0, op.aim_error_m, 3) * [1, 1, 0.3]
        # the pads' centres end up grasp_depth_m short of the marker's axis along the fingers
        self._aim = seen_aim - self.hidden["grasp_depth_m"] * along_finger
        self._grip_n = 2.0 * op.force_scale * (1.0 + rng.normal(0.0, op.force_noise))
        s_open = 2 * MARKER_RADIUS_M + 0.025 * (1 + op.aperture)
        # close fast enough to be holding it well within the grip phase (0.14 T)
        close = max(0.02 * op.speed, (s_open - 2 * MARKER_RADIUS_M) / (0.06 * self.duration_s))
        self._squeeze = Squeeze(s_open, close_speed_m_s=close, gain_m_per_n_s=0.004)
        # blind: the marker's width as the camera shows it; a rigid cylinder on a flat pad
        # touches along a line (two manifold points of the pad's stiffness)
        self._width_seen = 2 * MARKER_RADIUS_M + self.vision_rng.normal(0.0, CAMERA_SIZE_ERROR_M)
        self._k_model = 2 * HandParams().pad_stiffness
        self._tremor = Tremor(rng, op.tremor_m)
        hole = np.r_[self.holder_xy + rng.normal(0.0, op.aim_error_m * 0.7, 2), 0.0]
        low = MARKER_LENGTH_M / 2 + self._hold_along  # the marker's axis to its lower end, once upright
        # where the marker's axis (not the pads' centre) goes: its lower end 30 mm over the
        # rim, then 30 mm below it (the success check needs 25 mm)
        self._over = hole + [0, 0, HOLDER_DEPTH_M + low + 0.03]
        self._in = hole + [0, 0, HOLDER_DEPTH_M + low - 0.03]
        self._home = seen_aim + np.array([-0.05, 0.0, 0.12])  # the start pose does not depend on the hidden depth
        first = self._pose.command(self._home, self._axis, self._forward, s_open)
        hand.reset(pos=first.wrist_pos, quat=first.wrist_quat, q=first.joints)
        # reach, descend, grip, lift, turn+carry, lower, open, rise
        self._phases = (np.cumsum([0.0, 0.18, 0.08, 0.14, 0.1, 0.2, 0.12, 0.06, 0.12]) * self.duration_s).tolist()
        self._path: list[np.ndarray] | None = None
        self._turns: dict[float, np.ndarray] = {}  # _turn(0) and _turn(1), used most steps

    def felt_marker_axis(self, hand) -> np.ndarray:
        """(3,) m, wrist frame: a point on the marker's axis as the person knows it. With
        touch: midway between the thumb's and the index's load centroids (each pad's
        pressure map over its 8 x 16 taxel grid, placed by the pad's pose, which
        proprioception gives; a cylinder pinched between two pads has its axis midway
        between the two contact lines). Blind, or with a pad unloaded: midway between the
        two pads' centres, where the marker sits at the prior mean depth."""
        from dexvitac_lib.sim.tactile import DEFAULT_GEOMETRY, pad_pressure

        points = []
        for finger in ("thumb", "index"):
            pos, quat = hand.pad_frame(finger)
            load = np.zeros(1) if self.blind else pad_pressure(self.client, hand, hand.pad_link[finger])
            total = float(load.sum())
            xy = (load[..., None] * DEFAULT_GEOMETRY.taxel_xy).sum((0, 1)) / total if total > 0 else np.zeros(2)
            points.append(np.asarray(pos) + quat_to_matrix(quat)[:, :2] @ xy)
        wp, wq = hand.wrist_pose()
        return quat_to_matrix(wq).T @ (0.5 * (points[0] + points[1]) - wp)

    def _turn(self, a: float) -> np.ndarray:
        """Rotation turning the marker's long end down, a = 0..1 of the turn (about the
        pinch axis, through the pinch)."""
        if a in self._turns:
            return self._turns[a]
        ang = a * math.pi / 2
        k = self._axis
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        out = np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K
        if a in (0.0, 1.0):
            self._turns[a] = out
        return out

    def predicted_touch(self, hand) -> np.ndarray:
        return pinch_prediction(hand, self._axis, self._width_seen, self._k_model)

    def command(self, t_s: float, hand, touch: np.ndarray) -> HandCommand:
        touch = self.sense(hand, touch)
        k, a = phase_at(self._phases, t_s)
        if self._path is None:  # the waypoints are fixed by the plan
            lift = self._aim + [0, 0, 0.1]
            self._path = [self._home, self._aim + [0, 0, 0.05], self._aim, self._aim, lift, self._over, self._in,
                          self._in, self._in + [0, 0, 0.08]]
        path = self._path
        where = path[k] + a * (path[k + 1] - path[k])
        turn = 0.0 if k < 4 else (a if k == 4 else 1.0)
        if k == 3 and self.felt_axis is None and t_s >= 0.5 * (self._phases[3] + self._phases[4]):
            self.felt_axis = self.felt_marker_axis(hand)  # holding still, the grip settled
        sq = self._squeeze
        target = 0.0
        if k == 2:
            sq.close()
            if sq.contact_t is not None:
                target = self._grip_n * min(1.0, (t_s - sq.contact_t) / 0.4)
        elif 3 <= k <= 5 and sq.state == "squeezing":
            target = self._grip_n
        elif k >= 6 and sq.state == "squeezing":
            sq.open()
        s = sq.step(t_s, float(touch[0]), float(touch[1]), target)
        if k >= 5 and self.felt_axis is not None:
            # the path is the marker's axis: put the hand where that brings the marker there
            # (the pose puts the pinch centre on ``where``; the wrist's yield along the
            # pinch axis moves the marker too: undo it)
            R = quat_to_matrix(self._pose.command(where, self._axis, self._forward, s,
                                                  extra_rot=self._turn(turn)).wrist_quat)
            where = where - R @ (self.felt_axis - self._pose.family.at(s)[1]) - sq.offset * self._axis
        where = where + sq.offset * self._axis + self._tremor(t_s)
        return self._pose.command(where, self._axis, self._forward, s, extra_rot=self._turn(turn))
