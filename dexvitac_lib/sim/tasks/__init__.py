"""The paper's four tasks as simulated scenes with hidden physics and success checks.

``TASKS[name](rng, operator=..., nominal_duration_s=...)`` makes one episode; see
:class:`dexvitac_lib.sim.tasks.base.Task` for the API. ``RECORDABLE`` adds the routines
the rig can record that are not training tasks (the latency calibration); "all" in a
session means ``TASKS`` only.
"""
from __future__ import annotations

from .base import OPERATORS, HandCommand, Operator, Task
from .calibration import Calibration
from .erasing import Erasing
from .fruit import Fruit
from .insertion import Insertion
from .pipetting import Pipetting

TASKS: dict[str, type[Task]] = {t.name: t for t in (Pipetting, Erasing, Insertion, Fruit)}
RECORDABLE: dict[str, type[Task]] = {**TASKS, Calibration.name: Calibration}

__all__ = ["TASKS", "RECORDABLE", "Calibration", "Task", "HandCommand", "Operator", "OPERATORS", "Pipetting", "Erasing", "Insertion", "Fruit"]
