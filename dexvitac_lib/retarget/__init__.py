"""Retargeting (paper Sec. III-B): human fingertips -> robot hand actuators (F_R, ``ik``),
T265 motion -> robot end-effector (Eq. 2-3, ``arm``), with R_c2b calibration.

Modules: ``handmodel`` (hand spec -> URDF, numpy kinematics, PyBullet loading with
couplings), ``inspire`` / ``allegro`` (the two generated hands), ``ik`` (F_R),
``arm`` (Eq. 2-3, calibration, arm IK), ``robots`` (the embodiment registry).
"""
from dexvitac_lib.bodies.robots import ROBOTS, RobotConfig, get_robot, robot_names

__all__ = ["ROBOTS", "RobotConfig", "get_robot", "robot_names"]
