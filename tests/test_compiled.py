"""The compiled engine against its plain-Python execution and against MuJoCo itself.

The reference runs are the same loop, controllers and callbacks executed as plain Python in a
separate process (NUMBA_DISABLE_JIT=1): every sample must agree bit for bit. The sensors read
from the state are checked against MuJoCo's own sensors, the compiled circuit callback against
the Python one, the layout offsets against the bindings' fields."""

import json
import os
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from jointsim import compiled
from jointsim.controllers.base import Controller
from jointsim.engines.simulation import _sensor_sources, simulate
from jointsim.io.runs import run_scenario
from jointsim.io.scenario import build_bench, load_scenario
from jointsim.physics import callbacks, mjlayout
from jointsim.physics.circuit import ArmatureCircuit
from jointsim.physics.drivetrain import load_drivetrain
from jointsim.physics.sensors import SensorModel, SensorSettings

REPO = Path(__file__).resolve().parents[1]
SHORT = ["joint.rundown_turns=0.5", "tool.ramp_up_s=0.02", "tool.pause_s=0.01",
         "tool.second_ramp_s=0.02", "tool.final_hold_s=0.01"]
CONTROLLER_CASES = {
    f"{name}-delay{delay}": [f'controller.name="{name}"', f"run.delay_samples={delay}", *SHORT]
    for name in ("pid", "ff", "ff_current", "lqg") for delay in (0, 1)}
CONTROLLER_CASES["constant"] = ['controller.name="constant"', "controller.constant.voltage_V=3",
                                "controller.constant.step_time_s=0.01",
                                "controller.constant.step_voltage_V=-2",
                                "run.divergence_error_Nm=1e9", *SHORT]
CONTROLLER_CASES["pid-diverging"] = ['controller.name="pid"', "controller.pid.kp_V_per_rad=1e5",
                                     *SHORT]

_PLAIN_PYTHON_RUNS = """
import json, sys
import numpy as np
from jointsim import compiled
from jointsim.io.runs import run_scenario, write_run
from jointsim.io.scenario import load_scenario
assert not compiled.ENABLED
out, cases = sys.argv[1], json.loads(sys.argv[2])
tables = {}
for case, overrides in cases.items():
    trace = run_scenario(load_scenario(overrides=overrides)).trace
    for key, values in {**trace.fine, **trace.control}.items():
        tables[f"{case}/{key}"] = values
    tables[f"{case}/status"] = np.array([trace.status, trace.message])
np.savez(out + "/cases.npz", **tables)
write_run(run_scenario(load_scenario()), __import__("pathlib").Path(out) / "default", rrd=False)

# A Python callback failing inside mj_step: the run fails, the process lives on.
from jointsim.physics import callbacks
calls = []
def failing_circuit(actuator, circuit):
    def act_dyn(m, d, i):
        calls.append(i)
        if len(calls) > 400:
            raise ValueError("circuit exploded")
        return 0.0
    return act_dyn
callbacks.circuit_dynamics = failing_circuit
trace = run_scenario(load_scenario(overrides=cases["constant"])).trace
json.dump([trace.status, trace.message, trace.sim_time_s], open(out + "/failing.json", "w"))
"""

needs_numba = pytest.mark.skipif(not compiled.ENABLED, reason="numba disabled: nothing compiled")


@pytest.fixture(scope="module")
def plain_python(tmp_path_factory):
    """The controller cases and the default run, executed without JIT in another process."""
    out = tmp_path_factory.mktemp("plain_python")
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    subprocess.run([sys.executable, "-c", _PLAIN_PYTHON_RUNS, str(out),
                    json.dumps(CONTROLLER_CASES)], env=env, check=True, cwd=out)
    return out


@needs_numba
def test_default_trace_csv_is_identical_to_the_plain_python_run(plain_python, tmp_path):
    result = run_scenario(load_scenario())
    assert result.trace.extra["wall_time_s"] < 60.0  # a generous ceiling only
    result.trace.write_csv(tmp_path / "trace.csv")
    assert (tmp_path / "trace.csv").read_bytes() == \
        (plain_python / "default" / "trace.csv").read_bytes()


