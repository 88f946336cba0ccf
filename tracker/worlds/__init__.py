"""The worlds a run can happen in: the backend protocol and the ideal world (``backend``),
the MuJoCo world (``physics``; imports mujoco)."""
