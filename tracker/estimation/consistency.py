"""Consistency statistics: chi-square bounds, the single-run NEES/NIS test, ellipses.

One module for every consistency number the tool prints (the run report, ``compare``,
the sweep report and the rerun recording use it); numpy and scipy only, no filterpy.

**Chi-square bounds** (:func:`chi2_interval`, :func:`nees_bounds`): an honest filter
with Gaussian errors has NEES ~ chi2(d); the mean of N *independent* values is
chi2(N d) / N (Bar-Shalom, Li & Kirubarajan 2001, sec. 5.4.2). Exact across
independent Monte Carlo trials; far too narrow for the samples of one run.

**The single-run test** (:func:`mean_test`). Along one run the NEES samples are
strongly autocorrelated (the robot's error in directions nothing observes is a random
walk: its normalised value at t and s > t correlates as sqrt(t/s)), and their spread is
not that of chi2(d) (non-Gaussian errors give 2.5-4x its variance). The test therefore

1. estimates the spread of the samples from the series itself (its coefficient of
   variation CV = s / m), and the effective sample size n_eff = n / tau with the
   integrated autocorrelation time tau = 1 + 2 sum_k rho_k of the NEES;
2. takes the autocorrelation from the *signed* errors when they are given, whitened
   jointly in the filter's own error coordinates (w = L^-1 e with P = L L^T, so that
   NEES = |w|^2): for a zero-mean Gaussian component corr(w_t^2, w_{t+k}^2) =
   rho_w(k)^2, and because an honest filter's errors have mean zero, rho_w is estimated
   about that known mean. (The autocorrelation of the NEES series itself must be taken
   about its sample mean, which on a series only a few correlation times long removes
   most of the slow fluctuation and makes tau far too small.) Each component's sum is
   truncated by Geyer's initial positive sequence on its rho_w, and tau is the largest
   of the components' taus: the slowest component is the NEES's memory, and on a series
   a few correlation times long the truncation lag of any estimate is noisy and biased
   short, so the largest is the guard against calling a random walk's excursion
   significant. Measured when it was chosen, on seeded runs of the invariant filter in xi
   (share called honest): robot-frame study 150 s 0.86, world-frame 0.98, landmarks 1.00,
   issue 14's 40 s case 1.00, against 0.79 / 0.88 / 0.95 / 0.99 with one tau from the
   joint ||C(k)||_F^2 and 0.15 on the landmark study with components normalised one at a
   time without joint whitening (the invariant filter's position and heading errors are
   strongly correlated). (Today, 100 trials each: world frame 0.98, landmarks 0.99, and
   0.91 on the robot-frame study, whose filter is now the aligned chart, with item 4
   below; 0.95, 0.99 and 0.68 without it.) Without signed errors (NIS,
   nearly white for an honest filter) the NEES-like series' own autocorrelation is used
   with the same truncation;
3. tests H0: E[NEES] = d with the spread the samples would have *at the honest level*:
   z = (m - d) / (CV d / sqrt(n_eff)), against Student's t whose degrees of freedom are
   those of the spread estimate, n / tau_spread - 1 with tau_spread = 1 + 2 sum_k
   rho_x(k)^2 (Bartlett: the variance of a sample variance from a series with
   autocorrelation rho_x is 2 sigma^4 tau_spread / n, as for n / tau_spread independent
   samples; for the NEES rho_x = rho_w^2, so tau_spread = 1 + 2 sum_k rho_w(k)^4, the
   largest over components like tau). The spread forgets faster than the mean: on a
   random walk's NEES n / tau_spread is about 3.3 where n_eff = n / tau is 1.9, and
   Student's t with 1 degree of freedom (the n_eff - 1 this test used before, floored at
   1) needs z > 12.7 where t with 2.3 needs 4.0. NEES is a scale family (a filter whose
   covariance is c times too small multiplies every sample by c, and its spread with
   it), so the series' CV carries over to the hypothesised level d; a score-type test
   evaluates the variance under H0. With the run's own spread s instead
   ((m - d) / (s / sqrt(n_eff)), the plain t-test) a run that happens to sit low
   gets a small spread and a confident "pessimistic", an optimistic run a large one and
   no verdict: on pure dead reckoning it called 17.5 % of honest runs pessimistic, and
   1.5 % of the plain EKF's inconsistent runs optimistic.

4. for a mean *below* d that the data's memory calls pessimistic, takes tau and
   tau_spread as the longer of the data's and the filter's own model's
   (:mod:`tracker.estimation.memory`: the whitened errors' lagged covariance
   L_s^-1 Phi(s, t) P_t L_t^-T under H0, from the error transitions the filter records).
   A longer memory only raises p, so the verdict is the one the longer memory gives every
   mean below d; p and n_eff reported are those of the test that decided. A run sits low
   when its slow error happens to be small, and then the data cannot see that error's
   memory: with robot-frame bearings and no landmark, the fast
   corrections each observation makes are all such a run shows, its n_eff came out in the
   hundreds, and 20 of 100 ``consistency_robot_frame`` trials were called pessimistic (p
   below 1e-6 in the worst) while the filter's robot NEES averages 2.87 of 3 over trials.
   A run that sits high shows its slow error in full, and the data's memory alone keeps
   the test's power against an optimistic filter (the longer memory on both sides: the
   plain EKF's inconsistent runs called optimistic 0.545 of the time instead of 0.835).

5. tests the whole run and its later half, quarter and eighth (:data:`WINDOWS`; a
   window with fewer than :data:`MIN_SAMPLES` values is left out), each with steps 1-4
   on its own values (its memory from its own errors, the model's from its first row
   on), and takes Bonferroni's p, the number of windows tested times the smallest
   window's p: the family's level stays at most 1 - probability whatever the windows'
   dependence. Why windows at the end: a filter that gains information where there is
   none (the plain EKF without an absolute reference) has a covariance that keeps
   shrinking while its error does not, so its excess grows with time, and a mean over
   the whole run dilutes the part that shows it. Measured by ``bench/verdicts.py`` (200
   seeded runs per case; share of runs not called honest, and for the plain EKF the
   share called optimistic):

   ==========================  ==========  =========  =========  =========
   runs                        whole run   3 windows  4 windows  5 windows
   ==========================  ==========  =========  =========  =========
   Kalman, dead reckoning      0.035       0.035      0.065      0.07
   Kalman, observed            0.025       0.015      0.005      0.0
   plain EKF, landmarks        0.015       0.005      0.005      0.005
   invariant EKF, issue 14     0.04        0.055      0.085      0.095
   plain EKF, issue 14: opt.   0.835       0.895      0.925      0.935
   ==========================  ==========  =========  =========  =========

   (3 windows: down to the last quarter; 5: to the last sixteenth). Four is the fewest
   that reaches the issue's 0.90 with every honest case at most 0.10, chosen after these
   figures were seen; the price is the false-alarm rate on random-walk errors, above
   the nominal 0.05 (0.065, 0.085): the short windows' own memory, estimated from a few
   correlation times, comes out short, so each is somewhat liberal. On the 150 s studies
   the windows change little or help (Bonferroni makes the whole run's part stricter):
   the invariant filter's robot verdict is honest in 95 / 94 / 100 of 100 trials (world
   frame, robot frame, landmarks; 98 / 91 / 99 on the whole run alone).

Verdict: "honest" when p >= 1 - probability, else "optimistic" (the deciding window's
NEES above d: the covariance is too small) or "pessimistic". The assumption, in one
sentence, is :data:`ASSUMPTION`.

Why not batch means (the alternative the issue names), measured by ``bench/verdicts.py``
on 200 seeded runs each (share of runs *not* called honest; the first column is steps
1-4 on the whole run, the test before its windows):

=========================  =========  ============  =============  =====  =========
honest runs                whole run  own-spread t  batch means 4  ... 10  chi2 band
=========================  =========  ============  =============  =====  =========
Kalman, dead reckoning     0.035      0.175         0.345          0.555  0.95
Kalman, observed           0.025      0.05          0.065          0.08   0.71
plain EKF, landmarks       0.015      0.04          0.28           0.47   0.94
invariant EKF, issue 14    0.04       0.215         0.375          0.63   0.98
=========================  =========  ============  =============  =====  =========

(the last: issue 14's inconsistent configuration, robot-frame bearings, no landmarks,
40 s, run with the consistent filter, in its aligned chart), and on the plain EKF in
that configuration the share called optimistic is 0.835 (whole run; 0.70 with n_eff - 1
degrees of freedom), 0.015 (own-spread t), 0.065 and 0.69 (batch means). Adjacent batch means of a random
walk's NEES stay correlated whatever the batch length, and few batches leave the spread
itself too uncertain to reject anything. Two more powerful variants were measured and
not taken, because they call too many honest runs inconsistent: tau and tau_spread from
the components' mean instead of their largest (0.905 optimistic, but 0.165 of the
invariant filter's runs and 0.13 of honest dead reckoning not honest), and a test per
whitened component with Bonferroni's correction (0.93, but 0.155 and 0.125).

Tests built on the filter's own model of its errors (``bench/verdict_study.py``, which
records each row's closed-loop error transition; 200 seeded runs per case) were measured
and not taken either: the autocorrelation implied by the model under H0 is calibrated but
weaker (0.615 optimistic: the plain EKF's model, too, leaves the translation unobserved,
so its model memory is as long as the truth's, median n_eff 2.1); the whole error path
whitened by its H0 covariance (the prediction-error decomposition) is exact where the
model is first order (plain EKF with landmarks: median mean 2.985 of 3) but calls 0.785
of the invariant filter's 40 s runs not honest (its excess is in the heading, the
second-order noise a run carries only on average); projections on the H0 covariance's
leading eigenvectors reach 0.94 with 0.09 false alarms on one time grid (0.2 s) and fail
on the sensor's (0.125), a knob chosen after the fact.

**Limits.** A run whose errors are a random walk has only 2-4 effective samples,
whatever its length (the plain EKF's inconsistent runs: median n_eff 2.7); then even a
large excess of NEES is not always significant in one run: 7.5 % of those 40 s runs are
called honest (16.5 % on the whole run alone; of the 185 called optimistic, 76 were
decided on the whole run, 16 / 26 / 67 on its last half / quarter / eighth). Their run
means of NEES are 2.4 to 6.4, inside the honest filter's range (10-90 %: 1.2 to 5.0),
where no test of the mean can tell them from an honest run. Monte Carlo over trials
(:func:`nees_bounds`, the sweep) is the test that can tell.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2
from scipy.stats import t as student_t

VERDICTS = ("honest", "optimistic", "pessimistic")
#: Confidence of the single-run test (two-sided); a verdict other than "honest" has p < 0.05.
PROBABILITY = 0.95
#: Fewer finite samples than this give no verdict (and a window no test).
MIN_SAMPLES = 20
#: The windows the single-run test tests, as shares of the run at its end: the whole run,
#: its later half, quarter and eighth (module docstring, step 5).
WINDOWS = (1.0, 0.5, 0.25, 0.125)
#: What the single-run test assumes, in one sentence (printed by every report).
ASSUMPTION = ("Single-run verdict: the mean NEES (or NIS) of the whole run and of its last "
              "half, quarter and eighth is tested against the dimension with a spread "
              "estimated from the run itself (its coefficient of variation) and an "
              "effective sample size from the autocorrelation of the jointly whitened "
              "errors, the slowest component's (for a mean below the dimension, the "
              "longer of that and the memory the filter's own model implies; Student's t "
              "with the spread's degrees of freedom; Bonferroni's p over the windows, "
              "p < 0.05 gives optimistic or pessimistic); "
              "it assumes zero-mean errors whose dependence over time is roughly "
              "Gaussian, not that the values are chi-square distributed.")


def _check_probability(probability: float) -> None:
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability}")


# ---- chi-square bounds ------------------------------------------------------------


def chi2_interval(dof: float, probability: float = PROBABILITY) -> tuple[float, float]:
    """Two-sided interval holding ``probability`` of a chi-square(``dof``) variable.

    Returns:
      (lo, hi) with P(X < lo) = P(X > hi) = (1 - probability) / 2.

    Raises:
      ValueError: probability outside (0, 1) or dof <= 0.
    """
    _check_probability(probability)
    if not dof > 0:
        raise ValueError(f"dof must be > 0, got {dof}")
    tail = 0.5 * (1.0 - probability)
    return float(chi2.ppf(tail, dof)), float(chi2.ppf(1.0 - tail, dof))


def chi2_quantile(probability: float, dof: float) -> float:
    """The ``probability`` quantile of chi-square(``dof``): the squared Mahalanobis radius
    of a ``dof``-dimensional ``probability`` region (5.991 for 0.95 and 2 dof)."""
    _check_probability(probability)
    return float(chi2.ppf(probability, dof))


def nees_bounds(dof: int, n: int | np.ndarray = 1, probability: float = PROBABILITY):
    """Bounds of the mean of ``n`` independent NEES (or NIS) values of dimension ``dof``.

    n * mean is chi2(n dof) for an honest filter with Gaussian errors, so the bounds are
    that interval over n. ``n = 1`` gives the bounds of one value. Exact over
    independent trials (Bar-Shalom's averaged-NEES test); not a single-run test (see
    :func:`mean_test`).

    Args:
      dof: state (NEES) or measurement (NIS) dimension, > 0.
      n: number of values averaged, >= 1; an int or an array (then arrays come back).
      probability: in (0, 1).

    Returns:
      (lo, hi), floats for a scalar n, arrays of n's shape otherwise.
    """
    _check_probability(probability)
    if not dof > 0:
        raise ValueError(f"dof must be > 0, got {dof}")
    arr = np.asarray(n, dtype=float)
    if np.any(arr < 1):
        raise ValueError(f"n must be >= 1, got {n}")
    tail = 0.5 * (1.0 - probability)
    lo, hi = chi2.ppf(tail, arr * dof) / arr, chi2.ppf(1.0 - tail, arr * dof) / arr
    if arr.ndim == 0:
        return float(lo), float(hi)
    return lo, hi


# ---- the single-run test --------------------------------------------------------


def _autocorrelation(x: np.ndarray, *, demean: bool) -> np.ndarray:
    """Autocorrelation at lags 0..n-1 (biased normalisation), by FFT."""
    n = x.size
    y = x - x.mean() if demean else x
    f = np.fft.rfft(y, 2 * n)
    ac = np.fft.irfft(f * np.conj(f), 2 * n)[:n]
    return ac / ac[0] if ac[0] > 0 else np.zeros(n)


def _initial_positive_lag(rho: np.ndarray) -> int:
    """Geyer's initial positive sequence: the number of leading lags to keep (even)."""
    n = rho.size
    pairs = rho[: n - n % 2].reshape(-1, 2).sum(axis=1)
    bad = np.flatnonzero(pairs <= 0)
    return 2 * (int(bad[0]) if bad.size else pairs.size)


