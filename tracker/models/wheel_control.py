"""From a body twist to wheel-speed targets (and, in the physics world, to torques).

Differential drive with wheel radius r and wheelbase b:
  omega_R = (v + omega b/2) / r,  omega_L = (v - omega b/2) / r,
  v = r (omega_R + omega_L) / 2,  omega = r (omega_R - omega_L) / b.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tracker.core.state import Twist2D, WheelSpeeds


def twist_to_wheel_speeds(twist: Twist2D, *, wheel_radius_m: float, wheelbase_m: float,
                          max_wheel_speed_radps: float = math.inf) -> WheelSpeeds:
    """Wheel speeds (rad/s) that realise a body twist, saturated to +/- max.

    When a wheel would exceed the limit, both are scaled down together so the turn
    radius is kept and only the speed along the path is lost.
    """
    half = 0.5 * twist.omega_radps * wheelbase_m
    right = (twist.v_mps + half) / wheel_radius_m
    left = (twist.v_mps - half) / wheel_radius_m
    peak = max(abs(left), abs(right))
    if peak > max_wheel_speed_radps:
        scale = max_wheel_speed_radps / peak
        left *= scale
        right *= scale
    return WheelSpeeds(left, right)


def wheel_speeds_to_twist(wheels: WheelSpeeds, *, wheel_radius_m: float,
                          wheelbase_m: float) -> Twist2D:
    """Body twist of a differential drive rolling without slip at these wheel speeds."""
    return Twist2D(
        0.5 * wheel_radius_m * (wheels.right_radps + wheels.left_radps),
        wheel_radius_m * (wheels.right_radps - wheels.left_radps) / wheelbase_m,
    )


# ---- wheel-speed PI: the law that runs, and its design ---------------------------
#
# Plant, per wheel (the robot on the floor, rolling without slip):
#   J dw/dt = tau - b w,   G(s) = 1 / (J s + b)
# with J the wheel's own inertia about its axle (rotor armature included) plus the
# share of the chassis it pushes, m r^2 / 2, and b the axle damping. The PI
#   tau_k = Kp e_k + Ki I_k,   I_k = I_{k-1} + T e_k,   e_k = w_ref - w_k
# runs every period T with tau held between updates (zero-order hold), so the
# design is checked on C(z) = Kp + Ki T z / (z - 1) against G(z) = c2d(G, T, zoh).
# Anti-windup by conditional integration: while the output is saturated and the
# error pushes further into saturation, the integral is frozen.


@dataclass(frozen=True, slots=True, kw_only=True)
class WheelPlant:
    """First-order wheel-speed plant J dw/dt = tau - b w (per wheel).

    Attributes:
      inertia_kgm2: J seen by the motor when the robot rolls (wheel + armature +
        chassis mass reflected, m r^2 / 2).
      free_inertia_kgm2: J of the wheel alone (wheel + armature): what the motor
        sees when the tyre slips completely.
      damping_Nms_per_rad: b, axle damping (back-EMF, bearings).
      torque_limit_Nm: motor saturation, symmetric.
    """

    inertia_kgm2: float
    free_inertia_kgm2: float
    damping_Nms_per_rad: float
    torque_limit_Nm: float


@dataclass(frozen=True, slots=True, kw_only=True)
class PIGains:
    """Gains of the discrete wheel-speed PI that the physics backend runs."""

    kp_Nms_per_rad: float
    ki_Nm_per_rad: float
    period_s: float
    torque_limit_Nm: float


@dataclass(frozen=True, slots=True, kw_only=True)
class WheelPIDesign:
    """A wheel-speed PI design and what python-control says about it.

    Step figures are for a small (unsaturated) step of the wheel-speed target on the
    rolling plant; margins are of the loop C(z) G(z). ``free_wheel_*`` repeat the
    margins for a fully slipping tyre (wheel inertia alone), where the loop gain is
    largest: the loop must stay stable there too.
    """

    gains: PIGains
    plant: WheelPlant
    bandwidth_radps: float
    damping_ratio: float
    settling_time_s: float
    rise_time_s: float
    overshoot_pct: float
    phase_margin_deg: float
    gain_margin_db: float
    crossover_radps: float
    free_wheel_phase_margin_deg: float
    free_wheel_gain_margin_db: float
    free_wheel_stable: bool

    def as_dict(self) -> dict:
        """Plain data (for metrics and the report)."""
        out = {f: getattr(self, f) for f in self.__slots__ if f not in ("gains", "plant")}
        out |= {f"gains_{f}": getattr(self.gains, f) for f in self.gains.__slots__}
        out |= {f"plant_{f}": getattr(self.plant, f) for f in self.plant.__slots__}
        return out


def _require_control():
    try:
        import control
    except ImportError as exc:  # pragma: no cover - a declared dependency
        raise ImportError("the wheel-speed PI design needs python-control: "
                          "pip install 'control>=0.10.1'") from exc
    return control


def step_response(plant: WheelPlant, gains: PIGains, timepts: np.ndarray, *,
                  free_wheel: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Unit step response of the sampled closed loop (python-control).

    Args:
      plant, gains: as :func:`pi_loop`.
      timepts: (n,) sample times (s), multiples of the controller period.
      free_wheel: the wheel's own inertia alone (a tyre that slips).

    Returns:
      (t_s, wheel speed / target), both (n,).
    """
    ct = _require_control()
    _loop, closed = pi_loop(plant, gains, free_wheel=free_wheel)
    resp = ct.step_response(closed, timepts=timepts)
    return np.asarray(resp.time), np.squeeze(resp.outputs)


