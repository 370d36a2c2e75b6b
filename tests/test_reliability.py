"""A newcomer's rough edges (issue 8): bad input and output locations refused in one line before
anything is simulated, run folders never mixed, processes that end with jointsim, names, exit
codes, headless viewing, interrupted runs, and start-up without heavy imports.

Processes are inspected through /proc (Linux); every wait is bounded."""

from __future__ import annotations

import json
import math
import os
import selectors
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from jointsim.cli import main, summary
from jointsim.errors import EXIT_FAILED, EXIT_OK, EXIT_REQUIREMENT_FAILED, JointsimError
from jointsim.io.runs import RUN_FILES, default_out_dir, run_scenario
from jointsim.io.scenario import (
    MODELS_DIR,
    build_bench,
    load_scenario,
    run_label,
    shortcut_overrides,
)
from jointsim.io.workers import WorkerPool
from jointsim.studies.evaluation import parse_rate

# A short hard-joint tightening (about 0.15 s simulated).
SHORT = ["joint.rundown_turns=0.5", "tool.ramp_up_s=0.02", "tool.pause_s=0.01",
         "tool.second_ramp_s=0.02", "tool.final_hold_s=0.01"]
SHORT_ARGS = [arg for item in SHORT for arg in ("--set", item)]
linux_only = pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs /proc")


def jointsim(*args: str, cwd: Path, env: dict | None = None, timeout: float = 300.0):
    environment = dict(os.environ if env is None else env, PYTHONWARNINGS="ignore")
    return subprocess.run([sys.executable, "-m", "jointsim.cli", *args], cwd=cwd,
                          env=environment, capture_output=True, text=True, timeout=timeout)


def start(*args: str, cwd: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONWARNINGS="ignore", PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "jointsim.cli", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_interruptible)


def _interruptible() -> None:
    """In the child: Ctrl-C's default action, as in a terminal. A test run started in the
    background by a shell without job control inherits SIGINT ignored, and Python then never
    raises KeyboardInterrupt."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def wait_until(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.1)


def children(pid: int) -> set[int]:
    found = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        found |= {int(c) for c in (task / "children").read_text().split()}
    return found


def alive(pid: int) -> bool:
    """Running (not gone, not a zombie waiting for its new parent to reap it)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def one_line_error(proc: subprocess.CompletedProcess, text: str) -> None:
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    assert text in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "simulated" not in proc.stdout  # refused before any simulation


# --------------------------------------------------------------- 1. one line, before simulating


@pytest.fixture
def places(tmp_path):
    (tmp_path / "a_file").write_text("not a folder\n")
    (tmp_path / "binary.toml").write_bytes(bytes(range(128, 256)))
    (tmp_path / "scenario.toml").write_text("[joint]\nname = 'soft'\n")
    return tmp_path


@pytest.mark.parametrize("args, text", [
    (("run", "binary.toml"), "binary.toml: not a text file in UTF-8"),
    (("run", "--out", "a_file"), "a_file: --out is an existing file"),
    (("run", "--out", "a_file/run"), "cannot create --out: a_file is a file"),
    (("evaluate", "--out", "a_file"), "a_file: --out is an existing file"),
    (("evaluate", "--out", "a_file/ev"), "cannot create --out: a_file is a file"),
    (("evaluate", "--out", "."), "holds no evaluation"),
    (("compare", "x", "--out", "cmp.rrd"), "x: no recording found"),
    (("torque-step", "--from", "nan"), "--from nan Nm must be a number"),
    (("torque-step", "--to", "inf"), "--to inf Nm must be a number"),
    (("evaluate", "--rates", "nan"), "--rates: 'nan' must be a finite rate"),
    (("view", "scenario.toml"), "scenario.toml: not a recording"),
    (("run", "--set", "run.delay_samples=3"),
     "command line --set run.delay_samples=3 [run]: 'delay_samples' = 3"),
    (("run", "--force"), "--force goes with --out"),
])
def test_bad_input_and_output_locations_are_one_line_before_simulating(places, args, text):
    one_line_error(jointsim(*args, cwd=places), text)
    assert not (places / "runs").exists() and not (places / "a_file" / "run").exists()


