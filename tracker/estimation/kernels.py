"""The invariant filter's per-step arithmetic, compiled (numba): the cv predict and an update.

Why compiled: written on Python floats (issue 12's earlier rounds) a cv predict was about
300 float operations of the interpreter and an update a dozen numpy calls around them,
some 30 us of every 50 Hz control step against a bare loop of about 14 us. Compiled,
each is one call (most of its cost is the call itself).

Why these are the same numbers as the float and numpy code they replace, bit for bit:

- every expression keeps the operations and their order, and numba compiles without
  fast-math, so LLVM neither fuses a multiply and an add nor reorders a sum;
- ``math`` functions are the C library's, as CPython's are, and ``%`` on floats keeps
  Python's sign rule (numba implements CPython's ``float_rem``);
- the update's four products were numpy's ``dot`` (OpenBLAS): on this x86-64 machine
  its small gemm and syrk kernels form each element as an in-order chain of fused
  multiply-adds from zero, and its gemv of a 2-column matrix as
  fma(a0, b0, a1 * b1). :func:`fma` is LLVM's ``llvm.fma.f64`` (a correctly rounded
  fused multiply-add, the instruction where there is one), so the chains below are
  those elements exactly (tests/test_invariant.py checks them against ``np.dot``).

``cache=True`` keeps the compiled code beside this file (or in numba's user cache where
that is read-only, as in an installed wheel), so only the first run on a machine pays
the compilation.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba.core import types
from numba.extending import intrinsic

from tracker.core.state import TWO_PI

ROTATION = 2  # index of xi_th in the state layout (invariant.ROTATION)


@intrinsic
def fma(typingctx, a, b, c):
    """a * b + c rounded once (``llvm.fma.f64``), as OpenBLAS's kernels form products."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return sig, codegen


_jit = numba.njit(cache=True, nogil=True)


@_jit
def wrap_angle(a: float) -> float:
    """:func:`tracker.core.state.wrap_angle` (the same expression, the same bits)."""
    return (a + math.pi) % TWO_PI - math.pi


@_jit
def v_matrix(th: float) -> tuple[float, float]:
    """(A, B) of V(th) = A I + B J, as ``invariant._v_matrix`` (``th ** 3.0`` is the C
    library's ``pow``, as CPython's ``th ** 3``)."""
    if abs(th) < 1e-4:
        return 1.0 - th * th / 6.0, 0.5 * th - th**3.0 / 24.0
    return math.sin(th) / th, (1.0 - math.cos(th)) / th


@_jit
def gemm_fma(a, b, out) -> None:
    """out = a @ b as OpenBLAS forms it here: each element an in-order fma chain from 0."""
    n, k = a.shape
    m = b.shape[1]
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for t in range(k):
                acc = fma(a[i, t], b[t, j], acc)
            out[i, j] = acc


@_jit
def gemv2_fma(a, z0: float, z1: float, out) -> None:
    """out = a @ (z0, z1), a (n, 2), as OpenBLAS's gemv forms it here."""
    for i in range(a.shape[0]):
        out[i] = fma(a[i, 0], z0, a[i, 1] * z1)