def pi_loop(plant: WheelPlant, gains: PIGains, *, free_wheel: bool = False):
    """Discrete open loop L(z) = C(z) G(z) and closed loop L / (1 + L) (python-control)."""
    ct = _require_control()
    inertia = plant.free_inertia_kgm2 if free_wheel else plant.inertia_kgm2
    t = gains.period_s
    g = ct.c2d(ct.tf([1.0], [inertia, plant.damping_Nms_per_rad]), t, method="zoh")
    c = ct.tf([gains.kp_Nms_per_rad + gains.ki_Nm_per_rad * t, -gains.kp_Nms_per_rad],
              [1.0, -1.0], t)
    loop = c * g
    return loop, ct.feedback(loop, 1)


def design_wheel_pi(plant: WheelPlant, *, period_s: float, bandwidth_radps: float = 30.0,
                    damping_ratio: float = 0.9) -> WheelPIDesign:
    """Place the PI's closed-loop poles and check the sampled loop with python-control.

    Continuous pole placement: J s^2 + (b + Kp) s + Ki = J (s^2 + 2 zeta wn s + wn^2),
    so Kp = 2 zeta wn J - b, Ki = wn^2 J. The sampled loop (period ``period_s``, ZOH)
    is then what is checked: ``step_info`` of the closed loop, ``margin`` of L(z).

    Args:
      plant: wheel inertias, damping and torque limit (from the compiled model).
      period_s: PI update period (the physics timestep: it runs every step).
      bandwidth_radps: wn, natural frequency of the closed loop.
      damping_ratio: zeta.

    Raises:
      ValueError: non-positive period or bandwidth, or a design that is unstable on
        the rolling plant.
    """
    if period_s <= 0.0 or bandwidth_radps <= 0.0 or damping_ratio <= 0.0:
        raise ValueError(f"period_s, bandwidth_radps, damping_ratio must be > 0, got "
                         f"{period_s}, {bandwidth_radps}, {damping_ratio}")
    ct = _require_control()
    j, b = plant.inertia_kgm2, plant.damping_Nms_per_rad
    kp = max(2.0 * damping_ratio * bandwidth_radps * j - b, 0.0)
    ki = bandwidth_radps ** 2 * j
    gains = PIGains(kp_Nms_per_rad=kp, ki_Nm_per_rad=ki, period_s=period_s,
                    torque_limit_Nm=plant.torque_limit_Nm)
    loop, closed = pi_loop(plant, gains)
    if not all(abs(p) < 1.0 for p in ct.poles(closed)):
        raise ValueError(f"wheel PI (Kp={kp:.4g}, Ki={ki:.4g}) is unstable at period "
                         f"{period_s} s: lower bandwidth_radps ({bandwidth_radps})")
    horizon = max(20.0 / (damping_ratio * bandwidth_radps), 200 * period_s)
    n = int(round(horizon / period_s)) + 1
    info = ct.step_info(closed, timepts=[i * period_s for i in range(n)])
    gm, pm, wcp = _margins(loop)
    free_loop, free_closed = pi_loop(plant, gains, free_wheel=True)
    fgm, fpm, _ = _margins(free_loop)
    return WheelPIDesign(
        gains=gains, plant=plant, bandwidth_radps=bandwidth_radps,
        damping_ratio=damping_ratio, settling_time_s=float(info["SettlingTime"]),
        rise_time_s=float(info["RiseTime"]), overshoot_pct=float(info["Overshoot"]),
        phase_margin_deg=float(pm), gain_margin_db=_db(gm), crossover_radps=float(wcp),
        free_wheel_phase_margin_deg=float(fpm), free_wheel_gain_margin_db=_db(fgm),
        free_wheel_stable=bool(all(abs(p) < 1.0 for p in ct.poles(free_closed))))


