"""The seed thesis's appendix algorithms, ported literally (bugs included) to numpy.

These functions exist so ``tracker reproduce`` can show what the seed's MATLAB code
actually computes, side by side with what the project does instead. Nothing else in
the project uses them; do not "fix" them here (the fixes live in
:mod:`tracker.studies.reproduce` and :mod:`tracker.estimation.ekf`).

Appendix listings (seed, from line ~2017 of the extracted text):

1. "MATLAB Code Implementing Kalman Filter to show Error Ellipses" -> :func:`linear_kf`
   and :func:`seed_ellipse`.
2. "MATLAB Code Implementing the Navigation Law" -> :func:`navlaw`.
3. "MATLAB Code Implementing Kalman Filter for Path Planning" -> :func:`path_planning`.
"""

from __future__ import annotations

import math

import numpy as np

# ---- 1. the linear Kalman filter with error ellipses (fig. 11) ----------------------

KF_T_S = 0.5
KF_A = np.array([[1.0, KF_T_S], [0.0, 1.0]])
KF_B = np.array([0.0, KF_T_S])
KF_C = np.eye(2)
KF_Q = np.array([[0.2, 0.05], [0.05, 0.1]])
KF_R = 0.5 * np.eye(2)
KF_U = 1.5
KF_P0 = np.diag([1.0, 2.0])
KF_XHAT0 = np.array([2.0, 4.0])
KF_X0 = np.array([2.9, 3.5])
KF_N_STEPS = len(np.arange(1.0, 10.0 + 1e-9, 0.1))  # MATLAB `for i=1:0.1:10`: 91


def linear_kf(n_steps: int = KF_N_STEPS) -> dict[str, np.ndarray]:
    """The appendix's linear Kalman filter, exactly as printed.

    The plant is noise-free (``x1 = A*x0 + B*u``; the ``randn('seed',0)`` is never
    used) and is observed without noise (``y1 = C*x1``). The filter itself is the
    textbook one and is correct.

    Returns:
      dict of arrays, one row per step k = 1..n_steps:
        ``true`` (n, 2): x1 after the step;
        ``pred`` (n, 2): xhat1, the prediction x[k|k-1];
        ``est`` (n, 2): xhat11, the update x[k|k];
        ``P_pred`` (n, 2, 2), ``P`` (n, 2, 2): P1 and P11.
    """
    x0, xhat, P = KF_X0.copy(), KF_XHAT0.copy(), KF_P0.copy()
    out = {k: [] for k in ("true", "pred", "est", "P_pred", "P")}
    for _ in range(n_steps):
        x1 = KF_A @ x0 + KF_B * KF_U
        xhat1 = KF_A @ xhat + KF_B * KF_U
        P1 = KF_A @ P @ KF_A.T + KF_Q
        y1 = KF_C @ x1
        M = y1 - KF_C @ xhat1
        S = KF_C @ P1 @ KF_C.T + KF_R
        Z = P1 @ KF_C.T @ np.linalg.inv(S)
        xhat11 = xhat1 + Z @ M
        P11 = P1 - Z @ KF_C @ P1
        for key, val in (("true", x1), ("pred", xhat1), ("est", xhat11), ("P_pred", P1),
                         ("P", P11)):
            out[key].append(val)
        xhat, x0, P = xhat11, x1, P11
    return {k: np.array(v) for k, v in out.items()}


def seed_ellipse(P: np.ndarray) -> tuple[float, float, float]:
    """The ellipse the seed's listing draws for a 2x2 covariance ``n``.

    ``lm=eig(n); majmin=sqrt(lm); phi=0.5*atan2(2*n(1,2), n(1,1)^2-n(2,2)^2);
    a=majmin(1); b=majmin(2)`` and then points ``R(phi) (a cos t, b sin t)``.
    MATLAB's ``eig`` of a symmetric matrix is ascending, so ``a`` (drawn along phi) is
    the *minor* semi-axis; and phi squares the variances. (The listing also centres
    the ellipse on the prediction ``xhat1`` although ``n`` is the updated covariance.)

    Returns:
      (a_along_phi_m, b_across_phi_m, phi_rad) as the listing computes them.
    """
    lm = np.linalg.eigvalsh(P)  # ascending, as MATLAB's eig for a symmetric matrix
    a, b = math.sqrt(max(lm[0], 0.0)), math.sqrt(max(lm[1], 0.0))
    phi = 0.5 * math.atan2(2.0 * P[0, 1], P[0, 0] ** 2 - P[1, 1] ** 2)
    return a, b, phi