@_jit
def cv_predict(x, buf, src: int, dst: int, cfg, d_left_m: float, d_right_m: float,
               k_scale: float) -> bool:
    """One cv predict: the mean in place in ``x``, ``buf[dst]`` = P' from ``buf[src]``.

    :meth:`tracker.estimation.invariant.InvariantEstimator.predict`'s mean and Z, then
    :func:`tracker.estimation.invariant._cv_covariance_step`'s P' (see both for the
    algebra); the same expressions, line for line.

    Args:
      x: (7,) the estimate, moved in place.
      buf: (rows, 49) the filter's covariance rows; src the current one, dst the new.
      cfg: (wheelbase, k_left, k_right, dt, qa, qb, qc).
      d_left_m, d_right_m: the step's wheel travel; k_scale: the wheel-noise scale.

    Returns:
      whether every element of P' is finite.
    """
    b, k_left, k_right, dt, qa, qb, qc = (cfg[0], cfg[1], cfg[2], cfg[3], cfg[4], cfg[5],
                                          cfg[6])
    # the mean: the midpoint odometry step and the cv target
    ds = 0.5 * (d_right_m + d_left_m)
    dth = (d_right_m - d_left_m) / b
    thm = x[2] + 0.5 * dth
    x[0] += ds * math.cos(thm)
    x[1] += ds * math.sin(thm)
    x[2] = wrap_angle(x[2] + dth)
    x[3] += dt * x[5]
    x[4] += dt * x[6]
    # Z = Ad G sqrt(w)
    h = 0.5 * (d_right_m - d_left_m) / b
    ch, sh = math.cos(h), math.sin(h)
    a = ds / (2.0 * b)
    tr0, tr1 = 0.5 * ch - a * sh, 0.5 * sh + a * ch
    tl0, tl1 = 0.5 * ch + a * sh, 0.5 * sh - a * ch
    c2, s2 = math.cos(2.0 * h), math.sin(2.0 * h)
    wr = math.sqrt(k_right * k_scale * abs(d_right_m))
    wl = math.sqrt(k_left * k_scale * abs(d_left_m))
    g0r, g1r = (c2 * tr0 + s2 * tr1) * wr, (-s2 * tr0 + c2 * tr1) * wr
    g0l, g1l = (c2 * tl0 + s2 * tl1) * wl, (-s2 * tl0 + c2 * tl1) * wl
    gr, gl = wr / b, -wl / b
    c, sn = math.cos(x[2]), math.sin(x[2])
    x0, x1, x3, x4, x5, x6 = x[0], x[1], x[3], x[4], x[5], x[6]
    z00, z01 = c * g0r - sn * g1r + x1 * gr, c * g0l - sn * g1l + x1 * gl
    z10, z11 = sn * g0r + c * g1r - x0 * gr, sn * g0l + c * g1l - x0 * gl
    z20, z21 = gr, gl
    z30, z31 = x4 * gr, x4 * gl
    z40, z41 = -x3 * gr, -x3 * gl
    z50, z51 = x6 * gr, x6 * gl
    z60, z61 = -x5 * gr, -x5 * gl
    # the covariance step (upper triangle read)
    p = buf[src]
    p00, p01, p02, p03, p04, p05, p06 = p[0], p[1], p[2], p[3], p[4], p[5], p[6]
    p11, p12, p13, p14, p15, p16 = p[8], p[9], p[10], p[11], p[12], p[13]
    p22, p23, p24, p25, p26 = p[16], p[17], p[18], p[19], p[20]
    p33, p34, p35, p36 = p[24], p[25], p[26], p[27]
    p44, p45, p46 = p[32], p[33], p[34]
    p55, p56 = p[40], p[41]
    p66 = p[48]
    s03 = p03 + dt * p05
    s04 = p04 + dt * p06
    s13 = p13 + dt * p15
    s14 = p14 + dt * p16
    s23 = p23 + dt * p25
    s24 = p24 + dt * p26
    s33 = (p33 + dt * p35) + dt * (p35 + dt * p55)
    s34 = (p34 + dt * p45) + dt * (p36 + dt * p56)
    s35 = (p35 + dt * p55)
    s36 = (p36 + dt * p56)
    s44 = (p44 + dt * p46) + dt * (p46 + dt * p66)
    s45 = (p45 + dt * p56)
    s46 = (p46 + dt * p66)
    m00 = z00 * z00 + z01 * z01
    m01 = z00 * z10 + z01 * z11
    m02 = z00 * z20 + z01 * z21
    m03 = z00 * z30 + z01 * z31
    m04 = z00 * z40 + z01 * z41
    m05 = z00 * z50 + z01 * z51
    m06 = z00 * z60 + z01 * z61
    m11 = z10 * z10 + z11 * z11
    m12 = z10 * z20 + z11 * z21
    m13 = z10 * z30 + z11 * z31
    m14 = z10 * z40 + z11 * z41
    m15 = z10 * z50 + z11 * z51
    m16 = z10 * z60 + z11 * z61
    m22 = z20 * z20 + z21 * z21
    m23 = z20 * z30 + z21 * z31
    m24 = z20 * z40 + z21 * z41
    m25 = z20 * z50 + z21 * z51
    m26 = z20 * z60 + z21 * z61
    m33 = z30 * z30 + z31 * z31 + qa
    m34 = z30 * z40 + z31 * z41
    m35 = z30 * z50 + z31 * z51 + qb
    m36 = z30 * z60 + z31 * z61
    m44 = z40 * z40 + z41 * z41 + qa
    m45 = z40 * z50 + z41 * z51
    m46 = z40 * z60 + z41 * z61 + qb
    m55 = z50 * z50 + z51 * z51 + qc
    m56 = z50 * z60 + z51 * z61
    m66 = z60 * z60 + z61 * z61 + qc
    i00 = p22 * m00 + m22 * p00 - m02 * p02 - p02 * m02
    i01 = p22 * m01 + m22 * p01 - m02 * p12 - p02 * m12
    i03 = p22 * m03 + m22 * s03 - m02 * s23 - p02 * m23
    i04 = p22 * m04 + m22 * s04 - m02 * s24 - p02 * m24
    i05 = p22 * m05 + m22 * p05 - m02 * p25 - p02 * m25
    i06 = p22 * m06 + m22 * p06 - m02 * p26 - p02 * m26
    i11 = p22 * m11 + m22 * p11 - m12 * p12 - p12 * m12
    i13 = p22 * m13 + m22 * s13 - m12 * s23 - p12 * m23
    i14 = p22 * m14 + m22 * s14 - m12 * s24 - p12 * m24
    i15 = p22 * m15 + m22 * p15 - m12 * p25 - p12 * m25
    i16 = p22 * m16 + m22 * p16 - m12 * p26 - p12 * m26
    i33 = p22 * m33 + m22 * s33 - m23 * s23 - s23 * m23
    i34 = p22 * m34 + m22 * s34 - m23 * s24 - s23 * m24
    i35 = p22 * m35 + m22 * s35 - m23 * p25 - s23 * m25
    i36 = p22 * m36 + m22 * s36 - m23 * p26 - s23 * m26
    i44 = p22 * m44 + m22 * s44 - m24 * s24 - s24 * m24
    i45 = p22 * m45 + m22 * s45 - m24 * p25 - s24 * m25
    i46 = p22 * m46 + m22 * s46 - m24 * p26 - s24 * m26
    i55 = p22 * m55 + m22 * p55 - m25 * p25 - p25 * m25
    i56 = p22 * m56 + m22 * p56 - m25 * p26 - p25 * m26
    i66 = p22 * m66 + m22 * p66 - m26 * p26 - p26 * m26
    o00 = p00 + m00 + 0.25 * i11 - i00 / 6.0
    o01 = p01 + m01 - 0.25 * i01 - i01 / 6.0
    o02 = p02 + m02
    o03 = s03 + m03 + 0.25 * i14 - i03 / 6.0
    o04 = s04 + m04 - 0.25 * i13 - i04 / 6.0
    o05 = p05 + m05 + 0.25 * i16 - i05 / 6.0
    o06 = p06 + m06 - 0.25 * i15 - i06 / 6.0
    o11 = p11 + m11 + 0.25 * i00 - i11 / 6.0
    o12 = p12 + m12
    o13 = s13 + m13 - 0.25 * i04 - i13 / 6.0
    o14 = s14 + m14 + 0.25 * i03 - i14 / 6.0
    o15 = p15 + m15 - 0.25 * i06 - i15 / 6.0
    o16 = p16 + m16 + 0.25 * i05 - i16 / 6.0
    o22 = p22 + m22
    o23 = s23 + m23
    o24 = s24 + m24
    o25 = p25 + m25
    o26 = p26 + m26
    o33 = s33 + m33 + 0.25 * i44 - i33 / 6.0
    o34 = s34 + m34 - 0.25 * i34 - i34 / 6.0
    o35 = s35 + m35 + 0.25 * i46 - i35 / 6.0
    o36 = s36 + m36 - 0.25 * i45 - i36 / 6.0
    o44 = s44 + m44 + 0.25 * i33 - i44 / 6.0
    o45 = s45 + m45 - 0.25 * i36 - i45 / 6.0
    o46 = s46 + m46 + 0.25 * i35 - i46 / 6.0
    o55 = p55 + m55 + 0.25 * i66 - i55 / 6.0
    o56 = p56 + m56 - 0.25 * i56 - i56 / 6.0
    o66 = p66 + m66 + 0.25 * i55 - i66 / 6.0
    q = buf[dst]
    q[0], q[1], q[2], q[3], q[4], q[5], q[6] = o00, o01, o02, o03, o04, o05, o06
    q[7], q[8], q[9], q[10], q[11], q[12], q[13] = o01, o11, o12, o13, o14, o15, o16
    q[14], q[15], q[16], q[17], q[18], q[19], q[20] = o02, o12, o22, o23, o24, o25, o26
    q[21], q[22], q[23], q[24], q[25], q[26], q[27] = o03, o13, o23, o33, o34, o35, o36
    q[28], q[29], q[30], q[31], q[32], q[33], q[34] = o04, o14, o24, o34, o44, o45, o46
    q[35], q[36], q[37], q[38], q[39], q[40], q[41] = o05, o15, o25, o35, o45, o55, o56
    q[42], q[43], q[44], q[45], q[46], q[47], q[48] = o06, o16, o26, o36, o46, o56, o66
    # (a sum is finite only if every term is, unless the sum itself overflows)
    total = 0.0
    for j in range(49):
        total += q[j]
    if math.isfinite(total):
        return True
    for j in range(49):
        if not math.isfinite(q[j]):
            return False
    return True


