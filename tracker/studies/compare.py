"""Ideal against physics: one scenario, one seed, both worlds, and where the gap comes from.

``tracker compare SCENARIO --out DIR`` runs the scenario in the ideal (kinematic) and
the physics (MuJoCo) world with the same seed, so both draw the same sensor and
encoder noise, and writes::

  DIR/ideal/...        the ideal run, as ``tracker run`` writes it
  DIR/physics/...      the physics run, likewise
  DIR/variants/NAME/   the extra runs behind the attribution (trajectory.csv, metrics.json,
                       scenario.toml)
  DIR/plots/*.png      the comparison's figures
  DIR/comparison.json  both metric sets, their differences, divergence over time,
                       the attribution, slip-aware odometry on and off, slip figures,
                       the wheel-controller design
  DIR/report.html      self-contained (every figure embedded)

The attribution splits the physics-minus-ideal gap of each metric along the chain
``ideal -> physics on a floor that does not slip -> physics``: the first link is
what actuator limits and lag (motor torque limits, the wheel PI's response, contact
compliance) cost, the second what slip costs. The floor that does not slip is
:func:`tracker.worlds.physics.no_slip_variant` at :func:`no_slip_friction`: floor and patches
raised to 5 times the friction the motors need to break traction (mu N r_w above the
torque limit). The tyres touch the floor at one point each, so a grippier floor changes
slip and nothing else (grippy-floor runs at mu 2, 5 and 10 agree to the millimetre).
Where the floor already grips that well, the variant is the physics run itself and the
slip link is zero. Estimation is separated by two more comparisons: the
same physics run steered on the truth instead of the estimate (when the scenario
steers on the estimate), and the filter's robot error against dead reckoning's.

The physics world is also rerun with slip-aware odometry flipped (on if the scenario
has it off, off if on), and the ideal world too, so NEES with and without it is
reported in both worlds.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tracker.core import runner, safe_io, slip
from tracker.core import scenario as scenario_mod
from tracker.core.run_data import RunResult
from tracker.core.scenario import Scenario

#: Metrics of the attribution table: key, label, unit.
ATTRIBUTION_METRICS = (
    ("capture_time_s", "capture time", "s"),
    ("min_range_m", "closest approach", "m"),
    ("path_length_m", "path length", "m"),
    ("robot_pos_rmse_m", "robot position RMSE (EKF)", "m"),
    ("odometry_pos_rmse_m", "robot position RMSE (dead reckoning)", "m"),
    ("odometry_final_error_m", "dead-reckoning final error", "m"),
    ("nees_robot_mean", "robot NEES, mean (3 dof)", ""),
    ("sideslip_peak_rad", "peak side slip", "rad"),
    ("slipping_time_share", "share of time slipping", ""),
)
#: Metrics the ideal world has by definition (0: its wheels roll), not in its metrics.json.
ZERO_IN_IDEAL = frozenset(slip.SLIP_METRIC_KEYS)
#: Slip ratio above which a wheel counts as slipping in the slip summary.
SLIP_THRESHOLD = slip.SLIP_THRESHOLD
ROBOT_DOF = 3
PROBABILITY = 0.95


@dataclass
class Comparison:
    """The runs of one comparison and the numbers drawn from them.

    Attributes:
      scenario: the scenario as given.
      runs: name -> run; always "ideal" and "physics", then the variants
        ("physics_no_slip", "ideal_slip_aware"/"ideal_nominal_odometry", the same for
        physics, and "physics_truth_guided" when the scenario steers on the estimate).
      data: what comparison.json holds.
      design: the wheel-speed PI design the physics world ran (None if unavailable).
    """

    scenario: Scenario
    runs: dict[str, RunResult]
    data: dict = field(default_factory=dict)
    design: object | None = None

    @property
    def failed(self) -> dict[str, str]:
        """The primary runs (ideal, physics) that failed, with why."""
        return {k: self.runs[k].failure for k in ("ideal", "physics")
                if self.runs[k].failure}


# ---- running ------------------------------------------------------------------------


FILTERS = ("invariant_ekf", "ekf")


def other_filter(scenario: Scenario) -> str:
    """The filter the comparison's filter variant runs: the one the scenario does not."""
    return "ekf" if scenario.estimation.filter != "ekf" else "invariant_ekf"


def flipped_slip_name(scenario: Scenario) -> str:
    """Suffix of the runs with slip-aware odometry flipped relative to the scenario."""
    return "nominal_odometry" if scenario.odometry.slip_aware else "slip_aware"


#: Traction margin of the floor that does not slip: mu N r_w = this x the torque limit
#: (physics_spinout, 1.2 N m motors, still slips at 3x in its launch turn; 4x is clean).
NO_SLIP_MARGIN = 5.0


def no_slip_friction(scenario: Scenario) -> float:
    """The least friction at which the motors cannot break traction, with a margin.

    A wheel slips once its torque exceeds mu N r_w (N its share of the robot's weight,
    half of it here); ``NO_SLIP_MARGIN`` covers load transfer in hard launches and
    turns and the casters' share.
    """
    from tracker.worlds.physics import robot_weight_N

    weight_per_wheel = 0.5 * robot_weight_N(scenario)
    radius = scenario.robot.wheel_radius_m
    return NO_SLIP_MARGIN * scenario.physics.motor_torque_limit_Nm / (weight_per_wheel * radius)


def variant_scenarios(scenario: Scenario) -> dict[str, tuple[Scenario, str, str]]:
    """name -> (scenario, backend, what changed) for every run of a comparison."""
    from tracker.worlds.physics import no_slip_variant

    out = {"ideal": (scenario, "ideal", "the scenario as given"),
           "physics": (scenario, "physics", "the scenario as given")}
    mu = no_slip_friction(scenario)
    out["physics_no_slip"] = (
        no_slip_variant(scenario, friction=mu), "physics",
        f"floor and patches at friction >= {mu:.3g}, {NO_SLIP_MARGIN:g} x what the "
        f"{scenario.physics.motor_torque_limit_Nm:g} N m motors need to break traction: "
        "the wheels cannot slip")
    sa = not scenario.odometry.slip_aware
    flipped = scenario_mod.with_overrides(scenario, {"odometry.slip_aware": sa},
                                          source="compare")
    suffix = flipped_slip_name(scenario)
    how = f"odometry.slip_aware = {str(sa).lower()}"
    out[f"ideal_{suffix}"] = (flipped, "ideal", how)
    out[f"physics_{suffix}"] = (flipped, "physics", how)
    est = scenario.estimation
    if est.enabled:
        other = other_filter(scenario)
        flt = scenario_mod.with_overrides(scenario, {"estimation.filter": other},
                                          source="compare")
        how_f = f"estimation.filter = {other!r} (the other filter, same seed)"
        out[f"ideal_{other}"] = (flt, "ideal", how_f)
        out[f"physics_{other}"] = (flt, "physics", how_f)
    if est.enabled and est.guidance_uses_estimate:
        out["physics_truth_guided"] = (
            scenario_mod.with_overrides(scenario, {"estimation.guidance_uses_estimate": False},
                                        source="compare"),
            "physics", "guidance steers on the true poses, not the estimate")
    return out


