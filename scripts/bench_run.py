"""Benchmark: wall time of the default run's loop against bare MuJoCo stepping of the same model.

Prints the real-time factor of the run loop (simulated s per wall s, `wall_time_s` of the trace:
the loop only, compiled code loaded from numba's cache) and its ratio to a baseline measured in
the same process: the same number of steps of the same MJCF, time step and integrator, with no
callback, no controller and no recording (the faster of a Python loop of `mj_step` and one
`mj_step(..., nstep=N)` call). Target: ratio <= 1.3.

Also measured: the bare steps with the armature circuit kept (what the circuit's user
dynamics cost MuJoCo itself); the same controller run as a plain-Python controller (its `update`
overridden, so the loop runs in Python); and, each in a fresh process, the cold compilation
cost (the first run with an empty numba cache, as after an install, minus a run with the cache
filled).

    python scripts/bench_run.py [--repeat 3] [--set section.key=value ...] [--no-cold]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import mujoco

from jointsim.drivetrain import INTEGRATORS
from jointsim.runs import run_scenario
from jointsim.scenario import build_bench, load_scenario
from jointsim.simulation import simulate


def bare_steps_wall_s(xml_path: str, timestep_s: float, integrator: str, n_steps: int) -> float:
    model = mujoco.MjModel.from_xml_path(xml_path)
    model.opt.timestep, model.opt.integrator = timestep_s, INTEGRATORS[integrator]
    model.actuator_dyntype[:] = mujoco.mjtDyn.mjDYN_NONE  # no callback in the baseline
    model.actuator_actnum[:] = 0
    data = mujoco.MjData(model)
    start = time.perf_counter()
    for _ in range(n_steps):
        mujoco.mj_step(model, data)
    loop = time.perf_counter() - start
    mujoco.mj_resetData(model, data)
    start = time.perf_counter()
    mujoco.mj_step(model, data, nstep=n_steps)
    return min(loop, time.perf_counter() - start)


def circuit_steps_wall_s(scenario, n_steps: int) -> float:
    """The same steps with the armature circuit kept (user dynamics + the compiled callback),
    still no controller, tool drive or recording: what the circuit itself costs MuJoCo."""
    from jointsim import callbacks, mjlayout
    from jointsim.drivetrain import load_drivetrain

    train = load_drivetrain(scenario.drivetrain)
    model = train.model
    model.opt.timestep = scenario.run.timestep_s
    model.opt.integrator = INTEGRATORS[scenario.run.integrator]
    data = mujoco.MjData(model)
    act_dyn = callbacks.compiled_circuit_dynamics(train.motor_actuator, mjlayout.derive(model))
    with callbacks.installed(act_dyn=act_dyn):
        start = time.perf_counter()
        mujoco.mj_step(model, data, nstep=n_steps)
        return time.perf_counter() - start


def python_controller_wall_s(scenario) -> float:
    """The loop time with the same controller run as a plain-Python controller."""
    bench = build_bench(scenario)
    cls = type(bench.controller)
    plain = type(f"Python{cls.__name__}", (cls,), {"update": lambda self, m: cls.update(self, m)})
    bench.controller.__class__ = plain
    return simulate(bench).extra["wall_time_s"]


_FRESH_RUN = ("import time; t = time.perf_counter(); "
              "from jointsim.runs import run_scenario; "
              "from jointsim.scenario import load_scenario; "
              "run_scenario(load_scenario(overrides={overrides!r})); "
              "print(time.perf_counter() - t)")


def fresh_process_s(overrides: list[str], cache_dir: str) -> float:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run([sys.executable, "-c", _FRESH_RUN.format(overrides=overrides)],
                         env=env, capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--no-cold", action="store_true", help="skip the cold-compile measurement")
    args = parser.parse_args()
    scenario = load_scenario(overrides=args.overrides)
    run = scenario.run
    run_scenario(scenario)  # compiled code loaded (or compiled) once before timing
    best_run, best_bare, best_circuit, best_python = (float("inf"),) * 4
    sim_time, steps = 0.0, 0
    for _ in range(args.repeat):
        result = run_scenario(scenario)
        best_run = min(best_run, result.metrics["wall_time_s"])
        sim_time = result.metrics["sim_time_s"]
        steps = len(result.trace.fine["time_s"]) - 1
        best_bare = min(best_bare, bare_steps_wall_s(str(scenario.drivetrain), run.timestep_s,
                                                     run.integrator, steps))
        best_circuit = min(best_circuit, circuit_steps_wall_s(scenario, steps))
        best_python = min(best_python, python_controller_wall_s(scenario))
    print(f"scenario {scenario.name}: {steps} physics steps ({run.integrator}, "
          f"{run.timestep_s:g} s), {sim_time:.3f} s simulated")
    print(f"jointsim run loop : {best_run:.3f} s wall, real-time factor {sim_time / best_run:.2f}")
    print(f"bare mj_step      : {best_bare:.3f} s wall (same model, no callbacks)")
    print(f"ratio run / bare  : {best_run / best_bare:.2f}   (target <= 1.3)")
    print(f"bare + circuit    : {best_circuit:.3f} s wall (ratio to bare "
          f"{best_circuit / best_bare:.2f}: the circuit's own cost inside MuJoCo)")
    print(f"plain-Python controller loop: {best_python:.3f} s wall, "
          f"ratio to bare {best_python / best_bare:.1f}")
    if not args.no_cold:
        with tempfile.TemporaryDirectory() as cache:
            cold = fresh_process_s(args.overrides, cache)
            warm = min(fresh_process_s(args.overrides, cache) for _ in range(2))
        print(f"fresh process, empty numba cache: {cold:.2f} s; cache filled: {warm:.2f} s; "
              f"cold compilation cost {cold - warm:.2f} s")


if __name__ == "__main__":
    main()