def autocorrelation_times(values: np.ndarray,
                          signed: np.ndarray | None = None) -> tuple[float, float]:
    """The integrated autocorrelation times of a NEES-like series: of its mean and of its
    spread (n / tau and n / tau_spread are the effective sample sizes of the mean and of
    the sample variance).

    Args:
      values: (n,) the series (finite).
      signed: optional (k, n) signed errors of the same rows, whitened jointly (w = L^-1 e,
        P = L L^T, so that the NEES is |w|^2); then rho_x(k) = rho_i(k)^2 for each
        component i (rho_i taken about zero, truncated by Geyer's initial positive
        sequence on rho_i; module docstring), tau = max_i 1 + 2 sum_k rho_i(k)^2 and
        tau_spread = max_i 1 + 2 sum_k rho_i(k)^4; else the series' own autocorrelation
        rho_x about its mean, with the same truncation.

    Returns:
      (tau, tau_spread), both >= 1: tau = 1 + 2 sum_k rho_x(k) (the variance of the mean
      is Var(x) tau / n) and tau_spread = 1 + 2 sum_k rho_x(k)^2 (Bartlett: the variance
      of the sample variance is 2 Var(x)^2 tau_spread / n).
    """
    if signed is None:
        rho = _autocorrelation(np.asarray(values, float), demean=True)
        k = _initial_positive_lag(rho)
        head = rho[1:k]
        return (max(1.0, 1.0 + 2.0 * float(head.sum())),
                max(1.0, 1.0 + 2.0 * float((head * head).sum())))
    w = np.atleast_2d(np.asarray(signed, float))
    taus, spreads = [1.0], [1.0]
    for c in w:
        if not np.any(c != 0):
            continue
        rho = _autocorrelation(c, demean=False)  # about the known mean 0
        k = _initial_positive_lag(rho)
        r2 = rho[1:k] ** 2
        taus.append(1.0 + 2.0 * float(r2.sum()))
        spreads.append(1.0 + 2.0 * float((r2 * r2).sum()))
    return max(taus), max(spreads)