def compare(scenario: Scenario, *, progress=None) -> Comparison:
    """Run every run of the comparison and compute comparison.json's numbers.

    Args:
      scenario: a validated scenario.
      progress: optional callable(str) told which run starts.
    """
    runs: dict[str, RunResult] = {}
    plan = variant_scenarios(scenario)
    for name, (sc, backend, _how) in plan.items():
        if progress is not None:
            progress(name)
        runs[name] = runner.run(sc, backend)
    design = None
    try:
        from tracker.worlds.physics import wheel_pi_design

        design = wheel_pi_design(scenario)
    except Exception:  # noqa: BLE001 - the report says the design is missing
        design = None
    comp = Comparison(scenario=scenario, runs=runs, design=design)
    comp.data = comparison_data(comp, {k: v[2] for k, v in plan.items()})
    return comp


# ---- numbers --------------------------------------------------------------------------


def _num(v):
    return v if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) \
        else None


def metric_differences(a: dict, b: dict) -> dict:
    """b - a for every numeric key both have (None where either is missing)."""
    out = {}
    for k, va in a.items():
        if k not in b or isinstance(va, bool) or isinstance(b[k], bool):
            continue
        x, y = _num(va), _num(b[k])
        if isinstance(va, int | float) or isinstance(b[k], int | float) or va is None:
            out[k] = (y - x) if x is not None and y is not None else None
    return out


def divergence(a: RunResult, b: RunResult) -> dict:
    """Robot and target position difference between two runs, row by row (same dt).

    Rows are aligned by control step; the shorter run (stopped at capture or by a
    failure) sets the length. Returns the series and their summary.
    """
    n = min(a.table["t_s"].size, b.table["t_s"].size)
    t = a.table["t_s"][:n]
    out = {"t_s": t}
    summary = {}
    for who in ("robot", "target"):
        d = np.hypot(b.table[f"{who}_x_m"][:n] - a.table[f"{who}_x_m"][:n],
                     b.table[f"{who}_y_m"][:n] - a.table[f"{who}_y_m"][:n])
        out[f"{who}_pos_diff_m"] = d
        j = int(np.argmax(d)) if n else 0
        s = {"max_m": float(d[j]) if n else None, "t_at_max_s": float(t[j]) if n else None,
             "mean_m": float(np.mean(d)) if n else None,
             "final_m": float(d[-1]) if n else None}
        for thr in (0.1, 1.0):
            over = np.nonzero(d > thr)[0]
            s[f"first_t_over_{thr:g}m_s"] = float(t[over[0]]) if over.size else None
        summary[who] = s
    out["summary"] = summary
    out["n_rows_compared"] = n
    return out


def slip_summary(result: RunResult) -> dict | None:
    """Slip figures of a physics run (None for the ideal world)."""
    t = result.table
    if "slip_left" not in t:
        return None
    s = slip.wheel_slip(t)
    s = s[np.isfinite(s)]
    tau = np.maximum(np.abs(t["torque_left_Nm"]), np.abs(t["torque_right_Nm"]))
    tau = tau[np.isfinite(tau)]
    lim = result.scenario.physics.motor_torque_limit_Nm
    out = {
        "mean_abs_slip": float(np.mean(s)) if s.size else None,
        "max_abs_slip": float(np.max(s)) if s.size else None,
        f"share_steps_slip_over_{SLIP_THRESHOLD:g}": float(np.mean(s > SLIP_THRESHOLD))
        if s.size else None,
        "share_steps_torque_saturated": float(np.mean(tau >= 0.999 * lim)) if tau.size else None,
        "max_abs_torque_Nm": float(np.max(tau)) if tau.size else None,
    }
    out.update(slip.slip_metrics(t))
    return out


def consistency_summary(result: RunResult) -> dict:
    """Robot NEES of one run: its single-run verdict, and the share of steps inside the
    chi-square bounds of one value."""
    from tracker.estimation.consistency import chi2_interval

    m, t = result.metrics, result.table
    v = t["nees_robot"][np.isfinite(t["nees_robot"])]
    out = {"nees_robot_mean": m.get("nees_robot_mean"),
           "ellipse95_coverage_robot": m.get("ellipse95_coverage_robot"),
           "robot_pos_rmse_m": m.get("robot_pos_rmse_m"),
           "nis_mean": m.get("nis_mean"),
           "consistency_robot": m.get("consistency_robot"),
           "consistency_robot_p": m.get("consistency_robot_p"),
           "consistency_robot_n_eff": m.get("consistency_robot_n_eff"),
           "consistency_robot_window": m.get("consistency_robot_window"),
           "ellipse95_coverage_relative": m.get("ellipse95_coverage_relative"),
           "ellipse95_coverage_relative_body": m.get("ellipse95_coverage_relative_body"),
           "n_target_rejected": m.get("n_target_rejected"),
           "filter": result.scenario.estimation.filter,
           "pose95_coverage_robot": m.get("pose95_coverage_robot"),
           "nees_target_mean": m.get("nees_target_mean"),
           "state95_coverage_target": m.get("state95_coverage_target"),
           "slip_aware": result.scenario.odometry.slip_aware,
           "slip_aware_gyro_steps": m.get("slip_aware_gyro_steps"),
           "slip_aware_innovation_steps": m.get("slip_aware_innovation_steps")}
    if v.size:
        lo, hi = chi2_interval(ROBOT_DOF, PROBABILITY)
        out.update(nees_pointwise_bounds=[lo, hi],
                   share_steps_nees_inside_pointwise=float(np.mean((v >= lo) & (v <= hi))),
                   share_steps_nees_above_pointwise=float(np.mean(v > hi)))
    return out


def attribution(runs: dict[str, RunResult]) -> dict:
    """Per metric: the chain ideal -> physics_no_slip -> physics and its links."""
    out = {}
    m = {k: r.metrics for k, r in runs.items()}
    for key, label, unit in ATTRIBUTION_METRICS:
        a, b, c = (_num(m[k].get(key)) for k in ("ideal", "physics_no_slip", "physics"))
        if key in ZERO_IN_IDEAL and a is None and runs["ideal"].ok:
            a = 0.0  # the ideal world's wheels roll: no slip, no skid
        row = {"label": label, "unit": unit, "ideal": a, "physics_no_slip": b, "physics": c,
               "actuators_and_lag": (b - a) if a is not None and b is not None else None,
               "slip": (c - b) if b is not None and c is not None else None,
               "total": (c - a) if a is not None and c is not None else None}
        if "physics_truth_guided" in m:
            g = _num(m["physics_truth_guided"].get(key))
            row["physics_truth_guided"] = g
            row["estimation_guidance"] = (c - g) if c is not None and g is not None else None
        out[key] = row
    return out