# ---- 2. the navigation law (figs. 9-10) ----------------------------------------------

def navlaw(N: float, c_rad: float, *, v_goal_mps: float = 2.0, v_robot_mps: float = 4.0,
           theta_goal_rad: float = math.pi / 2, goal0_m: tuple[float, float] = (20.0, 20.0),
           robot0_m: tuple[float, float] = (0.0, 0.0), h_s: float = 0.25,
           n_steps: int = 400) -> dict[str, np.ndarray]:
    """The seed's navigation-law loop, for reference (the project runs it through
    :func:`tracker.core.runner.run` with ``sim.integrator = "seed"``).

    Each step: the goal moves ``vG h`` along its heading; ``psi = atan2(yG - yR,
    xG - xR)`` from the old robot position to the new goal position;
    ``thetaR = N psi + c``; the robot moves ``vR h`` along thetaR. The printed
    ``xR=xG0; yR=yG0`` is a typo: the robot starts at ``robot0_m``.

    Returns:
      columns t_s, target_x_m, target_y_m, robot_x_m, robot_y_m, (n_steps + 1,),
      the initial state first.
    """
    xg, yg = goal0_m
    xr, yr = robot0_m
    rows = [(0.0, xg, yg, xr, yr)]
    for k in range(1, n_steps + 1):
        xg = v_goal_mps * math.cos(theta_goal_rad) * h_s + xg
        yg = v_goal_mps * math.sin(theta_goal_rad) * h_s + yg
        psi = math.atan2(yg - yr, xg - xr)
        th = N * psi + c_rad
        xr = v_robot_mps * math.cos(th) * h_s + xr
        yr = v_robot_mps * math.sin(th) * h_s + yr
        rows.append((k * h_s, xg, yg, xr, yr))
    a = np.array(rows)
    return {name: a[:, i] for i, name in
            enumerate(("t_s", "target_x_m", "target_y_m", "robot_x_m", "robot_y_m"))}


# ---- 3. "Kalman filter for path planning" (figs. 12-14) ----------------------------

PP_V_ROBOT = 1.0
PP_V_DEST = 0.9
PP_H = 0.492   # "state transition matrix of robot": H = 0.492*eye(3)
PP_HD = 0.5    # "state transition matrix of destination": HD = 0.5*eye(3)
PP_X_W = 0.3   # "measurement noise": X_W = 0.3*eye(3)
PP_OBS_OFFSET = np.array([0.2, 0.1, 0.1])  # the "observation" is state + this constant
PP_LAST_I = 50  # for i=2:1:50


def _matlab_cov(cols: np.ndarray) -> np.ndarray:
    """MATLAB ``cov(A)``: columns are variables, rows observations, normalised by n-1."""
    return np.cov(cols, rowvar=False, ddof=1)


