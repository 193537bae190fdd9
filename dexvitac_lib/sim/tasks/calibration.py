"""The rig-latency calibration routine: fingertip taps and sharp wrist stops on the table.

Not one of the paper's tasks and not training data: a short prompted routine the
operator performs once per rig and session so that every stream sees sharp events at
known common instants (:mod:`dexvitac_lib.process.calibration` estimates the latencies from it):

The routine repeats a cycle (``cycles`` times, ~4.8 s each at the defaults):

1. **Wrist stops** (``stops_per_cycle``) - the flat hand moves down onto the mat at a
   steady speed and is stopped by it: a force onset on the pads, the T265's position
   stops, the wrist camera's image stops moving.
2. **Taps** - with the hand held still above the mat, each long finger (index, middle,
   ring, little) in turn flexes at its knuckle at a steady speed until the table stops
   its fingertip, presses briefly and lifts again: one instant for the tactile pad
   (force onset) and the glove (the knuckle's flexion stops).

The hand is pitched fingertips-down (the pads lead) and the thumb is tucked across the
palm so that only the four long fingers' pads meet the table. The mat is a high-contrast
checkerboard (as a camera calibration target is) so the fisheye sees motion.

``outcome`` reports whether every tap and stop touched the table (a routine that missed
some is still usable if enough events remain; the estimator decides).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.bodies.human_hand import HUMAN_JOINTS
from dexvitac_lib.sim.tasks.base import TABLE_TOP_Z, HandCommand, Task, make_box, quat_from_euler

TAP_FINGERS = ("index", "middle", "ring", "little")
_FINGER_INDEX = {"thumb": 0, "index": 1, "middle": 2, "ring": 3, "little": 4}
_MCP = {f: HUMAN_JOINTS.index(f"{f}_mcp_flex") for f in TAP_FINGERS}
_PIP = {f: HUMAN_JOINTS.index(f"{f}_pip") for f in TAP_FINGERS}
PITCH_RAD = 0.3
"""Hand pitched 17 deg fingertips-down: the long fingers' pads are the lowest points."""
THUMB_TUCK_RAD = (0.0, 0.8, 0.5, 0.3)
"""Thumb CMC abduction, CMC flexion, MCP, IP: across the palm, clear of the table."""
FELT_N = 0.3
"""Felt force at which the person notices the touch (N; fingertip touch thresholds are
well below 0.1 N, a tap is noticed as it lands)."""
TAP_PRESS_RAD = 0.01
"""After a fingertip lands the finger presses lightly on: 0.6 deg past where the table
stopped it (a couple of newtons; the finger itself stops where the table stops it)."""
REST_PRESS_M = 0.0005
"""After landing the arm rests the hand on the mat: wrist target 0.5 mm below where it
landed (the pads take a couple of newtons and the hand stops where it landed)."""
MAT_SQUARES = 8
MAT_SQUARE_M = 0.03
"""An 8 x 8 checkerboard of 3 cm squares (24 cm), as printed camera calibration targets are."""
MAT_CENTRE_XY = (0.3, 0.0)


