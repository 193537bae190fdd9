"""Hand and robot body models (human hand, glove calibration, robot hands, kinematics), shared by sim
and retarget and importing neither. They may use PyBullet as a kinematics library, never a task scene."""
