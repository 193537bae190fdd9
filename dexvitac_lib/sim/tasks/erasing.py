"""Whiteboard erasing: wipe an ink stroke off a board with the finger pads, pressing
inside a force band.

Scene: a whiteboard (static box) whose height and tilt are hidden per episode (+-2.5 cm,
+-6 deg about both horizontal axes: more than a monocular fisheye at arm's length
resolves), an ink stroke of ``N_INK`` dots along the board's x axis (visual only).

Each physics step the contacts of the board with anything else are collected; while the
board's total contact normal force (low-passed) is inside the hidden band
``[f_lo, f_hi]``, every ink dot within ``ERASE_RADIUS_M`` of a contact point is erased. A
force above the band for more than ``OVERPRESS_S`` in total fails the episode (pressed too
hard); too light erases nothing. Success = coverage >= ``COVERAGE_REQUIRED`` and never
over-pressed. "Pressure" is this total normal force in N over the pads in contact.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import pybullet as p

from dexvitac_lib.io.streams import FINGERS
from dexvitac_lib.bodies.human_hand import HandParams
from dexvitac_lib.sim.tasks.base import (CAMERA_POSITION_ERROR_M, CAMERA_TILT_ERROR_RAD, TABLE_TOP_Z, ForceRegulator, HandCommand, LowPass, Task, Tremor, make_box, matrix_to_quat, min_jerk, pad_corners, quat_from_euler, quat_to_matrix)

BOARD_HALF = (0.16, 0.11, 0.01)  # m
N_INK = 24
STROKE_HALF_M = 0.075            # the stroke runs +-7.5 cm along the board's x
ERASE_RADIUS_M = 0.012
COVERAGE_REQUIRED = 0.9
OVERPRESS_S = 0.2
_WOBBLE_IN_CONTACT = 0.15  # fraction of the wrist wobble along the vertical left while pressing
FINGER_PRESS_N_M = HandParams().pad_stiffness
"""Force per metre a finger's pad gives when pressed into the board at its lowest corner
(N/m): the tipped pad touches at one edge, one manifold point of the pad's contact
stiffness (a touch episode measured a median force / depth of 5.9 kN/m); the blind
demonstrator's model of a press."""
_PAD_CORNERS = [np.array([sx * 0.0083, sy * 0.0042, 0.0]) for sx in (-1, 1) for sy in (-1, 1)]


