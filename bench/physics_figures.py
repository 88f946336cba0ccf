"""The physics world's headline figures: slip on a grippy floor vs ice, the wheel PI.

  /work/venv/bin/python bench/physics_figures.py [--scenarios]

1. Straight launches at 20 rad/s (1 m/s) with encoder noise off: true distance,
   dead-reckoned distance from the encoder ticks, and the mean slip ratio, on a
   grippy floor (mu = 1) at gentle and full torque and on ice (mu = 0.1, 0.05).
2. The wheel-speed PI design of the default scenario (python-control figures).
3. With --scenarios: each bundled physics scenario in the physics world, slip and
   sideways-skid statistics per control step.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from tracker.core import runner, scenario
from tracker.core.state import WheelCommand, WheelSpeeds
from tracker.models.odometry import EncoderOdometry
from tracker.worlds.physics import MujocoBackend, wheel_pi_design

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
STILL = WheelSpeeds(0.0, 0.0)


def launch(physics: dict, seconds: float, until_m: float | None = None) -> str:
    sc = scenario.from_dict({"physics": physics, "odometry": {"k_left_m": 0.0, "k_right_m": 0.0}})
    backend = MujocoBackend(sc, np.random.default_rng(0))
    s0 = step = backend.reset()
    slips = []
    for _ in range(int(round(seconds / sc.sim.control_dt_s))):
        step = backend.step(WheelCommand(robot=WheelSpeeds(20.0, 20.0), target=STILL))
        slips.append(0.5 * (step.slip_left + step.slip_right))
        if until_m is not None and step.robot.x_m - s0.robot.x_m >= until_m:
            break
    true_m = step.robot.x_m - s0.robot.x_m
    travel = EncoderOdometry(wheel_radius_m=backend.wheel_radius_m,
                             ticks_per_rev=sc.odometry.ticks_per_rev).travel
    dr_m = 0.5 * sum(travel(step.encoder_left_ticks, step.encoder_right_ticks))
    return (f"true {true_m:6.3f} m, dead-reckoned {dr_m:6.3f} m ({100 * (dr_m - true_m) / true_m:+7.2f} %),"
            f" slip mean {np.mean(slips):.3f}, median {np.median(slips):.4f}")


class _Recording(MujocoBackend):
    def __init__(self, *args):
        super().__init__(*args)
        self.slip, self.lateral = [], []

    def step(self, command):
        out = super().step(command)
        self.slip.append(max(abs(out.slip_left), abs(out.slip_right)))
        self.lateral.append(abs(out.lateral_velocity_mps))
        return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", action="store_true")
    args = parser.parse_args(argv)
    print("straight launch at 20 rad/s, encoder noise off")
    print("  grippy mu=1,    0.3 N m, 5 m :", launch({"motor_torque_limit_Nm": 0.3}, 10.0, 5.0))
    print("  grippy mu=1,    0.6 N m, 5 m :", launch({}, 10.0, 5.0))
    print("  ice    mu=0.1,  0.6 N m, 1 s :", launch({"floor_friction": 0.1}, 1.0))
    print("  ice    mu=0.05, 0.6 N m, 1 s :", launch({"floor_friction": 0.05}, 1.0))
    d = wheel_pi_design(scenario.Scenario())
    g, p = d.gains, d.plant
    print(f"wheel PI: J = {p.inertia_kgm2:.3g} kg m^2 (wheel alone {p.free_inertia_kgm2:.3g}), "
          f"b = {p.damping_Nms_per_rad} N m s/rad, period {g.period_s} s; Kp = "
          f"{g.kp_Nms_per_rad:.4g} N m s/rad, Ki = {g.ki_Nm_per_rad:.4g} N m/rad")
    print(f"  step: settling {d.settling_time_s:.3f} s, rise {d.rise_time_s:.3f} s, overshoot "
          f"{d.overshoot_pct:.1f} %; margins: phase {d.phase_margin_deg:.1f} deg, gain "
          f"{d.gain_margin_db:.1f} dB, crossover {d.crossover_radps:.1f} rad/s; tyre slipping: "
          f"phase {d.free_wheel_phase_margin_deg:.1f} deg, gain {d.free_wheel_gain_margin_db:.1f} dB,"
          f" stable {d.free_wheel_stable}")
    if args.scenarios:
        for path in sorted(SCENARIOS.glob("physics_*.toml")):
            sc = scenario.load(path)
            backend = _Recording(sc, runner.rng_streams(sc.seed)["encoders"])  # as `tracker run`
            m = runner.run(sc, backend).metrics
            slip, lat = np.array(backend.slip), np.array(backend.lateral)
            print(f"  {sc.name:24s} captured {m['captured']!s:5s} odometry error "
                  f"{m['odometry_final_error_m']:6.2f} m; |slip| mean {slip.mean():.3f}, "
                  f"share > 0.1 {np.mean(slip > 0.1):.2f}; |sideways| max {lat.max():.2f} m/s")


if __name__ == "__main__":
    main()
