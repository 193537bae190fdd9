"""The paper's four tasks as simulated scenes with hidden physics and success checks.

``TASKS[name](rng, operator=..., nominal_duration_s=...)`` makes one episode; see
:class:`dexvitac_lib.sim.tasks.base.Task` for the API. ``RECORDABLE`` adds the routines
the rig can record that are not training tasks (the latency calibration); "all" in a
session means ``TASKS`` only.
"""
from __future__ import annotations

from dexvitac_lib.sim.tasks.base import OPERATORS, HandCommand, Operator, Task
from dexvitac_lib.sim.tasks.calibration import Calibration
from dexvitac_lib.sim.tasks.erasing import Erasing
from dexvitac_lib.sim.tasks.fruit import Fruit
from dexvitac_lib.sim.tasks.insertion import Insertion
from dexvitac_lib.sim.tasks.pipetting import Pipetting

TASKS: dict[str, type[Task]] = {t.name: t for t in (Pipetting, Erasing, Insertion, Fruit)}
RECORDABLE: dict[str, type[Task]] = {**TASKS, Calibration.name: Calibration}

__all__ = ["TASKS", "RECORDABLE", "Calibration", "Task", "HandCommand", "Operator", "OPERATORS", "Pipetting", "Erasing", "Insertion", "Fruit"]