class Erasing(Task):
    """Erase the stroke with the contact force inside the hidden band."""

    name = "erasing"
    default_duration_s = 14.0  # paper, Fig. 7
    scene_attributes = ("board_xy", "board_yaw", "ink_local")
    invisible = {"f_lo_n": (1.0, 1.6), "f_hi_n": (7.0, 9.0)}  # hidden, (low, high) of a uniform draw
    seen = {"board_height_m": (0.035, 0.085), "board_roll_rad": (-0.1, 0.1), "board_pitch_rad": (-0.1, 0.1)}
    """Hidden but seen, to the camera's precision (``CAMERA_*_ERROR``)."""

    def __init__(self, rng: np.random.Generator, **kw: Any):
        super().__init__(rng, **kw)
        ranges = {**self.seen, **self.invisible}
        self.hidden = {key: float(rng.uniform(*ranges[key]))
                       for key in ("board_height_m", "board_roll_rad", "board_pitch_rad", "f_lo_n", "f_hi_n")}
        self.board_xy = np.array([0.32 + rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02)])
        self.board_yaw = float(rng.uniform(-0.15, 0.15))
        # the stroke: gentle wave across the board, in board coordinates (x, y)
        xs = np.linspace(-STROKE_HALF_M, STROKE_HALF_M, N_INK)
        amp, ph = rng.uniform(0.0, 0.015), rng.uniform(0, 2 * np.pi)
        self.ink_local = np.stack([xs, amp * np.sin(xs / STROKE_HALF_M * np.pi + ph)], axis=1)
        self.erased = np.zeros(N_INK, bool)
        self.overpress_s = 0.0
        self.force_n = 0.0
        self.peak_n = 0.0
        self.contact_s = 0.0
        self._filter = LowPass()
        self._dt = 1e-3

    # ------------------------------------------------------------------ scene
    def build_scene(self, client: int) -> None:
        h = self.hidden
        self.board_quat = quat_from_euler(h["board_roll_rad"], h["board_pitch_rad"], self.board_yaw)
        R = quat_to_matrix(self.board_quat)
        self.board_normal = R[:, 2]
        top_centre = np.array([self.board_xy[0], self.board_xy[1], TABLE_TOP_Z + h["board_height_m"]])
        self.board_pos = top_centre - R[:, 2] * BOARD_HALF[2]
        self.board = make_box(client, BOARD_HALF, self.board_pos, self.board_quat, rgba=(0.95, 0.95, 0.95, 1),
                              friction=0.25)
        # a stand under the board (visual only: the board itself is static)
        make_box(client, (0.03, 0.03, h["board_height_m"] / 2 - 0.01),
                 (self.board_xy[0], self.board_xy[1], TABLE_TOP_Z + h["board_height_m"] / 2 - 0.01),
                 rgba=(0.4, 0.4, 0.45, 1), collide=False)
        self.ink_world = top_centre + self.ink_local @ R[:, :2].T
        self._ink_bodies = [make_box(client, (0.006, 0.006, 0.0005), pt + R[:, 2] * 0.0005, self.board_quat,
                                     rgba=(0.1, 0.15, 0.6, 1), collide=False) for pt in self.ink_world]
        self.top_centre = top_centre
        self._dt = float(p.getPhysicsEngineParameters(physicsClientId=client)["fixedTimeStep"])
        self._filter = LowPass(dt_s=self._dt)

    # ------------------------------------------------------------------ check
    def on_step(self, client: int, t_s: float) -> None:
        pts = p.getContactPoints(bodyA=self.board, physicsClientId=client)
        pts = [c for c in pts if c[2] != self.table and c[9] > 0.0]
        f = self._filter(sum(c[9] for c in pts))
        self.force_n = f
        self.peak_n = max(self.peak_n, f)
        if not pts:
            return
        self.contact_s += self._dt
        h = self.hidden
        if f > h["f_hi_n"]:
            self.overpress_s += self._dt
        elif f >= h["f_lo_n"]:
            where = np.array([c[5] for c in pts])
            d2 = ((self.ink_world[:, None, :] - where[None, :, :]) ** 2).sum(-1).min(axis=1)
            newly = (d2 < ERASE_RADIUS_M ** 2) & ~self.erased
            for i in np.nonzero(newly)[0]:
                p.changeVisualShape(self._ink_bodies[i], -1, rgbaColor=[0.95, 0.95, 0.95, 1],
                                    physicsClientId=client)
            self.erased |= newly

    @property
    def coverage(self) -> float:
        return float(self.erased.mean())

    def outcome(self) -> tuple[bool, str]:
        h = self.hidden
        if self.overpress_s > OVERPRESS_S:
            return False, (f"pressed too hard: {self.overpress_s:.2f} s above {h['f_hi_n']:.2f} N "
                           f"(peak {self.peak_n:.2f} N), coverage {self.coverage:.0%}")
        if self.coverage < COVERAGE_REQUIRED:
            return False, (f"not erased: coverage {self.coverage:.0%} < {COVERAGE_REQUIRED:.0%} "
                           f"(contact {self.contact_s:.2f} s, band [{h['f_lo_n']:.2f}, {h['f_hi_n']:.2f}] N)")
        return True, f"erased {self.coverage:.0%} (peak {self.peak_n:.2f} N)"

    # ------------------------------------------------------------------ demonstrator
    def plan(self, hand) -> None:
        """The person: fingers nearly straight, pads down, come down over the stroke's
        start until the board is felt (its height is not known from sight), then wipe
        along the stroke and back twice, keeping the felt force near a habitual target
        by raising or lowering the hand and rolling it towards the lighter side (which
        follows the unknown height and tilt); ink still seen is wiped again, then lift."""
        rng, op = self.rng, self.operator
        q = np.zeros(20)
        for j in range(4):  # the four fingers nearly straight
            q[4 + 4 * j + 1], q[4 + 4 * j + 2], q[4 + 4 * j + 3] = 0.1, 0.1, 0.05
        q[0:4] = (-0.6, 0.0, -0.3, -0.3)  # thumb lifted back, clear of the board
        self._q = q
        # wrist orientation: fingers along the stroke and tipped down 20 deg (so the
        # fingertip pads, not the palm, touch), back of the hand up; the four fingertips
        # then lie in a row across the stroke
        yaw = self.board_yaw
        tip = np.radians(20.0)
        fwd = np.array([np.cos(yaw) * np.cos(tip), np.sin(yaw) * np.cos(tip), -np.sin(tip)])

        def frame(a, f):
            b = f - (f @ a) * a
            b /= np.linalg.norm(b)
            return np.column_stack([a, b, np.cross(a, b)])

        R = frame(fwd, np.array([0, 0, 1.0])) @ frame(np.array([1.0, 0, 0]), np.array([0, 0, 1.0])).T
        fingers = ("index", "middle", "ring", "little")
        for _ in range(4):  # flex each finger so that all four pads reach the same height
            hand.reset(q=q)
            wp, wq = hand.wrist_pose()
            inv = p.invertTransform(wp.tolist(), wq.tolist())
            frames = [p.multiplyTransforms(inv[0], inv[1], *[v.tolist() for v in hand.pad_frame(f)]) for f in fingers]
            pads_w = np.array([fr[0] for fr in frames])
            # the lowest corner of each pad (a tilted pad touches with its edge)
            z = np.array([min((np.asarray(pos) + quat_to_matrix(orn) @ c) @ R[2] for c in _PAD_CORNERS)
                          for pos, orn in frames])
            q[5::4] = np.clip(q[5::4] + (z - z.min()) / 0.09, -0.3, 1.2)  # higher pads flex down
        mid_w = pads_w.mean(axis=0)
        self._R, self._quat, self._mid = R, matrix_to_quat(R), mid_w
        self._roll_axis = fwd
        self._roll = 0.0
        seen = self.ink_world[:, :2] + rng.normal(0.0, op.aim_error_m, 2)
        self._path = seen
        self._z_guess = TABLE_TOP_Z + 0.06 + 0.04  # a nominal board height plus a safe margin
        self._target_n = 2.8 * op.force_scale * (1.0 + rng.normal(0.0, op.force_noise))
        self._reg = ForceRegulator(0.006, 0.08, delay_s=0.04, rate_limit_per_s=0.05)
        self._z_contact: float | None = None
        self._t_contact: float | None = None
        self._tremor = Tremor(rng, op.tremor_m)
        # blind: the board's plane as the camera shows it (height and tilt with the
        # camera's errors), which a press into it by depth d answers with k d per finger
        v = self.vision_rng
        h = self.hidden
        self._plane_point = self.top_centre + [0.0, 0.0, v.normal(0.0, CAMERA_POSITION_ERROR_M)]
        seen_quat = quat_from_euler(h["board_roll_rad"] + v.normal(0.0, CAMERA_TILT_ERROR_RAD),
                                    h["board_pitch_rad"] + v.normal(0.0, CAMERA_TILT_ERROR_RAD), self.board_yaw)
        self._plane_normal = quat_to_matrix(seen_quat)[:, 2]
        self._home = np.r_[seen[0], self._z_guess + 0.06]
        first = self._at(self._home)
        hand.reset(pos=first.wrist_pos, quat=first.wrist_quat, q=q)
        self._t_reach = 0.15 * self.duration_s
        self._t_wipe_end = 0.85 * self.duration_s
        self._lift_s = 0.1 * self.duration_s
        # the person goes on wiping while ink is left, up to ~25 % over the usual time
        self._t_give_up = 1.15 * self.duration_s
        self._leg: tuple[float, float, float, float] | None = None
        self._t_lift: float | None = None
        self._last = self._home

    def _at(self, pads_target: np.ndarray) -> HandCommand:
        k = self._roll_axis
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = (np.eye(3) + np.sin(self._roll) * K + (1 - np.cos(self._roll)) * K @ K) @ self._R
        return HandCommand(pads_target - R @ self._mid, matrix_to_quat(R), self._q)

    def predicted_touch(self, hand) -> np.ndarray:
        out = np.zeros(len(FINGERS))
        for i, f in enumerate(FINGERS[1:], start=1):
            depth = float(((self._plane_point - pad_corners(hand, f)) @ self._plane_normal).max())
            out[i] = FINGER_PRESS_N_M * max(depth, 0.0)
        return out

    def command(self, t_s: float, hand, touch: np.ndarray) -> HandCommand:
        touch = self.sense(hand, touch)
        felt = float(touch[1:].sum())
        start = np.r_[self._path[0], self._z_guess]
        if t_s < self._t_reach:
            where = self._home + min_jerk(t_s / self._t_reach) * (start - self._home)
        elif self._z_contact is None:
            where = start - [0, 0, 0.02 * (t_s - self._t_reach)]  # feel for the board
            if felt > 0.4:
                self._z_contact, self._t_contact = float(where[2]), t_s
        if self._z_contact is not None:
            if self._t_lift is None:
                k = self._leg_position(t_s)
                i = int(min(k, len(self._path) - 2))
                xy = self._path[i] + (k - i) * (self._path[i + 1] - self._path[i])
                dz = -self._reg.step(self._target_n, felt, 1e-3)
                # roll the hand towards the side that feels less (the board's tilt)
                imbalance = float(touch[1] + touch[2] - touch[3] - touch[4])
                self._roll = float(np.clip(self._roll + 0.08 * imbalance * 1e-3, -0.3, 0.3))
                where = np.r_[xy, self._z_contact + dz]
                self._last = where
            else:
                lift = min_jerk((t_s - self._t_lift) / self._lift_s)
                where = self._last + [0, 0, 0.08 * lift]
        wobble = self._tremor(t_s)
        if self._z_contact is not None and self._t_lift is None:
            # pressing on the board, the arm holds the force, not a height: the wobble
            # along the normal is taken up by the arm's compliance (a rigid 1 mm wobble
            # against the pads' ~2 kN/m would swing the force by +-2 N)
            wobble = wobble * [1.0, 1.0, _WOBBLE_IN_CONTACT]
        return self._at(where + wobble)

    def _leg_position(self, t_s: float) -> float:
        """Where along the stroke (ink dot index, fractional) the wipe is: four planned
        legs (along and back, twice), then - while ink is still seen and time allows -
        extra legs out to the farthest dot left, then lift off."""
        n = len(self._path) - 1
        if self._leg is None:
            speed = 4 * n / max(self._t_wipe_end - self._t_contact - 0.3, 1.0)  # dots per second
            self._speed = speed
            self._leg = (self._t_contact + 0.3, 0.0, float(n), n / speed)
            self._legs_done = 0
        t0, a, b, dur = self._leg
        if t_s >= t0 + dur:
            self._legs_done += 1
            left = np.nonzero(~self.erased)[0]
            if self._legs_done < 4:
                nxt = 0.0 if b > a else float(n)
            elif left.size and t_s + abs(b - left).max() / self._speed < self._t_give_up:
                nxt = float(left[np.argmax(abs(b - left))])
            else:
                self._t_lift = t_s
                return b
            self._leg = (t_s, b, nxt, max(abs(nxt - b) / self._speed, 0.2))
            t0, a, b, dur = self._leg
        return a + min_jerk((t_s - t0) / dur) * (b - a)

    def done(self, t_s: float) -> bool:
        if getattr(self, "_t_lift", None) is not None:
            return t_s >= self._t_lift + self._lift_s
        if hasattr(self, "_t_give_up"):
            return t_s >= self._t_give_up + self._lift_s
        return super().done(t_s)
