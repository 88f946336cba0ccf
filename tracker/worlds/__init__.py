"""The worlds a run can happen in: the backend protocol and the ideal world (``backend``),
the MuJoCo world (``physics``; imports mujoco), and :func:`make_backend` to pick one by name."""

from __future__ import annotations

import numpy as np

from tracker.core.scenario import Scenario
from tracker.worlds.backend import Backend, IdealBackend


def make_backend(scenario: Scenario, name: str, encoder_rng: np.random.Generator) -> Backend:
    """The world called ``name`` ("ideal" or "physics"; physics imports mujoco)."""
    if name == "ideal":
        return IdealBackend(scenario, encoder_rng)
    if name == "physics":
        from tracker.worlds.physics import MujocoBackend  # imports mujoco: only when asked for

        return MujocoBackend(scenario, encoder_rng)
    raise ValueError(f"backend must be one of ('ideal', 'physics'), got {name!r}")