def comparison_data(comp: Comparison, how: dict[str, str]) -> dict:
    runs, sc = comp.runs, comp.scenario
    ideal, phys = runs["ideal"], runs["physics"]
    suffix = flipped_slip_name(sc)
    on_off = {}
    for world in ("ideal", "physics"):
        base, alt = runs[world], runs[f"{world}_{suffix}"]
        pair = {"off": alt, "on": base} if sc.odometry.slip_aware else {"off": base, "on": alt}
        on_off[world] = {k: consistency_summary(r) for k, r in pair.items()}
    filters = {}
    if sc.estimation.enabled:
        other = other_filter(sc)
        for world in ("ideal", "physics"):
            filters[world] = {sc.estimation.filter: consistency_summary(runs[world]),
                              other: consistency_summary(runs[f"{world}_{other}"])}
    data = {
        "scenario": sc.name,
        "seed": sc.seed,
        "worlds": {"ideal": ideal.metrics, "physics": phys.metrics},
        "difference_physics_minus_ideal": metric_differences(ideal.metrics, phys.metrics),
        "divergence": divergence(ideal, phys),
        "attribution": attribution(runs),
        "slip_aware_odometry": on_off,
        "filters": filters,
        "slip": {k: slip_summary(r) for k, r in runs.items() if slip_summary(r) is not None},
        "variants": {k: {"what": how.get(k, ""), "metrics": r.metrics}
                     for k, r in runs.items() if k not in ("ideal", "physics")},
        "wheel_controller": comp.design.as_dict() if comp.design is not None else None,
        "failures": {k: r.failure for k, r in runs.items() if r.failure},
    }
    data["prose"] = attribution_prose(data)
    return data


# ---- prose ----------------------------------------------------------------------------


def _fmt(v, unit: str = "", digits: int = 3) -> str:
    """A number for the prose (tracker.sinks.html.fmt), "n/a" when missing."""
    from tracker.sinks import html

    return html.fmt(v, unit, digits, missing="n/a")


def _share(part, total) -> str:
    """" (40 % of the gap)" when the link and the gap agree in sign, else ""."""
    if part is None or total is None or abs(total) < 1e-12:
        return ""
    share = part / total
    return f" ({100 * share:.0f} % of the gap)" if 0.0 <= share <= 1.0 else ""


def skid_sentence(data: dict) -> str | None:
    """What the physics run's slip and skid were, and what they did to odometry and filter."""
    s = data["slip"].get("physics")
    if not s or s.get("sideslip_peak_rad") is None:
        return None
    ns = data["slip"].get("physics_no_slip") or {}
    beta = s["sideslip_peak_rad"]
    out = (f"Slip in the physics run: side slip peaks at {beta:.3g} rad "
           f"({math.degrees(beta):.0f}°), the contact points skid sideways at up to "
           f"{_fmt(s['skid_peak_mps'], 'm/s')}, the wheels slip along their axis up to "
           f"{_fmt(s['slip_peak'])} (slip ratio), and the robot is slipping one way or the "
           f"other {100 * s['slipping_time_share']:.0f} % of the time")
    if ns.get("sideslip_peak_rad") is not None:
        out += (f" (on the floor that does not slip: side slip {ns['sideslip_peak_rad']:.3g} rad, "
                f"slipping {100 * ns['slipping_time_share']:.0f} % of the time)")
    att = data["attribution"]
    od, ne = att["odometry_final_error_m"], att["nees_robot_mean"]
    effects = []
    if od["slip"] is not None:
        effects.append(f"dead reckoning's final error by {od['slip']:+.3g} m "
                       f"({_fmt(od['physics_no_slip'], 'm')} -> {_fmt(od['physics'], 'm')})")
    if ne["slip"] is not None:
        effects.append(f"the robot NEES mean by {ne['slip']:+.3g} "
                       f"({_fmt(ne['physics_no_slip'])} -> {_fmt(ne['physics'])}; an honest "
                       "filter averages 3)")
    if effects:
        out += ". Against that floor, slip changes " + " and ".join(effects)
        if ne["physics"] is not None and ne["physics_no_slip"] is not None \
                and ne["physics"] > 3 * max(ne["physics_no_slip"], 3.0):
            out += (": the filter believes the wheels rolled, so its covariance does not "
                    "cover the skid and it grows overconfident")
    return out + "."