def autocorrelation_time(values: np.ndarray, signed: np.ndarray | None = None) -> float:
    """Integrated autocorrelation time tau >= 1 of a NEES-like series (n / tau = n_eff):
    the first of :func:`autocorrelation_times`."""
    return autocorrelation_times(values, signed)[0]


@dataclass(frozen=True, slots=True)
class MeanTest:
    """Result of :func:`mean_test`.

    Attributes:
      verdict: "honest", "optimistic" (the deciding window's mean above ``expected``)
        or "pessimistic".
      p_value: two-sided p-value of H0: E[value] = expected, Bonferroni's over the
        windows tested (``windows`` times the smallest window's p, at most 1).
      mean: the run's mean; expected: the dimension it is tested against.
      n: finite samples; n_eff: effective sample size of the run's mean, n / tau.
      cv: coefficient of variation of the samples (s / mean).
      dof: the degrees of freedom of Student's t for the whole run, n / tau_spread - 1
        (those of the spread: :func:`autocorrelation_times`).
      interval: the confidence interval of E[value] from the whole run, at the level
        its part of the test has (1 - (1 - probability) / windows): it holds
        ``expected`` whenever the verdict is honest.
      window: the deciding window's share of the run (1: the whole run, 0.5: its later
        half, ...); window_mean: that window's mean; windows: how many were tested.
    """

    verdict: str
    p_value: float
    mean: float
    expected: float
    n: int
    n_eff: float
    cv: float
    interval: tuple[float, float]
    dof: float
    window: float = 1.0
    window_mean: float | None = None
    windows: int = 1

    def to_json(self) -> dict:
        return {"verdict": self.verdict, "p_value": self.p_value, "mean": self.mean,
                "expected": self.expected, "n": self.n, "n_eff": self.n_eff, "cv": self.cv,
                "interval": list(self.interval), "dof": self.dof, "window": self.window,
                "window_mean": self.window_mean, "windows": self.windows}


