"""Closed-loop physics steps/s against raw mj_step steps/s, on one compiled model.

One scenario (default: scenarios/physics_ice_patch.toml) is run once to record what
happens, then three loops are timed on the same compiled model, interleaved in
rounds so machine load hits them alike, best round of each reported:

  raw        a bare Python loop of mujoco.mj_step, one call per physics step,
             replaying the actuator inputs of the recorded run (the PI activations
             and their rates written at each control step), so the
             physics does the same work with no Python around it: the floor cost
             (also printed: the same replay with one mj_step(model, data, nstep)
             call per control step, which saves the per-call overhead);
  backend    MujocoBackend.step replaying the recorded wheel commands: the PI's
             integrals and anti-windup, one mj_step(model, data, nstep), encoders,
             slip, poses, divergence check (the physics world's whole Python side);
  runner     tracker.core.runner.run(scenario, backend): the full closed loop (guidance,
             odometry, EKF, sensing, the trajectory table).

Then, in the same rounds, the runner's Python alone: the same run with MuJoCo's step
replaced by writing the recorded state of each control step back into data (qpos, qvel,
act, sensors, forces), less that copying's own time, in microseconds per control step. It
follows the recorded run exactly and has no physics to share the machine's noise with, so
it resolves a change of a few microseconds that the ratios above, under load, do not.

Rates are physics steps per CPU second of this process; ratios are closed-loop /
raw (issue 12: at least 0.7, goal 0.8).
The runner line also gives the real-time factor (simulated seconds per
wall-clock second).

  /work/venv/bin/python bench/bench_physics.py [SCENARIO.toml] [--rounds N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # this tree, not an install

import mujoco
import numpy as np

from tracker.core import runner  # noqa: E402
from tracker.core import scenario as scenario_mod  # noqa: E402
from tracker.worlds.physics import MujocoBackend  # noqa: E402

# CPU time of this process: on a shared machine, wall-clock rates mostly measure the
# neighbours. (The real-time factor is wall-clock, as a user would see it.)
CLOCK = time.process_time
DEFAULT = Path(__file__).resolve().parent.parent / "scenarios" / "physics_ice_patch.toml"


class _Recording(MujocoBackend):
    """A MujocoBackend that keeps each control step's command and actuator inputs."""

    def __init__(self, *args):
        super().__init__(*args)
        self.commands, self.controls, self.activations, self.states = [], [], [], []

    def _carry_integrals(self, reference):
        activations, rates = super()._carry_integrals(reference)
        self.controls.append(list(rates))
        self.activations.append(list(activations))
        return activations, rates

    def step(self, command):
        self.commands.append(command)
        out = super().step(command)
        d = self.data
        self.states.append(tuple(a.copy() for a in (d.qpos, d.qvel, d.act, d.sensordata,
                                                    d.actuator_force)))
        return out


class _Replay(MujocoBackend):
    """A MujocoBackend whose physics steps write the recorded states back instead."""

    def __init__(self, scenario, rng, states):
        super().__init__(scenario, rng)
        self._states, self._next = states, 0
        self._mj_step = self._replay_step

    def reset(self):
        self._next = 0
        return super().reset()

    def _replay_step(self):
        _write(self, self._states[self._next])
        self._next += 1


def _write(backend: MujocoBackend, state) -> None:
    q, v, act, sensors, force = state
    backend._qpos[:], backend._qvel[:], backend._act[:] = q, v, act
    backend._sensordata[:], backend._force[:] = sensors, force


def python_alone_us(scenario: scenario_mod.Scenario, backend: _Replay) -> float:
    """The runner over the replay, less the replay's copying, per control step (us)."""
    step = mujoco.mj_step  # (a backend that calls mujoco.mj_step itself replays too)
    mujoco.mj_step = lambda model, data, nstep=1: backend._replay_step()
    try:
        t0 = CLOCK()
        runner.run(scenario, backend)
        t1 = CLOCK()
    finally:
        mujoco.mj_step = step
    for state in backend._states:
        _write(backend, state)
    t2 = CLOCK()
    return ((t1 - t0) - (t2 - t1)) / len(backend._states) * 1e6


def raw_rate(model: mujoco.MjModel, controls: np.ndarray, activations: np.ndarray,
             n_sub: int, *, one_call: bool = False) -> float:
    data = mujoco.MjData(model)
    t0 = CLOCK()
    for ctrl, act in zip(controls, activations, strict=True):
        data.ctrl[:] = ctrl
        data.act[:] = act
        if one_call:
            mujoco.mj_step(model, data, n_sub)
        else:
            for _ in range(n_sub):
                mujoco.mj_step(model, data)
    return len(controls) * n_sub / (CLOCK() - t0)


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
    controls, activations = np.array(recorder.controls), np.array(recorder.activations)
    backend = MujocoBackend(scenario, np.random.default_rng(scenario.seed))
    n_sub = scenario.physics_steps_per_control
    replay = _Replay(scenario, np.random.default_rng(scenario.seed), recorder.states)
    raw, raw_n, closed, full, rtf, alone = [], [], [], [], [], []
    for _ in range(args.rounds):
        raw.append(raw_rate(backend.model, controls, activations, n_sub))
        raw_n.append(raw_rate(backend.model, controls, activations, n_sub, one_call=True))
        closed.append(backend_rate(backend, recorder.commands))
        rate, factor = runner_rate(scenario, backend)
        full.append(rate)
        rtf.append(factor)
        alone.append(python_alone_us(scenario, replay))
    best_raw = max(raw)
    m = backend.model
    print(f"{scenario.name}: nq={m.nq} nv={m.nv} nu={m.nu}, timestep {m.opt.timestep} s, "
          f"{n_sub} physics steps per control step, {len(controls) * n_sub} physics steps "
          f"per run; {args.rounds} interleaved rounds, best of each")
    print(f"raw mj_step          {best_raw:10.0f} steps/s")
    print(f"raw mj_step(nstep)   {max(raw_n):10.0f} steps/s   ratio {max(raw_n) / best_raw:.2f}")
    print(f"backend closed loop  {max(closed):10.0f} steps/s   ratio {max(closed) / best_raw:.2f}")
    print(f"runner closed loop   {max(full):10.0f} steps/s   ratio {max(full) / best_raw:.2f}"
          f"   real-time factor {max(rtf):.1f}x")
    print(f"runner Python alone  {min(alone):10.1f} us per control step (MuJoCo replayed; "
          f"physics {n_sub / best_raw * 1e6:.1f} us at the raw rate)")


if __name__ == "__main__":
    main()
