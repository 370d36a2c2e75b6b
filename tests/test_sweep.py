"""`jointsim sweep`: grid and random expansion against hand-listed cases, bad sweep files refused,
results stored run by run and resumed after a SIGKILL with every run exactly once and no worker
left, motor variants read back through MuJoCo, and a Dask cluster giving the local pool's
results bit for bit."""

import json
import math
import os
import signal
import subprocess
import sys
import time

import mujoco
import numpy as np
import pytest
from conftest import SHORT_TIGHTENING, campaign_file

from jointsim.cli import main
from jointsim.io.motor import motor_variant
from jointsim.io.results import ResultStore
from jointsim.io.scenario import DEFAULT_SCENARIO, MODELS_DIR
from jointsim.physics.drivetrain import load_drivetrain
from jointsim.studies.sweep import TIMING_KEYS, expand, parse_sweep, run_id, validate

SHORT = SHORT_TIGHTENING


def sweep_file(tmp_path, axes, head="", fixed=SHORT, name="sweep.toml"):
    """A sweep file with the short tightening fixed and the given [[axis]] tables."""
    return campaign_file(tmp_path / name, "sweep", head, fixed, axes)


def read_lines(path):
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            pass
    return rows


def test_grid_expands_in_axis_order_with_linear_and_log_ranges(tmp_path):
    path = sweep_file(tmp_path, [
        {"key": "controller.name", "values": ["pid", "lqg"]},
        {"key": "run.control_rate_Hz", "start": 10000, "stop": 20000, "num": 3},
        {"key": "motor.inductance_H", "start": 1e-3, "stop": 4e-3, "num": 3, "scale": "log"}])
    cases = [dict(c.values) for c in expand(parse_sweep(path))]
    expected = [{"controller.name": c, "run.control_rate_Hz": r, "motor.inductance_H": lh}
                for c in ("pid", "lqg") for r in (10000.0, 15000.0, 20000.0)
                for lh in (1e-3, 2e-3, 4e-3)]
    assert len(cases) == len(expected) == 18
    for got, want in zip(cases, expected, strict=True):
        assert got.keys() == want.keys()
        assert got["controller.name"] == want["controller.name"]
        assert got["run.control_rate_Hz"] == pytest.approx(want["run.control_rate_Hz"],
                                                           rel=1e-15)
        assert got["motor.inductance_H"] == pytest.approx(want["motor.inductance_H"], rel=1e-12)
    ids = [run_id(c) for c in cases]
    assert len(set(ids)) == 18 and ids == [run_id(dict(reversed(c.items()))) for c in cases]


def test_random_sample_is_seeded_uniform_and_log_uniform(tmp_path):
    axes = [{"key": "controller.name", "values": ["pid", "lqg"]},
            {"key": "tool.first_speed_rpm", "start": 100.0, "stop": 300.0},
            {"key": "motor.inductance_H", "start": 1e-4, "stop": 1e-2, "scale": "log"}]
    path = sweep_file(tmp_path, axes, 'mode = "random"\nsamples = 400\nseed = 7')
    cases = [dict(c.values) for c in expand(parse_sweep(path))]
    # The draw order, by hand: per sample, axis after axis, from default_rng(seed).
    rng = np.random.default_rng(7)
    first = {"controller.name": ["pid", "lqg"][int(rng.integers(2))],
             "tool.first_speed_rpm": rng.uniform(100.0, 300.0),
             "motor.inductance_H": math.exp(rng.uniform(math.log(1e-4), math.log(1e-2)))}
    assert cases[0] == first
    assert cases == [dict(c.values) for c in expand(parse_sweep(path))]
    speeds = np.array([c["tool.first_speed_rpm"] for c in cases])
    inductances = np.log10([c["motor.inductance_H"] for c in cases])
    assert speeds.min() >= 100 and speeds.max() <= 300 and abs(speeds.mean() - 200) < 10
    # Log-uniform over two decades: a quarter of the draws below 10^-3.5 (binomial sd 2 %).
    assert inductances.min() >= -4 and inductances.max() <= -2
    assert abs(np.mean(inductances < -3.5) - 0.25) < 0.07
    assert {c["controller.name"] for c in cases} == {"pid", "lqg"}
    other = sweep_file(tmp_path, axes, 'mode = "random"\nsamples = 400\nseed = 8', name="b.toml")
    assert [dict(c.values) for c in expand(parse_sweep(other))] != cases