def _t_test(m: float, expected: float, cv: float, n: int, tau: float, tau_spread: float):
    """(n_eff, dof, rel_se, p) of the scale-family t-test (module docstring, step 3)."""
    n_eff = n / tau
    dof = max(n / tau_spread - 1.0, 1.0)
    rel_se = max(cv, 1e-12) / math.sqrt(n_eff)  # sd of the mean over the level (scale family)
    z = (m - expected) / (expected * rel_se)
    return n_eff, dof, rel_se, float(min(1.0, 2.0 * student_t.sf(abs(z), dof)))


def _window_test(x, w, expected, model_taus, first_row, probability):
    """The scale-family t-test of one window's mean (module docstring, steps 1-4):
    (p, mean, n_eff, dof, cv, rel_se), or None for a window that is identically zero."""
    m = float(x.mean())
    if not m > 0:
        return None
    cv = float(x.std(ddof=1)) / m
    tau, tau_spread = autocorrelation_times(x, w)
    n_eff, dof, rel_se, p = _t_test(m, expected, cv, x.size, tau, tau_spread)
    if model_taus is not None and m < expected and p < 1.0 - probability:
        # pessimistic on the data's memory: consult the model's (a longer memory only
        # raises p, so a run the data calls honest stays honest without it)
        mt = model_taus(first_row) if callable(model_taus) else model_taus
        if mt is not None and (mt[0] > tau or mt[1] > tau_spread):
            tau, tau_spread = max(tau, float(mt[0])), max(tau_spread, float(mt[1]))
            n_eff, dof, rel_se, p = _t_test(m, expected, cv, x.size, tau, tau_spread)
    return p, m, n_eff, dof, cv, rel_se


