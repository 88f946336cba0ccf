"""Slip-aware odometry: inflate the wheel noise the EKF assumes while the wheels slip.

The Chong-Kleeman model (``k`` m^2/m per wheel) describes wheels that roll: small,
white errors that grow with the square root of distance. A slipping wheel breaks
it twice over: its error is large, and it is *not* white (a wheel that spins keeps
spinning for tens of control steps, always in the same direction), so the filter
becomes overconfident and its NEES leaves the chi-square bounds. Two triggers
widen the noise for the steps where that happens. Neither reads the true pose.

**Encoder-gyro disagreement (differential slip).** Encoders give the yaw rate
``w_enc = (dR - dL) / (b dt)``; the IMU gives ``w_gyro``. When they disagree by more
than the encoders' own modelled noise (a chi-square test, 1 dof, at
``odometry.slip_gyro_gate_probability``), the step's discrepancy ``dw = w_enc - w_gyro``
is a heading error of ``dw dt`` (rad) the encoders just made, that is a
differential wheel-travel error ``dw dt b`` (m). Because slip errors add up in one
direction, the hook keeps the running heading error of the current slip episode,
``E = sum(dw dt)``, and adds wheel variance so that the heading variance added
during the episode is at least ``(n E)^2`` (``n = odometry.slip_error_sigmas``); in
wheel terms each wheel gets ``(n E b)^2 / 2`` over the episode, the differential
travel error's square shared between the two wheels. The episode ends after
``odometry.slip_episode_end_s`` without a disagreement.

**Innovation trigger (straight-line wheelspin).** If both wheels spin alike the
chassis does not rotate and the gyro sees nothing: encoders and gyro agree while
the travel is overcounted. The only witness then is the target observation: when
a target innovation's NIS exceeds the chi-square quantile at
``odometry.slip_innovation_probability`` (2 dof), ``k`` is multiplied by
``odometry.slip_innovation_k_scale`` for the next ``odometry.slip_innovation_hold_s``.
Relative (range/bearing) observations cannot tell a robot error from a target
error, so a target maneuver the motion model did not expect inflates the robot's
noise too: the price of the trigger, visible as NEES below its mean.

The runner builds a :class:`SlipAwareOdometry` when ``odometry.slip_aware = true``
and drives it through the :class:`OdometryNoiseHook` protocol: :meth:`~OdometryNoiseHook.k_scale`
every step, :meth:`~OdometryNoiseHook.observe_nis` after each target update, and
:meth:`~OdometryNoiseHook.counters` into the metrics at the end. The estimator has
one scale for both wheels, so the added variance is expressed as the scale
``1 + added / (kR|dR| + kL|dL|)`` that raises the two wheels' total by ``added``.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Protocol

from scipy.stats import chi2

from tracker.core.scenario import Scenario
from tracker.core.state import BackendStep
from tracker.models.odometry import EncoderOdometry

#: scales above this are clipped (a step with almost no wheel travel and a large
#: gyro disagreement would otherwise ask for an unbounded one).
MAX_K_SCALE = 1e8


class OdometryNoiseHook(Protocol):
    """What the loop asks of a hook that adapts the wheel noise the filter assumes."""

    def k_scale(self, step: BackendStep, odo_omega_radps: float) -> float:
        """Multiplier of the wheel-noise variance k for this step (1.0 = nominal).

        Args:
          step: the backend's report after the step (cumulative encoder ticks, gyro).
          odo_omega_radps: the encoders' yaw rate over the step, (dR - dL) / (b dt).
        """

    def observe_nis(self, nis: float) -> None:
        """One target observation's NIS (2 dof, before its gate)."""

    def counters(self) -> dict[str, int]:
        """Counts for ``metrics.json`` (names are metric keys)."""


