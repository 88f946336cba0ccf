"""Wheel odometry with the Chong-Kleeman covariance model.

Encoder ticks -> wheel travel s = 2 pi r_w n / ticks_per_rev. For one step with wheel
travels dsL, dsR and wheelbase b (Siegwart & Nourbakhsh eq. 5.7-5.11):

  ds = (dsR + dsL)/2,  dth = (dsR - dsL)/b,  th_m = th + dth/2,
  x += ds cos th_m,  y += ds sin th_m,  th += dth,

  P' = Fp P Fp^T + Fd diag(kR |dsR|, kL |dsL|) Fd^T,

with Fp = d(pose')/d(pose) and Fd = d(pose')/d(dsR, dsL); k is a variance per metre
of wheel travel (m^2/m).
"""

from __future__ import annotations

import math

import numpy as np

from tracker.core.state import wrap_angle
from tracker.models import se2


def ticks_to_travel_m(delta_ticks: int, *, wheel_radius_m: float, ticks_per_rev: int) -> float:
    """Wheel travel (m) for a change in encoder count."""
    return 2.0 * math.pi * wheel_radius_m * delta_ticks / ticks_per_rev


def step_pose(pose: np.ndarray, d_left_m: float, d_right_m: float,
              wheelbase_m: float) -> np.ndarray:
    """The midpoint pose update alone; returns a new (3,) array [x_m, y_m, theta_rad]."""
    ds = 0.5 * (d_right_m + d_left_m)
    dth = (d_right_m - d_left_m) / wheelbase_m
    thm = pose[2] + 0.5 * dth
    return np.array([pose[0] + ds * math.cos(thm), pose[1] + ds * math.sin(thm),
                     wrap_angle(pose[2] + dth)])


def pose_jacobian(theta_rad: float, d_left_m: float, d_right_m: float,
                  wheelbase_m: float) -> np.ndarray:
    """Fp alone (3x3, d pose'/d pose), for callers that do not need Fd."""
    ds = 0.5 * (d_right_m + d_left_m)
    thm = theta_rad + 0.5 * (d_right_m - d_left_m) / wheelbase_m
    return np.array([[1.0, 0.0, -ds * math.sin(thm)], [0.0, 1.0, ds * math.cos(thm)],
                     [0.0, 0.0, 1.0]])