def test_an_uncreatable_folder_is_refused_before_the_run(places):
    locked = places / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):  # root writes anywhere: use a place no one can write
            target = "/proc/jointsim-test/run"
        else:
            target = str(locked / "run")
        started = time.monotonic()
        proc = jointsim("run", "--out", target, cwd=places)
        one_line_error(proc, f"{target}: cannot create --out")
        assert time.monotonic() - started < 60
    finally:
        locked.chmod(0o700)


def test_connect_without_a_viewer_is_refused_before_the_run(tmp_path):
    port = free_port()
    one_line_error(jointsim("run", "--connect", str(port), cwd=tmp_path),
                   f"no rerun viewer listening at 127.0.0.1:{port}")


def test_blame_the_file_when_the_file_is_wrong(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[run]\ndelay_samples = 3\n")
    with pytest.raises(JointsimError, match=r"bad.toml \[run\]: 'delay_samples' = 3"):
        load_scenario(bad, ["joint.name=soft"])
    with pytest.raises(JointsimError, match=r"^command line --set joint.final_target_Nm=1.0"):
        load_scenario(None, [("--joint soft", 'joint.name="soft"'), "joint.final_target_Nm=1.0"])
    with pytest.raises(JointsimError, match=r"^command line --controller magic \[controller\]"):
        load_scenario(None, [("--controller magic", 'controller.name="magic"')])


# --------------------------------------------------------------- 2. a run folder holds one run


def test_a_run_folder_is_never_mixed_and_force_replaces_only_our_files(tmp_path):
    out = tmp_path / "run"
    first = jointsim("run", "--controller", "pid", "--out", str(out), *SHORT_ARGS, cwd=tmp_path)
    assert first.returncode in (EXIT_OK, EXIT_REQUIREMENT_FAILED), first.stderr
    assert {p.name for p in out.iterdir()} == set(RUN_FILES)
    before = (out / "metrics.json").read_text()
    (out / "notes.txt").write_text("mine\n")
    refused = jointsim("run", "--out", str(out), "--no-rrd", *SHORT_ARGS, cwd=tmp_path)
    one_line_error(refused, "--out folder is not empty")
    assert (out / "metrics.json").read_text() == before and (out / "run.rrd").exists()
    forced = jointsim("run", "--out", str(out), "--no-rrd", "--force", *SHORT_ARGS, cwd=tmp_path)
    assert forced.returncode in (EXIT_OK, EXIT_REQUIREMENT_FAILED), forced.stderr
    # the earlier run's recording is gone (this run wrote none), the user's file is kept
    assert {p.name for p in out.iterdir()} == {"scenario.toml", "trace.csv", "metrics.json",
                                               "notes.txt"}
    assert 'name = "lqg"' in (out / "scenario.toml").read_text()


# --------------------------------------------------------------- 3. processes end with jointsim


def _start_evaluate(tmp_path: Path, *extra: str) -> subprocess.Popen:
    return start("evaluate", "--controllers", "lqg", "--joints", "hard", "--rates", "20k",
                 "--corners", "16", "--seeds", "4", "--no-torque-step", "--workers", "2",
                 "--out", str(tmp_path / "ev"), *extra, cwd=tmp_path)


@linux_only
def test_a_killed_evaluate_leaves_no_process_behind(tmp_path):
    proc = _start_evaluate(tmp_path)
    try:
        wait_until(lambda: len(children(proc.pid)) >= 2, 60, "two workers")
        workers = children(proc.pid)
        proc.kill()
        proc.wait(timeout=10)
        wait_until(lambda: not any(alive(pid) for pid in workers), 10,
                   "the workers to die with their parent")
    finally:
        proc.kill()
        proc.communicate(timeout=10)


@linux_only
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_an_interrupted_evaluate_ends_at_once_keeping_finished_rows(tmp_path, signum):
    proc = _start_evaluate(tmp_path, *SHORT_ARGS)
    rows = tmp_path / "ev" / "rows.jsonl"
    try:
        wait_until(lambda: rows.is_file() and rows.read_text().count("\n") >= 1, 240,
                   "a finished row")
        workers = children(proc.pid)
        proc.send_signal(signum)
        sent = time.monotonic()
        proc.wait(timeout=15)
        took = time.monotonic() - sent
        _, err = proc.communicate(timeout=10)
    finally:
        proc.kill()
    assert proc.returncode == EXIT_FAILED, err
    assert took < 5.0  # about a second of work at most; generous for a loaded machine
    assert "interrupted" in err and "Traceback" not in err
    kept = [json.loads(line) for line in rows.read_text().splitlines()]
    assert kept and all(row["status"] == "completed" for row in kept)
    assert not any(alive(pid) for pid in workers)


def _tiny_recording(path: Path) -> None:
    import rerun as rr

    rec = rr.RecordingStream("jointsim-test")
    rec.save(path)
    rec.log("x", rr.Scalars(1.0))
    rec.flush()
    rec.disconnect()


def _read_line(proc: subprocess.Popen, timeout_s: float) -> str:
    with selectors.DefaultSelector() as selector:
        selector.register(proc.stdout, selectors.EVENT_READ)
        if not selector.select(timeout_s):
            raise AssertionError(f"no output within {timeout_s} s")
    return proc.stdout.readline()


@linux_only
def test_view_serve_prints_the_recording_address_and_sigterm_stops_the_server(tmp_path):
    rrd = tmp_path / "x.rrd"
    _tiny_recording(rrd)
    port, web = free_port(), free_port()
    proc = start("view", "--serve", str(rrd), "--port", str(port), "--web-port", str(web),
                 cwd=tmp_path)
    try:
        line = _read_line(proc, 60)
        assert f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{port}%2Fproxy" \
            in line, line
        assert listening(port) and listening(web)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=15)
    finally:
        proc.kill()
        proc.communicate(timeout=10)
    wait_until(lambda: not listening(port) and not listening(web), 10,
               "the rerun server to stop")