@_jit
def _hz_pz(h00, h01, h11, gx, gy, cx, cy, exx, exy, eyy, ext, eyt, ttt):
    """Hz Pz (3 x 3, row-major) for one measurement: ``InvariantEstimator._measurement``'s
    loop body."""
    # Gz^T Hd Gz: columns e_x, e_y, th with the th column (-cy, cx)
    a02 = -cy * h00 + cx * h01
    a12 = -cy * h01 + cx * h11
    a22 = -cy * a02 + cx * a12
    k02, k12, k22 = a02 + 0.5 * gy, a12 - 0.5 * gx, a22 - gx * cx - gy * cy
    return (h00 * exx + h01 * exy + k02 * ext,
            h00 * exy + h01 * eyy + k02 * eyt,
            h00 * ext + h01 * eyt + k02 * ttt,
            h01 * exx + h11 * exy + k12 * ext,
            h01 * exy + h11 * eyy + k12 * eyt,
            h01 * ext + h11 * eyt + k12 * ttt,
            k02 * exx + k12 * exy + k22 * ext,
            k02 * exy + k12 * eyy + k22 * eyt,
            k02 * ext + k12 * eyt + k22 * ttt)


@_jit
def measurement(x, p, ht, target: bool, lx: float, ly: float, robot_frame: bool):
    """h, H^T (written into ``ht``) and the second-order terms, as floats.

    :meth:`tracker.estimation.invariant.InvariantEstimator._measurement` (its docstring
    gives the algebra), the same expressions in the same order.

    Args:
      x: (n,) the estimate; p: (n, n) its error covariance; ht: (n, 2) written.
      target: the target (True) or the landmark at (lx, ly).
      robot_frame: robot-frame bearings (else world-frame).

    Returns:
      (h_range, h_bearing, mean_r, mean_b, extra_rr, extra_rb, extra_bb).
    """
    if target:
        dx, dy = x[3] - x[0], x[4] - x[1]
        cx, cy = dx, dy
    else:
        dx, dy = lx - x[0], ly - x[1]
        cx, cy = -x[0], -x[1]
    r2 = dx * dx + dy * dy
    r = math.sqrt(r2)
    psi = math.atan2(dy, dx)
    hx1 = wrap_angle(psi - x[2]) if robot_frame else psi
    ht[0, 0], ht[1, 0] = -dx / r, -dy / r
    ht[0, 1], ht[1, 1] = dy / r2, -dx / r2
    if target:
        ht[3, 0], ht[4, 0] = dx / r, dy / r
        ht[3, 1], ht[4, 1] = -dy / r2, dx / r2
        ht[2, 0] = 0.0
        ht[2, 1] = 0.0 if robot_frame else 1.0
        exx = p[3, 3] + p[0, 0] - p[3, 0] - p[0, 3]
        exy = p[3, 4] + p[0, 1] - p[3, 1] - p[0, 4]
        eyy = p[4, 4] + p[1, 1] - p[4, 1] - p[1, 4]
        ext = p[3, 2] - p[0, 2]
        eyt = p[4, 2] - p[1, 2]
    else:
        px, py = x[0], x[1]
        ht[3, 0] = ht[4, 0] = ht[3, 1] = ht[4, 1] = 0.0
        ht[2, 0] = -(dx * -py + dy * px) / r
        ht[2, 1] = -(dx * px + dy * py) / r2 - (1.0 if robot_frame else 0.0)
        exx, exy, eyy = p[0, 0], p[0, 1], p[1, 1]
        ext, eyt = -p[0, 2], -p[1, 2]
    ttt = p[2, 2]
    r3, r4 = r2 * r, r2 * r2
    # Hz_i = Gz^T Hd_i Gz + g_ix Bz_x + g_iy Bz_y, Gz = [[1, 0, -cy], [0, 1, cx]]
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = _hz_pz(
        dy * dy / r3, -dx * dy / r3, dx * dx / r3, dx / r, dy / r, cx, cy,
        exx, exy, eyy, ext, eyt, ttt)
    b00, b01, b02, b10, b11, b12, b20, b21, b22 = _hz_pz(
        2 * dx * dy / r4, (dy * dy - dx * dx) / r4, -2 * dx * dy / r4, -dy / r2, dx / r2,
        cx, cy, exx, exy, eyy, ext, eyt, ttt)
    m0 = 0.5 * (a00 + a11 + a22)
    m1 = 0.5 * (b00 + b11 + b22)
    # tr(A B) = sum_ij A_ij B_ji
    e00 = (a00 * a00 + a11 * a11 + a22 * a22
           + 2.0 * (a01 * a10 + a02 * a20 + a12 * a21))
    e11 = (b00 * b00 + b11 * b11 + b22 * b22
           + 2.0 * (b01 * b10 + b02 * b20 + b12 * b21))
    e01 = (a00 * b00 + a01 * b10 + a02 * b20 + a10 * b01 + a11 * b11 + a12 * b21
           + a20 * b02 + a21 * b12 + a22 * b22)
    return r, hx1, m0, m1, 0.5 * e00, 0.5 * e01, 0.5 * e11