def attribution_prose(data: dict) -> list[str]:
    """Sentences that read the attribution table (plain text, one per paragraph)."""
    att = data["attribution"]
    out = []
    ct = att["capture_time_s"]
    if ct["ideal"] is None or ct["physics"] is None:
        caught = [w for w in ("ideal", "physics_no_slip", "physics") if ct[w] is not None]
        out.append("Capture: " + (("only " + ", ".join(caught) + " captured the target")
                                  if caught else "no world captured the target")
                   + "; closest approaches were "
                   + ", ".join(f"{w.replace('_', ' ')} {_fmt(att['min_range_m'][w], 'm')}"
                               for w in ("ideal", "physics_no_slip", "physics")) + ".")
    else:
        s = (f"Capture takes {_fmt(ct['ideal'], 's')} in the ideal world and "
             f"{_fmt(ct['physics'], 's')} in physics ({ct['total']:+.3g} s).")
        if ct["physics_no_slip"] is not None:
            s += (f" On a floor that does not slip it takes {_fmt(ct['physics_no_slip'], 's')}: "
                  f"actuator limits and lag account for {ct['actuators_and_lag']:+.3g} s"
                  f"{_share(ct['actuators_and_lag'], ct['total'])}, slip for "
                  f"{ct['slip']:+.3g} s{_share(ct['slip'], ct['total'])}.")
        out.append(s)
    pl = att["path_length_m"]
    if pl["total"] is not None and pl["actuators_and_lag"] is not None:
        out.append(f"Path length: {_fmt(pl['ideal'], 'm')} ideal, {_fmt(pl['physics_no_slip'], 'm')} "
                   f"without slip, {_fmt(pl['physics'], 'm')} with it; a longer path means the "
                   "robot was carried off its course and had to come back.")
    od = att["odometry_final_error_m"]
    if od["total"] is not None and od["slip"] is not None:
        s = (f"Dead reckoning ends {_fmt(od['ideal'], 'm')} from the truth in the ideal world "
             f"(encoder noise alone), {_fmt(od['physics_no_slip'], 'm')} in physics without "
             f"slip and {_fmt(od['physics'], 'm')} with it")
        if od["slip"] >= 0:
            s += (f": slip adds {od['slip']:+.3g} m{_share(od['slip'], od['total'])}, the rest "
                  "is the physical robot without slip (rolling radius under load, lag, contact).")
        else:
            s += (". The floor that does not slip does worse than the real one: without slip "
                  "the robot drove a slightly different course, and dead reckoning's error "
                  "(encoder noise integrated along it) changes with the course, so the slip "
                  "link here is not slip alone and should be read with care.")
        out.append(s)
    skid = skid_sentence(data)
    if skid:
        out.append(skid)
    rm, dr = att["robot_pos_rmse_m"], att["odometry_pos_rmse_m"]
    if rm["physics"] is not None and dr["physics"] is not None and dr["physics"] > 0:
        out.append(
            f"Estimation: the EKF's robot position RMSE is {_fmt(rm['physics'], 'm')} in physics "
            f"against {_fmt(dr['physics'], 'm')} for dead reckoning alone "
            f"({100 * rm['physics'] / dr['physics']:.0f} %), and {_fmt(rm['ideal'], 'm')} against "
            f"{_fmt(dr['ideal'], 'm')} in the ideal world: what the filter recovers with the "
            "target observations. Range and bearing to a moving target are relative "
            "measurements, so they cannot pin the robot's absolute position; they correct it "
            "only through the filter's robot-target correlations.")
    if "estimation_guidance" in ct:
        g = ct.get("physics_truth_guided")
        if g is not None and ct["physics"] is not None:
            out.append(f"Steering on the estimate instead of the truth changes the physics "
                       f"capture time by {ct['estimation_guidance']:+.3g} s "
                       f"({_fmt(g, 's')} on truth): the cost of estimation in the loop.")
    else:
        out.append("Guidance steers on the true poses in this scenario, so estimation does not "
                   "change the trajectory metrics; it shows only in the error and NEES rows.")
    ne = att["nees_robot_mean"]
    sa = data["slip_aware_odometry"]

    def nees_line(world: str) -> str:
        off, on = sa[world]["off"], sa[world]["on"]

        def said(s):
            v = s.get("consistency_robot")
            return f" ({v}, p = {s['consistency_robot_p']:.2g})" if v else ""

        return (f"{world}: {_fmt(off['nees_robot_mean'])}{said(off)} without and "
                f"{_fmt(on['nees_robot_mean'])}{said(on)} with slip-aware odometry; "
                f"95 % ellipse coverage {_fmt(off['ellipse95_coverage_robot'])} -> "
                f"{_fmt(on['ellipse95_coverage_robot'])}")

    if ne["ideal"] is not None and ne["physics"] is not None:
        out.append(
            f"Consistency: the robot NEES averages {_fmt(ne['ideal'])} in the ideal world, "
            f"{_fmt(ne['physics_no_slip'])} without slip and {_fmt(ne['physics'])} with it "
            "(an honest filter averages 3). Slip-aware odometry: " + nees_line("ideal") + "; "
            + nees_line("physics") + ".")
    return out


# ---- figures ----------------------------------------------------------------------------

WORLD_STYLE = {
    "ideal": dict(color="#1f6fb4", ls="-", label="ideal"),
    "physics_no_slip": dict(color="#7a7a7a", ls="--", label="physics, no slip"),
    "physics": dict(color="#2a9d5c", ls="-", label="physics"),
}


def _patch_spans(result: RunResult) -> list[tuple[float, float]]:
    """Time intervals the true robot spends on a friction patch."""
    patches = result.scenario.physics.patches
    if not patches:
        return []
    t = result.table
    x, y = t["robot_x_m"], t["robot_y_m"]
    on = np.zeros(x.size, dtype=bool)
    for p in patches:
        on |= (x >= p.x_min_m) & (x <= p.x_max_m) & (y >= p.y_min_m) & (y <= p.y_max_m)
    spans, start = [], None
    ts = t["t_s"]
    for i, flag in enumerate(on):
        if flag and start is None:
            start = ts[i]
        if not flag and start is not None:
            spans.append((start, ts[i]))
            start = None
    if start is not None:
        spans.append((start, ts[-1]))
    return spans


def _shade(ax, spans, label=True) -> None:
    for i, (a, b) in enumerate(spans):
        ax.axvspan(a, b, color="#9ecae1", alpha=0.25, lw=0,
                   label="robot on a friction patch" if (label and i == 0) else None)


def figure_trajectories(comp: Comparison):
    from tracker.sinks import plotting, report

    fig, (ax,) = report.new_figure(9.5, 7.4, top_in=0.35)
    # the physics world's floor under both: the ideal world drives the same ground, grip aside
    plotting.draw_world(ax, comp.scenario, "physics",
                        plotting.track_bounds(comp.runs["ideal"].table, comp.runs["physics"].table))
    report.plot_trajectories(ax, comp.runs["ideal"], label_prefix="ideal: ",
                             palette=report.DEFAULT_PALETTE, n_ellipses=8)
    report.plot_trajectories(ax, comp.runs["physics"], label_prefix="physics: ",
                             palette=report.ALT_PALETTE, n_ellipses=8, decorations=False)
    ns = comp.runs.get("physics_no_slip")
    if ns is not None:
        ax.plot(ns.table["robot_x_m"], ns.table["robot_y_m"], color="#555555", lw=1.0, ls="-.",
                label="physics, no slip: robot (truth)")
    ax.set_title(f"{comp.scenario.name}: ideal (blue/red) and physics (green/purple)",
                 fontsize=11, loc="left")
    ax.legend(fontsize=7, loc="best", framealpha=0.9, ncol=2)
    return fig


def figure_range_divergence(comp: Comparison):
    from tracker.sinks import report

    fig, axes = report.new_figure(9.5, 6.4, 2, top_in=0.35, gap_in=0.35)
    ax = axes[0]
    for name, style in WORLD_STYLE.items():
        r = comp.runs.get(name)
        if r is not None:
            ax.plot(r.table["t_s"], r.table["range_m"], lw=1.3, **style)
    ax.axhline(comp.scenario.sim.capture_radius_m, color="k", lw=0.8, ls=":",
               label="capture radius")
    _shade(ax, _patch_spans(comp.runs["physics"]))
    ax.set_ylabel("range (m)")
    ax.set_title("Range to the target", fontsize=10, loc="left")
    ax.legend(fontsize=8, frameon=False)
    ax = axes[1]
    div = comp.data["divergence"]
    ax.plot(div["t_s"], div["robot_pos_diff_m"], color="#2a9d5c", lw=1.3,
            label="robot: |physics − ideal|")
    ax.plot(div["t_s"], div["target_pos_diff_m"], color="#8e44ad", lw=1.1,
            label="target: |physics − ideal|")
    _shade(ax, _patch_spans(comp.runs["physics"]), label=False)
    ax.set_ylabel("position difference (m)")
    ax.set_xlabel("t (s)")
    ax.set_title("Divergence between the worlds (true positions, same control step)",
                 fontsize=10, loc="left")
    ax.legend(fontsize=8, frameon=False)
    return fig


