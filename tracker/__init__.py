"""tracker: a wheeled robot intercepting a moving target, in an ideal and a MuJoCo world.

The Python API (see the README's "Python API" section): :func:`load` a scenario by name or
path with dotted-key overrides, :func:`run` it in either world, :func:`compare` the worlds,
:func:`sweep` a grid of keys in a Monte Carlo campaign, :func:`reproduce` the seed's figures.
"""

from tracker.api import (
    RunResult,
    Scenario,
    ScenarioError,
    bundled_scenarios,
    compare,
    load,
    reproduce,
    run,
    sweep,
)

__version__ = "0.1.0"

__all__ = ["RunResult", "Scenario", "ScenarioError", "__version__", "bundled_scenarios",
           "compare", "load", "reproduce", "run", "sweep"]