@_jit
def retract(x, d, vectors, ctrv_heading: int) -> None:
    """X_hat <- exp(delta) X_hat in place, as ``RightInvariantEKF.retract``."""
    dth = d[ROTATION]
    c, s = math.cos(dth), math.sin(dth)
    a, b = v_matrix(dth)
    for i in range(0, vectors.size, 2):
        ix, iy = vectors[i], vectors[i + 1]
        px, py = x[ix], x[iy]
        ex, ey = d[ix], d[iy]
        x[ix] = c * px - s * py + a * ex - b * ey
        x[iy] = s * px + c * py + b * ex + a * ey
    x[ROTATION] = wrap_angle(x[ROTATION] + dth)
    if ctrv_heading >= 0:
        h = ctrv_heading
        x[h] = wrap_angle(x[h] + dth + d[h])
        x[h + 1] += d[h + 1]
        x[h + 2] += d[h + 2]


@_jit
def update(x, buf, src: int, dst: int, ht, vectors, ctrv_heading: int, cfg, target: bool,
           lx: float, ly: float, range_m: float, bearing_rad: float):
    """Measurement, gate, update and retraction of one observation; (accepted, NIS).

    ``InvariantEstimator.update``'s innovation from :func:`measurement`, then
    ``RightInvariantEKF.update_invariant``: M = P H^T, S as 2 x 2 scalars (R + the
    second-order term + H M over the first five rows), its Cholesky factor L, NIS =
    |L^-1 y|^2; if accepted, W = M L^-T, P' = P - W W^T into ``buf[dst]`` and the
    correction W L^-1 y retracted into ``x``. The products are numpy's (OpenBLAS's)
    elements, formed as :func:`fma` chains (module docstring).

    Args:
      x: (n,) the estimate, corrected in place if accepted.
      buf: (rows, n * n) covariance rows; src the current one, dst the new (written
        only if accepted).
      ht: (n, 2) scratch for H^T (left holding this observation's).
      vectors, ctrv_heading: the state layout (``RightInvariantEKF``'s).
      cfg: (R_rr, R_bb, gate, robot-frame bearings 1.0 / world-frame 0.0).
      target, lx, ly: the target, or the landmark at (lx, ly); range_m, bearing_rad:
        the observation.
    """
    n = x.size
    p = buf[src].reshape(n, n)
    robot_frame = cfg[3] != 0.0
    hx0, hx1, mr, mb, e00, e01, e11 = measurement(x, p, ht, target, lx, ly, robot_frame)
    y0 = range_m - (hx0 + mr)
    y1 = wrap_angle(bearing_rad - (hx1 + mb))
    pht = np.empty((n, 2))
    gemm_fma(p, ht, pht)
    s00, s01, s11 = cfg[0] + e00, e01, cfg[1] + e11
    for i in range(5):
        m0, m1 = pht[i, 0], pht[i, 1]
        h0, h1 = ht[i, 0], ht[i, 1]
        s00 += h0 * m0
        s01 += h0 * m1
        s11 += h1 * m1
    l00 = math.sqrt(s00)
    l10 = s01 / l00
    l11 = math.sqrt(s11 - l10 * l10)
    z0 = y0 / l00
    z1 = (y1 - l10 * z0) / l11
    nis = z0 * z0 + z1 * z1
    if not nis <= cfg[2]:
        return False, nis
    li = np.empty((2, 2))
    li[0, 0], li[0, 1] = 1.0 / l00, -l10 / (l00 * l11)
    li[1, 0], li[1, 1] = 0.0, 1.0 / l11
    w = np.empty((n, 2))
    gemm_fma(pht, li, w)
    q = buf[dst].reshape(n, n)
    for i in range(n):
        for j in range(n):
            q[i, j] = p[i, j] - fma(w[i, 1], w[j, 1], fma(w[i, 0], w[j, 0], 0.0))
    d = np.empty(n)
    gemv2_fma(w, z0, z1, d)
    retract(x, d, vectors, ctrv_heading)
    return True, nis