def mean_test(values, expected: float, *, signed=None, model_taus=None,
              probability: float = PROBABILITY,
              windows: tuple[float, ...] = WINDOWS) -> MeanTest | None:
    """Single-run test of a NEES or NIS series against its dimension (module docstring).

    Args:
      values: (n,) NEES or NIS values; NaN rows are dropped (also from ``signed``).
      expected: the dimension d (E[value] of an honest filter), > 0.
      signed: optional (k, n) signed errors of the same rows, whitened jointly (w =
        L^-1 e), whose autocorrelation gives the effective sample size
        (:func:`autocorrelation_time`).
      model_taus: optional (tau, tau_spread) in rows that the filter's own model implies
        (:meth:`tracker.estimation.memory.ErrorMemory.autocorrelation_times`), or a
        callable of the window's first row (an index into ``values``) giving them or
        None (formed only when it is needed); a window's mean below ``expected`` that
        the data's memory calls pessimistic is then tested with the longer of each and
        the data's (a run sits low when its slow error happens to be small, which hides
        that error's memory from the data: :mod:`tracker.estimation.memory`). A longer
        memory only raises p, so the verdict is the one the longer memory gives to every
        mean below ``expected``.
      probability: confidence; p < 1 - probability gives a verdict other than honest.
      windows: the shares of the run tested, each the run's last share of its finite
        values (module docstring, step 5); windows with fewer than :data:`MIN_SAMPLES`
        values are left out, and p is Bonferroni's over those tested.

    Returns:
      A :class:`MeanTest`, or None with fewer than :data:`MIN_SAMPLES` finite values or
      a series that is identically zero.
    """
    _check_probability(probability)
    if not expected > 0:
        raise ValueError(f"expected must be > 0, got {expected}")
    if not windows or any(not 0.0 < f <= 1.0 for f in windows):
        raise ValueError(f"windows must be shares in (0, 1], got {windows}")
    x = np.asarray(values, dtype=float)
    keep = np.isfinite(x)
    w = None
    if signed is not None:
        w = np.atleast_2d(np.asarray(signed, dtype=float))
        if w.shape[1] != x.size:
            raise ValueError(f"signed must have {x.size} columns, got shape {w.shape}")
        keep &= np.all(np.isfinite(w), axis=0)
        w = w[:, keep]
    rows = np.flatnonzero(keep)
    x = x[keep]
    if x.size < MIN_SAMPLES or not float(x.mean()) > 0:
        return None
    n = x.size
    tested = []  # (share, p, mean, n_eff, dof, cv, rel_se), the whole run first
    for share in sorted(set(windows), reverse=True):
        lo = n - int(round(share * n))
        if n - lo < MIN_SAMPLES:
            continue
        res = _window_test(x[lo:], None if w is None else w[:, lo:], expected, model_taus,
                           int(rows[lo]), probability)
        if res is not None:
            tested.append((share, *res))
    if not tested:
        return None
    k = len(tested)
    share, p_min, m_win = min(tested, key=lambda r: r[1])[:3]
    p = float(min(1.0, k * p_min))
    m, n_eff, dof, cv, rel_se = tested[0][2:]  # the longest window's (the whole run's)
    # its interval, at the level its part of the test has (alpha / k)
    c = float(student_t.ppf(1.0 - 0.5 * (1.0 - probability) / k, dof)) * rel_se
    # {mu : |m - mu| <= c mu}: the values of E[value] that window's test would not reject
    interval = (m / (1.0 + c), m / (1.0 - c) if c < 1.0 else math.inf)
    if p >= 1.0 - probability:
        verdict = "honest"
    else:
        verdict = "optimistic" if m_win > expected else "pessimistic"
    return MeanTest(verdict=verdict, p_value=p, mean=m, expected=float(expected), n=int(n),
                    n_eff=float(n_eff), cv=cv, interval=interval, dof=float(dof),
                    window=float(share), window_mean=float(m_win), windows=k)