class SlipAwareOdometry:
    """An :class:`OdometryNoiseHook`: per-step multiplier of the wheel-noise variance k.

    Args:
      scenario: the resolved scenario (its ``[odometry]`` slip keys and control step).
      wheel_radius_m, wheelbase_m: the geometry odometry believes (the backend's).

    Attributes (for reports):
      last_scale: the scale returned at the latest step.
      n_gyro_steps, n_innovation_steps: steps inflated by each trigger so far.
    """

    def __init__(self, scenario: Scenario, *, wheel_radius_m: float, wheelbase_m: float):
        odo = scenario.odometry
        self._dt = scenario.sim.control_dt_s
        self._b = wheelbase_m
        self._encoders = EncoderOdometry(wheel_radius_m=wheel_radius_m,
                                         ticks_per_rev=odo.ticks_per_rev)
        self._m_per_tick = self._encoders.metres_per_tick
        self._k = (odo.k_left_m, odo.k_right_m)
        self._gyro_var = odo.slip_gyro_sigma_radps ** 2
        self._gyro_gate = float(chi2.ppf(odo.slip_gyro_gate_probability, 1))
        self._sigmas = odo.slip_error_sigmas
        self._end_steps = max(1, int(round(odo.slip_episode_end_s / self._dt)))
        self._innov_gate = float(chi2.ppf(odo.slip_innovation_probability, 2))
        self._innov_scale = odo.slip_innovation_k_scale
        self._hold_steps = int(round(odo.slip_innovation_hold_s / self._dt))
        self._episode_error_rad = 0.0
        self._episode_added_m2 = 0.0  # wheel variance added this episode (both wheels)
        self._quiet_steps = 0
        self._in_episode = False
        self._window_steps = max(1, int(round(odo.slip_gyro_window_s / self._dt)))
        self._window: deque = deque()
        self._win_sum = 0.0
        self._win_var = 0.0
        self._hold_left = 0
        self.last_scale = 1.0
        self.n_gyro_steps = 0
        self.n_innovation_steps = 0

    def k_scale(self, step: BackendStep, odo_omega_radps: float) -> float:
        """Scale of k for this step, from the step's encoder ticks and gyro.

        Args:
          step: the backend's report after the step (cumulative encoder ticks, gyro).
          odo_omega_radps: the encoders' yaw rate over the step (dR - dL) / (b dt).
        """
        d_left, d_right = self._encoders.travel(step.encoder_left_ticks,
                                                step.encoder_right_ticks)
        kl, kr = self._k
        nominal = kr * abs(d_right) + kl * abs(d_left)  # m^2, the two wheels' variance
        # The disagreement test: encoder yaw-rate noise (Chong-Kleeman plus the
        # quantisation of two tick counts, q^2/6 per wheel) plus gyro noise.
        q2 = self._m_per_tick ** 2
        var_enc = (nominal + 2.0 * q2 / 6.0) / (self._b * self._dt) ** 2
        d_omega = odo_omega_radps - step.gyro_z_radps
        # Heading disagreement over the last window (rad) and its modelled variance:
        # a persistent bias too small to see in one step shows in the window's sum.
        step_var = (var_enc + self._gyro_var) * self._dt ** 2
        self._window.append((d_omega * self._dt, step_var))
        self._win_sum += d_omega * self._dt
        self._win_var += step_var
        if len(self._window) > self._window_steps:
            old_e, old_v = self._window.popleft()
            self._win_sum -= old_e
            self._win_var -= old_v
        added = 0.0
        if self._win_sum ** 2 > self._gyro_gate * self._win_var:
            if self._quiet_steps >= self._end_steps or not self._in_episode:
                # A new episode starts with the window's disagreement so far.
                self._episode_error_rad = self._win_sum
                self._episode_added_m2 = 0.0
            else:
                self._episode_error_rad += d_omega * self._dt
            self._in_episode = True
            self._quiet_steps = 0
            wanted = (self._sigmas * self._episode_error_rad * self._b) ** 2  # both wheels
            added = max(0.0, wanted - self._episode_added_m2)
            self._episode_added_m2 += added
            self.n_gyro_steps += 1
        else:
            self._quiet_steps += 1
            if self._in_episode:
                self._episode_error_rad += d_omega * self._dt
            if self._quiet_steps >= self._end_steps:
                self._in_episode = False
        scale = 1.0
        if added > 0.0:
            # One tick of travel as the floor, so a wheel at rest can still carry noise.
            floor = 0.5 * (kl + kr) * self._m_per_tick
            denom = max(nominal, floor)
            scale = 1.0 + added / denom if denom > 0.0 else 1.0
        if self._hold_left > 0:
            self._hold_left -= 1
            scale *= self._innov_scale
            self.n_innovation_steps += 1
        self.last_scale = min(scale, MAX_K_SCALE)
        return self.last_scale

    def observe_nis(self, nis: float) -> None:
        """Note one target observation's NIS (before its gate); a large one starts a hold."""
        if math.isfinite(nis) and nis > self._innov_gate:
            self._hold_left = self._hold_steps

    def counters(self) -> dict[str, int]:
        return {"slip_aware_gyro_steps": self.n_gyro_steps,
                "slip_aware_innovation_steps": self.n_innovation_steps}


def build(scenario: Scenario, *, wheel_radius_m: float, wheelbase_m: float
          ) -> SlipAwareOdometry | None:
    """The hook for a scenario, or None when ``odometry.slip_aware`` is off."""
    if not scenario.odometry.slip_aware:
        return None
    return SlipAwareOdometry(scenario, wheel_radius_m=wheel_radius_m, wheelbase_m=wheelbase_m)
