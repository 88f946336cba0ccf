"""``tracker.scenario`` is a path of the contract (DESIGN.md): the module ``tracker.core.scenario``."""

import sys

from tracker.core import scenario as _module

sys.modules[__name__] = _module