def deciding_window(verdict: str | None, share: float | None) -> str:
    """How a report names the window that decided a verdict other than honest ("last
    half", "last quarter", ...); "" for an honest verdict, none, or the whole run."""
    if verdict in (None, "honest") or share is None or share >= 1.0:
        return ""
    names = {0.5: "half", 0.25: "quarter", 0.125: "eighth", 0.0625: "sixteenth"}
    return f"last {names.get(share, f'{100 * share:.3g} %')}"


# ---- quadratic forms, relative covariance, coverage ------------------------------


def mahalanobis2_2d(ex, ey, sxx, sxy, syy) -> np.ndarray:
    """e^T S^-1 e for 2-D errors and covariances given by elements (arrays, (n,)).

    Rows whose covariance is not positive definite give NaN.
    """
    ex, ey = np.asarray(ex, float), np.asarray(ey, float)
    sxx, sxy, syy = np.asarray(sxx, float), np.asarray(sxy, float), np.asarray(syy, float)
    det = sxx * syy - sxy**2
    ok = (det > 0) & (sxx > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        d2 = (syy * ex**2 - 2.0 * sxy * ex * ey + sxx * ey**2) / det
    return np.where(ok, d2, np.nan)


def coverage(d2: np.ndarray, dof: int, probability: float = PROBABILITY) -> float | None:
    """Share of finite squared Mahalanobis distances inside the ``probability`` region."""
    d2 = np.asarray(d2, float)
    d2 = d2[np.isfinite(d2)]
    if d2.size == 0:
        return None
    return float(np.mean(d2 <= chi2_quantile(probability, dof)))


def relative_covariance(p: np.ndarray, robot=slice(0, 2), target=slice(3, 5)) -> np.ndarray:
    """Covariance of p_T - p_R from a joint covariance (seed ch. 8: 2-point ellipses).

    Sigma_rel = P_TT + P_RR - P_TR - P_RT over the position blocks; the cross terms
    are what make it smaller than the sum when robot and target errors are correlated.

    Args:
      p: (n, n) joint covariance, or (m, n, n) a stack of them.
      robot, target: the position blocks (2 rows each).

    Returns:
      (2, 2) or (m, 2, 2).
    """
    p = np.asarray(p, dtype=float)
    prr = p[..., robot, robot]
    ptt = p[..., target, target]
    ptr = p[..., target, robot]
    return ptt + prr - ptr - np.swapaxes(ptr, -1, -2)


def relative_cov_elements(p: np.ndarray) -> tuple[float, float, float]:
    """(xx, xy, yy) of :func:`relative_covariance` for robot x, y at 0, 1 and target x, y
    at 3, 4, in scalar arithmetic (the loop records it every step)."""
    return (p[3, 3] + p[0, 0] - 2.0 * p[3, 0],
            p[3, 4] + p[0, 1] - p[3, 1] - p[0, 4],
            p[4, 4] + p[1, 1] - 2.0 * p[4, 1])


def relative_body_covariance(p: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Covariance of q = R(theta)^T (p_T - p_R) from a joint Cartesian covariance, first order.

    delta q = R(th)^T (delta p_T - delta p_R - delta th J d), d = p_T - p_R, so
    Sigma_q = R^T (Sigma_rel + P_thth u u^T - c u^T - u c^T) R with u = J d and
    c = Cov(delta p_T - delta p_R, delta th).

    Args:
      p: (m, n, n) Cartesian covariances [x, y, theta, target x, y, ...].
      x: (m, n) the estimates they belong to.

    Returns:
      (m, 2, 2).
    """
    rel = relative_covariance(p)
    ux, uy = -(x[:, 4] - x[:, 1]), x[:, 3] - x[:, 0]
    cx, cy = p[:, 3, 2] - p[:, 0, 2], p[:, 4, 2] - p[:, 1, 2]
    pth = p[:, 2, 2]
    s = rel.copy()
    s[:, 0, 0] += pth * ux * ux - 2.0 * cx * ux
    s[:, 1, 1] += pth * uy * uy - 2.0 * cy * uy
    s[:, 0, 1] += pth * ux * uy - cx * uy - ux * cy
    s[:, 1, 0] = s[:, 0, 1]
    return rotate_to_body(s, x[:, 2])


def rotate_to_body(s: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """R(theta)^T S R(theta) for stacks (m, 2, 2) and (m,)."""
    c, sn = np.cos(theta), np.sin(theta)
    r = np.empty(s.shape)
    r[:, 0, 0], r[:, 0, 1], r[:, 1, 0], r[:, 1, 1] = c, -sn, sn, c
    return r.transpose(0, 2, 1) @ s @ r


def relative_body_d2(table) -> np.ndarray | None:
    """Per-row squared Mahalanobis distance of q - q_hat, q = R(theta)^T (p_T - p_R) (2 dof),
    against ``est_rel_body_cov_*``; None when the table has no such columns."""
    t = table
    if "est_rel_body_cov_xx_m2" not in t:
        return None
    dx, dy = t["target_x_m"] - t["robot_x_m"], t["target_y_m"] - t["robot_y_m"]
    ex_, ey_ = t["est_target_x_m"] - t["est_robot_x_m"], t["est_target_y_m"] - t["est_robot_y_m"]
    c, s = np.cos(t["robot_theta_rad"]), np.sin(t["robot_theta_rad"])
    ce, se = np.cos(t["est_robot_theta_rad"]), np.sin(t["est_robot_theta_rad"])
    qx, qy = c * dx + s * dy, -s * dx + c * dy
    qex, qey = ce * ex_ + se * ey_, -se * ex_ + ce * ey_
    return mahalanobis2_2d(qx - qex, qy - qey, t["est_rel_body_cov_xx_m2"],
                           t["est_rel_body_cov_xy_m2"], t["est_rel_body_cov_yy_m2"])


def run_consistency(table, *, target_dof: int, memory: dict | None = None,
                    probability: float = PROBABILITY) -> dict:
    """The consistency metrics of one run, from its trajectory table.

    Reads the truth, estimate and covariance columns (``est_*``, ``nees_*``, ``nis``,
    ``est_rel_cov_*`` when present) and returns ``consistency_robot``,
    ``consistency_target``, ``consistency_nis`` (verdicts, None without enough samples)
    with ``*_p`` (p-values), ``*_n_eff`` and ``*_window`` (the share of the run, at its
    end, whose test decided: :func:`mean_test`); the per-component NEES means
    ``nees_robot_position_mean`` (2 dof), ``nees_robot_heading_mean`` (1 dof),
    ``nees_target_position_mean`` (2 dof), ``nees_relative_mean`` (2 dof); and
    ``ellipse95_coverage_relative``; the same two for the offset in the robot's axes
    (``nees_relative_body_mean``, ``ellipse95_coverage_relative_body``).

    ``memory``: the filter's own model of its errors' memory, {"robot": (tau,
    tau_spread), "target": ...} in rows, or callables giving them or None
    (:mod:`tracker.estimation.memory`), for the test of a mean below the dimension
    (:func:`mean_test`'s ``model_taus``).
    """
    t = table
    memory = memory or {}
    out: dict = {}
    ex = t["robot_x_m"] - t["est_robot_x_m"]
    ey = t["robot_y_m"] - t["est_robot_y_m"]
    eth = np.angle(np.exp(1j * (t["robot_theta_rad"] - t["est_robot_theta_rad"])))
    sxx, sxy, syy = t["est_robot_cov_xx_m2"], t["est_robot_cov_xy_m2"], t["est_robot_cov_yy_m2"]
    sth = t["est_robot_cov_thth_rad2"]
    tx = t["target_x_m"] - t["est_target_x_m"]
    ty = t["target_y_m"] - t["est_target_y_m"]
    txx, txy, tyy = (t["est_target_cov_xx_m2"], t["est_target_cov_xy_m2"],
                     t["est_target_cov_yy_m2"])
    if "nees_robot_position" in t:
        # the filter's own coordinates (those of nees_robot; a run's table has them)
        w_robot = np.vstack([t["nerr_robot_x"], t["nerr_robot_y"], t["nerr_robot_theta"]])
        # the whole target block (position and motion), as its NEES; components a
        # cv run leaves NaN (v3) are not part of it
        w_target = np.vstack([t[k] for k in ("nerr_target_x", "nerr_target_y", "nerr_target_v1",
                                             "nerr_target_v2", "nerr_target_v3")
                              if k in t and not np.all(np.isnan(t[k]))])
        position, heading = t["nees_robot_position"], t["nees_robot_heading"]
        target_position = t["nees_target_position"]
    else:  # a table without them: the Cartesian columns
        with np.errstate(invalid="ignore", divide="ignore"):
            w_robot = np.vstack([ex / np.sqrt(sxx), ey / np.sqrt(syy), eth / np.sqrt(sth)])
            w_target = np.vstack([tx / np.sqrt(txx), ty / np.sqrt(tyy)])
            heading = np.where(sth > 0, eth**2 / sth, np.nan)
        position = mahalanobis2_2d(ex, ey, sxx, sxy, syy)
        target_position = mahalanobis2_2d(tx, ty, txx, txy, tyy)
    for key, col, dof, w in (("robot", "nees_robot", 3, w_robot),
                             ("target", "nees_target", target_dof, w_target),
                             ("nis", "nis", 2, None)):
        res = (mean_test(t[col], dof, signed=w, model_taus=memory.get(key),
                         probability=probability) if col in t else None)
        out[f"consistency_{key}"] = res.verdict if res else None
        out[f"consistency_{key}_p"] = res.p_value if res else None
        out[f"consistency_{key}_n_eff"] = res.n_eff if res else None
        out[f"consistency_{key}_window"] = res.window if res else None
    out["nees_robot_position_mean"] = _finite_mean(position)
    out["nees_robot_heading_mean"] = _finite_mean(heading)
    out["nees_target_position_mean"] = _finite_mean(target_position)
    rel = relative_d2(t)
    out["nees_relative_mean"] = _finite_mean(rel) if rel is not None else None
    out["ellipse95_coverage_relative"] = (coverage(rel, 2, probability) if rel is not None
                                          else None)
    relb = relative_body_d2(t)
    out["nees_relative_body_mean"] = _finite_mean(relb) if relb is not None else None
    out["ellipse95_coverage_relative_body"] = (coverage(relb, 2, probability)
                                               if relb is not None else None)
    return out


def relative_d2(table) -> np.ndarray | None:
    """Per-row squared Mahalanobis distance of the relative position error (2 dof).

    The error is (p_T - p_R) - (p^_T - p^_R), the covariance the ``est_rel_cov_*``
    columns; None when the table has no such columns.
    """
    t = table
    if "est_rel_cov_xx_m2" not in t:
        return None
    rx = (t["target_x_m"] - t["robot_x_m"]) - (t["est_target_x_m"] - t["est_robot_x_m"])
    ry = (t["target_y_m"] - t["robot_y_m"]) - (t["est_target_y_m"] - t["est_robot_y_m"])
    return mahalanobis2_2d(rx, ry, t["est_rel_cov_xx_m2"], t["est_rel_cov_xy_m2"],
                           t["est_rel_cov_yy_m2"])


def _finite_mean(v: np.ndarray) -> float | None:
    v = np.asarray(v, float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else None
