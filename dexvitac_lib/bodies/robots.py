"""Registry of robot embodiments: a generated hand on a ``pybullet_data`` arm.

Switching robots changes only the hand spec (so F_R) and the arm (so the IK target and
R_c2b), as the paper claims; everything upstream of retargeting is shared.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.bodies.allegro import build_allegro_spec
from dexvitac_lib.bodies.handmodel import HandSpec
from dexvitac_lib.bodies.inspire import build_inspire_spec


@dataclass(frozen=True)
class RobotConfig:
    """One embodiment.

    hand: builds the hand spec. arm_urdf: path relative to ``pybullet_data``. ee_link: the
    arm's flange link. mount_pos (m) / mount_quat (xyzw): the hand base frame in the
    flange frame (hand +z along the flange's outward +z, palm normal along flange +x).
    """

    name: str
    hand: Callable[[], HandSpec]
    arm_urdf: str
    ee_link: str
    mount_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mount_quat: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)


_ARMS = {
    # xArm6: link6 is the tool flange. Panda: panda_link8 is the flange (its gripper links
    # come with pybullet_data's panda.urdf and are ignored by the IK target).
    "xarm6": ("xarm/xarm6_robot.urdf", "link6", (0.0, 0.0, 0.005)),
    "panda": ("franka_panda/panda.urdf", "panda_link8", (0.0, 0.0, 0.005)),
}
_HANDS = {"inspire": build_inspire_spec, "allegro": build_allegro_spec}

ROBOTS: dict[str, RobotConfig] = {
    f"{h}_{a}": RobotConfig(f"{h}_{a}", build, urdf, ee, mount)
    for h, build in _HANDS.items() for a, (urdf, ee, mount) in _ARMS.items()
}


def robot_names() -> tuple[str, ...]:
    """The valid robot names, sorted."""
    return tuple(sorted(ROBOTS))


def get_robot(name: str) -> RobotConfig:
    """The embodiment called ``name``; ConfigError listing the valid names otherwise."""
    try:
        return ROBOTS[name]
    except KeyError:
        raise ConfigError(f"unknown robot {name!r}; valid robots: {', '.join(robot_names())}") from None