@pytest.mark.parametrize("head, axes, text", [
    ('mode = "lattice"', [{"key": "run.seed", "values": [1]}], "'mode' = 'lattice'"),
    ("workers = 3", [{"key": "run.seed", "values": [1]}], "unknown key 'workers'"),
    ("", [], "no [[axis]]"),
    ("", [{"key": "run.control_rate_Hz", "start": 1e4, "stop": 2e4}], "needs 'num'"),
    ("", [{"key": "motor.inductance_H", "start": 0.0, "stop": 1e-3, "num": 3,
           "scale": "log"}], "log range needs 'start' and 'stop' > 0"),
    ('mode = "random"\nsamples = 0', [{"key": "run.seed", "values": [1]}], "'samples' in [1,"),
    ("", [{"key": "run.engine", "values": ["exact"]}], "cannot be swept"),
    ("", [{"key": "run.control_rate_Hz", "values": [20000, -5]}],
     "[[axis]] #1 (run.control_rate_Hz = -5)"),
    ("", [{"key": "joint.nonsense", "values": [1]}], "unknown key 'nonsense'"),
    ("", [{"key": "motor.inductance_H", "values": [-1e-3]}], "must be a number > 0"),
    ("", [{"key": "motor.mass", "values": [1.0]}], "unknown key 'motor.mass'"),
    ("", [{"key": "run.seed", "values": [1, 1]}], "has a value twice"),
    ('engine = "warp"', [{"key": "run.seed", "values": [1]}], "'engine' = 'warp'"),
])
def test_bad_sweep_files_are_refused_before_running(tmp_path, capsys, head, axes, text):
    path = sweep_file(tmp_path, axes, head)
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(path) in err and text in err, err
    assert not (tmp_path / "out").exists()


def test_results_store_drops_a_torn_last_line(tmp_path):
    store = ResultStore(tmp_path / "results.jsonl")
    store.append({"run_id": "a", "x": 1.0, "y": float("nan")})
    with open(store.path, "a") as fh:
        fh.write('{"run_id": "b", "x"')  # a kill in the middle of a write
    assert store.load() == {"a": {"run_id": "a", "x": 1.0, "y": None}}
    store.append({"run_id": "c", "x": 2})
    assert [json.loads(line)["run_id"] for line in store.path.read_text().splitlines()] == \
        ["a", "c"]


def test_a_motor_variant_has_the_asked_parameters_in_mujoco(tmp_path, monkeypatch):
    monkeypatch.setenv("JOINTSIM_CACHE_DIR", str(tmp_path))
    values = {"rotor_inertia_kgm2": 3.0e-3, "inductance_H": 1.5e-3,
              "torque_constant_Nm_per_A": 1.4, "voltage_limit_V": 200.0}
    train = load_drivetrain(motor_variant(MODELS_DIR / "test_joint.xml", values))
    m = train.model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)  # MuJoCo's own mass matrix, not jointsim's reading
    assert full[train.rotor_dof, train.rotor_dof] == pytest.approx(3.0e-3, rel=1e-12)
    motor = train.motor_actuator
    assert m.actuator_dynprm[motor, :2] == pytest.approx([0.5, 1.5e-3])
    assert m.actuator_gainprm[motor, 0] == 1.4
    assert list(m.actuator_ctrlrange[motor]) == [-200.0, 200.0]
    assert m.tendon_stiffness[train.spring_tendon] == 750.0
    # Values that MuJoCo's 6-digit MJCF numbers cannot hold exactly still give a variant.
    for inertia in np.geomspace(3e-4, 4.8e-3, 10):
        path = motor_variant(MODELS_DIR / "test_joint.xml", {"rotor_inertia_kgm2": inertia})
        got = load_drivetrain(path).parameters().rotor_inertia_kgm2
        assert got == pytest.approx(inertia, rel=1e-5)