@needs_numba
@pytest.mark.parametrize("case", sorted(CONTROLLER_CASES))
def test_compiled_controller_and_loop_match_plain_python_per_sample(plain_python, case):
    reference = np.load(plain_python / "cases.npz")
    trace = run_scenario(load_scenario(overrides=CONTROLLER_CASES[case])).trace
    assert trace.status == ("diverged" if "diverging" in case else "completed")
    signals = {**trace.fine, **trace.control, "status": np.array([trace.status, trace.message])}
    keys = [k[len(case) + 1:] for k in reference.files if k.startswith(case + "/")]
    assert set(keys) == set(signals)
    for key in keys:
        np.testing.assert_array_equal(signals[key], reference[f"{case}/{key}"], err_msg=key)


def test_a_failing_python_callback_fails_the_plain_python_run_not_the_process(plain_python):
    status, message, sim_time_s = json.loads((plain_python / "failing.json").read_text())
    assert status == "failed" and "circuit exploded" in message
    # 400 calls, 4 a step (RK4): the run stopped at step 100.
    assert sim_time_s == pytest.approx(100 * 1e-5)


class PythonConstant(Controller):
    """A user's controller in plain Python: 40 V, then -25 V from 0.05 s."""

    def reset(self) -> None:
        pass

    def update(self, measurement) -> float:
        self.telemetry["reference_motor_angle_rad"] = 0.0
        return -25.0 if measurement.time_s >= 0.05 else 40.0


def test_a_plain_python_controller_runs_the_same_loop_as_the_compiled_one():
    sets = ['controller.name="constant"', "controller.constant.voltage_V=40",
            "controller.constant.step_time_s=0.05", "controller.constant.step_voltage_V=-25",
            "sensors.noise=false", "run.divergence_error_Nm=1e9", *SHORT]
    compiled_run = simulate(build_bench(load_scenario(overrides=sets)))
    bench = build_bench(load_scenario(overrides=sets))
    bench.controller = PythonConstant(bench.controller.context)
    assert bench.controller.kernel() is None
    python_run = simulate(bench)
    assert python_run.status == compiled_run.status == "completed"
    for key, values in compiled_run.fine.items():
        np.testing.assert_array_equal(python_run.fine[key], values, err_msg=key)


def test_a_subclass_replacing_update_runs_its_own_update():
    bench = build_bench(load_scenario(overrides=['controller.name="pid"', *SHORT]))
    cls = type(bench.controller)
    calls = []

    def counted(self, measurement):
        calls.append(measurement.time_s)
        return cls.update(self, measurement)

    bench.controller.__class__ = type("CountedPID", (cls,), {"update": counted})
    trace = simulate(bench)
    assert trace.status == "completed"
    assert calls == list(trace.control["time_s"])


@pytest.mark.parametrize("path", [REPO / "models/test_joint.xml",
                                  *sorted((REPO / "models/drivetrains").glob("*/*.xml"))],
                         ids=lambda p: p.stem)
def test_sensors_read_from_the_state_equal_mujoco_sensors(path):
    train = load_drivetrain(path)
    model = train.model
    sources = _sensor_sources(train, model)
    d = mujoco.MjData(model)
    rng = np.random.default_rng(1)
    adr = train.sensor_adr
    for _ in range(20):
        d.qpos[:] = rng.normal(0.0, 3.0, model.nq)
        d.qvel[:] = rng.normal(0.0, 50.0, model.nv)
        mujoco.mj_forward(model, d)
        assert d.sensordata[adr["motor_angle"]] == d.qpos[sources["rotor_qpos"]]
        assert d.sensordata[adr["motor_speed"]] == d.qvel[sources["rotor_dof"]]
        twist = 0.0
        for q, c in zip(sources["transducer_qpos"], sources["transducer_coef"], strict=True):
            twist += c * d.qpos[q]
        assert twist == d.ten_length[train.transducer_tendon]


def test_compiled_circuit_callback_equals_the_python_callback():
    train = load_drivetrain(REPO / "models/test_joint.xml")
    model, motor = train.model, train.motor_actuator
    p = train.parameters()
    circuit = ArmatureCircuit(p.resistance_ohm, p.inductance_H, p.torque_constant_Nm_per_A,
                              p.voltage_limit_V)
    runs = []
    for act_dyn in (callbacks.circuit_dynamics(motor, circuit),
                    callbacks.compiled_circuit_dynamics(motor, mjlayout.derive(model))):
        d = mujoco.MjData(model)
        states = []
        with callbacks.installed(act_dyn=act_dyn):
            for step in range(2000):
                d.ctrl[motor] = 450.0 * np.sin(step * 0.01)  # beyond v_max at times: clamped
                mujoco.mj_step(model, d)
                states.append(np.concatenate([d.qpos, d.qvel, d.act]))
        runs.append(np.array(states))
    assert np.abs(runs[0][:, -1]).max() > 10.0  # the current did move
    np.testing.assert_array_equal(runs[1], runs[0])