def figure_drift(comp: Comparison):
    from tracker.sinks import report

    fig, axes = report.new_figure(9.5, 6.4, 2, top_in=0.35, gap_in=0.35)
    for ax, col, title in (
            (axes[0], "odo", "Dead reckoning against truth (odometry alone)"),
            (axes[1], "est_robot", "EKF robot estimate against truth")):
        for name, style in WORLD_STYLE.items():
            r = comp.runs.get(name)
            if r is None:
                continue
            t = r.table
            e = np.hypot(t[f"{col}_x_m"] - t["robot_x_m"], t[f"{col}_y_m"] - t["robot_y_m"])
            ax.plot(t["t_s"], e, lw=1.3, **style)
        _shade(ax, _patch_spans(comp.runs["physics"]), label=col == "odo")
        ax.set_ylabel("|position error| (m)")
        ax.set_ylim(bottom=0)
        ax.set_title(title, fontsize=10, loc="left")
        ax.legend(fontsize=8, frameon=False, loc="upper left")
    axes[-1].set_xlabel("t (s)")
    return fig


def figure_wheels(comp: Comparison):
    from tracker.sinks import report

    fig, axes = report.new_figure(9.5, 9.6, 4, top_in=0.35, gap_in=0.3)
    phys = comp.runs["physics"]
    spans = _patch_spans(phys)
    t = phys.table
    ns = comp.runs.get("physics_no_slip")
    ax = axes[0]
    ax.plot(t["t_s"], t["slip_left"], color="#1f6fb4", lw=1.0, label="left")
    ax.plot(t["t_s"], t["slip_right"], color="#e08a00", lw=1.0, label="right")
    if ns is not None:
        smax = np.maximum(np.abs(ns.table["slip_left"]), np.abs(ns.table["slip_right"]))
        ax.plot(ns.table["t_s"], smax, color="#555555", lw=0.9, ls="--",
                label="no-slip floor: max |slip|")
    _shade(ax, spans)
    ax.set_ylabel("slip ratio")
    ax.set_title("Slip (0 rolling, 1 spinning in place) — physics", fontsize=10, loc="left")
    ax.legend(fontsize=8, frameon=False, ncol=4, loc="upper right")
    ax = axes[1]
    ax.plot(t["t_s"], np.degrees(t["sideslip_rad"]), color="#b00020", lw=1.2,
            label="chassis side slip (°)")
    if ns is not None:
        ax.plot(ns.table["t_s"], np.degrees(ns.table["sideslip_rad"]), color="#555555", lw=0.9,
                ls="--", label="no-slip floor")
    ax.axhspan(-math.degrees(slip.SIDESLIP_THRESHOLD_RAD), math.degrees(slip.SIDESLIP_THRESHOLD_RAD),
               color="#cccccc", alpha=0.4, lw=0, label="counted as gripping")
    _shade(ax, spans, label=False)
    ax.plot(t["t_s"], 100.0 * slip.wheel_skid(t), color="#e08a00", lw=0.8, alpha=0.8,
            label="sideways contact speed, larger wheel (cm/s)")
    ax.set_ylabel("side slip (°)\nskid (cm/s)")
    ax.set_title("Side slip: the angle between heading and velocity — physics", fontsize=10,
                 loc="left")
    ax.legend(fontsize=8, frameon=False, ncol=2, loc="upper left")
    ax = axes[2]
    ax.plot(t["t_s"], t["torque_left_Nm"], color="#1f6fb4", lw=1.0, label="left")
    ax.plot(t["t_s"], t["torque_right_Nm"], color="#e08a00", lw=1.0, label="right")
    lim = comp.scenario.physics.motor_torque_limit_Nm
    ax.axhline(lim, color="#b00020", lw=0.8, ls="--", label=f"limit ±{lim:g} N·m")
    ax.axhline(-lim, color="#b00020", lw=0.8, ls="--")
    _shade(ax, spans, label=False)
    ax.set_ylabel("torque (N·m)")
    ax.set_title("Motor torque", fontsize=10, loc="left")
    ax.legend(fontsize=8, frameon=False, ncol=3, loc="upper right")
    ax = axes[3]
    for name in ("physics", f"physics_{flipped_slip_name(comp.scenario)}"):
        r = comp.runs.get(name)
        if r is not None and r.scenario.odometry.slip_aware:
            ax.semilogy(r.table["t_s"], r.table["odo_k_scale"], color="#8e44ad", lw=1.0,
                        label="k scale, slip-aware run")
    _shade(ax, spans, label=False)
    ax.set_ylabel("k multiplier")
    ax.set_xlabel("t (s)")
    ax.set_title("Wheel-noise inflation of the slip-aware odometry", fontsize=10, loc="left")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, frameon=False)
    return fig


def figure_nees(comp: Comparison):
    from tracker.sinks import report

    fig, axes = report.new_figure(9.5, 7.0, 2, top_in=0.35, gap_in=0.45)
    suffix = flipped_slip_name(comp.scenario)
    window = max(5, round(report.WINDOW_S / comp.scenario.sim.control_dt_s))
    lo, hi = report.chi2_interval(ROBOT_DOF, PROBABILITY)
    for ax, world in zip(axes, ("ideal", "physics"), strict=True):
        pair = [(world, comp.runs[world]), (f"{world}_{suffix}", comp.runs[f"{world}_{suffix}"])]
        for _name, r in pair:
            sa = r.scenario.odometry.slip_aware
            color = "#8e44ad" if sa else ("#1f6fb4" if world == "ideal" else "#2a9d5c")
            label = "slip-aware odometry" if sa else "nominal odometry"
            t, v = r.table["t_s"], r.table["nees_robot"]
            ax.semilogy(t, np.clip(v, 1e-3, None), color=color, lw=0.4, alpha=0.35)
            tm, vm = report.moving_mean(t, v, window)
            finite = v[np.isfinite(v)]
            mean = f"run mean {finite.mean():.2f}" if finite.size else "no estimate"
            if r.metrics.get("consistency_robot"):
                mean += f", {r.metrics['consistency_robot']}"
            ax.semilogy(tm, np.clip(vm, 1e-3, None), color=color, lw=1.6,
                        label=f"{label}: {report.WINDOW_S:g} s mean ({mean})")
        ax.axhline(lo, color="#1b7a3a", ls="--", lw=0.8, label="95 % bounds, one sample")
        ax.axhline(hi, color="#1b7a3a", ls="--", lw=0.8)
        ax.axhline(ROBOT_DOF, color="#333333", lw=0.6)
        if world == "physics":
            _shade(ax, _patch_spans(comp.runs["physics"]))
        ax.set_ylabel("robot NEES (log)")
        ax.set_title(f"Robot NEES, {world} world (3 dof; honest filter averages 3)",
                     fontsize=10, loc="left")
        ax.legend(fontsize=7.5, frameon=False, ncol=2, loc="lower left")
    axes[-1].set_xlabel("t (s)")
    return fig


