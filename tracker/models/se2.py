"""Dead reckoning in exponential coordinates of SE(2), propagated to second order.

Why. Dead reckoning with heading noise spreads the pose along an arc ("banana") and
shortens the path: a heading error e_th makes the along-track travel D cos(e_th) ~
D (1 - e_th^2/2), so the Cartesian along-track error has mean ~ -k D^2 / (2 b^2) and a
spread of the same size, skewed. Chong-Kleeman (Cartesian, first order) has neither,
and its 3-dof 95 % region holds the true pose only 0.26 of the time after 50 m at
k = 1e-5 m^2/m (0.001 at 1e-3). In exponential coordinates of SE(2) the banana is
almost Gaussian (Long, Wolfe, Mashner & Chirikjian, "The banana distribution is
Gaussian: a localization study with exponential coordinates", RSS 2012): a pose on
an arc of length D has exponential coordinates (D, 0, th) whatever its curvature, so
the shortening disappears from the coordinates and the region, mapped back through
``exp``, is the curved band the poses really fill.

Convention (left / body error). Poses are X = (R(th), t) in SE(2), written as
arrays [x_m, y_m, theta_rad]. The odometry pose X_hat is the mean; the true pose is

    X = X_hat exp(xi),    xi = log(X_hat^-1 X) = (rho_x_m, rho_y_m, theta_rad),

with xi ~ N(0, Sigma). ``rho`` is in the frame of X_hat (body axes: forward, left).
``Sigma`` is what the trajectory columns ``odo_cov_*`` hold when
``odometry.uncertainty = "se2"`` (m^2, m rad, rad^2).

Propagation. One step of wheel travel (dL, dR) is the body increment
U = (ds cos(dth/2), ds sin(dth/2), dth) (the same midpoint model as
:mod:`tracker.models.odometry`), X' = X U exp(n) with n the body-twist error of
the wheel-travel noise, n ~ N(0, Q), Q = G diag(kR|dR|, kL|dL|) G^T,
G = d log(U(d)^-1 U(d + delta)) / d delta. Then exactly

    xi' = log(exp(a) exp(n)),    a = Ad_{U^-1} xi,

and by the Baker-Campbell-Hausdorff series, to first order in the (small, per-step) n
and second order in the (accumulated, not small) a,

    xi' = a + n + 1/2 ad_a n + 1/12 ad_a^2 n + 1/12 ad_n^2 a + ...

Its mean stays 0 to this order (a and n are independent and zero-mean); its
covariance, to first order in Q (each step's noise is small) and second order in S
(the accumulated error is not), is

    Sigma' = S + Q + 1/4 E[ad_a Q ad_a^T] + 1/12 (E[ad_a^2] Q + Q E[ad_a^2]^T)
               + 1/12 (E[ad_n^2] S + S E[ad_n^2]^T),
    S = Ad_{U^-1} Sigma Ad_{U^-1}^T,

the second-order composition of Wang & Chirikjian (2008) that Long et al. use, with
all the terms of Barfoot & Furgale (2014, "Associating uncertainty with
three-dimensional poses", eq. 55) that are of order S Q, in closed form for SE(2)
(:func:`second_order_noise`). The last term is second order in n but first in S, so
per step it is as large as the others: without it the composition over-states the
vector variance by up to 1/6 Q_th S_vv per step (46 % of the increment in the test's
Monte Carlo of one composition). The terms in S times Q are what a first-order
propagation (Sigma' = S + Q) leaves out; they are the heading spread times the
along-track noise and vice versa, and they widen the band as it curls (and, along a
long axis of S, can narrow it: exponential coordinates straighten the band).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from tracker.core.state import wrap_angle

#: the 2-D rotation generator J = [[0, -1], [1, 0]].
J2 = np.array([[0.0, -1.0], [1.0, 0.0]])
_SMALL = 1e-9


def _v_coeffs(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A = sin(th)/th, B = (1 - cos(th))/th, with their series near 0, elementwise."""
    th = np.asarray(theta, dtype=float)
    small = np.abs(th) < 1e-4
    safe = np.where(small, 1.0, th)
    th2 = th * th
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, th / 2.0 - th * th2 / 24.0, (1.0 - np.cos(safe)) / safe)
    return a, b