def test_view_serve_on_a_busy_port_is_refused(tmp_path):
    rrd = tmp_path / "x.rrd"
    _tiny_recording(rrd)
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = jointsim("view", "--serve", str(rrd), "--web-port", str(port), cwd=tmp_path)
    one_line_error(proc, f"port {port} on 127.0.0.1 is in use")


# --------------------------------------------------------------- 4. names and paths


def test_folders_and_headings_name_scenario_joint_controller_and_rate(tmp_path):
    scenario = load_scenario(None, shortcut_overrides(joint="soft", controller="pid")
                             + ["run.control_rate_Hz=10000"])
    assert run_label(scenario) == "two_stage_hard-soft-pid-10kHz"
    first = default_out_dir(scenario, tmp_path)
    assert first.parent == tmp_path and first.name.startswith("two_stage_hard-soft-pid-10kHz-")
    first.mkdir()
    assert default_out_dir(scenario, tmp_path) != first  # never an existing folder


def test_a_drivetrain_path_on_the_command_line_is_relative_to_the_current_folder(
        tmp_path, monkeypatch):
    soft = MODELS_DIR / "drivetrains" / "soft_shaft" / "soft_shaft.xml"
    monkeypatch.chdir(tmp_path)
    relative = os.path.relpath(soft, tmp_path)
    scenario = load_scenario(None, [f'model.drivetrain="{relative}"'])
    assert scenario.drivetrain == soft.resolve()
    # inside a scenario file the path stays relative to that file
    assert load_scenario().drivetrain == (MODELS_DIR / "test_joint.xml").resolve()


# --------------------------------------------------------------- 5. documented paths work