def test_layout_offsets_read_the_bindings_fields():
    model = load_drivetrain(REPO / "models/test_joint.xml").model
    layout = mjlayout.derive(model)
    d = mujoco.MjData(model)
    mujoco.mj_step(model, d)
    base = d._address
    assert compiled.pointer_at(base + layout.data_ctrl) == d.ctrl.ctypes.data
    assert compiled.pointer_at(base + layout.data_act) == d.act.ctypes.data
    assert compiled.pointer_at(base + layout.data_actuator_velocity) == \
        d.actuator_velocity.ctypes.data
    assert compiled.double_at(base + layout.data_time) == d.time == model.opt.timestep
    d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number = 3
    assert compiled.int_at(base + layout.warning_number + layout.warning_stride
                           * int(mujoco.mjtWarning.mjWARN_BADQACC)) == 3
    m = model._address
    assert compiled.pointer_at(m + layout.model_actuator_dynprm) == \
        model.actuator_dynprm.ctypes.data


def test_block_of_noise_draws_equals_one_draw_per_sample():
    settings = SensorSettings(speed_noise_rad_s=0.1)
    one_by_one = SensorModel(settings, np.random.default_rng(7))
    block = SensorModel(settings, np.random.default_rng(7)).draws(50)
    for row in block:
        m = one_by_one.measure(0.0, 1.0, 2.0, 3.0, 4.0)
        noisy = np.array([1.0, 2.0, 3.0, 4.0]) + np.array([0.05, 1e-5, 0.1, 0.05]) * row
        assert (m.current_A, m.motor_angle_rad, m.motor_speed_rad_s, m.spring_torque_Nm) == \
            tuple(noisy)


def test_interrupting_a_run_keeps_the_partial_trace():
    bench = build_bench(load_scenario(overrides=SHORT))
    chunks = []

    def listener(chunk):
        chunks.append(chunk)
        if len(chunks) == 3:
            raise KeyboardInterrupt

    trace = simulate(bench, listener=listener, chunk_samples=100)
    assert trace.status == "interrupted"
    assert len(trace.control["time_s"]) == 300
    streamed = np.concatenate([c.fine["time_s"] for c in chunks[:3]])
    np.testing.assert_array_equal(streamed, trace.fine["time_s"][:len(streamed)])


class PythonLaw:
    """A user's joint law with no compiled form (here the two-zone law, delegated)."""

    def __init__(self, law):
        self.law, self.snug_angle_rad = law, law.snug_angle_rad

    def torque(self, theta_rad):
        return self.law.torque(theta_rad)

    def slope(self, theta_rad):
        return self.law.slope(theta_rad)

    def angle_at_torque(self, torque_Nm):
        return self.law.angle_at_torque(torque_Nm)


@pytest.mark.parametrize("name", ["pid", "lqg"])
def test_a_law_without_compiled_form_runs_the_controller_in_python(name):
    from dataclasses import replace

    from jointsim.controllers import build_controller

    scenario = load_scenario(overrides=[f'controller.name="{name}"', *SHORT])
    compiled_run = simulate(build_bench(scenario))
    bench = build_bench(scenario)
    context = replace(bench.controller.context, law=PythonLaw(bench.controller.context.law))
    bench.controller = build_controller(name, scenario.controller_params, context)
    assert bench.controller.kernel() is None
    python_run = simulate(bench)
    assert python_run.status == compiled_run.status == "completed"
    for key, values in {**compiled_run.fine, **compiled_run.control}.items():
        np.testing.assert_array_equal({**python_run.fine, **python_run.control}[key], values,
                                      err_msg=key)


