"""Pipetting: squeeze a pipette's rubber bulb between thumb and index inside a force window.

Scene: a pipette stands in a rack above a beaker; its bulb is two jaw plates on
prismatic joints, each pushed outwards by a spring (the rubber's elasticity, applied as a
joint force every step) and stopped at rest and at full compression. Squeezing the jaws
by ``x`` needs ``k x`` newtons.

Hidden per episode: the bulb's stiffness ``k`` (so the finger travel a given force needs
varies ~3x; the travel is a few millimetres and the fingers hide it), the window
``[f_lo, f_hi]`` and the hold time. Liquid is drawn once the squeeze force (the spring
force, low-passed like every force check) has stayed inside the window for the hold time;
a squeeze above ``f_hi`` at any time spills. Success = drawn and never spilled.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import pybullet as p

from dexvitac_lib.bodies.human_hand import HandParams
from dexvitac_lib.sim.tasks.base import (CAMERA_SIZE_ERROR_M, TABLE_TOP_Z, HandCommand, LowPass, PinchFamily, PinchPose, Squeeze, Task, Tremor, make_box, min_jerk, pinch_prediction, quat_from_euler, series)

BULB_WIDTH_M = 0.024       # rest distance between the jaw plates' centres
JAW_HALF = (0.009, 0.003, 0.011)  # jaw plate half extents (x along, y thickness, z height)
JAW_MASS_KG = 0.02
JAW_TRAVEL_M = 0.009       # full compression per jaw
STOP_STIFFNESS_N_M = 8000.0
JAW_DAMPING_N_S_M = 3.0
BULB_HEIGHT_M = 0.16       # bulb centre above the table
STIFFNESS_RANGE_N_M = (450.0, 1400.0)
"""Per-jaw stiffness range, N/m (uniform): 2-4.5 N over 1.5-9 mm, a soft pipette bulb."""
SQUEEZE_GAIN_M_PER_N_S = 0.008
"""How fast the person's closure creeps per newton of felt shortfall. Closing the pads by
u compresses each jaw by u/2, so the stiffest bulb (1400 N/m a jaw, in series with the
pads) answers ~650 N/m of closure; with the reaction delay (80 ms) and the finger's lag
(~20 ms) a loop with a 60 deg phase margin (a squeeze that settles without overshooting
the window) crosses over at <= 0.52 rad / 0.1 s = 5.2 rad/s: gain <= 5.2 / 650 m/(N s).
The softest bulb (~220 N/m of closure) then settles with a ~0.6 s time constant."""
ANCHOR_S = 0.2
"""How long the grip takes to steady the hand after contact (s): about the squeeze's
first rise to a holding force (see ``Pipetting._steadied``)."""
PAD_PRESS_STIFFNESS_N_M = 4 * HandParams().pad_stiffness
"""A fingertip pad pressed flat on a jaw plate: four manifold points of the pad's contact
stiffness each (N/m)."""


class Pipetting(Task):
    """Squeeze the bulb within the hidden force window for the hidden hold time."""

    name = "pipetting"
    default_duration_s = 12.5  # paper, Fig. 7
    scene_attributes = ("bulb_pos", "bulb_quat")
    # hidden, (low, high) of a uniform draw; none of it shows: rubber looks alike, the
    # window and the hold are the liquid's
    invisible = {
        "stiffness_n_m": STIFFNESS_RANGE_N_M,
        "f_lo_n": (1.6, 2.2),
        "f_hi_n": (4.0, 4.8),
        "hold_s": (0.6, 0.9),
    }

    def __init__(self, rng: np.random.Generator, **kw: Any):
        super().__init__(rng, **kw)
        # Bulb stiffness per jaw: 2-4.5 N over 1.5-9 mm, a soft pipette bulb.
        self.hidden = {key: float(rng.uniform(*self.invisible[key]))
                       for key in ("stiffness_n_m", "f_lo_n", "f_hi_n", "hold_s")}
        yaw = float(rng.uniform(-0.25, 0.25))
        self.bulb_pos = np.array([0.30 + rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02),
                                  TABLE_TOP_Z + BULB_HEIGHT_M])
        self.bulb_quat = quat_from_euler(0.0, 0.0, yaw)
        self.bulb: int | None = None
        # statistics
        self._filter = LowPass()
        self.force_n = 0.0
        self.peak_n = 0.0
        self.in_window_s = 0.0
        self.best_hold_s = 0.0
        self.drawn_at_s: float | None = None
        self.spilled_at_s: float | None = None
        self._dt = 1e-3

    # ------------------------------------------------------------------ scene
    def build_scene(self, client: int) -> None:
        jaw_col = p.createCollisionShape(p.GEOM_BOX, halfExtents=JAW_HALF, physicsClientId=client)
        jaw_vis = p.createVisualShape(p.GEOM_BOX, halfExtents=JAW_HALF, rgbaColor=[0.75, 0.15, 0.12, 1],
                                      physicsClientId=client)
        core_vis = p.createVisualShape(p.GEOM_SPHERE, radius=BULB_WIDTH_M / 2, rgbaColor=[0.8, 0.2, 0.15, 1],
                                       physicsClientId=client)
        half = BULB_WIDTH_M / 2
        self.bulb = p.createMultiBody(
            0.0, -1, core_vis, self.bulb_pos.tolist(), self.bulb_quat.tolist(),
            linkMasses=[JAW_MASS_KG] * 2, linkCollisionShapeIndices=[jaw_col] * 2,
            linkVisualShapeIndices=[jaw_vis] * 2, linkPositions=[[0, half, 0], [0, -half, 0]],
            linkOrientations=[[0, 0, 0, 1]] * 2, linkInertialFramePositions=[[0, 0, 0]] * 2,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * 2, linkParentIndices=[0, 0],
            linkJointTypes=[p.JOINT_PRISMATIC] * 2, linkJointAxis=[[0, -1, 0], [0, 1, 0]],
            physicsClientId=client)
        for j in (0, 1):
            p.changeDynamics(self.bulb, j, lateralFriction=1.2, linearDamping=0.0, angularDamping=0.0,
                             jointDamping=0.0, physicsClientId=client)
        # free the joints from PyBullet's default velocity motors: only the spring acts
        p.setJointMotorControlArray(self.bulb, [0, 1], p.VELOCITY_CONTROL, forces=[0.0, 0.0],
                                    physicsClientId=client)
        # pipette barrel (glass), its liquid column and the beaker: visual only
        top = self.bulb_pos[2] - half
        barrel_len = top - TABLE_TOP_Z - 0.02
        self._liquid = make_box(client, (0.002, 0.002, barrel_len / 2),
                                (self.bulb_pos[0], self.bulb_pos[1], TABLE_TOP_Z + 0.02 + barrel_len / 2),
                                rgba=(0.85, 0.9, 0.95, 1), collide=False)
        make_box(client, (0.03, 0.03, 0.025), (self.bulb_pos[0], self.bulb_pos[1], TABLE_TOP_Z + 0.025),
                 rgba=(0.3, 0.5, 0.9, 1))
        self._dt = float(p.getPhysicsEngineParameters(physicsClientId=client)["fixedTimeStep"])
        self._filter = LowPass(dt_s=self._dt)

    # ------------------------------------------------------------------ physics + check
    def jaw_axis_world(self) -> np.ndarray:
        """Unit vector from jaw 1 to jaw 0 (the squeeze axis), world frame."""
        R = np.asarray(p.getMatrixFromQuaternion(self.bulb_quat.tolist())).reshape(3, 3)
        return R[:, 1]

    def jaw_positions(self) -> np.ndarray:
        """(2,) inward jaw displacements (m)."""
        s = p.getJointStates(self.bulb, [0, 1], physicsClientId=self.client)
        return np.array([s[0][0], s[1][0]])

    def on_step(self, client: int, t_s: float) -> None:
        k = self.hidden["stiffness_n_m"]
        (x0, v0, _, _), (x1, v1, _, _) = p.getJointStates(self.bulb, [0, 1], physicsClientId=client)
        forces = [self._spring(k, x0, v0), self._spring(k, x1, v1)]
        p.setJointMotorControlArray(self.bulb, [0, 1], p.TORQUE_CONTROL, forces=forces, physicsClientId=client)
        # squeeze force = the rubber's reaction, mean of the two sides
        f = self._filter(0.5 * k * (max(x0, 0.0) + max(x1, 0.0)))
        self.force_n = f
        self.peak_n = max(self.peak_n, f)
        h = self.hidden
        if f > h["f_hi_n"] and self.spilled_at_s is None:
            self.spilled_at_s = t_s
        if h["f_lo_n"] <= f <= h["f_hi_n"]:
            self.in_window_s += self._dt
            self.best_hold_s = max(self.best_hold_s, self.in_window_s)
            if self.in_window_s >= h["hold_s"] and self.drawn_at_s is None and self.spilled_at_s is None:
                self.drawn_at_s = t_s
                p.changeVisualShape(self._liquid, -1, rgbaColor=[0.2, 0.4, 0.95, 1], physicsClientId=client)
        else:
            self.in_window_s = 0.0

    @staticmethod
    def _spring(k: float, x: float, v: float) -> float:
        """Joint force (N, along the inward axis) of the rubber plus its end stops."""
        f = -k * x - JAW_DAMPING_N_S_M * v
        if x < 0.0:
            f -= STOP_STIFFNESS_N_M * x
        elif x > JAW_TRAVEL_M:
            f -= STOP_STIFFNESS_N_M * (x - JAW_TRAVEL_M)
        return f

    def outcome(self) -> tuple[bool, str]:
        h = self.hidden
        if self.spilled_at_s is not None:
            return False, (f"spilled: squeeze reached {self.peak_n:.2f} N > {h['f_hi_n']:.2f} N "
                           f"at t={self.spilled_at_s:.2f} s")
        if self.drawn_at_s is None:
            return False, (f"nothing drawn: best hold {self.best_hold_s:.2f} s of {h['hold_s']:.2f} s in "
                           f"[{h['f_lo_n']:.2f}, {h['f_hi_n']:.2f}] N (peak {self.peak_n:.2f} N)")
        return True, f"drew liquid at t={self.drawn_at_s:.2f} s (peak {self.peak_n:.2f} N)"

    # ------------------------------------------------------------------ demonstrator
    def plan(self, hand) -> None:
        """The person: reach the bulb from behind and above, pinch it between thumb and
        index, squeeze to a habitual force (felt, not seen), hold until the liquid is
        seen rising in the barrel (squeezing a little harder if it does not), let go and
        withdraw."""
        rng, op, T = self.rng, self.operator, self.duration_s
        # the narrow family: the default one (facing pads first) cannot close this hand's
        # pads below 29 mm between their centres (22 mm at the corners), about the rest
        # width of the bulb (30 mm), so the squeeze ran out of closure after 2-3 mm of
        # jaw travel; the narrow one reaches every separation down to 5 mm with the pads
        # within 18 deg of facing, as a person's pinch closes fully
        self._pose = PinchPose(PinchFamily.for_hand(hand, ("index",), narrow=True))
        self._axis = -self.jaw_axis_world()
        self._forward = np.array([0.35, 0.0, -1.0])  # fingers down onto the bulb
        outer = BULB_WIDTH_M + 2 * JAW_HALF[1]
        s_open = outer + 0.02 * (1.0 + op.aperture) * rng.uniform(0.8, 1.2)
        self._squeeze = Squeeze(s_open, close_speed_m_s=0.015 * op.speed, gain_m_per_n_s=SQUEEZE_GAIN_M_PER_N_S,
                                rate_m_s=0.03, max_squeeze_m=0.05)
        # the remembered squeeze ("gently, about 3 N") with the person's own bias
        self._target_n = 3.1 * op.force_scale * (1.0 + rng.normal(0.0, op.force_noise))
        self._ramp_s = rng.uniform(0.5, 0.9) / op.speed
        self._hold_s = rng.uniform(2.5, 3.5)  # patience before giving up
        self._aim = self.bulb_pos + rng.normal(0.0, op.aim_error_m, 3) * [1.0, 0.5, 1.0]
        self._start = self._aim + np.array([-0.04, 0.0, 0.12]) + rng.normal(0, 0.01, 3)
        self._t_reach = 0.22 * T
        self._t_release: float | None = None
        self._tremor = Tremor(rng, op.tremor_m)
        # blind: the bulb's width as the camera shows it, and the rubber at its mean stiffness
        self._width_seen = outer + self.vision_rng.normal(0.0, CAMERA_SIZE_ERROR_M)
        self._k_model = series(0.5 * sum(STIFFNESS_RANGE_N_M), PAD_PRESS_STIFFNESS_N_M)
        self._init_cmd = self._pose.command(self._start, self._axis, self._forward, s_open)
        hand.reset(pos=self._init_cmd.wrist_pos, quat=self._init_cmd.wrist_quat, q=self._init_cmd.joints)

    def predicted_touch(self, hand) -> np.ndarray:
        return pinch_prediction(hand, self._axis, self._width_seen, self._k_model)

    def command(self, t_s: float, hand, touch: np.ndarray) -> HandCommand:
        touch = self.sense(hand, touch)
        sq, T = self._squeeze, self.duration_s
        target_n = 0.0
        if t_s < self._t_reach:  # over the bulb, then straight down beside its jaws
            above = self._aim + np.array([0.0, 0.0, 0.045])
            t_over = 0.65 * self._t_reach
            if t_s < t_over:
                where = self._start + min_jerk(t_s / t_over) * (above - self._start)
            else:
                where = above + min_jerk((t_s - t_over) / (self._t_reach - t_over)) * (self._aim - above)
        else:
            where = self._aim
            if sq.state == "open" and self._t_release is None:
                sq.close()
            if sq.state == "squeezing":
                held = t_s - sq.contact_t
                target_n = self._target_n * min(1.0, held / self._ramp_s)
                # the person watches the barrel: no liquid rising a while after reaching
                # the habitual force -> squeeze a little harder; liquid drawn -> let go soon
                waiting = held - self._ramp_s - 0.8
                if self.drawn_at_s is None and waiting > 0:
                    target_n += 0.4 * waiting
                seen_drawn = self.drawn_at_s is not None and t_s > self.drawn_at_s + 0.3
                if held > self._ramp_s + 0.3 and (seen_drawn or held > self._ramp_s + self._hold_s):
                    sq.open()
                    self._t_release = t_s
            if self._t_release is not None and sq.state == "open":
                back = min(1.0, (t_s - self._t_release) / max(T - self._t_release - 0.3, 0.3))
                where = self._aim + min_jerk(back) * (self._start - self._aim)
        s = sq.step(t_s, float(touch[0]), float(touch[1]), target_n)
        where = where + sq.offset * self._axis + self._steadied(t_s, self._tremor(t_s))
        return self._pose.command(where, self._axis, self._forward, s)

    def _steadied(self, t_s: float, wobble: np.ndarray) -> np.ndarray:
        """The wrist's wobble while the fingers pinch the bulb: across the squeeze axis it
        fades out over ``ANCHOR_S`` after contact and back in over ``ANCHOR_S`` after
        letting go; along the axis it stays (the relaxed wrist's centring takes it up).
        A pinch of a fixed object anchors the hand: the arm's slow drift (its endpoint
        stiffness is a few hundred N/m) is held by the grip's friction (mu x squeeze, a
        few N), whereas the simulated wrist is a stiff position source that would drag
        the stuck pads across the jaws and, through the fingers' joints, load and unload
        the bulb (measured on seed 16, a brisk operator: at a nearly steady closure the
        squeeze swung between 2.0 and 5.4 N and spilled; without the cross-axis wobble it
        settled at 3.1 N; along the axis alone it did not matter)."""
        sq = self._squeeze
        if sq.state == "squeezing":
            w = max(0.0, 1.0 - (t_s - sq.contact_t) / ANCHOR_S)
        elif self._t_release is not None:
            w = min(1.0, (t_s - self._t_release) / ANCHOR_S)
        else:
            w = 1.0
        along = (wobble @ self._axis) * self._axis
        return along + w * (wobble - along)
