"""`jointsim sweep SWEEP.toml`: many runs of one scenario over a grid or a seeded random sample of
its keys, on this machine's worker pool or a Dask cluster, resumable run by run.

A sweep file (paths in it are relative to it):

    [sweep]
    scenario = "../models/scenarios/two_stage_hard.toml"   # the base (default: two_stage_hard)
    mode = "grid"            # or "random": `samples` points drawn with `seed`
    engine = "auto"          # exact where the drivetrain is linear (`jointsim check`), else mujoco
    engine_check = 3         # cases also run on MuJoCo, to report the engines' disagreement

    [fixed]                  # keys set in every run (`--set` paths)
    joint.rundown_turns = 0.5

    [[axis]]
    key = "run.control_rate_Hz"
    values = [10000, 20000]  # a list, or a range:
    [[axis]]
    key = "motor.inductance_H"
    start = 1e-3
    stop = 4e-3
    num = 4                  # grid points (random mode: drawn uniformly in [start, stop])
    scale = "log"            # linear (default) or log (log-spaced / log-uniform)

Axis keys are scenario keys (`section.key`, `controller.lqg.weight_torque_Nm`), `motor.<key>`
(io/motor.py: the drivetrain's motor parameters) or `model_error.<parameter>` (the controller
designed with that plant parameter multiplied by the value). Every run is one line of
`results.jsonl` (io/results.py): its run id (a digest of its key values), the key values, the
engine, the metrics.json keys and the run's wall time; a run that cannot be built (an
infeasible profile, a failed design) is a line with status "refused" and its message.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import itertools
import json
import math
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from jointsim.controllers.cache import cached_controller
from jointsim.engines.simulation import Bench
from jointsim.errors import EXIT_OK, JointsimError, OutputError, ScenarioError
from jointsim.io.motor import check_motor_values, check_positive_values, motor_variant
from jointsim.io.results import ResultStore, write_parquet
from jointsim.io.runs import check_creatable, run_bench
from jointsim.io.scenario import DEFAULT_SCENARIO, Scenario, build_bench, load_scenario
from jointsim.io.workers import WorkerError
from jointsim.params import read_toml
from jointsim.storage import json_tree

MODES = ("grid", "random")
ENGINES = ("auto", "exact", "mujoco")
SCALES = ("linear", "log")
MAX_RUNS = 1_000_000
"""Most runs one sweep may have (a typo of num or samples would otherwise never end)."""
MODEL_ERROR_KEYS = ("rotor_inertia_kgm2", "resistance_ohm", "inductance_H",
                    "torque_constant_Nm_per_A")
PSEUDO_SECTIONS = ("motor", "model_error")
"""Key sections that are not scenario sections (handled here, not by the scenario)."""
TIMING_KEYS = ("wall_time_s", "real_time_factor", "case_wall_time_s")
"""Row keys that differ between two runs of the same case (everything else is bit-identical)."""
RESULTS, PARQUET, MANIFEST, SUMMARY = ("results.jsonl", "results.parquet", "sweep.json",
                                       "summary.json")
WORST_SHOWN = 5


# ---------------------------------------------------------------- the sweep file


@dataclass(frozen=True)
class Axis:
    """One swept key: explicit `values`, or a range start..stop (num points in a grid)."""

    key: str
    values: tuple[Any, ...] | None = None
    start: float | None = None
    stop: float | None = None
    num: int | None = None
    scale: str = "linear"

    def grid_values(self) -> list[Any]:
        if self.values is not None:
            return list(self.values)
        space = np.geomspace if self.scale == "log" else np.linspace
        return [float(v) for v in space(self.start, self.stop, self.num)]

    def draw(self, rng: np.random.Generator) -> Any:
        if self.values is not None:
            return self.values[int(rng.integers(len(self.values)))]
        if self.scale == "log":
            return float(math.exp(rng.uniform(math.log(self.start), math.log(self.stop))))
        return float(rng.uniform(self.start, self.stop))

    def checked_values(self) -> list[Any]:
        """The values whose validity stands for the axis's: every listed value, the ends of a
        range."""
        return self.grid_values() if self.values is not None else [self.start, self.stop]


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep file."""

    source: str
    scenario: Path | None
    fixed: tuple[tuple[str, Any], ...]
    axes: tuple[Axis, ...]
    mode: str = "grid"
    samples: int = 0
    seed: int = 0
    engine: str = "auto"
    engine_check: int = 3

    def normalised(self) -> dict[str, Any]:
        """What the sweep is, for its digest (not where its file is)."""
        return {"scenario": str(self.scenario), "fixed": [list(f) for f in self.fixed],
                "axes": [vars(a) | {"values": None if a.values is None else list(a.values)}
                         for a in self.axes],
                "mode": self.mode, "samples": self.samples, "seed": self.seed,
                "engine": self.engine, "engine_check": self.engine_check}


