"""``tracker.odometry`` is a path of the contract (DESIGN.md): the module ``tracker.models.odometry``."""

import sys

from tracker.models import odometry as _module

sys.modules[__name__] = _module