def test_stiffest_runs_from_the_shipped_scenario_and_the_refusal_points_there():
    with pytest.raises(JointsimError, match="two_stage_stiffest.toml has a slower tool profile"):
        build_bench(load_scenario(None, [("--joint stiffest", 'joint.name="stiffest"')]))
    scenario = load_scenario(MODELS_DIR / "scenarios" / "two_stage_stiffest.toml")
    bench = build_bench(scenario)
    assert scenario.joint.name == "stiffest"
    # every plateau solved positive, and the profile reaches the final target's angle
    law = bench.law
    final_angle = law.angle_at_torque(scenario.joint.final_target_Nm)
    durations = {s.name: s.duration_s for s in bench.profile.segments}
    assert min(durations.values()) >= 0.0
    second = next(s for s in bench.profile.segments if s.name == "second stage")
    assert second.end_angle_rad == pytest.approx(final_angle, abs=1e-9)


def test_an_empty_scenario_uses_the_documented_default_controller(tmp_path):
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    assert load_scenario(empty).controller == "lqg"
    assert load_scenario().controller == "lqg"


def test_check_says_the_controllers_refuse_three_mass_before_any_ok(capsys):
    three = MODELS_DIR / "drivetrains" / "three_mass" / "three_mass.xml"
    assert main(["check", str(three), "--no-bound"]) == EXIT_OK
    out = capsys.readouterr().out
    assert out.index("REFUSE") < out.index("ok")


# --------------------------------------------------------------- 6. exit codes


def _ramp_up(seconds: float) -> list[str]:
    """A short run (one turn to snug) whose 0 -> 650 rpm ramp-up takes `seconds`."""
    values = ["joint.rundown_turns=1", f"tool.ramp_up_s={seconds}", *SHORT[2:]]
    return [arg for item in values for arg in ("--set", item)]


def test_exit_codes_completed_requirement_failed_and_help(tmp_path, capsys):
    passed = main(["run", "--out", str(tmp_path / "a"), "--no-rrd", *_ramp_up(0.05)])
    metrics = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert metrics["R0_pass"] and metrics["R1_pass"] and metrics["R2_pass"] and passed == EXIT_OK
    failed = main(["run", "--controller", "pid", "--out", str(tmp_path / "b"), "--no-rrd",
                   *SHORT_ARGS])
    metrics = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert metrics["status"] == "completed" and not metrics["R1_pass"]
    assert failed == EXIT_REQUIREMENT_FAILED
    # A 5 ms ramp-up to 650 rpm asks the rotor for J_m * 13600 rad/s^2 = 16 Nm before snug:
    # R0 fails while R1 and R2 hold, and the run says so in its exit status.
    r0_failed = main(["run", "--out", str(tmp_path / "c"), "--no-rrd", *_ramp_up(0.005)])
    metrics = json.loads((tmp_path / "c" / "metrics.json").read_text())
    assert not metrics["R0_pass"] and metrics["R1_pass"] and metrics["R2_pass"]
    assert r0_failed == EXIT_REQUIREMENT_FAILED
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    for line in ("0  completed", "1  diverged, interrupted", "2  bad input",
                 "3  completed, but a requirement failed"):
        assert line in text


# --------------------------------------------------------------- 7. headless viewing


def test_view_without_a_display_says_use_serve(tmp_path):
    rrd = tmp_path / "x.rrd"
    _tiny_recording(rrd)
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    if sys.platform.startswith("linux"):
        one_line_error(jointsim("view", str(rrd), cwd=tmp_path, env=env),
                       "no display for a viewer window")
    proc = jointsim("view", "--port", "99999", str(rrd), cwd=tmp_path)
    assert proc.returncode == 2 and "99999 is not a port" in proc.stderr


# --------------------------------------------------------------- 9. start-up and help


HEAVY = ("mujoco", "control", "rerun", "scipy")


def _imported_by(argv: list[str]) -> set[str]:
    code = ("import sys\nfrom jointsim.cli import main\n"
            f"try:\n    main({argv!r})\nexcept SystemExit:\n    pass\n"
            f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120).stdout
    return set(eval(out.strip().splitlines()[-1]))  # noqa: S307 - our own printed list