def figure_controller(comp: Comparison):
    from tracker.models.wheel_control import step_response
    from tracker.sinks import report

    d = comp.design
    fig, axes = report.new_figure(9.5, 3.8, 1, top_in=0.35)
    ax = axes[0]
    dt = d.gains.period_s
    horizon = max(6.0 * d.settling_time_s, 60 * dt) if math.isfinite(d.settling_time_s) \
        else 0.5
    tp = np.arange(int(round(horizon / dt)) + 1) * dt
    for free, color, label in ((False, "#1f6fb4", "rolling (design plant)"),
                               (True, "#e08a00", "tyre slipping (wheel inertia alone)")):
        t_s, y = step_response(d.plant, d.gains, tp, free_wheel=free)
        ax.step(t_s * 1e3, y, where="post", color=color, lw=1.3, label=label)
    ax.axhline(1.0, color="#333333", lw=0.6)
    ax.axhspan(0.98, 1.02, color="#cccccc", alpha=0.4, lw=0, label="±2 % band")
    ax.axvline(d.settling_time_s * 1e3, color="#1f6fb4", ls=":", lw=1.0,
               label=f"settling {d.settling_time_s * 1e3:.0f} ms")
    ax.set_xlabel("t (ms)")
    ax.set_ylabel("wheel speed / target")
    ax.set_title("Wheel-speed PI: unit step response of the sampled loop (python-control)",
                 fontsize=10, loc="left")
    ax.legend(fontsize=8, frameon=False)
    return fig


def figure_capture_geometry(comp: Comparison):
    from tracker.sinks import report

    return report.figure_capture_geometry(
        comp.runs["physics"], title=f"{comp.scenario.name}: the start of the chase (both worlds)")


FIGURES = (
    ("capture_geometry", "Capture geometry", figure_capture_geometry,
     "The chase at t = 0, the same in both worlds: robot (blue) and target (red) with their "
     "velocity vectors, the line of sight, the heading the guidance law commands at once "
     "(orange, dashed), the capture circle, the obstacles and the friction patches of the "
     "physics world."),
    ("trajectories", "Trajectories", figure_trajectories,
     "Both worlds on one map: solid truth, dashed estimate, dotted dead reckoning, 95 % "
     "ellipses; ideal in blue (robot) and red (target), physics in green and purple; the "
     "dash-dotted grey line is the physics robot on a floor that does not slip."),
    ("range_divergence", "Range and divergence", figure_range_divergence,
     "Top: true range in each world. Bottom: how far the physics robot and target are from "
     "their ideal-world selves at the same control step. Shading: the physics robot is on "
     "a friction patch."),
    ("drift", "Dead-reckoning drift and estimation error", figure_drift,
     "Top: |dead reckoning − truth| (odometry alone). Bottom: |EKF estimate − truth|. "
     "Physics world with and without slip, and the ideal world."),
    ("wheels", "Slip, skid and torque", figure_wheels,
     "Physics world: per-wheel slip ratio along the wheel; the chassis side slip (heading "
     "against velocity) and the wheels' sideways skid at the contact; motor torque against "
     "its limit; and the factor by which slip-aware odometry inflated the wheel noise."),
    ("nees", "NEES over time", figure_nees,
     "Robot NEES per step (faint) and its moving mean (bold), with the 95 % χ² bounds of one "
     "sample (green, a reference for Gaussian errors); the legend gives each run's mean and "
     "single-run verdict. Nominal against slip-aware odometry."),
    ("controller", "Wheel-speed controller", figure_controller,
     "Unit step of the wheel-speed target through the sampled PI loop that runs in the "
     "physics world, on the rolling plant it was designed for and on a slipping tyre."),
)


def write_figures(comp: Comparison, out_dir: Path) -> dict[str, Path | str]:
    """DIR/plots/NAME.png for every figure; a figure that fails is returned as its error."""
    from tracker.sinks import report

    plots = Path(out_dir) / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    out: dict[str, Path | str] = {}
    for name, _title, build, _cap in FIGURES:
        if name == "controller" and comp.design is None:
            out[name] = "no wheel-controller design available"
            continue
        path = plots / f"{name}.png"
        try:
            fig = build(comp)
            with safe_io.atomic_path(path) as tmp:
                fig.savefig(tmp, format="png", dpi=report.DPI, facecolor="white")
        except OSError:  # a full disk fails the writing, not one plot
            raise
        except Exception as exc:  # noqa: BLE001 - the rest of the report must still be written
            out[name] = f"{type(exc).__name__}: {exc}"
            continue
        out[name] = path
    return out


# ---- HTML --------------------------------------------------------------------------------


def _cell(v, unit="", signed=False) -> str:
    if v is None:
        return "—"
    s = f"{v:+.3g}" if signed else f"{v:.4g}"
    return s + (f" {unit}" if unit else "")


def attribution_table(data: dict) -> str:
    from tracker.sinks.report import esc

    att = data["attribution"]
    guided = any("estimation_guidance" in r for r in att.values())
    head = ["metric", "ideal", "physics, no slip", "physics", "actuators &amp; lag<br>"
            "<small>(no slip − ideal)</small>", "slip<br><small>(physics − no slip)</small>",
            "total gap<br><small>(physics − ideal)</small>"]
    if guided:
        head += ["physics steered on truth", "estimation in the loop<br>"
                 "<small>(physics − on truth)</small>"]
    rows = ["<tr>" + "".join(f"<th>{h}</th>" for h in head) + "</tr>"]
    for _key, r in att.items():
        u = r["unit"]
        cells = [esc(r["label"]), _cell(r["ideal"], u), _cell(r["physics_no_slip"], u),
                 _cell(r["physics"], u), _cell(r["actuators_and_lag"], u, True),
                 _cell(r["slip"], u, True), _cell(r["total"], u, True)]
        if guided:
            cells += [_cell(r.get("physics_truth_guided"), u),
                      _cell(r.get("estimation_guidance"), u, True)]
        rows.append("<tr>" + "".join(f"<td class='val'>{c}</td>" for c in cells) + "</tr>")
    return "<table class='metrics'>" + "".join(rows) + "</table>"


def _pct(share) -> str:
    return "—" if share is None else f"{100 * share:.1f} %"