def _literal_update(X: np.ndarray, Y: np.ndarray, P: np.ndarray, h: float,
                    X_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The listing's "update" of one body, with its sign error.

    ``X = X + (P.*eye(3))*H'/(H*(P.*eye(3))*H' + X_W)*(Y - H*X)`` and
    ``P = (P.*eye(3)) + ((P.*eye(3))*H')/((H*(P.*eye(3))*H') + X_W)*H*(P.*eye(3))``
    (MATLAB's ``/`` is right division, ``A/B = A*inv(B)``; ``*`` and ``/`` bind left
    to right).
    """
    H = h * np.eye(3)
    D = P * np.eye(3)
    K = D @ H.T @ np.linalg.inv(H @ D @ H.T + X_W)
    X_new = X + K @ (Y - H @ X)
    P_new = D + (D @ H.T) @ np.linalg.inv(H @ D @ H.T + X_W) @ H @ D
    return X_new, P_new


def path_planning() -> dict[str, np.ndarray]:
    """The appendix's "Kalman filter for path planning", line by line.

    What it does (and the project's verdict on each line is in the reproduce report):
    the destination's "angular" variable follows ``wd(i+1) = HD(3,3)*vd*td(i) + wd(i)``,
    ``td(i+1) = wd(i+1)/2``, and it steps ``HD(1,1)*vd`` along ``td(i+1)``; the robot
    copies the heading (``tr(i+1) = td(i+1)``, ``wr(i+1) = 2*tr(i+1)``) and steps
    ``H(1,1)*vr``. The "observation" is the state plus the constant [0.2, 0.1, 0.1].
    Each step the "covariance" is recomputed as MATLAB ``cov`` of the last three
    state columns (rows x, y, w taken as three observations of three time-step
    variables), "predicted" as ``H P H' + P``, and "updated" with a plus sign. The
    updated states are stored in ``X_R``/``X_D`` but the motion continues from the
    un-updated ``xr``/``xd``.

    Returns:
      ``robot_motion``, ``dest_motion`` (51, 3): [x, y, heading] from the motion
        arrays (xr, yr, tr) and (xd, yd, td), heading in radians, unwrapped;
      ``robot_w``, ``dest_w`` (51,): wr and wd;
      ``X_R``, ``X_D`` (51, 3): the listing's state matrices [x, y, w] per step (the
        first two user-defined, the rest after the "update");
      ``X_C``, ``X_CD`` (49, 3, 3): the "updated" covariances, page arr = 1..49;
      ``X_C_pred``, ``X_CD_pred`` (49, 3, 3): after ``H P H' + P``;
      ``CR``, ``CD`` (49, 3, 3): the raw ``cov`` of three columns.
    """
    vr, vd, h, hd = PP_V_ROBOT, PP_V_DEST, PP_H, PP_HD
    X_W = PP_X_W * np.eye(3)
    n = PP_LAST_I + 1
    tr, xr, yr, wr = (np.zeros(n) for _ in range(4))
    td, xd, yd, wd = (np.zeros(n) for _ in range(4))
    for k in (0, 1):  # tr(1), tr(2) ... user defined
        tr[k] = math.pi
        xr[k], yr[k], wr[k] = vr * math.cos(tr[k]), vr * math.sin(tr[k]), vr * tr[k]
        td[k] = math.pi
        xd[k], yd[k], wd[k] = vd * math.cos(td[k]), vd * math.sin(td[k]), vd * td[k]
    X_R = np.zeros((3, n))
    X_D = np.zeros((3, n))
    for k in (0, 1):
        X_R[:, k] = (xr[k], yr[k], wr[k])
        X_D[:, k] = (xd[k], yd[k], wd[k])
    pages = {name: [] for name in ("X_C", "X_CD", "X_C_pred", "X_CD_pred", "CR", "CD")}
    for i in range(1, PP_LAST_I):  # MATLAB i = 2..50 is 0-based 1..49; column i+1
        wd[i + 1] = hd * vd * td[i] + wd[i]
        td[i + 1] = wd[i + 1] / 2.0
        xd[i + 1] = hd * vd * math.cos(td[i + 1]) + xd[i]
        yd[i + 1] = hd * vd * math.sin(td[i + 1]) + yd[i]
        X_D[:, i + 1] = (xd[i + 1], yd[i + 1], wd[i + 1])
        Y_D = X_D[:, i + 1] + PP_OBS_OFFSET
        cd = _matlab_cov(X_D[:, i - 1:i + 2])
        x_cd = hd * cd * hd + cd  # (HD*X_CD*HD') + X_CD

        tr[i + 1] = td[i + 1]
        wr[i + 1] = 2.0 * tr[i + 1]
        xr[i + 1] = h * vr * math.cos(tr[i + 1]) + xr[i]
        yr[i + 1] = h * vr * math.sin(tr[i + 1]) + yr[i]
        X_R[:, i + 1] = (xr[i + 1], yr[i + 1], wr[i + 1])
        Y_R = X_R[:, i + 1] + PP_OBS_OFFSET
        cr = _matlab_cov(X_R[:, i - 1:i + 2])
        x_c = h * cr * h + cr

        X_D[:, i + 1], x_cd_upd = _literal_update(X_D[:, i + 1], Y_D, x_cd, hd, X_W)
        X_R[:, i + 1], x_c_upd = _literal_update(X_R[:, i + 1], Y_R, x_c, h, X_W)
        for name, val in (("X_C", x_c_upd), ("X_CD", x_cd_upd), ("X_C_pred", x_c),
                          ("X_CD_pred", x_cd), ("CR", cr), ("CD", cd)):
            pages[name].append(val)
    out = {name: np.array(v) for name, v in pages.items()}
    out["robot_motion"] = np.column_stack([xr, yr, tr])
    out["dest_motion"] = np.column_stack([xd, yd, td])
    out["robot_w"], out["dest_w"] = wr, wd
    out["X_R"], out["X_D"] = X_R.T.copy(), X_D.T.copy()
    return out
