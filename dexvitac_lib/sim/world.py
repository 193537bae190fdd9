"""A deterministic PyBullet world: DIRECT mode (no GUI, CPU), fixed 1 ms step, gravity.

Same sequence of commands -> same state, bit for bit: PyBullet is deterministic on one
thread once the time step, solver iterations and overlapping-pair order are fixed.
"""
from __future__ import annotations

import pybullet as p

from dexvitac_lib.errors import ConfigError

GRAVITY_M_S2 = 9.81
SOLVER_ITERATIONS = 30
"""Constraint-solver iterations of the human-hand scenes: the hand has no gear couplings
(its joints are independent servos), and 30 iterations keep the press location and force
within the tactile tests' tolerances (20 do not: a fingertip press lands 2.7 mm off);
the former 50 cost 1.5x the physics time. Robot scenes with coupled joints need
``retarget.handmodel.MIN_SOLVER_ITERATIONS``."""


def connect(timestep_s: float = 1e-3, solver_iterations: int = SOLVER_ITERATIONS) -> int:
    """Start a PyBullet DIRECT client with the rig's physics settings.

    Args:
        timestep_s: fixed physics step, seconds (the tactile board's 1 kHz by default).
        solver_iterations: constraint-solver iterations per step. Robot hands whose
            couplings are gear constraints need >= 150 to hold them under load.
    Returns:
        the PyBullet client id (pass it as ``physicsClientId`` to every call).
    """
    if not 0 < timestep_s <= 0.01:
        raise ConfigError(f"timestep_s must be in (0, 0.01] s, got {timestep_s}")
    if solver_iterations < 1:
        raise ConfigError(f"solver_iterations must be >= 1, got {solver_iterations}")
    client = p.connect(p.DIRECT)
    p.resetSimulation(physicsClientId=client)
    p.setPhysicsEngineParameter(
        fixedTimeStep=timestep_s,
        numSubSteps=0,
        numSolverIterations=int(solver_iterations),
        deterministicOverlappingPairs=1,  # pair order independent of memory layout
        physicsClientId=client,
    )
    p.setGravity(0.0, 0.0, -GRAVITY_M_S2, physicsClientId=client)
    return client


def disconnect(client: int) -> None:
    """Close a client made by :func:`connect` (no error if it is already closed)."""
    if p.isConnected(physicsClientId=client):
        p.disconnect(physicsClientId=client)


def timestep(client: int) -> float:
    """The client's fixed physics step, seconds."""
    return float(p.getPhysicsEngineParameters(physicsClientId=client)["fixedTimeStep"])
