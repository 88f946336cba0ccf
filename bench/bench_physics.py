"""Closed-loop physics steps/s against raw mj_step steps/s, on one compiled model.

One scenario (default: scenarios/physics_ice_patch.toml) is run once to record what
happens, then three loops are timed on the same compiled model, interleaved in
rounds so machine load hits them alike, best round of each reported:

  raw        a bare Python loop of mujoco.mj_step replaying the motor torques of the
             recorded run (held over each control step), so the physics does the
             same work with no Python around it: the floor cost;
  backend    MujocoBackend.step replaying the recorded wheel commands: the wheel PI
             before every mj_step, encoders, slip, poses, divergence check (the
             physics world's whole Python side);
  runner     tracker.core.runner.run(scenario, backend): the full closed loop (guidance,
             odometry, EKF, sensing, the trajectory table).

Rates are physics steps per CPU second of this process; ratios are closed-loop /
raw, and the issue's target is >= 0.5 (the Python side costs no more than the
physics). The runner line also gives the real-time factor (simulated seconds per
wall-clock second).

  /work/venv/bin/python bench/bench_physics.py [SCENARIO.toml] [--rounds N]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import mujoco
import numpy as np

from tracker.core import runner
from tracker.core import scenario as scenario_mod
from tracker.worlds.physics import MujocoBackend

# CPU time of this process: on a shared machine, wall-clock rates mostly measure the
# neighbours. (The real-time factor is wall-clock, as a user would see it.)
CLOCK = time.process_time
DEFAULT = Path(__file__).resolve().parent.parent / "scenarios" / "physics_ice_patch.toml"


class _Recording(MujocoBackend):
    """A MujocoBackend that keeps each control step's command and final torques."""

    def __init__(self, *args):
        super().__init__(*args)
        self.commands, self.torques = [], []

    def step(self, command):
        out = super().step(command)
        self.commands.append(command)
        self.torques.append(self.data.ctrl.copy())
        return out


def raw_rate(model: mujoco.MjModel, torques: np.ndarray, n_sub: int) -> float:
    data = mujoco.MjData(model)
    t0 = CLOCK()
    for row in torques:
        data.ctrl[:] = row
        for _ in range(n_sub):
            mujoco.mj_step(model, data)
    return len(torques) * n_sub / (CLOCK() - t0)


def backend_rate(backend: MujocoBackend, commands: list) -> float:
    backend.reset()
    t0 = CLOCK()
    n = 0
    for command in commands:
        n += backend.step(command).n_physics_steps
    return n / (CLOCK() - t0)


def runner_rate(scenario: scenario_mod.Scenario, backend: MujocoBackend) -> tuple[float, float]:
    t0, w0 = CLOCK(), time.perf_counter()
    result = runner.run(scenario, backend)
    cpu, wall = CLOCK() - t0, time.perf_counter() - w0
    n = result.metrics["n_physics_steps"]
    return n / cpu, n * scenario.physics.timestep_s / wall


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default=str(DEFAULT))
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args(argv)
    scenario = scenario_mod.load(args.scenario)
    recorder = _Recording(scenario, np.random.default_rng(scenario.seed))
    runner.run(scenario, recorder)
    torques = np.array(recorder.torques)
    backend = MujocoBackend(scenario, np.random.default_rng(scenario.seed))
    n_sub = scenario.physics_steps_per_control
    raw, closed, full, rtf = [], [], [], []
    for _ in range(args.rounds):
        raw.append(raw_rate(backend.model, torques, n_sub))
        closed.append(backend_rate(backend, recorder.commands))
        rate, factor = runner_rate(scenario, backend)
        full.append(rate)
        rtf.append(factor)
    best_raw = max(raw)
    m = backend.model
    print(f"{scenario.name}: nq={m.nq} nv={m.nv} nu={m.nu}, timestep {m.opt.timestep} s, "
          f"{n_sub} physics steps per control step, {len(torques) * n_sub} physics steps "
          f"per run; {args.rounds} interleaved rounds, best of each")
    print(f"raw mj_step          {best_raw:10.0f} steps/s")
    print(f"backend closed loop  {max(closed):10.0f} steps/s   ratio {max(closed) / best_raw:.2f}")
    print(f"runner closed loop   {max(full):10.0f} steps/s   ratio {max(full) / best_raw:.2f}"
          f"   real-time factor {max(rtf):.1f}x")


if __name__ == "__main__":
    main()