def slip_aware_table(data: dict) -> str:
    from tracker.estimation import consistency

    rows = ["<tr><th>world</th><th>odometry</th><th>robot NEES mean</th><th>single-run verdict"
            "</th><th>steps inside one-sample bounds</th><th>95 % ellipse coverage</th>"
            "<th>relative 95 % ellipse coverage</th>"
            "<th>robot RMSE</th><th>steps inflated (gyro / innovation)</th></tr>"]
    for world, pair in data["slip_aware_odometry"].items():
        for which in ("off", "on"):
            s = pair[which]
            verdict = s.get("consistency_robot")
            badge = ("" if verdict is None else
                     f'<span class="badge {"ok" if verdict == "honest" else "bad"}">{verdict}'
                     "</span>")
            bounds = ("—" if verdict is None else
                      f"p = {s['consistency_robot_p']:.2g}, "
                      f"{s['consistency_robot_n_eff']:.1f} effective samples"
                      + (f"; decided on the {w} of the run" if (w := consistency.deciding_window(
                          verdict, s.get("consistency_robot_window"))) else ""))
            share = s.get("share_steps_nees_inside_pointwise")
            infl = (f"{s.get('slip_aware_gyro_steps')} / {s.get('slip_aware_innovation_steps')}"
                    if which == "on" else "—")
            rows.append(
                f"<tr><td>{world}</td><td>{'slip-aware' if which == 'on' else 'nominal'}</td>"
                f"<td class='val'>{_cell(s['nees_robot_mean'])}{badge}</td><td>{bounds}</td>"
                f"<td class='val'>{_pct(share)}</td>"
                f"<td class='val'>{_pct(s['ellipse95_coverage_robot'])}</td>"
                f"<td class='val'>{_pct(s['ellipse95_coverage_relative'])}</td>"
                f"<td class='val'>{_cell(s['robot_pos_rmse_m'], 'm')}</td><td>{infl}</td></tr>")
    return "<table class='metrics'>" + "".join(rows) + "</table>"


def filter_table(data: dict) -> str:
    """Both filters, both worlds: robot and target consistency side by side."""
    rows = ["<tr><th>world</th><th>filter</th><th>robot NEES mean (3)</th><th>95 % pose "
            "region holds the truth</th><th>95 % ellipse coverage</th><th>target NEES mean"
            "</th><th>95 % target region</th><th>relative 95 % ellipse, world axes</th>"
            "<th>relative, robot's axes</th><th>robot RMSE</th></tr>"]
    for world, pair in data.get("filters", {}).items():
        for name in FILTERS:
            if name not in pair:
                continue
            s = pair[name]
            rows.append(
                f"<tr><td>{world}</td><td>{name}</td>"
                f"<td class='val'>{_cell(s['nees_robot_mean'])}</td>"
                f"<td class='val'>{_pct(s.get('pose95_coverage_robot'))}</td>"
                f"<td class='val'>{_pct(s['ellipse95_coverage_robot'])}</td>"
                f"<td class='val'>{_cell(s.get('nees_target_mean'))}</td>"
                f"<td class='val'>{_pct(s.get('state95_coverage_target'))}</td>"
                f"<td class='val'>{_pct(s.get('ellipse95_coverage_relative'))}</td>"
                f"<td class='val'>{_pct(s.get('ellipse95_coverage_relative_body'))}</td>"
                f"<td class='val'>{_cell(s['robot_pos_rmse_m'], 'm')}</td></tr>")
    return "<table class='metrics'>" + "".join(rows) + "</table>"


def controller_table(design) -> str:
    from tracker.sinks import html
    from tracker.sinks.report import esc

    d = design.as_dict()
    labels = (("gains_kp_Nms_per_rad", "Kp", "N·m·s/rad"), ("gains_ki_Nm_per_rad", "Ki", "N·m/rad"),
              ("gains_period_s", "update period", "s"),
              ("plant_inertia_kgm2", "J (wheel + chassis reflected, m r²/2)", "kg·m²"),
              ("plant_free_inertia_kgm2", "J of the wheel alone", "kg·m²"),
              ("plant_damping_Nms_per_rad", "axle damping b", "N·m·s/rad"),
              ("plant_torque_limit_Nm", "torque limit", "N·m"),
              ("bandwidth_radps", "design ωn", "rad/s"), ("damping_ratio", "design ζ", ""),
              ("rise_time_s", "rise time", "s"), ("settling_time_s", "settling time (2 %)", "s"),
              ("overshoot_pct", "overshoot", "%"), ("phase_margin_deg", "phase margin", "°"),
              ("gain_margin_db", "gain margin", "dB"), ("crossover_radps", "crossover", "rad/s"),
              ("free_wheel_phase_margin_deg", "phase margin, tyre slipping", "°"),
              ("free_wheel_gain_margin_db", "gain margin, tyre slipping", "dB"),
              ("free_wheel_stable", "stable with the tyre slipping", ""))
    rows = ["<tr><th>quantity</th><th>value</th></tr>"]
    for k, label, unit in labels:
        v = d.get(k)
        shown = html.yes_no(v) if isinstance(v, bool) or v is None else _cell(v, unit)
        rows.append(f"<tr><td>{esc(label)}</td><td class='val'>{esc(shown)}</td></tr>")
    return "<table class='metrics'>" + "".join(rows) + "</table>"


def _divergence_html(data: dict) -> str:
    s = data["divergence"]["summary"]
    parts = []
    for who in ("robot", "target"):
        d = s[who]
        if d["max_m"] is None:
            continue
        first = d["first_t_over_0.1m_s"]
        parts.append(f"{who}: largest {d['max_m']:.3g} m at t = {d['t_at_max_s']:.2f} s, mean "
                     f"{d['mean_m']:.3g} m, final {d['final_m']:.3g} m"
                     + (f"; first beyond 0.1 m at t = {first:.2f} s" if first is not None else
                        "; never beyond 0.1 m"))
    return "<p>" + ". ".join(parts) + ".</p>"


def _slip_html(data: dict) -> str:
    head = ("run", "slip ratio: mean of the larger wheel's", "peak slip ratio",
            f"time with slip ratio &gt; {SLIP_THRESHOLD:g}", "peak side slip",
            "mean side slip", f"time with side slip &gt; {slip.SIDESLIP_THRESHOLD_RAD:g} rad",
            "peak sideways skid", "time torque-saturated")
    rows = ["<tr>" + "".join(f"<th>{h}</th>" for h in head) + "</tr>"]
    key = f"share_steps_slip_over_{SLIP_THRESHOLD:g}"
    for name, s in data["slip"].items():
        cells = (_cell(s["mean_abs_slip"]), _cell(s["max_abs_slip"]), _pct(s[key]),
                 _cell(s.get("sideslip_peak_rad"), "rad"), _cell(s.get("sideslip_mean_rad"), "rad"),
                 _pct(s.get("sideslip_time_share")), _cell(s.get("skid_peak_mps"), "m/s"),
                 _pct(s["share_steps_torque_saturated"]))
        rows.append(f"<tr><td>{name.replace('_', ' ')}</td>"
                    + "".join(f"<td class='val'>{c}</td>" for c in cells) + "</tr>")
    return "<table class='metrics'>" + "".join(rows) + "</table>"