def test_the_compile_cache_is_keyed_by_all_of_the_source(tmp_path, monkeypatch):
    """A kernel keeps the constants it read from other modules (e.g. a law form's size), and
    numba checks only the kernel's own file: any changed source must mean another cache folder,
    and the folders of older sources are removed."""
    package = tmp_path / "jointsim"
    (package / "controllers").mkdir(parents=True)
    (package / "screw.py").write_text("LAW_FORM_SIZE = 4\n")
    (package / "controllers" / "lqg.py").write_text("from ..screw import LAW_FORM_SIZE\n")
    monkeypatch.setattr(compiled, "PACKAGE_DIR", package)
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    compiled.source_digest.cache_clear()
    try:
        first = compiled.cache_folder()
        first.mkdir(parents=True)
        (package / "screw.py").write_text("LAW_FORM_SIZE = 4098\n")  # lqg.py itself unchanged
        compiled.source_digest.cache_clear()
        second = compiled.cache_folder()
    finally:
        compiled.source_digest.cache_clear()
    assert first != second and second.parent == package / "__pycache__"
    assert not first.exists()


def test_a_chosen_numba_cache_dir_holds_the_compile_cache(tmp_path, monkeypatch):
    """NUMBA_CACHE_DIR (e.g. an empty folder, to measure a cold compilation) is where the
    source's cache folder goes."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "chosen"))
    assert compiled.cache_folder().parent == tmp_path / "chosen"


# ----------------------------------------------- the observer's loops against matrix products

def _correct_by_matrices(form, n, p, x, y, innovation):
    """x + M (y - C x), the Kalman correction by its definition with numpy's products; returns
    the innovation y - C x."""
    C = form[n * n + n:n * n + n + p * n].reshape(p, n)
    M = form[n * n + n + p * n:n * n + n + 2 * p * n].reshape(p, n).T
    innovation[:p] = y - C @ x
    x += M @ innovation[:p]
    return innovation


def _predict_by_matrices(form, n, x, u, scratch):
    """Ad x + Bd u by its definition with numpy's products."""
    x[:] = form[:n * n].reshape(n, n) @ x + form[n * n:n * n + n] * u


@pytest.mark.parametrize("n, p", [(7, 3), (11, 3), (1, 1)])
def test_kalman_loops_equal_the_matrix_products(n, p):
    from jointsim.controllers.observer import kalman_correct, kalman_form_size, kalman_predict

    rng = np.random.default_rng(n)
    for _ in range(50):
        form = rng.normal(size=kalman_form_size(n, p))
        x, y, u = rng.normal(size=n), rng.normal(size=p), rng.normal()
        corrected, expected = x.copy(), x.copy()
        innovation = kalman_correct(form, n, p, corrected, y, np.empty(n + p))[:p]
        by_matrices = _correct_by_matrices(form, n, p, expected, y, np.empty(p))
        np.testing.assert_allclose(innovation, by_matrices, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(corrected, expected, rtol=1e-13, atol=1e-13)
        predicted, expected = x.copy(), x.copy()
        kalman_predict(form, n, predicted, u, np.empty(n))
        _predict_by_matrices(form, n, expected, u, None)
        np.testing.assert_allclose(predicted, expected, rtol=1e-13, atol=1e-13)


def test_lqg_closed_loop_with_the_observer_as_matrix_products_agrees_within_1e9():
    """The whole closed loop (MuJoCo plant, noise on) with lqg's observer as loops, against the
    same kernel run in Python with the observer by its matrix definition: only the order of the
    additions differs, so every signal agrees within 1e-9 of its range. Without the motor fit:
    redesigning on parameters that differ in their last digits moves the gains by about 1e-8
    of themselves (the design's conditioning, not the observer's arithmetic)."""
    scenario = load_scenario(None, [*SHORT, "controller.lqg.identify_s=0"])
    loops = simulate(build_bench(scenario))
    bench = build_bench(scenario)
    controller = bench.controller
    calls = []

    def predict(form, n, x, u, scratch):
        calls.append(n)
        _predict_by_matrices(form, n, x, u, scratch)

    controller._update = compiled.python_twin(controller._kernel.update, {
        "kalman_correct": _correct_by_matrices, "kalman_predict": predict})
    controller.kernel = lambda: None  # the loop runs the Python update above
    matrices = simulate(bench)
    samples = len(next(iter(matrices.control.values())))
    assert len(calls) >= samples - 1  # the matrix form did run, at every control sample
    for name in ("voltage_V", "current_A", "spring_torque_Nm", "motor_speed_rad_s"):
        a, b = loops.fine[name], matrices.fine[name]
        assert a.shape == b.shape
        assert np.max(np.abs(a - b)) <= 1e-9 * np.max(np.abs(a)), name