def jacobians(theta_rad: float, d_left_m: float, d_right_m: float,
              wheelbase_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Fp (3x3, d pose'/d pose) and Fd (3x2, d pose'/d(dsR, dsL)) at one step."""
    b = wheelbase_m
    ds = 0.5 * (d_right_m + d_left_m)
    thm = theta_rad + 0.5 * (d_right_m - d_left_m) / b
    c, s = math.cos(thm), math.sin(thm)
    fp = np.array([[1.0, 0.0, -ds * s], [0.0, 1.0, ds * c], [0.0, 0.0, 1.0]])
    a = ds / (2.0 * b)
    fd = np.array([
        [0.5 * c - a * s, 0.5 * c + a * s],
        [0.5 * s + a * c, 0.5 * s - a * c],
        [1.0 / b, -1.0 / b],
    ])
    return fp, fd


def wheel_noise(d_left_m: float, d_right_m: float, k_left_m: float,
                k_right_m: float) -> np.ndarray:
    """diag(kR |dsR|, kL |dsL|): the wheel-travel covariance, ordered (right, left)."""
    # (np.array rather than np.diag: the same matrix, a third of the cost in the loop)
    return np.array([[k_right_m * abs(d_right_m), 0.0], [0.0, k_left_m * abs(d_left_m)]])


def _wheel_noise_terms(c: float, s: float, ds: float, d_left_m: float, d_right_m: float,
                       b: float, k_left_m: float, k_right_m: float) -> tuple[float, ...]:
    """Fd diag(kR|dsR|, kL|dsL|) Fd^T as (xx, xy, xt, yy, yt, tt), with c, s the cosine
    and sine of the mid heading and ds the centre travel."""
    h = ds / (2.0 * b)
    ux, vx = 0.5 * c - h * s, 0.5 * c + h * s
    uy, vy = 0.5 * s + h * c, 0.5 * s - h * c
    ut, vt = 1.0 / b, -1.0 / b
    n_r, n_l = k_right_m * abs(d_right_m), k_left_m * abs(d_left_m)
    return (ux * ux * n_r + vx * vx * n_l, ux * uy * n_r + vx * vy * n_l,
            ux * ut * n_r + vx * vt * n_l, uy * uy * n_r + vy * vy * n_l,
            uy * ut * n_r + vy * vt * n_l, ut * ut * n_r + vt * vt * n_l)


def wheel_travel_noise(theta_rad: float, d_left_m: float, d_right_m: float, *,
                       wheelbase_m: float, k_left_m: float, k_right_m: float) -> np.ndarray:
    """The pose covariance one step of wheel-travel noise adds: Fd diag(kR|dsR|, kL|dsL|) Fd^T.

    Returns a new (3, 3) array (m^2, m rad, rad^2).
    """
    b = wheelbase_m
    ds = 0.5 * (d_right_m + d_left_m)
    thm = theta_rad + 0.5 * (d_right_m - d_left_m) / b
    xx, xy, xt, yy, yt, tt = _wheel_noise_terms(math.cos(thm), math.sin(thm), ds, d_left_m,
                                                d_right_m, b, k_left_m, k_right_m)
    return np.array([[xx, xy, xt], [xy, yy, yt], [xt, yt, tt]])


def propagate(pose, cov, d_left_m: float, d_right_m: float, *, wheelbase_m: float,
              k_left_m: float, k_right_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One odometry step: pose and its covariance through the Chong-Kleeman model.

    Args:
      pose: (3,) [x_m, y_m, theta_rad] in the world frame. Not modified.
      cov: (3, 3) symmetric pose covariance (m^2, m rad, rad^2). Not modified.
      d_left_m, d_right_m: wheel travel over the step (m), forward positive.
      wheelbase_m: distance between the wheels (m), > 0.
      k_left_m, k_right_m: wheel-travel variance per metre (m^2/m), >= 0.

    Returns:
      (pose', cov'): new (3,) and (3, 3) arrays.
    """
    # The same products as Fp P Fp^T + Fd N Fd^T (see :func:`jacobians`), written out
    # on floats: this runs every control step, where 3x3 numpy products cost more in
    # call overhead than in arithmetic. tests/test_odometry.py checks it against the
    # matrix form.
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    (pxx, pxy, pxt), (_, pyy, pyt), (_, _, ptt) = np.asarray(cov, dtype=float).tolist()
    b = wheelbase_m
    ds = 0.5 * (d_right_m + d_left_m)
    dth = (d_right_m - d_left_m) / b
    thm = th + 0.5 * dth
    c, s = math.cos(thm), math.sin(thm)
    fa, fb = -ds * s, ds * c  # Fp[0, 2], Fp[1, 2]
    # rows of Fp P
    r0 = (pxx + fa * pxt, pxy + fa * pyt, pxt + fa * ptt)
    r1 = (pxy + fb * pxt, pyy + fb * pyt, pyt + fb * ptt)
    qxx, qxy, qxt, qyy, qyt, qtt = _wheel_noise_terms(c, s, ds, d_left_m, d_right_m, b,
                                                      k_left_m, k_right_m)
    cxx = r0[0] + fa * r0[2] + qxx
    cxy = r0[1] + fb * r0[2] + qxy
    cxt = r0[2] + qxt
    cyy = r1[1] + fb * r1[2] + qyy
    cyt = r1[2] + qyt
    ctt = ptt + qtt
    new_pose = np.array([x + ds * c, y + ds * s, wrap_angle(th + dth)])
    new_cov = np.array([[cxx, cxy, cxt], [cxy, cyy, cyt], [cxt, cyt, ctt]])
    return new_pose, new_cov


class EncoderOdometry:
    """Cumulative encoder counts -> wheel travel per step, the one place ticks become metres.

    Args:
      wheel_radius_m: the wheel radius odometry believes (m).
      ticks_per_rev: encoder counts per wheel revolution.
      left_scale, right_scale: calibration factors applied to each wheel's travel
        (UMBmark's correction; 1.0 = nominal).
    """

    __slots__ = ("metres_per_tick", "_scales", "_last")

    def __init__(self, *, wheel_radius_m: float, ticks_per_rev: int, left_scale: float = 1.0,
                 right_scale: float = 1.0):
        self.metres_per_tick = ticks_to_travel_m(1, wheel_radius_m=wheel_radius_m,
                                                 ticks_per_rev=ticks_per_rev)
        self._scales = (left_scale, right_scale)
        self._last = (0, 0)

    def reset(self, left_ticks: int = 0, right_ticks: int = 0) -> None:
        self._last = (left_ticks, right_ticks)

    def travel(self, left_ticks: int, right_ticks: int) -> tuple[float, float]:
        """Wheel travel (left, right) in metres since the previous call (or reset)."""
        d_left = (left_ticks - self._last[0]) * self.metres_per_tick * self._scales[0]
        d_right = (right_ticks - self._last[1]) * self.metres_per_tick * self._scales[1]
        self._last = (left_ticks, right_ticks)
        return d_left, d_right


class DeadReckoning:
    """The pose from wheel travel alone, and its covariance.

    Args:
      pose: (3,) initial [x_m, y_m, theta_rad]; copied.
      cov: (3, 3) initial covariance in Cartesian coordinates (m^2, m rad, rad^2); copied.
      wheelbase_m, k_left_m, k_right_m: as :func:`propagate`.
      uncertainty: "chong_kleeman" (Cartesian, first order: :func:`propagate`) or "se2"
        (body exponential coordinates of SE(2), second order: :func:`tracker.models.se2.propagate`);
        ``cov`` is held in the coordinates it names.

    With "chong_kleeman" the step is :func:`propagate`'s arithmetic on plain floats (the
    same operations in the same order, so the same bits); ``pose`` and ``cov`` are formed
    as arrays only when read, and :meth:`values` gives the recorder's nine numbers.
    """

    __slots__ = ("_pose", "_cov", "_b", "_k", "_propagate", "_f", "_arrays")

    def __init__(self, pose, cov, *, wheelbase_m: float, k_left_m: float, k_right_m: float,
                 uncertainty: str = "chong_kleeman"):
        self._pose = np.array(pose, dtype=float)
        self._cov = np.array(cov, dtype=float)
        self._b = wheelbase_m
        self._k = (k_left_m, k_right_m)
        self._propagate = None
        self._f = None  # (x, y, th, xx, xy, xt, yy, yt, tt): the chong_kleeman state
        self._arrays = True  # _pose and _cov are current
        if uncertainty == "se2":
            self._propagate = se2.propagate
            self._cov = se2.cartesian_to_body_cov(self._pose, self._cov)
        elif uncertainty == "chong_kleeman":
            (pxx, pxy, pxt), (_, pyy, pyt), (_, _, ptt) = self._cov.tolist()
            x, y, th = self._pose.tolist()
            self._f = (x, y, th, pxx, pxy, pxt, pyy, pyt, ptt)
        else:
            raise ValueError(f"uncertainty must be 'chong_kleeman' or 'se2', got {uncertainty!r}")

    def _form_arrays(self) -> None:
        x, y, th, xx, xy, xt, yy, yt, tt = self._f
        self._pose = np.array([x, y, th])
        self._cov = np.array([[xx, xy, xt], [xy, yy, yt], [xt, yt, tt]])
        self._arrays = True

    @property
    def pose(self) -> np.ndarray:
        """(3,) [x_m, y_m, theta_rad]."""
        if not self._arrays:
            self._form_arrays()
        return self._pose

    @property
    def cov(self) -> np.ndarray:
        """(3, 3) pose covariance, in the coordinates ``uncertainty`` names."""
        if not self._arrays:
            self._form_arrays()
        return self._cov

    def values(self) -> tuple[float, ...]:
        """(x, y, theta, cov xx, xy, yy, xt, yt, tt): the pose and the covariance's upper
        triangle as floats, in the order of the table's odo_* columns."""
        f = self._f
        if f is None or self._arrays:
            p, c = self._pose, self._cov
            return (p[0], p[1], p[2], c[0, 0], c[0, 1], c[1, 1], c[0, 2], c[1, 2], c[2, 2])
        return (f[0], f[1], f[2], f[3], f[4], f[6], f[5], f[7], f[8])

    def advance(self, d_left_m: float, d_right_m: float) -> None:
        """One step of wheel travel (m)."""
        if self._propagate is not None:
            self._pose, self._cov = self._propagate(self._pose, self._cov, d_left_m, d_right_m,
                                                    wheelbase_m=self._b, k_left_m=self._k[0],
                                                    k_right_m=self._k[1])
            return
        # :func:`propagate` and :func:`_wheel_noise_terms`, written out on the float state
        x, y, th, pxx, pxy, pxt, pyy, pyt, ptt = self._f
        b = self._b
        k_left_m, k_right_m = self._k
        ds = 0.5 * (d_right_m + d_left_m)
        dth = (d_right_m - d_left_m) / b
        thm = th + 0.5 * dth
        c, s = math.cos(thm), math.sin(thm)
        fa, fb = -ds * s, ds * c
        r00, r01, r02 = pxx + fa * pxt, pxy + fa * pyt, pxt + fa * ptt
        r11, r12 = pyy + fb * pyt, pyt + fb * ptt
        h = ds / (2.0 * b)
        ux, vx = 0.5 * c - h * s, 0.5 * c + h * s
        uy, vy = 0.5 * s + h * c, 0.5 * s - h * c
        ut, vt = 1.0 / b, -1.0 / b
        n_r, n_l = k_right_m * abs(d_right_m), k_left_m * abs(d_left_m)
        self._f = (x + ds * c, y + ds * s, wrap_angle(th + dth),
                   r00 + fa * r02 + (ux * ux * n_r + vx * vx * n_l),
                   r01 + fb * r02 + (ux * uy * n_r + vx * vy * n_l),
                   r02 + (ux * ut * n_r + vx * vt * n_l),
                   r11 + fb * r12 + (uy * uy * n_r + vy * vy * n_l),
                   r12 + (uy * ut * n_r + vy * vt * n_l),
                   ptt + (ut * ut * n_r + vt * vt * n_l))
        self._arrays = False
