"""F_R: fingertip positions -> robot hand actuators (paper Eq. 1, the robot half).

Per frame, with the hand's own numpy kinematics (:class:`HandKinematics`), solve

    min_a  sum_f w_f |p_f(a) - t_f|^2  +  mu |a - a_prev|^2     s.t.  lo <= a <= hi

by damped least squares (Levenberg-Marquardt) on the fingertip Jacobians in actuator
space (chain rule through the couplings), joint limits as box constraints handled by
clamping plus an active set (an actuator at a bound whose step points outwards is frozen
and the step re-solved over the others), ``mu`` a smoothness term towards the previous
frame's solution, warm-started from it. The same solver serves every generated hand:
switching hands changes only the spec (and so F_R), nothing upstream.

Targets ``t`` are pad-centre positions in the robot hand base frame (m; +z distal, +x
out of the palm, +y towards the thumb). :func:`human_to_robot_targets` takes the human
hand's pad centres (dexvitac_lib.bodies.human_hand wrist frame: +x distal, +y radial, +z
dorsal), rotates them into that convention and scales them about the wrist by
``robot hand length / human hand length`` (wrist to middle fingertip; longest fingertip
for a 4-finger hand) — the documented human -> robot scale.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.bodies.handmodel import HandKinematics, HandSpec
from dexvitac_lib.io.streams import FINGERS


@dataclass(frozen=True)
class IKConfig:
    """Solver settings.

    damping: Levenberg-Marquardt damping lambda (m^2 per rad^2), keeps steps finite near
    singularities. smooth: mu, weight of |a - a_prev|^2 (m^2 per rad^2); 1e-5 makes a
    0.1 rad jump cost as much as 0.3 mm of fingertip error. max_iters: per frame.
    step_tol: stop when the largest actuator step is below this (rad).
    weights: per-finger weight in the spec's finger order, or None for all 1.
    """

    damping: float = 1e-5
    smooth: float = 1e-5
    max_iters: int = 12
    step_tol: float = 1e-4
    weights: tuple[float, ...] | None = None

    def __post_init__(self):
        if self.damping < 0 or self.smooth < 0:
            raise ConfigError(f"IKConfig: damping and smooth must be >= 0, got {self.damping}, {self.smooth}")
        if self.damping + self.smooth <= 0:
            raise ConfigError("IKConfig: damping + smooth must be > 0 so every step is well posed")
        if self.max_iters < 1 or self.step_tol <= 0:
            raise ConfigError(f"IKConfig: max_iters >= 1 and step_tol > 0, got {self.max_iters}, {self.step_tol}")
        if self.weights is not None and min(self.weights) < 0:
            raise ConfigError(f"IKConfig: finger weights must be >= 0, got {self.weights}")


@dataclass
class RetargetResult:
    """F_R over a sequence of N frames.

    actuators: (N, n_actuators) rad. joints: (N, n_joints) rad (couplings applied).
    tip_err_mm: (N, n_fingers) fingertip position error after solving, mm.
    limit_hits: (N,) int, actuators held at a limit by the active set at the solution.
    held: (N,) bool, frames whose targets were not finite: the previous solution is held.
    iters: (N,) int solver iterations.
    """

    actuators: np.ndarray
    joints: np.ndarray
    tip_err_mm: np.ndarray
    limit_hits: np.ndarray
    held: np.ndarray
    iters: np.ndarray

    @property
    def fingertip_err_mm(self) -> np.ndarray:
        """Mean fingertip error per frame, (N,) mm."""
        return self.tip_err_mm.mean(axis=1)


#: Rotation from the human wrist frame (x distal, y radial, z dorsal) to the robot hand
#: base frame (x palmar, y radial, z distal): robot = R @ human.
HUMAN_TO_ROBOT_R = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])


def human_to_robot_targets(tips_human: np.ndarray, human_hand_length_m: float, spec: HandSpec,
                           human_fingers: tuple[str, ...] = FINGERS) -> np.ndarray:
    """Human pad centres ``(N, len(human_fingers), 3)`` m in the human wrist frame ->
    robot targets ``(N, len(spec.fingers), 3)`` m (the robot's fingers picked by name,
    rotated by :data:`HUMAN_TO_ROBOT_R`, scaled by :func:`scale_targets`)."""
    tips = np.asarray(tips_human, float)
    missing = [f for f in spec.fingers if f not in human_fingers]
    if missing or tips.ndim != 3 or tips.shape[1:] != (len(human_fingers), 3):
        raise ConfigError(f"human fingertips must be (N, {len(human_fingers)}, 3) for {human_fingers} "
                          f"covering the robot's fingers {spec.fingers}, got {tips.shape}")
    picked = tips[:, [human_fingers.index(f) for f in spec.fingers]] @ HUMAN_TO_ROBOT_R.T
    return scale_targets(picked, human_hand_length_m, spec)


def scale_targets(tips_human: np.ndarray, human_hand_length_m: float, spec: HandSpec) -> np.ndarray:
    """Fingertips ``(..., n_fingers, 3)`` (m, already in the robot's axis convention) ->
    robot-size targets: scaled about the wrist by
    ``spec.hand_length_m / human_hand_length_m``."""
    if not human_hand_length_m > 0:
        raise ConfigError(f"human hand length must be > 0 m, got {human_hand_length_m}")
    return np.asarray(tips_human, float) * (spec.hand_length_m / human_hand_length_m)


class HandRetargeter:
    """Damped-least-squares F_R for one hand; keeps the previous frame for warm starts.

    Args:
        spec: the robot hand. config: solver settings.
        a0: initial actuators (rad), default the middle of each range.
    """

    def __init__(self, spec: HandSpec, config: IKConfig = IKConfig(), a0: np.ndarray | None = None):
        self.spec, self.config = spec, config
        self.kin = HandKinematics(spec)
        self.lo, self.hi = self.kin.lower, self.kin.upper
        n_f = len(spec.fingers)
        w = np.ones(n_f) if config.weights is None else np.asarray(config.weights, float)
        if w.shape != (n_f,):
            raise ConfigError(f"IKConfig.weights needs {n_f} values ({spec.fingers}), got {w.shape}")
        self._w = np.repeat(w, 3)
        self._reg = (config.damping + config.smooth) * np.eye(len(self.lo))
        self.reset(a0)

    def reset(self, a0: np.ndarray | None = None) -> None:
        """Forget the previous frame; start the next one from ``a0`` (default mid-range)."""
        self.a_prev = (0.5 * (self.lo + self.hi) if a0 is None
                       else np.clip(np.asarray(a0, float), self.lo, self.hi))

    def _at_bound(self, a: np.ndarray) -> bool:
        return bool((a <= self.lo).any() or (a >= self.hi).any())

    def solve(self, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int]:
        """One frame: targets ``(n_fingers, 3)`` m -> (actuators (n_act,) rad, fingertips
        (n_fingers, 3) m, limit hits, iterations). Becomes the next frame's warm start."""
        cfg, kin, lo, hi = self.config, self.kin, self.lo, self.hi
        a_prev = self.a_prev
        a = a_prev.copy()
        t = np.asarray(targets, float).reshape(-1)
        w, mu = self._w, cfg.smooth
        it, blocked = 0, None
        tips, J = kin.fingertips_and_jacobian(a)
        r = t - tips.reshape(-1)
        cost = r @ (w * r)
        for it in range(1, cfg.max_iters + 1):
            Jw = J.T * w
            g = Jw @ r - mu * (a - a_prev)  # descent direction (-grad/2)
            H = Jw @ J + self._reg
            blocked = ((a <= lo) & (g < 0)) | ((a >= hi) & (g > 0)) if self._at_bound(a) else None
            if blocked is not None and blocked.any():
                # active set: freeze blocked actuators, solve for the rest
                free = ~blocked
                step = np.zeros_like(a)
                if free.any():
                    step[free] = np.linalg.solve(H[np.ix_(free, free)], g[free])
            else:
                step = np.linalg.solve(H, g)
            # projected step with backtracking: a clamped Gauss-Newton step can overshoot
            # (and oscillate) near the limits, so only a step that lowers the cost is taken
            for _ in range(4):
                a_new = np.minimum(np.maximum(a + step, lo), hi)
                tips_new, J_new = kin.fingertips_and_jacobian(a_new)
                r_new = t - tips_new.reshape(-1)
                d = a_new - a_prev
                cost_new = r_new @ (w * r_new) + mu * (d @ d)
                if cost_new <= cost + mu * ((a - a_prev) @ (a - a_prev)):
                    break
                step = 0.5 * step
            else:
                break  # no descent along this direction: a (constrained) minimum
            done = np.max(np.abs(a_new - a)) < cfg.step_tol
            a, tips, J, r, cost = a_new, tips_new, J_new, r_new, r_new @ (w * r_new)
            if done:
                break
        # limit hits: the active set of the last iteration (the step after it was < step_tol)
        hits = 0 if blocked is None else int(np.count_nonzero(blocked))
        self.a_prev = a
        return a, tips, hits, it

    def retarget(self, targets: np.ndarray) -> RetargetResult:
        """A sequence: targets ``(N, n_fingers, 3)`` m -> :class:`RetargetResult`. Frames
        with a non-finite target (a glove dropout) hold the previous solution, flagged."""
        targets = np.asarray(targets, float)
        n_f = len(self.spec.fingers)
        if targets.ndim != 3 or targets.shape[1:] != (n_f, 3):
            raise ConfigError(f"hand {self.spec.name}: targets must be (N, {n_f}, 3) for fingers "
                              f"{self.spec.fingers}, got {targets.shape}")
        N = len(targets)
        acts = np.empty((N, len(self.lo)))
        err = np.full((N, n_f), np.nan)
        hits = np.zeros(N, np.int32)
        iters = np.zeros(N, np.int32)
        held = ~np.isfinite(targets).all(axis=(1, 2))
        for i in range(N):
            if held[i]:
                acts[i] = self.a_prev
                continue
            acts[i], tips, hits[i], iters[i] = self.solve(targets[i])
            err[i] = 1e3 * np.linalg.norm(tips - targets[i], axis=1)
        return RetargetResult(acts, self.kin.joints_from_actuators(acts), err, hits, held, iters)