SWEEP_KEYS = {"scenario": str, "mode": str, "samples": int, "seed": int, "engine": str,
              "engine_check": int}
AXIS_KEYS = {"key": str, "values": list, "start": float, "stop": float, "num": int, "scale": str}


def _typed(value: Any, kind: type, where: str, key: str) -> Any:
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if kind is float and isinstance(value, float) and not math.isfinite(value):
        raise ScenarioError(f"{where}: '{key}' = {value} must be a finite number")
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise ScenarioError(f"{where}: '{key}' must be {_KIND_NAMES[kind]}, got {value!r}")
    return value


_KIND_NAMES = {str: "a string", int: "an integer", float: "a number", list: "a list",
               bool: "true or false"}


def _checked_table(table: Any, allowed: Mapping[str, type], where: str) -> dict[str, Any]:
    if not isinstance(table, Mapping):
        raise ScenarioError(f"{where}: must be a table")
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ScenarioError(f"{where}: unknown key '{unknown[0]}'; allowed: "
                            f"{', '.join(allowed)}")
    return {k: _typed(v, allowed[k], where, k) for k, v in table.items()}


def _flatten(table: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    items = []
    for key, value in table.items():
        if isinstance(value, Mapping):
            items += _flatten(value, f"{prefix}{key}.")
        else:
            items.append((f"{prefix}{key}", value))
    return items


def _path_value(key: str, value: Any, base_dir: Path) -> Any:
    """A drivetrain or curve path in the sweep file is relative to the sweep file."""
    if key in ("model.drivetrain", "joint.curve") and isinstance(value, str):
        return str((base_dir / value).resolve())
    return value


def _check_scalar(value: Any, where: str) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise ScenarioError(f"{where}: {value} is not a finite number")
    if not isinstance(value, str | int | float | bool):
        raise ScenarioError(f"{where}: {value!r} must be a string, number or boolean")


def _parse_axis(raw: Any, where: str, mode: str, base_dir: Path) -> Axis:
    table = _checked_table(raw, AXIS_KEYS, where)
    key = table.get("key")
    if key is None:
        raise ScenarioError(f"{where}: 'key' is missing (a dotted path, e.g. "
                            f"run.control_rate_Hz)")
    parts = key.split(".")
    if len(parts) < 2 or not all(parts):
        raise ScenarioError(f"{where}: 'key' = {key!r} must be a dotted path section.key")
    if key == "run.engine":
        raise ScenarioError(f"{where}: 'key' = 'run.engine' cannot be swept; the engine is set "
                            f"per sweep ([sweep] engine)")
    where = f"{where} ({key})"
    if "values" in table:
        if {"start", "stop", "num", "scale"} & set(table):
            raise ScenarioError(f"{where}: give either 'values' or 'start'/'stop', not both")
        values = [_path_value(key, v, base_dir) for v in table["values"]]
        if not values:
            raise ScenarioError(f"{where}: 'values' must not be empty")
        for value in values:
            _check_scalar(value, f"{where} values")
        if len(set(map(repr, values))) < len(values):
            raise ScenarioError(f"{where}: 'values' has a value twice")
        return Axis(key, values=tuple(values))
    return _parse_range(table, key, where, mode)


def _parse_range(table: Mapping[str, Any], key: str, where: str, mode: str) -> Axis:
    missing = [k for k in ("start", "stop") if k not in table]
    if missing:
        raise ScenarioError(f"{where}: give 'values' (a list) or a range 'start', 'stop'"
                            f"{', num' if mode == 'grid' else ''}; '{missing[0]}' is missing")
    scale = table.get("scale", "linear")
    if scale not in SCALES:
        raise ScenarioError(f"{where}: 'scale' = {scale!r} must be one of {', '.join(SCALES)}")
    start, stop = table["start"], table["stop"]
    if scale == "log" and not (start > 0 and stop > 0):
        raise ScenarioError(f"{where}: a log range needs 'start' and 'stop' > 0, got {start:g} "
                            f"and {stop:g}")
    num = table.get("num")
    if mode == "grid":
        if num is None:
            raise ScenarioError(f"{where}: a grid range needs 'num', the number of points "
                                f"(>= 1)")
        if not 1 <= num <= MAX_RUNS:
            raise ScenarioError(f"{where}: 'num' = {num} must be in [1, {MAX_RUNS}]")
        if num > 1 and start == stop:
            raise ScenarioError(f"{where}: 'start' and 'stop' are equal; use values = [...]")
    elif num is not None:
        raise ScenarioError(f"{where}: 'num' is for grid sweeps; a random sweep draws "
                            f"[sweep] samples points")
    return Axis(key, start=start, stop=stop, num=num, scale=scale)


def parse_sweep(path: Path, section: str = "sweep", extra: Mapping[str, type] | None = None
                ) -> SweepSpec:
    """Read and check a sweep file's structure (each value is checked by `validate`). A
    command built on sweeps (`jointsim size`) names its own head section and its `extra` keys
    there (read back with `head_table`)."""
    raw = read_toml(path, "sweep file")
    where = str(path)
    unknown = sorted(set(raw) - {section, "fixed", "axis"})
    if unknown:
        raise ScenarioError(f"{where}: unknown section '{unknown[0]}'; allowed: [{section}], "
                            f"[fixed], [[axis]]")
    head = {k: v for k, v in _checked_table(raw.get(section, {}), {**SWEEP_KEYS, **(extra or {})},
                                            f"{where} [{section}]").items()
            if k in SWEEP_KEYS}
    where_head = f"{where} [{section}]"
    mode = head.get("mode", "grid")
    if mode not in MODES:
        raise ScenarioError(f"{where_head}: 'mode' = {mode!r} must be grid or random")
    engine = head.get("engine", "auto")
    if engine not in ENGINES:
        raise ScenarioError(f"{where_head}: 'engine' = {engine!r} must be one of "
                            f"{', '.join(ENGINES)}")
    samples = head.get("samples", 0)
    if mode == "random" and not 1 <= samples <= MAX_RUNS:
        raise ScenarioError(f"{where_head}: a random sweep needs 'samples' in [1, "
                            f"{MAX_RUNS}], got {samples}")
    if mode == "grid" and "samples" in head:
        raise ScenarioError(f"{where_head}: 'samples' is for random sweeps (mode = "
                            f"\"random\")")
    check = head.get("engine_check", 3)
    if not 0 <= check <= 1000:
        raise ScenarioError(f"{where_head}: 'engine_check' = {check} must be in [0, 1000]")
    base_dir = path.resolve().parent
    axes_raw = raw.get("axis", [])
    if not isinstance(axes_raw, list) or not axes_raw:
        raise ScenarioError(f"{where}: no [[axis]]; a sweep needs at least one swept key")
    axes = tuple(_parse_axis(a, f"{where} [[axis]] #{i}", mode, base_dir)
                 for i, a in enumerate(axes_raw, 1))
    keys = [a.key for a in axes]
    if len(set(keys)) < len(keys):
        raise ScenarioError(f"{where} [[axis]]: key "
                            f"'{next(k for k in keys if keys.count(k) > 1)}' is swept twice")
    fixed = _parse_fixed(raw.get("fixed", {}), f"{where} [fixed]", base_dir)
    clash = sorted(set(keys) & {k for k, _ in fixed})
    if clash:
        raise ScenarioError(f"{where}: '{clash[0]}' is both [fixed] and swept")
    scenario = head.get("scenario")
    spec = SweepSpec(source=where, scenario=None if scenario is None else
                     (base_dir / scenario).resolve(), fixed=fixed, axes=axes, mode=mode,
                     samples=samples, seed=head.get("seed", 0), engine=engine,
                     engine_check=check)
    if count_runs(spec) > MAX_RUNS:
        raise ScenarioError(f"{where}: {count_runs(spec)} runs; a sweep may have at most "
                            f"{MAX_RUNS}")
    return spec


def head_table(path: Path, section: str) -> dict[str, Any]:
    """The head section of a sweep file as read (after `parse_sweep` has checked it)."""
    return dict(read_toml(path, "sweep file").get(section, {}))


def _parse_fixed(raw: Any, where: str, base_dir: Path) -> tuple[tuple[str, Any], ...]:
    """[fixed] as (dotted key, value) pairs; each is checked against the scenario by
    `validate`."""
    if not isinstance(raw, Mapping):
        raise ScenarioError(f"{where}: must be a table of keys, e.g. joint.rundown_turns = 0.5")
    fixed = []
    for key, value in _flatten(raw):
        if "." not in key:
            raise ScenarioError(f"{where}: '{key}' must be a dotted path section.key")
        _check_scalar(value, f"{where} {key}")
        fixed.append((key, _path_value(key, value, base_dir)))
    return tuple(fixed)


def count_runs(spec: SweepSpec) -> int:
    if spec.mode == "random":
        return spec.samples
    return math.prod(len(a.values) if a.values is not None else a.num for a in spec.axes)


# ---------------------------------------------------------------- cases and their scenarios


@dataclass(frozen=True)
class SweepCase:
    """One run: the swept keys' values, and labels carried into its row (not into its id)."""

    values: tuple[tuple[str, Any], ...]
    labels: tuple[tuple[str, Any], ...] = ()

    @property
    def run_id(self) -> str:
        return run_id(dict(self.values))


def run_id(values: Mapping[str, Any]) -> str:
    """A stable id of a run from its resolved key values (16 hex digits of a sha256)."""
    text = json.dumps({k: values[k] for k in sorted(values)}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def expand(spec: SweepSpec) -> list[SweepCase]:
    """Every case: the grid in axis order (the first axis varies slowest), or `samples` seeded
    draws (axis by axis within a draw; a draw that repeats an earlier one is run once)."""
    keys = [a.key for a in spec.axes]
    if spec.mode == "grid":
        rows = itertools.product(*(a.grid_values() for a in spec.axes))
    else:
        rng = np.random.default_rng(spec.seed)
        rows = ([a.draw(rng) for a in spec.axes] for _ in range(spec.samples))
    cases, seen = [], set()
    for row in rows:
        case = SweepCase(tuple(zip(keys, row, strict=True)))
        if case.run_id not in seen:
            seen.add(case.run_id)
            cases.append(case)
    return cases


@dataclass(frozen=True)
class Base:
    """What every run starts from: the base scenario file (None: the default) and the [fixed]
    keys; `source` names the sweep file in messages."""

    scenario: Path | None
    fixed: tuple[tuple[str, Any], ...]
    source: str = "sweep"
    overrides: tuple[str, ...] = ()
    """--set overrides given on the command line (applied first, blamed on it)."""


def _toml_literal(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, int):
        return str(value)
    return json.dumps(str(value))


def _split(values: Sequence[tuple[str, Any]]) -> tuple[list, dict, dict]:
    """Scenario keys, motor values and model-error factors."""
    scenario, motor, errors = [], {}, {}
    for key, value in values:
        section, _, name = key.partition(".")
        if section == "motor":
            motor[name] = value
        elif section == "model_error":
            errors[name] = value
        else:
            scenario.append((key, value))
    return scenario, motor, errors


def _check_model_error(errors: Mapping[str, Any], where: str) -> None:
    check_positive_values(errors, "model_error", MODEL_ERROR_KEYS, where,
                          "a factor > 0 (1 = the plant's own value)")


def case_scenario(base: Base, values: Sequence[tuple[str, Any]]) -> tuple[Scenario, dict]:
    """The scenario of one run (its motor variant's drivetrain included) and its model-error
    factors; a bad value is a ScenarioError naming the sweep file and the key."""
    scenario_keys, motor, errors = _split(list(base.fixed) + list(values))
    overrides = list(base.overrides) + [(f"{base.source} {key}", f"{key}={_toml_literal(value)}")
                                        for key, value in scenario_keys]
    try:
        scenario = load_scenario(base.scenario, overrides)
    except ScenarioError as exc:
        raise ScenarioError(str(exc).removeprefix("command line ")) from None
    check_motor_values(motor, base.source)
    _check_model_error(errors, base.source)
    if motor:
        scenario = replace(scenario, drivetrain=motor_variant(scenario.drivetrain, motor))
    return scenario, errors


def _without_origin(message: str, *origins: str) -> str:
    """The message without the origins it starts with (the caller names them itself)."""
    for origin in origins:
        message = message.removeprefix(origin + " ")
    return message


def validate(spec: SweepSpec) -> Scenario:
    """Refuse, before any run, every bad value: the base with [fixed] and every axis at its
    first value (the reference point), then each axis value (each listed value, the ends of a
    range) with the other axes at the reference. Returns the reference point's scenario."""
    base = Base(spec.scenario, spec.fixed, spec.source)
    reference = {axis.key: axis.checked_values()[0] for axis in spec.axes}
    scenario = None
    for i, axis in enumerate(spec.axes, 1):
        for value in axis.checked_values():
            try:
                point, _ = case_scenario(base, tuple({**reference, axis.key: value}.items()))
            except JointsimError as exc:
                raise ScenarioError(f"{spec.source} [[axis]] #{i} ({axis.key} = {value!r}): "
                                    f"{_without_origin(str(exc), spec.source, axis.key)}") from None
            scenario = scenario or point
    return scenario


# ---------------------------------------------------------------- running one case


@dataclass(frozen=True)
class Task:
    """One unit of work for a worker: a case, the engine, and the role of its row ('run', or
    'engine_check': the case on MuJoCo, compared with the exact engine)."""

    base: Base
    case: SweepCase
    engine: str
    role: str = "run"
    bound_after_snug_s: float | None = None
    """If set, the row also holds the physical bound (`bound_Nm`: the causal figure of
    studies/bound.py over 20 ms before snug to this long after it)."""


_ONE_RUN_AT_A_TIME = threading.Lock()
"""MuJoCo's callbacks are process-global: a process runs one case at a time, also on a Dask
worker with several threads."""


def redesign(bench: Bench, name: str, params: Any, factors: Mapping[str, float]) -> None:
    """Give the bench a controller designed with scaled (wrong) plant parameters."""
    context = bench.controller.context
    believed = replace(context, plant=context.plant.scaled(**factors))
    bench.controller = cached_controller(name, params, believed)


def _build(task: Task, engine: str) -> tuple[Scenario, Bench]:
    scenario, errors = case_scenario(task.base, task.case.values)
    scenario = replace(scenario, run=replace(scenario.run, engine=engine))
    bench = build_bench(scenario)
    if errors:
        redesign(bench, scenario.controller, scenario.controller_params, errors)
    return scenario, bench


def _simulated(task: Task, engine: str) -> tuple[dict[str, Any], Any]:
    scenario, bench = _build(task, engine)
    result = run_bench(scenario, bench)
    return result.metrics, result.trace


def _refused(message: str) -> dict[str, Any]:
    return {"status": "refused", "diverged": False, "message": message, "R0_pass": False,
            "R1_pass": False, "R2_pass": False}


def run_task(task: Task) -> dict[str, Any]:
    """Simulate one case and return its row; a case that cannot be built is a row with status
    'refused' (the sweep goes on)."""
    started = time.perf_counter()
    values = dict(task.case.values)
    rid = task.case.run_id
    row: dict[str, Any] = {"run_id": rid if task.role == "run" else f"{rid}-{task.engine}",
                           "role": task.role, "engine": task.engine, **values,
                           **dict(task.case.labels)}
    with _ONE_RUN_AT_A_TIME:
        try:
            metrics, trace = _simulated(task, task.engine)
            if task.bound_after_snug_s is not None:
                row.update(_bound(task))
            if task.role == "engine_check":
                row.update(_engine_difference(task, metrics, trace))
        except JointsimError as exc:
            metrics = _refused(str(exc))
    row.update(metrics)
    row["case_wall_time_s"] = time.perf_counter() - started
    return row


def run_tasks(tasks: Sequence[Task]) -> list[dict[str, Any]]:
    """A batch of tasks (the unit a Dask worker is given)."""
    return [run_task(task) for task in tasks]


def _bound(task: Task) -> dict[str, Any]:
    """The causal physical bound of the case's bench (no noise: the bound is on the motor).
    HiGHS fails on some windows ('Not Set'); then the CLI's window (to the end of the first
    stop) is tried, and if that fails too the row says so and keeps its run."""
    from jointsim.studies.bound import LEAD_S, REPORTED_UNTIL, bench_bound

    scenario, bench = _build(task, "exact")
    ends = (bench.profile.segment("snug slowdown").end_s + task.bound_after_snug_s,
            bench.profile.segment(REPORTED_UNTIL).end_s)
    started = time.perf_counter()
    message = ""
    for end in ends:
        try:
            bound = bench_bound(bench, "causal", LEAD_S, end)
        except JointsimError as exc:
            message = str(exc)
            continue
        return {"bound_Nm": bound.solution.max_error, "bound_window_end_s": end,
                "bound_wall_time_s": time.perf_counter() - started}
    return {"bound_Nm": None, "bound_message": message,
            "bound_wall_time_s": time.perf_counter() - started}


COMPARED = ("max_torque_error_after_snug_Nm", "max_torque_error_before_snug_Nm",
            "rms_torque_error_after_snug_Nm", "standstill_max_angle_error_deg")
"""Metrics whose difference between the engines an engine check reports."""


def _engine_difference(task: Task, mujoco: dict[str, Any], mujoco_trace: Any
                       ) -> dict[str, Any]:
    """The case on the exact engine too: the largest |T_m| difference over the physics steps
    both traces hold, and each compared metric's difference (MuJoCo minus exact)."""
    exact, exact_trace = _simulated(task, "exact")
    a, b = mujoco_trace.fine["spring_torque_Nm"], exact_trace.fine["spring_torque_Nm"]
    n = min(a.size, b.size)
    out = {"of_run": task.case.run_id,
           "spring_torque_difference_Nm": float(np.max(np.abs(a[:n] - b[:n]))) if n else None,
           "verdicts_agree": all(mujoco[k] == exact[k] for k in ("R0_pass", "R1_pass",
                                                                 "R2_pass"))}
    for key in COMPARED:
        out[f"difference_{key}"] = float(mujoco[key] - exact[key])
    return out


# ---------------------------------------------------------------- executors


class LocalExecutor:
    """This machine's long-lived worker pool (io/workers.py)."""

    def __init__(self, workers: int):
        from jointsim.io.workers import WorkerPool

        self.pool = WorkerPool(workers)
        self.description = f"{self.pool.n} local worker process{'es' if self.pool.n > 1 else ''}"

    def __enter__(self) -> LocalExecutor:
        self.pool.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.pool.__exit__(*exc)

    def run(self, tasks: Sequence[Task]) -> Iterator[dict[str, Any]]:
        for _, row in self.pool.imap_unordered(run_task, [(t,) for t in tasks]):
            yield row


class DaskExecutor:
    """A Dask distributed cluster: tasks go in batches, rows come back as batches finish.
    Each Dask worker imports jointsim and builds its own models and compiled callbacks."""

    def __init__(self, address: str):
        try:
            from dask.distributed import Client
        except ImportError:
            raise ScenarioError("--scheduler needs Dask: pip install 'jointsim[cluster]' "
                                "(dask[distributed])") from None
        try:
            self.client = Client(address, timeout="10s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise ScenarioError(f"--scheduler {address}: cannot connect: {exc}") from None
        self.threads = max(1, sum(self.client.nthreads().values()))
        self.description = f"the Dask cluster at {address} ({self.threads} threads)"

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.client.close()

    def run(self, tasks: Sequence[Task]) -> Iterator[dict[str, Any]]:
        from dask.distributed import as_completed

        size = max(1, min(16, len(tasks) // (4 * self.threads)))
        batches = [list(tasks[i:i + size]) for i in range(0, len(tasks), size)]
        futures = self.client.map(run_tasks, batches, pure=False)
        try:
            for future in as_completed(futures):
                try:
                    rows = future.result()
                except Exception as exc:  # noqa: BLE001 - e.g. jointsim missing on a worker
                    raise WorkerError(f"a task failed on the Dask cluster: "
                                      f"{type(exc).__name__}: {exc}") from None
                yield from rows
        finally:
            self.client.cancel(futures)


# ---------------------------------------------------------------- progress and summary


@dataclass
class Progress:
    """A progress line on stderr: runs done / total, rate, ETA (redrawn in place on a
    terminal, a line every few seconds otherwise)."""

    total: int
    done: int = 0
    started: float = field(default_factory=time.perf_counter)
    shown: float = 0.0
    new: int = 0
    stream: Any = field(default_factory=lambda: sys.stderr)

    def step(self) -> None:
        self.done += 1
        self.new += 1
        now = time.perf_counter()
        tty = getattr(self.stream, "isatty", lambda: False)()
        if self.done == self.total or now - self.shown >= (0.2 if tty else 5.0):
            self.shown = now
            self.stream.write(("\r" if tty else "") + self.line(now) + ("" if tty else "\n"))
            self.stream.flush()

    def line(self, now: float) -> str:
        elapsed = now - self.started
        rate = self.new / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else math.inf
        eta = f"{left:.0f} s" if math.isfinite(left) else "-"
        return (f"  [{self.done}/{self.total}] {rate * 60:.0f} runs/min, ETA {eta}, "
                f"elapsed {elapsed:.0f} s")

    def close(self) -> None:
        if getattr(self.stream, "isatty", lambda: False)():
            self.stream.write("\n")


def _badness(row: Mapping[str, Any]) -> float:
    if row.get("status") != "completed":
        return math.inf
    value = row.get("max_torque_error_after_snug_Nm")
    return math.inf if value is None or not math.isfinite(value) else value


def summarise(rows: Sequence[Mapping[str, Any]], keys: Sequence[str]) -> dict[str, Any]:
    """Pass fractions, counts of unfinished runs, the worst runs and the engine check."""
    runs = [r for r in rows if r["role"] == "run"]
    checks = [r for r in rows if r["role"] == "engine_check" and r.get("status") == "completed"]
    completed = [r for r in runs if r.get("status") == "completed"]
    n = len(runs)
    summary: dict[str, Any] = {
        "runs": n, "completed": len(completed),
        "not_completed": {s: sum(r.get("status") == s for r in runs)
                          for s in sorted({r.get("status") for r in runs} - {"completed"})},
        "first_message": {s: next(r.get("message") for r in runs if r.get("status") == s)
                          for s in sorted({r.get("status") for r in runs} - {"completed"})},
        **{f"{req}_pass_fraction": (sum(bool(r.get(f"{req}_pass")) for r in runs) / n
                                    if n else math.nan) for req in ("R0", "R1", "R2")},
        "worst": [{"run_id": r["run_id"], **{k: r.get(k) for k in keys},
                   "status": r.get("status"),
                   "max_torque_error_after_snug_Nm": r.get("max_torque_error_after_snug_Nm")}
                  for r in sorted(runs, key=_badness, reverse=True)[:WORST_SHOWN]],
    }
    if checks:
        summary["engine_check"] = {
            "cases": len(checks),
            "max_spring_torque_difference_Nm": max(
                (r["spring_torque_difference_Nm"] or 0.0) for r in checks),
            "max_metric_difference_Nm": max(
                abs(r[f"difference_{k}"] or 0.0) for r in checks for k in COMPARED[:3]),
            "verdict_disagreements": sum(not r["verdicts_agree"] for r in checks)}
    return summary


def _shown(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def summary_table(summary: Mapping[str, Any], keys: Sequence[str], limit_Nm: float) -> str:
    unfinished = ", ".join(f"{v} {k}" for k, v in summary["not_completed"].items() if v)
    lines = [f"{summary['runs']} runs, {summary['completed']} completed"
             f"{' (' + unfinished + ')' if unfinished else ''}; passing: "
             + ", ".join(f"{req} {100 * summary[f'{req}_pass_fraction']:.1f} %"
                         for req in ("R0", "R1", "R2")) + f" (R1 limit {limit_Nm:.2f} Nm)",
             *(f"  {status}, e.g.: {message}"
               for status, message in summary["first_message"].items()),
             "worst runs (max |T_m - T_ideal| after snug):"]
    head = "  " + "".join(f"{k:>26}" for k in keys) + f"{'max err Nm':>12}  run id"
    lines.append(head)
    for w in summary["worst"]:
        error = w["max_torque_error_after_snug_Nm"]
        shown = w["status"] if w["status"] != "completed" else f"{error:.4f}"
        lines.append("  " + "".join(f"{_shown(w[k]):>26}" for k in keys)
                     + f"{shown:>12}  {w['run_id']}")
    check = summary.get("engine_check")
    if check:
        lines.append(f"engine check: {check['cases']} cases re-run on MuJoCo; largest "
                     f"|T_m(mujoco) - T_m(exact)| {check['max_spring_torque_difference_Nm']:.2e}"
                     f" Nm, largest metric difference {check['max_metric_difference_Nm']:.2e} "
                     f"Nm, {check['verdict_disagreements']} verdict disagreements")
    return "\n".join(lines)


# ---------------------------------------------------------------- the campaign


def choose_engine(spec: SweepSpec, base: Scenario, cases: Sequence[SweepCase]) -> str:
    """The sweep's engine: `exact` where every drivetrain it runs is linear (jointsim check's
    verdict), else `mujoco`; an explicit `exact` on a nonlinear drivetrain is refused."""
    if spec.engine == "mujoco":
        return "mujoco"
    from jointsim.physics.drivetrain import load_drivetrain
    from jointsim.physics.linearise import linearity

    swept = {str(v) for case in cases for k, v in case.values if k == "model.drivetrain"}
    for path in sorted(swept or {str(base.drivetrain)}):
        verdict = linearity(load_drivetrain(path))
        if not verdict.linear:
            if spec.engine == "exact":
                raise ScenarioError(f"{spec.source} [sweep]: engine = \"exact\" needs a linear "
                                    f"drivetrain; {path} is not: {verdict.reason()}")
            return "mujoco"
    return "exact"


def engine_check_cases(cases: Sequence[SweepCase], n: int, seed: int) -> list[SweepCase]:
    """A seeded sample of n cases (in sweep order)."""
    if n <= 0 or not cases:
        return []
    chosen = np.random.default_rng(seed).choice(len(cases), size=min(n, len(cases)),
                                                replace=False)
    return [cases[i] for i in sorted(int(i) for i in chosen)]


def prepare_folder(out: Path, manifest: Mapping[str, Any], force: bool) -> None:
    """A new folder, or one holding this same sweep (resumed); another sweep's folder is
    refused unless `force`, which removes its results (and only them)."""
    check_creatable(out, "--out")
    path = out / MANIFEST
    if out.is_dir() and any(out.iterdir()):
        if not path.is_file():
            raise OutputError(f"{out}: --out folder is not empty and holds no sweep (no "
                              f"{MANIFEST}); choose an empty or new folder")
        previous = json.loads(path.read_text())
        if previous.get("digest") != manifest["digest"]:
            if not force:
                raise OutputError(f"{out}: holds the results of a different sweep "
                                  f"({previous.get('source')}, digest "
                                  f"{str(previous.get('digest'))[:12]}); use another --out or "
                                  f"--force to discard them")
            for name in (RESULTS, PARQUET, SUMMARY):
                with contextlib.suppress(FileNotFoundError):
                    (out / name).unlink()
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(manifest, indent=2) + "\n")


def row_id(task: Task) -> str:
    """The run id of a task's row (an engine check's carries its engine)."""
    rid = task.case.run_id
    return rid if task.role == "run" else f"{rid}-{task.engine}"


def run_campaign(tasks: Sequence[Task], store: ResultStore, executor: Any,
                 done: dict[str, dict[str, Any]],
                 on_row: Callable[[dict[str, Any], int], None] | None = None
                 ) -> dict[str, dict[str, Any]]:
    """Run the tasks not yet in `done`, storing each row the moment it arrives; `on_row` gets
    each new row and the number of rows done."""
    todo = [t for t in tasks if row_id(t) not in done]
    progress = Progress(len(tasks), done=len(tasks) - len(todo))
    try:
        for row in executor.run(todo):
            store.append(row)
            done[row["run_id"]] = row
            progress.step()
            if on_row is not None:
                on_row(row, progress.done)
    finally:
        progress.close()
    return done


def sweep_tasks(spec: SweepSpec, cases: Sequence[SweepCase], engine: str) -> list[Task]:
    base = Base(spec.scenario, spec.fixed, spec.source)
    tasks = [Task(base, case, engine) for case in cases]
    if engine == "exact":
        tasks += [Task(base, case, "mujoco", "engine_check")
                  for case in engine_check_cases(cases, spec.engine_check, spec.seed)]
    return tasks


def executor_for(args: argparse.Namespace, n_tasks: int) -> Any:
    if args.scheduler:
        return DaskExecutor(args.scheduler)
    from jointsim.io.workers import default_workers

    if args.workers is not None and args.workers < 1:
        raise ScenarioError(f"--workers {args.workers}: must be >= 1")
    return LocalExecutor(min(args.workers or default_workers(), max(1, n_tasks)))


def sweep_digest(spec: SweepSpec, extra: Mapping[str, Any] | None = None) -> str:
    """What a results folder belongs to: the sweep file's meaning (not its comments or layout),
    the base scenario file's text and a command's own options that change results."""
    base_text = Path(spec.scenario or DEFAULT_SCENARIO).read_text(encoding="utf-8")
    return hashlib.sha256(json.dumps({"spec": spec.normalised(), "extra": extra,
                                      "base": base_text}).encode()).hexdigest()


def run_sweep(command: str, spec: SweepSpec, tasks: Sequence[Task], out: Path,
              args: argparse.Namespace, extra: Mapping[str, Any] | None = None
              ) -> list[dict[str, Any]]:
    """Run `tasks` into `out` (new, or resumed when it holds the same sweep:
    `sweep_digest(spec, extra)`) and return every task's row in order."""
    runs = sum(t.role == "run" for t in tasks)
    digest = sweep_digest(spec, extra)
    manifest = {"command": command, "source": str(Path(spec.source).resolve()),
                "digest": digest, "engine": tasks[0].engine, "runs": runs,
                "engine_checks": len(tasks) - runs, "keys": [a.key for a in spec.axes]}
    prepare_folder(out, manifest, args.force)
    store = ResultStore(out / RESULTS)
    done = store.load()
    checks = f", {len(tasks) - runs} re-run on MuJoCo" if len(tasks) > runs else ""
    with executor_for(args, len(tasks)) as executor:
        print(f"jointsim {command}: {runs} runs ({spec.mode}, {len(spec.axes)} keys) on engine "
              f"{tasks[0].engine}{checks}, {executor.description}, into {out}"
              f"{f'; {len(done)} of {len(tasks)} already done' if done else ''}", flush=True)
        try:
            done = run_campaign(tasks, store, executor, done)
        except KeyboardInterrupt:
            print(f"jointsim {command}: interrupted; {len(store.load())} of {len(tasks)} runs "
                  f"kept in {store.path} (the same command resumes)", file=sys.stderr,
                  flush=True)
            raise
    return [done[row_id(t)] for t in tasks]


def cmd_sweep(args: argparse.Namespace) -> int:
    spec = parse_sweep(Path(args.sweep))
    base = validate(spec)
    cases = expand(spec)
    tasks = sweep_tasks(spec, cases, choose_engine(spec, base, cases))
    out = args.out or Path("runs") / f"sweep-{Path(args.sweep).stem}"
    rows = run_sweep("sweep", spec, tasks, out, args)
    keys = [a.key for a in spec.axes]
    store = ResultStore(out / RESULTS)
    summary = summarise(rows, keys)
    (out / SUMMARY).write_text(json.dumps(json_tree(summary), indent=2) + "\n")
    parquet = write_parquet(rows, out / PARQUET)
    print(summary_table(summary, keys, 0.01 * base.joint.final_target_Nm))
    written = [store.path, out / SUMMARY] + ([parquet] if parquet else [])
    print(f"  wrote {', '.join(str(p) for p in written)}")
    return EXIT_OK