def exp(xi) -> np.ndarray:
    """exp: exponential coordinates (rho_x, rho_y, theta) -> pose [x, y, theta].

    Vectorised: ``xi`` of shape (3,) or (n, 3); returns the same shape.
    x + i y = (A + i B)(rho_x + i rho_y), A = sin(th)/th, B = (1 - cos th)/th; the
    heading is wrapped to [-pi, pi).
    """
    xi = np.asarray(xi, dtype=float)
    rx, ry, th = xi[..., 0], xi[..., 1], xi[..., 2]
    a, b = _v_coeffs(th)
    out = np.empty(xi.shape)
    out[..., 0] = a * rx - b * ry
    out[..., 1] = b * rx + a * ry
    out[..., 2] = (th + math.pi) % (2.0 * math.pi) - math.pi
    return out


def log(pose) -> np.ndarray:
    """log: pose [x, y, theta] -> exponential coordinates, heading in [-pi, pi).

    Vectorised like :func:`exp`; ``log(exp(xi)) == xi`` for |theta| < pi.
    """
    pose = np.asarray(pose, dtype=float)
    x, y = pose[..., 0], pose[..., 1]
    th = (pose[..., 2] + math.pi) % (2.0 * math.pi) - math.pi
    a, b = _v_coeffs(th)
    d = a * a + b * b
    out = np.empty(pose.shape)
    out[..., 0] = (a * x + b * y) / d
    out[..., 1] = (-b * x + a * y) / d
    out[..., 2] = th
    return out


def compose(p, q) -> np.ndarray:
    """The pose p q (q expressed in p's frame); (3,) or broadcastable (n, 3)."""
    p, q = np.asarray(p, dtype=float), np.asarray(q, dtype=float)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    out = np.empty(np.broadcast_shapes(p.shape, q.shape))
    out[..., 0] = p[..., 0] + c * q[..., 0] - s * q[..., 1]
    out[..., 1] = p[..., 1] + s * q[..., 0] + c * q[..., 1]
    out[..., 2] = (p[..., 2] + q[..., 2] + math.pi) % (2.0 * math.pi) - math.pi
    return out


def inverse(p) -> np.ndarray:
    """p^-1; (3,) or (n, 3)."""
    p = np.asarray(p, dtype=float)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    out = np.empty(p.shape)
    out[..., 0] = -(c * p[..., 0] + s * p[..., 1])
    out[..., 1] = s * p[..., 0] - c * p[..., 1]
    out[..., 2] = -p[..., 2]
    return out


def body_error(estimate, truth) -> np.ndarray:
    """xi = log(X_hat^-1 X): the true pose in the estimate's exponential coordinates."""
    return log(compose(inverse(estimate), truth))


def adjoint(pose) -> np.ndarray:
    """Ad_X (3x3) for X = [x, y, theta]: X exp(xi) X^-1 = exp(Ad_X xi).

    Ad_X = [[R, -J t], [0, 1]], i.e. rho -> R rho + theta (y, -x).
    """
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.array([[c, -s, pose[1]], [s, c, -pose[0]], [0.0, 0.0, 1.0]])


def increment(d_left_m: float, d_right_m: float, wheelbase_m: float) -> np.ndarray:
    """The body-frame pose increment U of one step of wheel travel (midpoint model)."""
    ds = 0.5 * (d_right_m + d_left_m)
    dth = (d_right_m - d_left_m) / wheelbase_m
    return np.array([ds * math.cos(0.5 * dth), ds * math.sin(0.5 * dth), dth])


def twist_noise(d_left_m: float, d_right_m: float, *, wheelbase_m: float, k_left_m: float,
                k_right_m: float) -> np.ndarray:
    """Q (3x3): covariance of the body-twist error n of one step, U(d + delta) = U(d) exp(n).

    Q = G diag(kR |dR|, kL |dL|) G^T with G = [R(-dth) dt/d(dR, dL); d dth/d(dR, dL)],
    the derivative of U(d)^-1 U(d + delta) at delta = 0 (exp is the identity to first
    order there). Units m^2, m rad, rad^2.
    """
    b = wheelbase_m
    ds = 0.5 * (d_right_m + d_left_m)
    h = 0.5 * (d_right_m - d_left_m) / b
    ch, sh = math.cos(h), math.sin(h)
    a = ds / (2.0 * b)
    # d t / d(dR, dL) in the step's start frame (Chong-Kleeman's Fd at heading 0) ...
    t_r = (0.5 * ch - a * sh, 0.5 * sh + a * ch)
    t_l = (0.5 * ch + a * sh, 0.5 * sh - a * ch)
    # ... seen from the step's end frame, rotated by -dth = -2h.
    c2, s2 = math.cos(2.0 * h), math.sin(2.0 * h)
    g = np.array([[c2 * t_r[0] + s2 * t_r[1], c2 * t_l[0] + s2 * t_l[1]],
                  [-s2 * t_r[0] + c2 * t_r[1], -s2 * t_l[0] + c2 * t_l[1]],
                  [1.0 / b, -1.0 / b]])
    w = np.array([k_right_m * abs(d_right_m), k_left_m * abs(d_left_m)])
    return (g * w) @ g.T


