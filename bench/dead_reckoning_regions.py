"""Dead reckoning's 95 % regions by Monte Carlo of the wheel noise: Chong-Kleeman
(Cartesian, first order) against exponential coordinates of SE(2) (second order).

Usage:
  /work/venv/bin/python bench/dead_reckoning_regions.py [--trials 2000]

For 50 m of straight driving and of weaving (heading 0.8 rad/m sinusoid, 8 m period),
b = 0.3 m, 0.1 m steps, k = 1e-5, 1e-4, 1e-3 m^2/m: the share of trials whose true
end pose lies in each model's own 3-dof 95 % region, the same for a Gaussian with the
sample's exact moments (Cartesian), and the areas (m^2) of the se2 region's (x, y)
footprint and of the Cartesian ellipse, centred on the sample mean with the sample
covariance, scaled to hold the same share of the true positions as the footprint
does. Seeded; about half a minute.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from scipy.stats import chi2

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tracker.models import odometry, se2  # noqa: E402

B, DS, DIST = 0.3, 0.1, 50.0


def wheels(path: str) -> list[tuple[float, float]]:
    out = []
    for i in range(int(DIST / DS)):
        dth = 0.0 if path == "straight" else 0.8 * math.sin(2 * math.pi * i * DS / 8.0) * DS
        out.append((DS - dth * B / 2, DS + dth * B / 2))
    return out


def study(path: str, k: float, n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    truth = np.zeros((n, 3))
    pose, sig, cpose, ccov = np.zeros(3), np.zeros((3, 3)), np.zeros(3), np.zeros((3, 3))
    for dl, dr in wheels(path):
        tl = dl - rng.standard_normal(n) * math.sqrt(k * abs(dl))
        tr = dr - rng.standard_normal(n) * math.sqrt(k * abs(dr))
        ds, dth = 0.5 * (tl + tr), (tr - tl) / B
        truth = se2.compose(truth, np.stack([ds * np.cos(dth / 2), ds * np.sin(dth / 2), dth], 1))
        pose, sig = se2.propagate(pose, sig, dl, dr, wheelbase_m=B, k_left_m=k, k_right_m=k)
        cpose, ccov = odometry.propagate(cpose, ccov, dl, dr, wheelbase_m=B, k_left_m=k,
                                         k_right_m=k)
    c3 = chi2.ppf(0.95, 3)
    xi = se2.body_error(np.broadcast_to(pose, truth.shape), truth)
    cover_se2 = np.mean(se2.mahalanobis2(xi, np.broadcast_to(sig, (n, 3, 3))) <= c3)
    e = truth - cpose
    e[:, 2] = (e[:, 2] + math.pi) % (2 * math.pi) - math.pi
    cover_ck = np.mean(se2.mahalanobis2(e, np.broadcast_to(ccov, (n, 3, 3))) <= c3)
    em = e - e.mean(axis=0)
    cover_exact = np.mean(se2.mahalanobis2(em, np.broadcast_to(np.cov(e.T), (n, 3, 3))) <= c3)
    fp = se2.footprint(pose, sig, 0.95)
    share = float(np.mean(fp.contains(truth[:, :2])))
    # the Cartesian ellipse (sample mean, sample covariance) holding the same share
    pm = truth[:, :2] - truth[:, :2].mean(axis=0)
    pc = np.cov(pm.T)
    d2 = np.einsum("ni,ij,nj->n", pm, np.linalg.inv(pc), pm)
    scale2 = float(np.quantile(d2, share))
    ellipse = math.pi * scale2 * math.sqrt(np.linalg.det(pc))
    return dict(se2=cover_se2, ck=cover_ck, exact=cover_exact, share=share,
                area_se2=fp.area_m2, area_ellipse=ellipse)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=2000)
    n = ap.parse_args().trials
    print(f"{n} trials, 50 m, b = 0.3 m; coverage of each model's own 3-dof 95 % region")
    print(f"{'path':9s} {'k m^2/m':>8s} {'CK':>6s} {'se2':>6s} {'exact-moment':>13s} "
          f"{'footprint share':>16s} {'area se2 m^2':>13s} {'area ellipse m^2':>17s}")
    for path in ("straight", "weave"):
        for i, k in enumerate((1e-5, 1e-4, 1e-3)):
            r = study(path, k, n, seed=100 + i)
            print(f"{path:9s} {k:8.0e} {r['ck']:6.3f} {r['se2']:6.3f} {r['exact']:13.3f} "
                  f"{r['share']:16.3f} {r['area_se2']:13.3g} {r['area_ellipse']:17.3g}")


if __name__ == "__main__":
    main()