class Calibration(Task):
    """Wrist stops and fingertip taps on a checkerboard mat (see the module doc).

    Args:
        rng, operator, nominal_duration_s: as :class:`~.base.Task` (the duration is
            derived from the routine and only caps it).
        cycles: repetitions of the routine's cycle: ``stops_per_cycle`` wrist stops, then
            one tap of each long finger (index, middle, ring, little). A recording cut
            before the first tap (``run_episode(duration_s=...)``) has no taps.
        stops_per_cycle: wrist stops per cycle.

    The defaults (10 cycles of 2 stops and 4 taps: 20 wrist stops and 40 taps, ~50 s) are
    set by the estimator's per-landing uncertainty. A tap's knee from the glove's 0.4 deg
    noise at 120 Hz is uncertain by ~2.5-3 ms and its tactile onset by ~1-2 ms (spreads
    per tap measured on rigs 11-25), so the median of n taps errs by ~1.25 x 3.3 / sqrt(n)
    ms: with the earlier 16 taps ~1 ms rms over rigs 11-20, so some rig beyond 2 ms; 40
    taps bring it to ~0.65 ms, 2 ms at ~3 sigma. The wrist stops' pose and camera knees
    are sharper: 12 stops already gave them <= 1.7 ms, 20 keep that margin.
    """

    name = "calibration"
    default_duration_s = 50.0

    def __init__(self, rng: np.random.Generator, *, cycles: int = 10, stops_per_cycle: int = 2, **kw: Any):
        super().__init__(rng, **kw)
        if not (1 <= cycles <= 25 and 0 <= stops_per_cycle <= 5):
            raise ConfigError(f"calibration: cycles must be 1-25 and stops_per_cycle 0-5, got {cycles}, {stops_per_cycle}")
        op = self.operator
        # A person's tap: the fingertip lands at ~0.2-0.3 m/s (MCP at ~2.5-3.5 rad/s x a
        # 9 cm finger), rests ~0.1-0.2 s, lifts; a tapping rhythm of ~1.5-2 taps/s.
        self.tap_speed = float(rng.uniform(2.5, 3.5) * op.speed)  # rad/s at the MCP
        self.tap_hold_s = float(rng.uniform(0.1, 0.18))
        self.tap_period_s = float(0.6 / op.speed)
        # The hand comes down at ~0.15-0.25 m/s from ~4 cm and rests ~0.3 s on the mat.
        self.stop_speed = float(rng.uniform(0.15, 0.25) * op.speed)
        self.stop_drop_m = 0.04
        self.stop_hold_s = 0.3
        self.stop_period_s = float(1.2 / op.speed)
        self.settle_s = 0.5
        # the schedule: (kind, finger, start s, end s)
        self.segments: list[tuple[str, str, float, float]] = []
        t = self.settle_s
        for _ in range(int(cycles)):
            for _ in range(int(stops_per_cycle)):
                self.segments.append(("stop", "", t, t + self.stop_period_s))
                t += self.stop_period_s
            for f in TAP_FINGERS:
                self.segments.append(("tap", f, t, t + self.tap_period_s))
                t += self.tap_period_s
        self.duration_s = t + 0.3
        self.hidden = {"segments": [[k, f, round(a, 4)] for k, f, a, _ in self.segments],
                       "tap_speed_rad_s": self.tap_speed, "stop_speed_m_s": self.stop_speed}
        self.landed = [False] * len(self.segments)
        self._t_last = 0.0

    # ------------------------------------------------------------------ scene
    def build_scene(self, client: int) -> None:
        """A checkerboard mat (visual only, on the table top) in front of the hand."""
        n, a = MAT_SQUARES, MAT_SQUARE_M
        for i in range(n):
            for j in range(n):
                shade = 0.95 if (i + j) % 2 else 0.08
                make_box(client, (a / 2, a / 2, 0.0005),
                         (MAT_CENTRE_XY[0] + (i - (n - 1) / 2) * a, MAT_CENTRE_XY[1] + (j - (n - 1) / 2) * a,
                          TABLE_TOP_Z + 0.0005), rgba=(shade, shade, shade, 1.0), collide=False)

    # ------------------------------------------------------------------ demonstrator
    def plan(self, hand) -> None:
        """Place the hand: pitched, thumb tucked, the lowest pad ``clear`` above the mat."""
        self._quat = quat_from_euler(0.0, PITCH_RAD, 0.0)
        self._q0 = np.zeros(20)
        self._q0[:4] = THUMB_TUCK_RAD
        hand.reset(pos=(0.2, 0.0, 0.3), quat=self._quat, q=self._q0)
        lowest = min(hand.pad_frame(f)[0][2] for f in TAP_FINGERS)
        # fingertips 25 mm above the mat while tapping: a tap travels ~20-35 deg at the
        # knuckle, long enough that the finger lands at a steady speed
        self.clear_m = 0.025
        self._rest = np.array([0.2, 0.0, 0.3 - (lowest - TABLE_TOP_Z) + self.clear_m])
        hand.reset(pos=self._rest, quat=self._quat, q=self._q0)
        self._state: dict[str, Any] = {"i": -1, "phase": "idle", "t": 0.0, "angle": 0.0}
        self._z = float(self._rest[2])

    def _tap(self, i: int, t_s: float, touch: np.ndarray, hand, q: np.ndarray) -> None:
        """Segment i, a tap: down at a steady speed until felt, hold, lift, wait."""
        st = self._state
        f = self.segments[i][1]
        dt = 1e-3  # the rig's physics step (RigConfig.timestep_s)
        if st["phase"] == "start":
            st.update(phase="down", angle=0.0)
        if st["phase"] == "down":
            st["angle"] += self.tap_speed * dt
            if touch[_FINGER_INDEX[f]] >= FELT_N:
                # the table has stopped the fingertip; the finger then presses lightly
                st.update(phase="hold", t=t_s, angle=float(hand.joint_angles()[_MCP[f]]) + TAP_PRESS_RAD)
                self.landed[i] = True
            elif st["angle"] > 1.0:  # missed the table: give up this tap
                st.update(phase="up", t=t_s)
        elif st["phase"] == "hold" and t_s - st["t"] >= self.tap_hold_s:
            st.update(phase="up", t=t_s)
        elif st["phase"] == "up":
            st["angle"] = max(0.0, st["angle"] - self.tap_speed * dt)
        q[_MCP[f]] = st["angle"]
        q[_PIP[f]] = 0.3 * st["angle"]  # the middle joint joins a little, as in a natural tap

    def _stop(self, i: int, t_s: float, touch: np.ndarray, hand) -> None:
        """Segment i, a wrist stop: rise to the start height, wait, come down at a steady
        speed until the pads land, rest, rise back to the tapping height (``self._z``)."""
        st = self._state
        top = float(self._rest[2] + self.stop_drop_m - self.clear_m)
        dt = 1e-3
        u = t_s - self.segments[i][2]
        if st["phase"] == "start":
            st.update(phase="rise")
        if st["phase"] == "rise":
            self._z = min(top, self._z + self.stop_speed * dt)
            if u >= 0.35:
                st.update(phase="down", t=t_s)
        elif st["phase"] == "down":
            self._z -= self.stop_speed * dt
            if touch[1:].max() >= FELT_N:
                # the mat stops the hand; the arm then rests a little weight on it
                self._z = float(hand.wrist_pose()[0][2]) - REST_PRESS_M
                st.update(phase="hold", t=t_s)
                self.landed[i] = True
            elif self._z < self._rest[2] - 2 * self.clear_m:  # missed the mat
                st.update(phase="up", t=t_s)
        elif st["phase"] == "hold" and t_s - st["t"] >= self.stop_hold_s:
            st.update(phase="up", t=t_s)
        elif st["phase"] == "up":
            self._z = min(float(self._rest[2]), self._z + self.stop_speed * dt)

    def command(self, t_s: float, hand, touch: np.ndarray) -> HandCommand:
        q = self._q0.copy()
        i = next((j for j, seg in enumerate(self.segments) if seg[2] <= t_s < seg[3]), None)
        if i is not None:
            if self._state["i"] != i:
                self._state = {"i": i, "phase": "start", "t": t_s, "angle": 0.0}
            if self.segments[i][0] == "tap":
                self._tap(i, t_s, touch, hand, q)
            else:
                self._stop(i, t_s, touch, hand)
        return HandCommand(np.array([self._rest[0], self._rest[1], self._z]), self._quat, q)

    # ------------------------------------------------------------------ check
    def on_step(self, client: int, t_s: float) -> None:
        self._t_last = t_s  # the demonstrator notes each landing itself (it reacts to it)

    def outcome(self) -> tuple[bool, str]:
        """Whether every tap and wrist stop begun before the recording ended landed."""
        begun = [(k, ok) for (k, _, a, _), ok in zip(self.segments, self.landed) if a < self._t_last]
        taps = [ok for k, ok in begun if k == "tap"]
        stops = [ok for k, ok in begun if k == "stop"]
        ok = bool(begun) and all(taps) and all(stops)
        return ok, f"{sum(taps)} of {len(taps)} taps and {sum(stops)} of {len(stops)} wrist stops landed"