@functools.lru_cache(maxsize=16)
def _structure(n: int, rotation: int, vectors: tuple[int, ...]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """JJ = diag(J, ..., J) on the vector pairs (0 elsewhere) as a signed permutation:
    (JJ X JJ^T)[a, b] = sign[a] sign[b] X[perm[a], perm[b]]; and the 0/1 mask of the
    vector rows (n, 1)."""
    perm = np.arange(n)
    sign = np.zeros(n)
    for i in range(0, len(vectors), 2):
        ix, iy = vectors[i], vectors[i + 1]
        perm[ix], perm[iy] = iy, ix          # (J x)_x = -x_y, (J x)_y = x_x
        sign[ix], sign[iy] = -1.0, 1.0
    mask = (sign != 0.0).astype(float)[:, None]
    signs = sign[:, None] * sign[None, :]
    for arr in (perm, signs, mask):
        arr.setflags(write=False)
    return perm, signs, mask


def second_order_noise(s: np.ndarray, q: np.ndarray, *, rotation: int,
                       vectors: tuple[int, ...]) -> np.ndarray:
    """cov(log(exp(a) exp(n))) - S to order S Q: the step's noise with its second-order terms.

    log(exp(a) exp(n)) = a + n + 1/2 ad_a n + 1/12 ad_a^2 n + 1/12 ad_n^2 a + ... (BCH);
    the covariance terms of order S Q are Q + 1/4 E[ad_a Q ad_a^T] + 1/12 (E[ad_a^2] Q +
    Q E[ad_a^2]^T) + 1/12 (E[ad_n^2] S + S E[ad_n^2]^T) (module docstring).

    For a group SO(2) x| R^(2m) (x) R^p: one rotation coordinate, m planar vectors the
    rotation acts on, and p scalars it does not (SE(2) is m = 1, p = 0; the joint
    robot-target state of :mod:`tracker.estimation.invariant` has more). With a ~
    N(0, S) independent of the noise n ~ N(0, Q), ad_a n = (0, th_a J n_v - th_n J a_v),
    ad_a^2 n = (0, -th_a^2 n_v + th_a th_n a_v) on the vector part, so in closed form
    (V the vector indices, r the rotation's, JJ = diag(J, ..., J)):

      1/4 E[ad Q ad^T]_VV = 1/4 JJ (S_rr Q_VV - Q_Vr S_rV - S_Vr Q_rV + Q_rr S_VV) JJ^T,
      (E[ad_a^2] Q)_V. = -S_rr Q_V. + S_Vr Q_r.,
      (E[ad_n^2] S)_V. = -Q_rr S_V. + Q_Vr S_r.   (both zero outside the rows V).

    Args:
      s: (n, n) covariance of the accumulated error a.
      q: (n, n) covariance of the step's noise n (same coordinates).
      rotation: index of the rotation coordinate.
      vectors: indices of the vector coordinates, in (x, y) pairs.

    Returns:
      (n, n): Q plus the second-order terms (symmetric).
    """
    r = rotation
    perm, signs, mask = _structure(s.shape[0], r, tuple(vectors))
    s_r, q_r = s[:, r, None], q[:, r, None]
    # JJ zeroes every row and column outside V, so the full matrices can be used.
    qs = q_r * s_r.T
    inner = s[r, r] * q + q[r, r] * s - qs - qs.T
    e2 = mask * (s_r * q_r.T + q_r * s_r.T - s[r, r] * q - q[r, r] * s)
    return q + 0.25 * signs * inner[perm][:, perm] + (e2 + e2.T) / 12.0


@functools.lru_cache(maxsize=16)
def second_order_operator(n: int, rotation: int, vectors: tuple[int, ...]
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`second_order_noise` as one linear operator on the bracket it is built from.

    With inner = S_rr Q + Q_rr S - Q_r S_r^T - S_r Q_r^T (the bracket of both terms: the
    second is minus it on the rows V), second_order_noise(S, Q) = Q + K(inner),
    K(Y) = C1 * Y.take(perm_flat) - C2 * Y elementwise, C1 = 1/4 sign_a sign_b (the
    signed permutation JJ Y JJ^T) and C2 = (mask_a + mask_b) / 12 (the rows and columns
    V). Returns (perm_flat (n*n,), C1 (n, n), C2 (n, n)), read-only.
    """
    perm, signs, mask = _structure(n, rotation, tuple(vectors))
    flat = (perm[:, None] * n + perm[None, :]).ravel()
    c1 = 0.25 * signs
    c2 = (mask + mask.T) / 12.0
    for arr in (flat, c1, c2):
        arr.setflags(write=False)
    return flat, c1, c2


def propagate(pose, cov, d_left_m: float, d_right_m: float, *, wheelbase_m: float,
              k_left_m: float, k_right_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One dead-reckoning step in exponential coordinates, second order.

    Args:
      pose: (3,) mean pose [x_m, y_m, theta_rad] (world). Not modified.
      cov: (3, 3) covariance Sigma of xi = log(X_hat^-1 X) (m^2, m rad, rad^2).
        Not modified.
      d_left_m, d_right_m: wheel travel over the step (m).
      wheelbase_m: (m), > 0.
      k_left_m, k_right_m: wheel-travel variance per metre (m^2/m), >= 0.

    Returns:
      (pose', Sigma'): the mean moves by the midpoint model exactly as
      :func:`tracker.models.odometry.propagate`'s; Sigma' as in the module docstring.
    """
    u = increment(d_left_m, d_right_m, wheelbase_m)
    new_pose = compose(pose, u)
    new_pose[2] = wrap_angle(float(new_pose[2]))
    ad = adjoint(inverse(u))
    s = ad @ np.asarray(cov, dtype=float) @ ad.T
    q = twist_noise(d_left_m, d_right_m, wheelbase_m=wheelbase_m, k_left_m=k_left_m,
                    k_right_m=k_right_m)
    new_cov = s + second_order_noise(s, q, rotation=2, vectors=(0, 1))
    return new_pose, 0.5 * (new_cov + new_cov.T)


def cartesian_to_body_cov(pose, cov_cartesian) -> np.ndarray:
    """A Cartesian pose covariance (world x, y, theta) as a body exponential-coordinate one.

    To first order xi = [R(th)^T (t - t_hat), th - th_hat], so Sigma = T P T^T with
    T = diag(R^T, 1) (exact in the limit of small errors, as for an initial prior).
    """
    c, s = math.cos(pose[2]), math.sin(pose[2])
    t = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return t @ np.asarray(cov_cartesian, dtype=float) @ t.T


def body_to_cartesian_cov(pose, cov) -> np.ndarray:
    """The first-order Cartesian (world x, y, theta) covariance of a body exp-coordinate one.

    The inverse of :func:`cartesian_to_body_cov`: P = T^-1 Sigma T^-T, T = diag(R^T, 1).
    It is the tangent ellipse of the region at the mean (for a quick +-sigma band); the
    region itself is curved (:func:`region_points`).
    """
    c, s = math.cos(pose[2]), math.sin(pose[2])
    t = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return t @ np.asarray(cov, dtype=float) @ t.T


def mahalanobis2(xi: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """xi^T Sigma^-1 xi, rows of (n, 3) against (n, 3, 3) (or one (3,) and (3, 3))."""
    xi = np.asarray(xi, dtype=float)
    cov = np.asarray(cov, dtype=float)
    if xi.ndim == 1:
        return float(xi @ np.linalg.solve(cov, xi))
    sol = np.linalg.solve(cov, xi[:, :, None])
    return (xi[:, None, :] @ sol)[:, 0, 0]


def region_points(pose, cov, probability: float = 0.95, *, n_theta: int = 24,
                  n_phi: int = 48) -> np.ndarray:
    """Points of the surface of the pose's ``probability`` region, for drawing.

    The region is {X_hat exp(xi) : xi^T Sigma^-1 xi <= chi2_3(probability)} (3 dof).
    The surface of that ellipsoid in xi, sampled on an (n_theta x n_phi) latitude-
    longitude grid of the unit sphere, is scaled by Sigma^(1/2) and mapped through
    exp: the curved band the dead-reckoning poses fill. Its (x, y) projection's
    outline (e.g. a convex or concave hull of ``out[..., :2]``) is the region in the
    plane; for a flat outline only, the equator of the ellipsoid's heading-marginal
    can be taken instead.

    Args:
      pose: (3,) mean pose [x_m, y_m, theta_rad].
      cov: (3, 3) covariance of xi = log(X_hat^-1 X), symmetric positive semi-definite.
      probability: in (0, 1).
      n_theta, n_phi: grid size on the sphere.

    Returns:
      (n_theta, n_phi, 3) poses [x_m, y_m, theta_rad] in the world frame.
    """
    from scipy.stats import chi2

    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability}")
    c = np.asarray(cov, dtype=float)
    w, vecs = np.linalg.eigh(0.5 * (c + c.T))
    root = vecs * np.sqrt(np.clip(w, 0.0, None))  # Sigma^(1/2) up to a rotation
    r = math.sqrt(float(chi2.ppf(probability, 3)))
    lat = np.linspace(-0.5 * math.pi, 0.5 * math.pi, n_theta)
    lon = np.linspace(-math.pi, math.pi, n_phi)
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    unit = np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], axis=-1)
    xi = r * unit @ root.T
    return compose(np.asarray(pose, dtype=float), exp(xi))


