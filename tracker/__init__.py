"""tracker: a wheeled robot intercepting a moving target, in an ideal and a MuJoCo world."""

__version__ = "0.1.0"