def report_html(comp: Comparison, plots: dict[str, Path | str], *, media: str = "") -> str:
    """The comparison's page; ``media`` is the video and recording section (or "")."""
    from tracker.estimation import consistency
    from tracker.sinks import report

    esc = report.esc
    data, runs, sc = comp.data, comp.runs, comp.scenario
    figs = {name: (title, cap) for name, title, _b, cap in FIGURES}

    def fig(name: str) -> str:
        title, cap = figs[name]
        return report.figure_html(plots[name], cap, title)

    banners = "".join(f"<h3>{esc(w)}</h3>{report.status_banner(runs[w])}"
                      for w in ("ideal", "physics"))
    failed_variants = {k: v for k, v in data["failures"].items() if k not in ("ideal", "physics")}
    if failed_variants:
        banners += ("<div class='banner bad'>Variant runs that failed: "
                    + "; ".join(f"{esc(k)}: {esc(v)}" for k, v in failed_variants.items())
                    + "</div>")
    prose = "".join(f"<p>{esc(p)}</p>" for p in data["prose"])
    sections = [("Outcome", fig("capture_geometry") + banners + prose)]
    if media:
        sections.append(("Video and recording", media))
    checks = {name: report.consistency_checks(r) for name, r in runs.items()}
    cols = {name.replace("_", " "): r.metrics for name, r in runs.items()}
    sections.append(("Metrics side by side", report.metrics_table(
        cols, checks={name.replace("_", " "): c for name, c in checks.items()},
        hide=("backend", "failure"))))
    variants = "".join(f"<li><b>{esc(k)}</b>: {esc(v['what'])}</li>"
                       for k, v in data["variants"].items())
    sections.append((
        "Error attribution",
        "<p>Each metric along the chain ideal → physics on a floor that does not slip → "
        "physics. The first link is what the physical robot costs without slip (motor torque "
        "limits, the wheel controller's lag, the compliant contact); the second is what slip "
        "costs. Differences are physics minus ideal, so a positive number is a longer, larger "
        "or worse value in the more physical world.</p>" + attribution_table(data)
        + f"<p class='sub'>Runs behind the table:</p><ul>{variants}</ul>"))
    sections.append(("Trajectories", fig("trajectories")))
    sections.append(("Range and divergence", _divergence_html(data) + fig("range_divergence")))
    sections.append(("Drift and estimation error", fig("drift")))
    sections.append(("Slip, skid and torque", _slip_html(data) + fig("wheels")))
    sections.append((
        "NEES and slip-aware odometry",
        "<p>Slip-aware odometry (<code>[odometry] slip_aware</code>) widens the wheel noise "
        "the filter assumes while encoders and gyro disagree on the yaw rate (the heading "
        "error a slip episode accumulated, times the wheelbase, is the wheel-travel error "
        "whose square is added), and for a hold after a target innovation fails its χ² test "
        "(the gyro cannot see both wheels spinning alike on a straight line). It never reads "
        "the truth.</p>" + slip_aware_table(data)
        + f"<p class='sub'>{esc(consistency.ASSUMPTION)}</p>" + fig("nees")))
    if data.get("filters"):
        sections.append((
            "The filter: plain EKF and its remedy",
            "<p>The same seed through both filters (<code>[estimation] filter</code>). The "
            "plain EKF linearises the bearing at estimates that move, and so gains "
            "information along directions no measurement observes (the scene's rotation "
            "and translation): its robot NEES grows past the state dimension and its "
            "regions stop holding the truth. The right-invariant EKF "
            "(<code>invariant_ekf</code>) uses error coordinates in which those "
            "directions do not depend on the estimate, and propagates the odometry to "
            "second order. Its NEES and regions are in its own error coordinates; "
            "the ellipse column is the plotted Cartesian 95 % ellipse. One run is one "
            "sample: the Monte Carlo figures are in the README.</p>" + filter_table(data)))
    if comp.design is not None:
        sections.append(("Wheel-speed controller",
                         "<p>The discrete PI per wheel that the physics world runs every "
                         "physics step, designed by pole placement on the model's own "
                         "inertias and checked with python-control (step_info, margin).</p>"
                         + controller_table(comp.design) + fig("controller")))
    sections.append(("Files", "<p><a href='ideal/report.html'>ideal/report.html</a> · "
                     "<a href='physics/report.html'>physics/report.html</a> · "
                     "comparison.json · variants/*/trajectory.csv</p>"))
    sections.append(("Resolved scenario", report.scenario_html(
        sc, command="tracker compare", file_name="ideal/scenario.toml")))
    return report.html_page(f"{sc.name} — ideal vs physics", sections,
                            subtitle=sc.description or "")


# ---- writing -----------------------------------------------------------------------------


def _json_ready(data: dict) -> dict:
    def conv(v):
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        if isinstance(v, np.ndarray):
            return [None if not math.isfinite(x) else round(float(x), 6) for x in v]
        if isinstance(v, list | tuple):
            return [conv(x) for x in v]
        return v

    return conv(data)


def write_comparison(comp: Comparison, out_dir: Path, *, video=False,
                     rrd: bool = False, quiet: bool = False) -> Path:
    """Write every file of the comparison into ``out_dir``; returns report.html's path.

    ``video`` (True, or a ``tracker.sinks.render.VideoConfig``) adds ``video.mp4`` (ideal
    and physics side by side, tracker.sinks.render),
    ``rrd`` adds ``run.rrd`` (both worlds, tracker.sinks.rerun_sink); ``quiet`` hides the
    renderer's progress bar.
    """
    from tracker.sinks import files as outputs

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, r in comp.runs.items():
        if name in ("ideal", "physics"):
            outputs.write_run(r, out_dir / name)
        else:
            outputs.write_run(r, out_dir / "variants" / name, report=False)
    outputs.write_json(out_dir / "comparison.json", _json_ready(comp.data))
    plots = write_figures(comp, out_dir)
    main = {"ideal": comp.runs["ideal"], "physics": comp.runs["physics"]}
    # video and recording first, so that the page can show and link them; the page is
    # written even when one of them fails (and the failure raised after it)
    sink_error = None
    try:
        if video:
            from tracker.sinks import render

            cfg = video if isinstance(video, render.VideoConfig) else render.VideoConfig()
            cfg = dataclasses.replace(cfg, progress=not quiet)
            render.write_video([main["ideal"], main["physics"]], out_dir / "video.mp4", cfg,
                               labels=["ideal", "physics"])
        if rrd:
            from tracker.sinks import rerun_sink

            rerun_sink.write_recording(main, out_dir / "run.rrd")
    except Exception as exc:  # noqa: BLE001 - re-raised once the page is written
        sink_error = exc
    from tracker.sinks import html

    path = out_dir / "report.html"
    safe_io.write_text(path, report_html(comp, plots, media=html.media_section(out_dir)))
    if sink_error is not None:
        raise sink_error
    return path