class Footprint:
    """The (x, y) footprint of a pose region, rasterised (see :func:`footprint`).

    Attributes:
      origin: (2,) lower-left corner of the raster (m).
      cell_m: cell side (m).
      grid: (nx, ny) bool, True where the region reaches.
    """

    def __init__(self, origin: np.ndarray, cell_m: float, grid: np.ndarray):
        self.origin, self.cell_m, self.grid = origin, cell_m, grid

    @property
    def area_m2(self) -> float:
        return float(self.grid.sum()) * self.cell_m**2

    def contains(self, xy) -> np.ndarray:
        """(n,) bool: which of the (n, 2) points fall in a reached cell."""
        idx = np.floor((np.asarray(xy, dtype=float) - self.origin) / self.cell_m).astype(np.int64)
        nx, ny = self.grid.shape
        inside = (idx[:, 0] >= 0) & (idx[:, 0] < nx) & (idx[:, 1] >= 0) & (idx[:, 1] < ny)
        out = np.zeros(idx.shape[0], dtype=bool)
        out[inside] = self.grid[idx[inside, 0], idx[inside, 1]]
        return out


def footprint(pose, cov, probability: float = 0.95, *, cell_m: float | None = None,
              n_samples: int = 200_000, seed: int = 0) -> Footprint:
    """The (x, y) footprint of the ``probability`` region (all headings), rasterised.

    The region's solid ellipsoid in xi is sampled uniformly (``n_samples`` points,
    seeded), mapped through exp, and the plane cells of side ``cell_m`` (default: 1/200
    of the footprint's larger extent) that receive a point are marked: the curved
    footprint, accurate to about a cell along its outline (a little under, where the
    ellipsoid is thin).
    """
    from scipy.stats import chi2

    rng = np.random.default_rng(seed)
    c = np.asarray(cov, dtype=float)
    w, vecs = np.linalg.eigh(0.5 * (c + c.T))
    root = vecs * np.sqrt(np.clip(w, 0.0, None))
    u = rng.standard_normal((n_samples, 3))
    u *= (rng.random(n_samples) ** (1.0 / 3.0) / np.linalg.norm(u, axis=1))[:, None]
    xi = math.sqrt(float(chi2.ppf(probability, 3))) * u @ root.T
    xy = compose(np.asarray(pose, dtype=float), exp(xi))[:, :2]
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    cell = cell_m or float(max(hi - lo)) / 200.0
    idx = np.floor((xy - lo) / cell).astype(np.int64)
    grid = np.zeros(tuple(idx.max(axis=0) + 1), dtype=bool)
    grid[idx[:, 0], idx[:, 1]] = True
    return Footprint(lo, cell, grid)


def footprint_area_m2(pose, cov, probability: float = 0.95, **kwargs) -> float:
    """Area (m^2) of :func:`footprint` (same arguments)."""
    return footprint(pose, cov, probability, **kwargs).area_m2
