"""Inverse kinematics of a robot arm (damped least squares on PyBullet's Jacobians)."""
from __future__ import annotations

from dataclasses import dataclass
import numpy as np
from scipy.spatial.transform import Rotation
from dexvitac_lib.errors import ConfigError


# -------------------------------------------------------------------- arm IK ---------
@dataclass
class ArmIKResult:
    """Arm IK over N frames.

    q: (N, dof) rad, within limits. pos_err_mm: (N,) distance reached-vs-requested
    target. rot_err_deg: (N,) orientation error. clamped: (N,) the target lay beyond the
    arm's reach and was pulled onto the reach sphere. unreachable: (N,) clamped, or the
    final error exceeds the tolerances.
    """

    q: np.ndarray
    pos_err_mm: np.ndarray
    rot_err_deg: np.ndarray
    clamped: np.ndarray
    unreachable: np.ndarray

    @property
    def n_unreachable(self) -> int:
        return int(self.unreachable.sum())


class ArmIK:
    """Inverse kinematics of a ``pybullet_data`` arm: our damped least squares on
    PyBullet's Jacobians (PyBullet's own null-space IK was biased by several mm here).

    Args:
        client: PyBullet client id (the arm is loaded into it, fixed base).
        urdf: path relative to ``pybullet_data`` (e.g. "xarm/xarm6_robot.urdf").
        ee_link: end-effector link name (e.g. "link6", "panda_link8").
        base_pos, base_quat: arm base pose (m, xyzw).
        pos_tol_m, rot_tol_deg: error above which a frame is flagged unreachable.
        reach_margin: targets farther than this fraction of the sampled max reach from the
        shoulder are clamped onto that sphere. max_iters, damping (m^2): DLS settings per
        frame. rot_weight_m: metres of position error one radian of orientation error
        counts as. seed: for the reach sampling.
    """

    def __init__(self, client: int, urdf: str, ee_link: str, base_pos=(0.0, 0.0, 0.0),
                 base_quat=(0.0, 0.0, 0.0, 1.0), *, pos_tol_m: float = 5e-3, rot_tol_deg: float = 3.0,
                 reach_margin: float = 0.97, max_iters: int = 30, damping: float = 1e-4,
                 rot_weight_m: float = 0.1, seed: int = 0):
        import pybullet as p
        import pybullet_data

        self._p, self.client = p, client
        self.pos_tol_m, self.rot_tol_deg = pos_tol_m, rot_tol_deg
        self.max_iters, self.damping, self.rot_weight_m = max_iters, damping, rot_weight_m
        path = f"{pybullet_data.getDataPath()}/{urdf}"
        self.body = p.loadURDF(path, base_pos, base_quat, useFixedBase=True, physicsClientId=client)
        info = [p.getJointInfo(self.body, i, physicsClientId=client)
                for i in range(p.getNumJoints(self.body, physicsClientId=client))]
        links = {i[12].decode(): i[0] for i in info}
        if ee_link not in links:
            raise ConfigError(f"{urdf}: no link {ee_link!r}; links are {sorted(links)}")
        self.ee = links[ee_link]
        self._dofs = [i[0] for i in info if i[2] != p.JOINT_FIXED]  # IK's variable order
        self.joints = [i[0] for i in info if i[2] == p.JOINT_REVOLUTE]
        self.joint_names = tuple(info[j][1].decode() for j in self.joints)
        self.lower = np.array([info[j][8] for j in self.joints])
        self.upper = np.array([info[j][9] for j in self.joints])
        self._pick = [self._dofs.index(j) for j in self.joints]
        self.home = np.clip(np.zeros(len(self.joints)), self.lower, self.upper)
        rng = np.random.default_rng(seed)
        self.shoulder = np.array(p.getLinkState(self.body, self.joints[1], computeForwardKinematics=True,
                                                physicsClientId=client)[4])
        tips = np.array([self.fk(rng.uniform(self.lower, self.upper))[0] for _ in range(1500)])
        self.reach_m = float(reach_margin * np.linalg.norm(tips - self.shoulder, axis=1).max())

    def _set(self, q: np.ndarray) -> None:
        for j, v in zip(self.joints, q):
            self._p.resetJointState(self.body, j, float(v), physicsClientId=self.client)

    def _dls(self, q: np.ndarray, goal: np.ndarray, R_goal: Rotation):
        """Damped least squares on PyBullet's geometric Jacobian, 6-D error (position m,
        rotation vector rad weighted by ``rot_weight_m``), joint limits by clamping."""
        p, w = self._p, self.rot_weight_m
        zeros = [0.0] * len(self._dofs)
        for _ in range(self.max_iters):
            pos, quat = self.fk(q)
            e = np.concatenate([goal - pos, w * (R_goal * Rotation.from_quat(quat).inv()).as_rotvec()])
            if np.linalg.norm(e[:3]) < 1e-4 and np.linalg.norm(e[3:]) < w * 1e-3:
                break
            full = np.zeros(len(self._dofs))
            full[self._pick] = q
            Jt, Jr = p.calculateJacobian(self.body, self.ee, [0.0, 0.0, 0.0], full.tolist(), zeros, zeros,
                                         physicsClientId=self.client)
            J = np.vstack([np.asarray(Jt)[:, self._pick], w * np.asarray(Jr)[:, self._pick]])
            step = J.T @ np.linalg.solve(J @ J.T + self.damping * np.eye(6), e)
            q = np.clip(q + step, self.lower, self.upper)
        pos, quat = self.fk(q)
        return q, pos, quat

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """End-effector pose for joint angles ``q`` (dof,): position (3,) m, quat (4,) xyzw."""
        self._set(q)
        st = self._p.getLinkState(self.body, self.ee, computeForwardKinematics=True, physicsClientId=self.client)
        return np.array(st[4]), np.array(st[5])

    def solve(self, p_ee: np.ndarray, quat_ee: np.ndarray, q0: np.ndarray | None = None) -> ArmIKResult:
        """Joint trajectories for end-effector targets ``p_ee`` (N, 3) m, ``quat_ee`` (N, 4)
        xyzw in the world frame; each frame warm-starts from the previous solution."""
        p_ee, quat_ee = np.atleast_2d(np.asarray(p_ee, float)), np.atleast_2d(np.asarray(quat_ee, float))
        N = len(p_ee)
        if p_ee.shape != (N, 3) or quat_ee.shape != (N, 4):
            raise ConfigError(f"targets must be (N, 3) and (N, 4), got {p_ee.shape}, {quat_ee.shape}")
        d = p_ee - self.shoulder
        dist = np.linalg.norm(d, axis=1)
        clamped = dist > self.reach_m
        goal = np.where(clamped[:, None], self.shoulder + d * (self.reach_m / np.maximum(dist, 1e-9))[:, None], p_ee)
        q = np.clip(self.home if q0 is None else np.asarray(q0, float), self.lower, self.upper)
        Q = np.empty((N, len(self.joints)))
        perr, rerr = np.empty(N), np.empty(N)
        for i in range(N):
            q, pos, quat = self._dls(q, goal[i], Rotation.from_quat(quat_ee[i]))
            Q[i] = q
            perr[i] = 1e3 * np.linalg.norm(pos - p_ee[i])
            rerr[i] = np.degrees((Rotation.from_quat(quat) * Rotation.from_quat(quat_ee[i]).inv()).magnitude())
        unreachable = clamped | (perr > 1e3 * self.pos_tol_m) | (rerr > self.rot_tol_deg)
        return ArmIKResult(Q, perr, rerr, clamped, unreachable)