# (row, column) of the first-order Cartesian covariance that the estimate columns read
# (InvariantEstimator.estimate_rows), in the order cartesian_entries writes them.
CARTESIAN_ENTRIES = ((0, 0), (0, 1), (1, 1), (2, 2), (3, 3), (3, 4), (4, 4), (3, 0), (3, 1),
                     (0, 4), (4, 1))


@_jit
def cartesian_entries(x_rows, p_rows, vectors, ctrv_heading: int, out) -> None:
    """The :data:`CARTESIAN_ENTRIES` of T^-1 P T^-T for every row, into ``out`` (rows, 11).

    T^-1 = I with the rotation column (-x_iy, x_ix) on each world vector (and 1 on a ctrv
    heading): ``InvariantEstimator.estimate_rows`` formed the whole stack as numpy's
    ``t_inv @ p_rows @ t_inv^T``, whose elements are in-order fma chains (module
    docstring); these are the same chains, for the entries that are read, without
    forming T or the full products (rows 0-4 of T P, then 11 dot products).

    Args:
      x_rows: (rows, n) the states; p_rows: (rows, n, n) the covariances of xi.
      vectors, ctrv_heading: the state layout (``RightInvariantEKF``'s).
    """
    rows, n = x_rows.shape
    t = np.zeros((5, n))  # rows 0-4 of T^-1 (all that the entries read)
    tp = np.empty((5, n))
    for i in range(rows):
        x = x_rows[i]
        p = p_rows[i]
        for a in range(5):
            for k in range(n):
                t[a, k] = 1.0 if a == k else 0.0
        for j in range(0, vectors.size, 2):
            ix, iy = vectors[j], vectors[j + 1]
            if ix < 5:
                t[ix, ROTATION] = -x[iy]
            if iy < 5:
                t[iy, ROTATION] = x[ix]
        if 0 <= ctrv_heading < 5:
            t[ctrv_heading, ROTATION] = 1.0
        for a in range(5):
            for b in range(n):
                acc = 0.0
                for k in range(n):
                    acc = fma(t[a, k], p[k, b], acc)
                tp[a, b] = acc
        for e in range(len(CARTESIAN_ENTRIES)):
            a, b = CARTESIAN_ENTRIES[e]
            acc = 0.0
            for k in range(n):
                acc = fma(tp[a, k], t[b, k], acc)
            out[i, e] = acc