def pi_step_response(design: WheelPIDesign, duration_s: float | None = None, *,
                     free_wheel: bool = False):
    """Unit step of the wheel-speed target through the sampled loop, for plotting.

    Returns:
      (t_s, speed) arrays of shape (n,): time (s) and wheel speed per rad/s of step.
    """
    ct = _require_control()
    t = design.gains.period_s
    duration_s = 3.0 * design.settling_time_s if duration_s is None else duration_s
    timepts = [i * t for i in range(int(round(duration_s / t)) + 1)]
    _, closed = pi_loop(design.plant, design.gains, free_wheel=free_wheel)
    response = ct.step_response(closed, timepts=timepts)
    return response.time, response.outputs.reshape(-1)


def _margins(loop) -> tuple[float, float, float]:
    """Gain margin (ratio), phase margin (deg) and gain crossover (rad/s) of L(z).

    From ``control.stability_margins(returnall=True)``, with two corrections for a
    sampled PI loop: a "phase crossover" at 0 rad/s (the integrator's pole at z = 1
    read through rounding) is not one; and a ZOH first-order plant reaches -180 deg
    exactly at z = -1, the end of the frequency axis, where the gain margin is
    1/|L(-1)| but stability_margins does not look.
    """
    ct = _require_control()
    gms, pms, _sms, wpcs, wgcs, _wms = ct.stability_margins(loop, returnall=True)
    gains = [float(g) for g, w in zip(gms, wpcs, strict=True) if w > 0.0]
    value = complex(loop(-1.0))
    if value.real < 0.0 and abs(value.imag) <= 1e-9 * abs(value):
        gains.append(1.0 / abs(value))
    phases = [(float(p), float(w)) for p, w in zip(pms, wgcs, strict=True) if w > 0.0]
    pm, wgc = min(phases) if phases else (math.inf, math.nan)
    return min(gains, default=math.inf), pm, wgc


def _db(gain: float) -> float:
    return math.inf if not math.isfinite(gain) else 20.0 * math.log10(gain)


class WheelPI:
    """Discrete PI per wheel with conditional-integration anti-windup.

    One instance runs any number of wheels (the physics backend runs robot and
    target, four wheels, in one call per physics step). Plain floats on purpose:
    it runs every physics step, where numpy's per-call overhead would dominate.
    """

    __slots__ = ("_kp", "_ki", "_t", "_limit", "_integral")

    def __init__(self, gains: PIGains, n_wheels: int):
        self._kp = gains.kp_Nms_per_rad
        self._ki = gains.ki_Nm_per_rad
        self._t = gains.period_s
        self._limit = gains.torque_limit_Nm
        self._integral = [0.0] * n_wheels

    def reset(self) -> None:
        self._integral = [0.0] * len(self._integral)

    def update(self, target_radps, measured_radps) -> list[float]:
        """Torques (N m) for one period, given target and measured wheel speeds (rad/s)."""
        kp, ki, t, lim = self._kp, self._ki, self._t, self._limit
        integral = self._integral
        out = []
        for i in range(len(integral)):
            e = target_radps[i] - measured_radps[i]
            candidate = integral[i] + t * e
            u = kp * e + ki * candidate
            if u > lim:
                if e < 0.0:
                    integral[i] = candidate
                u = lim
            elif u < -lim:
                if e > 0.0:
                    integral[i] = candidate
                u = -lim
            else:
                integral[i] = candidate
            out.append(u)
        return out
