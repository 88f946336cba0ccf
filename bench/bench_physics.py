"""Closed-loop physics steps/s against raw mj_step steps/s, on one compiled model.

Three loops on the same model, interleaved in rounds so that machine load hits
them alike, best round of each reported:

  raw        a bare Python loop of mujoco.mj_step replaying the torques the closed
             loop applied, so the physics does the same work (the floor cost);
  backend    MujocoBackend.step: the wheel PI before every mj_step, encoders, slip,
             poses, divergence check (the physics world's whole Python side);
  runner     tracker.runner.run(scenario, "physics"): the full loop (guidance,
             odometry, EKF, sensing, the trajectory table), if the runner exists.

Ratios are closed-loop / raw physics steps per second; the issue's target is
>= 0.5. The runner line also gives the real-time factor (simulated s per wall s).

  /work/venv/bin/python bench/bench_physics.py [SCENARIO.toml] [--rounds N]
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

from tracker import scenario as scenario_mod
from tracker.state import WheelCommand, WheelSpeeds
from tracker.world import MujocoBackend

COMMAND = WheelCommand(robot=WheelSpeeds(18.0, 22.0), target=WheelSpeeds(10.0, 10.0))


def record_torques(backend: MujocoBackend, n_control: int) -> np.ndarray:
    """Motor torques at each control step of a closed-loop drive, shape (n_control, nu)."""
    backend.reset()
    out = np.empty((n_control, backend.model.nu))
    for i in range(n_control):
        backend.step(COMMAND)
        out[i] = backend.data.ctrl
    return out


def raw_rate(model: mujoco.MjModel, torques: np.ndarray, n_sub: int) -> float:
    """A bare Python loop of mj_step replaying the closed loop's torques (same motion)."""
    data = mujoco.MjData(model)
    t0 = time.perf_counter()
    for row in torques:
        data.ctrl[:] = row
        for _ in range(n_sub):
            mujoco.mj_step(model, data)
    return len(torques) * n_sub / (time.perf_counter() - t0)


def backend_rate(backend: MujocoBackend, n_control: int) -> float:
    backend.reset()
    t0 = time.perf_counter()
    n = 0
    for _ in range(n_control):
        n += backend.step(COMMAND).n_physics_steps
    return n / (time.perf_counter() - t0)


def runner_rate(scenario) -> tuple[float, float] | None:
    try:
        from tracker import runner
    except ImportError:
        return None
    t0 = time.perf_counter()
    result = runner.run(scenario, "physics")
    wall = time.perf_counter() - t0
    n = result.metrics["n_physics_steps"]
    simulated = n * scenario.physics.timestep_s
    return n / wall, simulated / wall


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default=None)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--control-steps", type=int, default=500)
    args = parser.parse_args(argv)
    scenario = (scenario_mod.load(args.scenario) if args.scenario
                else scenario_mod.from_dict({"duration_s": 10.0}, "<default, 10 s>"))
    backend = MujocoBackend(scenario, np.random.default_rng(0))
    n_sub = scenario.physics_steps_per_control
    torques = record_torques(backend, args.control_steps)
    raw, closed, full, rtf = [], [], [], []
    for _ in range(args.rounds):
        raw.append(raw_rate(backend.model, torques, n_sub))
        closed.append(backend_rate(backend, args.control_steps))
        got = runner_rate(scenario)
        if got is not None:
            full.append(got[0])
            rtf.append(got[1])
    best_raw = max(raw)
    print(f"model: nq={backend.model.nq} nv={backend.model.nv} nu={backend.model.nu}, "
          f"timestep {scenario.physics.timestep_s} s, {n_sub} physics steps per control step, "
          f"{args.rounds} interleaved rounds, best of each")
    print(f"raw mj_step          {best_raw:10.0f} steps/s")
    print(f"backend closed loop  {max(closed):10.0f} steps/s   ratio {max(closed) / best_raw:.2f}")
    if full:
        print(f"runner closed loop   {max(full):10.0f} steps/s   ratio {max(full) / best_raw:.2f}"
              f"   real-time factor {max(rtf):.1f}x ({scenario.name})")
    else:
        print("runner closed loop   (tracker.runner not available)")


if __name__ == "__main__":
    main()
