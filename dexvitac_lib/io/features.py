"""The feature contract shared by the export, the loader and the robot environment.

Names of the LeRobot features that a DexViTac dataset holds and that
:class:`dexvitac_lib.sim.env.RobotEnv` observes and acts in, so a policy trained on the
dataset runs unchanged in the environment. Units: m, rad, N; quaternions xyzw.
"""
from __future__ import annotations

from typing import Sequence

IMAGE_KEY = "observation.images.fisheye"
ENV_STATE_KEY = "observation.environment_state"
EE_COLUMNS = ("ee_x", "ee_y", "ee_z", "ee_qx", "ee_qy", "ee_qz", "ee_qw")
FORCE_TARGET_KEY = "action.force_target"
FORCE_TARGET_COLUMNS = ("force_thumb", "force_index", "force_middle", "force_ring", "force_little")
# the two action layouts: layout name -> the features concatenated into one action vector
# (meta/info.json ``dexvitac_action_layouts``): position (7 + N_hand), force_target (7 + N_hand + 5)
ACTION_LAYOUTS = {"position": ("action",), "force_target": ("action", FORCE_TARGET_KEY)}


def hand_columns(actuators: Sequence[str]) -> tuple[str, ...]:
    """``hand_<actuator>`` per hand actuator, the ``_proximal`` suffix dropped (Inspire:
    ``hand_thumb_yaw``, ``hand_thumb_pitch``, ``hand_index`` ... ``hand_little``)."""
    return tuple("hand_" + a.removesuffix("_proximal") for a in actuators)