def test_help_and_typos_import_nothing_heavy(tmp_path):
    assert _imported_by(["--help"]) == set()
    assert _imported_by(["evaluate", "--help"]) == set()
    assert _imported_by(["rnu"]) == set()
    assert _imported_by(["run", "--jiont", "soft"]) == set()
    # a pid run without a recording never needs python-control or rerun
    assert "control" not in _imported_by(["run", "--controller", "pid", "--no-rrd", "--set",
                                          "tool.final_hold_s=0.0", "--set",
                                          "joint.rundown_turns=0.1", "--out",
                                          str(tmp_path / "pid")])


def test_compare_prints_a_table_of_the_runs(tmp_path, capsys):
    out = tmp_path / "one"
    main(["run", "--out", str(out), *SHORT_ARGS])
    capsys.readouterr()
    assert main(["compare", str(out), "--out", str(tmp_path / "c.rrd")]) == 0
    printed = capsys.readouterr().out
    metrics = json.loads((out / "metrics.json").read_text())
    row = next(line for line in printed.splitlines() if line.strip().startswith("one"))
    assert f"{metrics['max_torque_error_after_snug_Nm']:.3f}" in row
    assert row.split()[2:4] == ["pass" if metrics["R1_pass"] else "FAIL",
                                "pass" if metrics["R2_pass"] else "FAIL"]


# --------------------------------------------------------------- 10. an interrupted run


class _InterruptAfterFirstChunk:
    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, trace) -> None:
        self.calls += 1
        if self.calls == 1:  # the first chunk, as if Ctrl-C came then
            raise KeyboardInterrupt


def test_an_interrupted_run_says_not_evaluated_not_fail():
    scenario = load_scenario(None, SHORT)
    result = run_scenario(scenario, stream=lambda bench: _InterruptAfterFirstChunk())
    assert result.metrics["status"] == "interrupted"
    text = summary(result)
    t = result.metrics["sim_time_s"]
    assert f"R1 not evaluated (interrupted at t = {t:.4f} s)" in text
    assert f"R2 not evaluated (interrupted at t = {t:.4f} s)" in text
    assert "FAIL" not in text and 0.0 < t < 0.1


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@linux_only
def test_sigterm_of_a_run_ends_it_like_ctrl_c_with_its_files_and_summary(tmp_path):
    out = tmp_path / "run"
    proc = start("run", "--no-rrd", "--out", str(out), "--set", "tool.final_hold_s=60.0",
                 cwd=tmp_path)
    try:
        # start-up, design (or the design cache) and loading the compiled loop take about 2 s
        # of CPU; past 6 s the run is in its loop, which the 60 s hold keeps going
        wait_until(lambda: cpu_seconds(proc.pid) > 6.0, 120, "the simulation loop")
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == EXIT_FAILED, stderr
    assert "RUN INTERRUPTED" in stdout and "R1 not evaluated (interrupted at t = " in stdout
    assert "Traceback" not in stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "interrupted" and 0.0 < metrics["sim_time_s"] < 60.5


# --------------------------------------------------------------- the worker pool


def test_the_pool_returns_every_result_and_reports_a_refused_task():
    from jointsim.units import rpm_to_rad_s

    speeds = [(float(x),) for x in range(7)]
    with WorkerPool(2) as pool:
        results = dict(pool.imap_unordered(rpm_to_rad_s, speeds))
        assert results == {i: x * 2.0 * math.pi / 60.0 for i, (x,) in enumerate(speeds)}
        workers = [w.process.pid for w in pool.workers]
        assert len(set(workers)) == 2 and os.getpid() not in workers
        # a refused task (a JointsimError in the worker) comes back with its message
        with pytest.raises(JointsimError, match="--rates: 'nan' must be a finite rate"):
            list(pool.imap_unordered(parse_rate, [("20k",), ("nan",)]))
    assert not any(alive(pid) for pid in workers)


def test_workers_run_one_blas_thread_each_unless_the_user_chose(monkeypatch):
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    with WorkerPool(1) as pool:
        seen = dict(pool.imap_unordered(os.getenv, [("OPENBLAS_NUM_THREADS",),
                                                          ("OMP_NUM_THREADS",)]))
    assert seen == {0: "1", 1: "3"}