# ---- the aligned chart's predict (tracker.estimation.aligned) ----------------------


@_jit
def aligned_predict(x, buf, src: int, dst: int, cfg, d_left_m: float, d_right_m: float,
                    k_scale: float) -> bool:
    """The aligned chart's predict (:mod:`tracker.estimation.aligned`): the mean in place
    in ``x``, ``buf[dst]`` = P' from ``buf[src]``; ``AlignedEstimator._covariance_step``'s
    algebra in loops, equal to its numpy to rounding (tests/test_aligned.py). ``cfg`` =
    (wheelbase, k_left, k_right, dt, qa, qb, qc). Returns whether P' is finite."""
    b, k_left, k_right, dt, qa, qb, qc = (cfg[0], cfg[1], cfg[2], cfg[3], cfg[4], cfg[5],
                                          cfg[6])
    ds = 0.5 * (d_right_m + d_left_m)
    dth = (d_right_m - d_left_m) / b
    thm = x[2] + 0.5 * dth
    x[0] += ds * math.cos(thm)
    x[1] += ds * math.sin(thm)
    x[2] = wrap_angle(x[2] + dth)
    x[3] += dt * x[5]
    x[4] += dt * x[6]
    h = 0.5 * (d_right_m - d_left_m) / b
    ch, sh = math.cos(h), math.sin(h)
    a = ds / (2.0 * b)
    tr0, tr1 = 0.5 * ch - a * sh, 0.5 * sh + a * ch
    tl0, tl1 = 0.5 * ch + a * sh, 0.5 * sh - a * ch
    c2, s2 = math.cos(2.0 * h), math.sin(2.0 * h)
    wr = math.sqrt(k_right * k_scale * abs(d_right_m))
    wl = math.sqrt(k_left * k_scale * abs(d_left_m))
    g0r, g1r = (c2 * tr0 + s2 * tr1) * wr, (-s2 * tr0 + c2 * tr1) * wr
    g0l, g1l = (c2 * tl0 + s2 * tl1) * wl, (-s2 * tl0 + c2 * tl1) * wl
    c, sn = math.cos(x[2]), math.sin(x[2])
    gx0, gx1 = c * g0r - sn * g1r, c * g0l - sn * g1l
    gy0, gy1 = sn * g0r + c * g1r, sn * g0l + c * g1l
    gt0, gt1 = wr / b, -wl / b
    dx, dy = x[3] - x[0], x[4] - x[1]
    z = np.empty((7, 2))
    z[0, 0], z[0, 1] = gx0 + x[1] * gt0, gx1 + x[1] * gt1
    z[1, 0], z[1, 1] = gy0 - x[0] * gt0, gy1 - x[0] * gt1
    z[2, 0], z[2, 1] = gt0, gt1
    z[3, 0], z[3, 1] = -gx0 + dy * gt0, -gx1 + dy * gt1
    z[4, 0], z[4, 1] = -gy0 - dx * gt0, -gy1 - dx * gt1
    z[5, 0], z[5, 1] = x[6] * gt0, x[6] * gt1
    z[6, 0], z[6, 1] = -x[5] * gt0, -x[5] * gt1
    m = np.empty((7, 7))
    for i in range(7):
        for j in range(7):
            m[i, j] = z[i, 0] * z[j, 0] + z[i, 1] * z[j, 1]
    for i in (3, 4):
        m[i, i] += qa
        m[i, i + 2] += qb
        m[i + 2, i] += qb
        m[i + 2, i + 2] += qc
    mth = m[2, 2]
    ex, ey = gt0 * gx0 + gt1 * gx1, gt0 * gy0 + gt1 * gy1
    x[3] += -0.5 * mth * dx - ey
    x[4] += -0.5 * mth * dy + ex
    x[5] -= 0.5 * mth * x[5]
    x[6] -= 0.5 * mth * x[6]
    # S = F P F^T
    s = buf[src].reshape(7, 7).copy()
    for j in range(7):
        s[3, j] += dt * s[5, j]
        s[4, j] += dt * s[6, j]
    for i in range(7):
        s[i, 3] += dt * s[i, 5]
        s[i, 4] += dt * s[i, 6]
    p = np.empty((7, 7))
    # robot block: S_rr + M_rr + se2 second-order terms (vectors (0, 1), rotation 2)
    inner = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            inner[i, j] = (s[2, 2] * m[i, j] + m[2, 2] * s[i, j] - m[i, 2] * s[j, 2]
                           - s[i, 2] * m[j, 2])
    perm = (1, 0, 2)
    sign = (-1.0, 1.0, 0.0)
    for i in range(3):
        for j in range(3):
            e2ij = 0.0
            if i < 2:
                e2ij += (s[i, 2] * m[j, 2] + m[i, 2] * s[j, 2] - s[2, 2] * m[i, j]
                         - m[2, 2] * s[i, j])
            if j < 2:
                e2ij += (s[j, 2] * m[i, 2] + m[j, 2] * s[i, 2] - s[2, 2] * m[j, i]
                         - m[2, 2] * s[j, i])
            p[i, j] = (s[i, j] + m[i, j] + 0.25 * sign[i] * sign[j] * inner[perm[i], perm[j]]
                       + e2ij / 12.0)
    # target block: S_ww + M_ww + M_thth (JJ S_ww JJ^T - S_ww), (J A J^T) = [[a11, -a10],
    # [-a01, a00]] per 2 x 2 block
    for bi in (3, 5):
        for bj in (3, 5):
            a00, a01 = s[bi, bj], s[bi, bj + 1]
            a10, a11 = s[bi + 1, bj], s[bi + 1, bj + 1]
            p[bi, bj] = a00 + m[bi, bj] + mth * (a11 - a00)
            p[bi, bj + 1] = a01 + m[bi, bj + 1] + mth * (-a10 - a01)
            p[bi + 1, bj] = a10 + m[bi + 1, bj] + mth * (-a01 - a10)
            p[bi + 1, bj + 1] = a11 + m[bi + 1, bj + 1] + mth * (a00 - a11)
    # cross block
    cpx, cpy, cth = m[0, 2], m[1, 2], m[2, 2]
    for j in range(3, 7):
        jp = j + 1 if j in (3, 5) else j - 1  # the other column of j's (x, y) pair
        a0p = -cth * s[1, jp] + cpy * s[2, jp]
        a1p = cth * s[0, jp] - cpx * s[2, jp]
        # (ad) JJ^T: column pair (a, b) -> (-b, a)
        if j in (3, 5):
            adj0, adj1 = -a0p, -a1p
        else:
            adj0, adj1 = a0p, a1p
        em0 = -cth * s[0, j] + cpx * s[2, j]
        em1 = -cth * s[1, j] + cpy * s[2, j]
        ea0 = -s[2, 2] * m[0, j] + s[0, 2] * m[2, j]
        ea1 = -s[2, 2] * m[1, j] + s[1, 2] * m[2, j]
        p[0, j] = (s[0, j] + m[0, j] - 0.5 * mth * s[0, j] + 0.5 * adj0 + em0 / 12.0
                   + ea0 / 12.0)
        p[1, j] = (s[1, j] + m[1, j] - 0.5 * mth * s[1, j] + 0.5 * adj1 + em1 / 12.0
                   + ea1 / 12.0)
        p[2, j] = s[2, j] + m[2, j] - 0.5 * mth * s[2, j]
    for i in range(3):
        for j in range(3, 7):
            p[j, i] = p[i, j]
    q = buf[dst]
    finite = True
    for i in range(7):
        for j in range(7):
            v = 0.5 * (p[i, j] + p[j, i])
            q[7 * i + j] = v
            if not math.isfinite(v):
                finite = False
    return finite