def _workers_of(pid):
    """Live worker processes started by the jointsim process `pid` (their command line names
    their parent)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as fh:
                argv = fh.read().split(b"\0")
            with open(f"/proc/{entry}/stat") as fh:
                state = fh.read().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if b"jointsim.io.workers" in argv and str(pid).encode() in argv and state != "Z":
            found.append(int(entry))
    return found


def _sweep_with_runs_done(path, out, done, stderr):
    """A 2-worker sweep started in a process of its own, once `done` runs are in its results
    (or a minute has passed): the process and the results file."""
    parent = subprocess.Popen([sys.executable, "-m", "jointsim.cli", "sweep", str(path),
                               "--out", str(out), "--workers", "2"],
                              stdout=subprocess.DEVNULL, stderr=stderr, text=True)
    results = out / "results.jsonl"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and parent.poll() is None:
        if results.exists() and len(results.read_text().splitlines()) >= done:
            break
        time.sleep(0.05)
    assert parent.poll() is None, "the sweep ended before it could be stopped"
    return parent, results


def test_a_sigkilled_sweep_resumes_with_every_run_once_and_no_worker_left(tmp_path, capsys):
    path = sweep_file(tmp_path, [{"key": "run.seed", "values": list(range(16))}],
                      "engine_check = 0")
    out = tmp_path / "out"
    parent, results = _sweep_with_runs_done(path, out, 3, subprocess.DEVNULL)
    assert _workers_of(parent.pid), "no worker seen"
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    kept = len(read_lines(results))
    assert 3 <= kept < 16
    for _ in range(100):  # the kernel's parent-death signal reaches the workers at once
        if not _workers_of(parent.pid):
            break
        time.sleep(0.05)
    assert not _workers_of(parent.pid)
    with open(results, "a") as fh:
        fh.write('{"run_id": "torn')
    assert main(["sweep", str(path), "--out", str(out), "--workers", "2"]) == 0
    assert f"{kept} of 16 already done" in capsys.readouterr().out
    rows = read_lines(results)
    ids = [r["run_id"] for r in rows]
    assert sorted(ids) == sorted(c.run_id for c in expand(parse_sweep(path)))
    assert all(r["status"] == "completed" for r in rows)
    assert results.read_text().endswith("\n") and len(results.read_text().splitlines()) == 16


def test_sigterm_ends_a_sweep_at_once_keeping_its_runs(tmp_path):
    path = sweep_file(tmp_path, [{"key": "run.seed", "values": list(range(16))}],
                      "engine_check = 0")
    out = tmp_path / "out"
    parent, results = _sweep_with_runs_done(path, out, 2, subprocess.PIPE)
    parent.send_signal(signal.SIGTERM)
    _, err = parent.communicate(timeout=10)
    assert parent.returncode == 1
    kept = len(read_lines(results))
    assert f"interrupted; {kept} of 16 runs kept" in err
    assert not _workers_of(parent.pid)


def test_another_sweep_is_refused_in_the_folder_unless_forced(tmp_path, capsys):
    out = tmp_path / "out"
    first = sweep_file(tmp_path, [{"key": "run.seed", "values": [0]}], "engine_check = 0")
    assert main(["sweep", str(first), "--out", str(out), "--workers", "1"]) == 0
    second = sweep_file(tmp_path, [{"key": "run.seed", "values": [1]}], "engine_check = 0",
                        name="other.toml")
    capsys.readouterr()
    assert main(["sweep", str(second), "--out", str(out), "--workers", "1"]) == 2
    assert "different sweep" in capsys.readouterr().err
    assert main(["sweep", str(second), "--out", str(out), "--workers", "1", "--force"]) == 0
    (row,) = read_lines(out / "results.jsonl")
    assert row["run.seed"] == 1


def test_the_engine_check_finds_the_engines_agree(tmp_path):
    """The exact engine and MuJoCo integrate the same linear bench (README: Engines)."""
    path = sweep_file(tmp_path, [{"key": "controller.name", "values": ["lqg", "pid"]}],
                      "engine_check = 2")
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--workers", "2"]) == 0
    rows = read_lines(out / "results.jsonl")
    checks = [r for r in rows if r["role"] == "engine_check"]
    assert len(rows) == 4 and len(checks) == 2
    assert {r["engine"] for r in rows if r["role"] == "run"} == {"exact"}
    for check in checks:
        assert check["engine"] == "mujoco" and check["verdicts_agree"]
        assert 0 < check["spring_torque_difference_Nm"] < 1e-3
    summary = json.loads((out / "summary.json").read_text())
    assert summary["engine_check"]["cases"] == 2
    parquet = pytest.importorskip("pyarrow.parquet")
    table = parquet.read_table(out / "results.parquet")
    assert table.num_rows == 4 and "max_torque_error_after_snug_Nm" in table.column_names


def test_a_dask_cluster_gives_the_local_pools_results_bit_for_bit(tmp_path, capsys):
    distributed = pytest.importorskip("distributed")
    path = sweep_file(tmp_path, [{"key": "run.seed", "values": [0, 1, 2]},
                                 {"key": "controller.name", "values": ["lqg"]}],
                      "engine_check = 1", fixed={**SHORT, "sensors.noise": True})
    assert main(["sweep", str(path), "--out", str(tmp_path / "local"), "--workers", "1"]) == 0
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, host="127.0.0.1",
                                  processes=True, dashboard_address=None) as cluster:
        assert main(["sweep", str(path), "--out", str(tmp_path / "dask"),
                     "--scheduler", cluster.scheduler_address]) == 0
    assert "Dask cluster" in capsys.readouterr().out

    def rows(folder):
        return {r["run_id"]: {k: v for k, v in r.items() if k not in TIMING_KEYS}
                for r in read_lines(tmp_path / folder / "results.jsonl")}

    local, dask = rows("local"), rows("dask")
    assert len(local) == 4 and local == dask


def test_default_scenario_is_the_base_unless_named(tmp_path):
    path = sweep_file(tmp_path, [{"key": "run.seed", "values": [0]}],
                      f'scenario = "{DEFAULT_SCENARIO}"')
    assert parse_sweep(path).scenario == DEFAULT_SCENARIO
    assert parse_sweep(sweep_file(tmp_path, [{"key": "run.seed", "values": [0]}],
                                  name="b.toml")).scenario is None


def test_fixed_keys_may_need_a_swept_one_to_be_valid(tmp_path):
    """A custom joint needs its rate: fixed `joint.name = "custom"` with the rate swept."""
    path = sweep_file(tmp_path, [{"key": "joint.rate_Nm_per_rad", "values": [10.0, 40.0]}],
                      fixed={**SHORT, "joint.name": "custom"})
    scenario = validate(parse_sweep(path))
    assert scenario.joint.name == "custom" and scenario.joint.rate_Nm_per_rad == 10.0


def test_a_case_that_cannot_be_built_is_a_refused_row():
    from jointsim.studies.sweep import Base, SweepCase, Task, run_task

    case = SweepCase((("joint.name", "stiffest"),))  # the default profile overshoots it
    row = run_task(Task(Base(None, tuple(SHORT.items())), case, "exact"))
    assert row["status"] == "refused" and not row["R1_pass"]
    assert "two_stage_stiffest.toml" in row["message"] and row["run_id"] == case.run_id
