"""``tracker.world`` is a path of the contract (DESIGN.md): the module ``tracker.worlds.physics``."""

import sys

from tracker.worlds import physics as _module

sys.modules[__name__] = _module