@_jit
def aligned_update(x, buf, src: int, dst: int, cfg, range_m: float, bearing_rad: float):
    """The aligned chart's update of one robot-frame observation of the target:
    ``AlignedEstimator.update_numpy`` compiled (h, H on w_T, Gelb's second-order terms,
    the gate, K, P - K S K^T, the retraction and its reset). ``cfg`` = (R_rr, R_bb, gate,
    -). Writes ``buf[dst]`` and moves ``x`` only if accepted; returns (accepted, NIS)."""
    r_rr, r_bb, gate = cfg[0], cfg[1], cfg[2]
    p = buf[src].reshape(7, 7)
    dx, dy = x[3] - x[0], x[4] - x[1]
    r2 = dx * dx + dy * dy
    r = math.sqrt(r2)
    hb_ = wrap_angle(math.atan2(dy, dx) - x[2])
    # H on w_T: range (dx, dy) / r, bearing (-dy, dx) / r^2
    h00, h01, h10, h11 = dx / r, dy / r, -dy / r2, dx / r2
    w00, w01, w11 = p[3, 3], p[3, 4], p[4, 4]
    r3, r4 = r2 * r, r2 * r2
    # Hessians in d: range (I - u u^T) / r, bearing
    ra, rb, rc = dy * dy / r3, -dx * dy / r3, dx * dx / r3
    ba, bb, bc = 2 * dx * dy / r4, (dy * dy - dx * dx) / r4, -2 * dx * dy / r4
    # A = Hr Pw, B = Hb Pw (2 x 2)
    a00, a01 = ra * w00 + rb * w01, ra * w01 + rb * w11
    a10, a11 = rb * w00 + rc * w01, rb * w01 + rc * w11
    b00, b01 = ba * w00 + bb * w01, ba * w01 + bb * w11
    b10, b11 = bb * w00 + bc * w01, bb * w01 + bc * w11
    m0, m1 = 0.5 * (a00 + a11), 0.5 * (b00 + b11)
    e00 = 0.5 * (a00 * a00 + a01 * a10 + a10 * a01 + a11 * a11)
    e01 = 0.5 * (a00 * b00 + a01 * b10 + a10 * b01 + a11 * b11)
    e11 = 0.5 * (b00 * b00 + b01 * b10 + b10 * b01 + b11 * b11)
    y0 = range_m - (r + m0)
    y1 = wrap_angle(bearing_rad - (hb_ + m1))
    # M = P H^T (7 x 2), S = H M + R + E
    mm = np.empty((7, 2))
    for i in range(7):
        mm[i, 0] = p[i, 3] * h00 + p[i, 4] * h01
        mm[i, 1] = p[i, 3] * h10 + p[i, 4] * h11
    s00 = h00 * mm[3, 0] + h01 * mm[4, 0] + r_rr + e00
    s01 = h00 * mm[3, 1] + h01 * mm[4, 1] + e01
    s11 = h10 * mm[3, 1] + h11 * mm[4, 1] + r_bb + e11
    det = s00 * s11 - s01 * s01
    i00, i01, i11 = s11 / det, -s01 / det, s00 / det
    nis = y0 * (i00 * y0 + i01 * y1) + y1 * (i01 * y0 + i11 * y1)
    if not nis <= gate:
        return False, nis
    k = np.empty((7, 2))
    for i in range(7):
        k[i, 0] = mm[i, 0] * i00 + mm[i, 1] * i01
        k[i, 1] = mm[i, 0] * i01 + mm[i, 1] * i11
    post = np.empty((7, 7))
    for i in range(7):
        for j in range(7):
            # P - K S K^T = P - M K^T (K S = M)
            post[i, j] = p[i, j] - (mm[i, 0] * k[j, 0] + mm[i, 1] * k[j, 1])
    d = np.empty(7)
    for i in range(7):
        d[i] = k[i, 0] * y0 + k[i, 1] * y1
    # the retraction: robot exp(d_r) X_hat, target turned with the heading correction
    dth = d[2]
    c, s = math.cos(dth), math.sin(dth)
    va, vb = v_matrix(dth)
    px, py = x[0], x[1]
    x0 = c * px - s * py + va * d[0] - vb * d[1]
    x1 = s * px + c * py + vb * d[0] + va * d[1]
    rx, ry = x[3] - px + d[3], x[4] - py + d[4]
    vx, vy = x[5] + d[5], x[6] + d[6]
    x[0], x[1] = x0, x1
    x[2] = wrap_angle(x[2] + dth)
    x[3], x[4] = x0 + c * rx - s * ry, x1 + s * rx + c * ry
    x[5], x[6] = c * vx - s * vy, s * vx + c * vy
    # the reset: G turns each w pair by d_th
    g = np.eye(7)
    for ix in (3, 5):
        g[ix, ix], g[ix, ix + 1] = c, -s
        g[ix + 1, ix], g[ix + 1, ix + 1] = s, c
    tmp = g @ post
    out = tmp @ g.T
    q = buf[dst]
    for i in range(7):
        for j in range(7):
            q[7 * i + j] = 0.5 * (out[i, j] + out[j, i])
    return True, nis
