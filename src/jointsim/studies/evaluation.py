"""The design study's evaluation: every controller under nominal, model-error and noise conditions,
and the motor's torque-step check.

Conditions (each case is one full run of the scenario):
- nominal: the controller designed with the plant's own parameters, sensor noise off;
- model_error: designed with J_m, R, L, k_m each off by +-10 % (the 16 corners), the scenario's
  sensors (default: noise on) and seed;
- noise: exact design, sensor noise on at the scenario's levels, n seeds from the first (0 by
  default; `--first-seed`, so that a design is checked on seeds its search never saw).
A diverged run is a result (row with diverged = true), never a crash.

`jointsim evaluate` runs the cases in a pool of long-lived worker processes (io/workers.py; one per
processor by default; MuJoCo's callbacks are process-global, so each worker builds its own
model). The matrix is a sweep (studies/sweep.py: each case is a set of key values, the
model-error corners `model_error.*` factors of the design): every finished run is appended at
once to `rows.jsonl` in the output folder; given the same folder again, finished cases are
skipped. Then `evaluate.csv`, `evaluate.json` and the
results table are written.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from jointsim.controllers import CONTROLLERS, build_controller
from jointsim.engines.simulation import Bench
from jointsim.errors import EXIT_FAILED, EXIT_OK, OutputError, ScenarioError
from jointsim.io.results import ResultStore
from jointsim.io.runs import check_creatable, simulate_on_engine
from jointsim.io.scenario import (
    Scenario,
    build_bench,
    load_scenario,
    resolved_toml,
    shortcut_overrides,
    with_choices,
)
from jointsim.joints.laws import CONSTANT
from jointsim.results.metrics import (
    PASS_RATE_CONFIDENCE,
    R0_FRACTION,
    R1_FRACTION,
    R2_LIMIT_DEG,
    pass_rate_lower_bound,
    worst_error_from_snug_ms,
)
from jointsim.storage import json_safe
from jointsim.studies import sweep
from jointsim.studies.sweep import (
    Base,
    LocalExecutor,
    SweepCase,
    Task,
    row_id,
    run_campaign,
    run_task,
)
from jointsim.tools.profile import SpeedProfile

CONDITIONS = ("nominal", "model_error", "noise")
ERROR_PARAMETERS = (("rotor_inertia_kgm2", "J_m"), ("resistance_ohm", "R"),
                    ("inductance_H", "L"), ("torque_constant_Nm_per_A", "k_m"))
MODEL_ERROR = 0.10
CORNERS = tuple(itertools.product((-1, 1), repeat=len(ERROR_PARAMETERS)))
ROW_KEYS = ("controller", "joint", "rate_hz", "delay_samples", "condition", "case", "diverged")
ROWS = "rows.jsonl"
"""The evaluation's results file (a sweep's results.jsonl)."""


@dataclass(frozen=True)
class Case:
    """One run of the evaluation matrix."""

    controller: str
    joint: str
    rate_hz: float
    delay_samples: int
    condition: str
    case: str

    @property
    def key(self) -> str:
        return (f"{self.controller}|{self.joint}|{self.rate_hz:g}|{self.delay_samples}|"
                f"{self.condition}|{self.case}")


def corner_label(signs: Sequence[int]) -> str:
    """e.g. 'J_m+10% R-10% L+10% k_m-10%'."""
    pct = round(100 * MODEL_ERROR)
    return " ".join(f"{short}{'+' if s > 0 else '-'}{pct}%"
                    for (_, short), s in zip(ERROR_PARAMETERS, signs, strict=True))


def corner_factors(label: str) -> dict[str, float]:
    """The DrivetrainParameters.scaled factors of a corner label."""
    factors = {}
    for (name, short), part in zip(ERROR_PARAMETERS, label.split(), strict=True):
        sign = 1.0 if part[len(short)] == "+" else -1.0
        factors[name] = 1.0 + sign * MODEL_ERROR
    return factors


def build_matrix(controllers: Sequence[str], joints: Sequence[str], rates: Sequence[float],
                 delays: Sequence[int], conditions: Sequence[str], n_corners: int,
                 n_seeds: int, first_seed: int = 0) -> list[Case]:
    """Every case, in table order; the noise condition's seeds are first_seed onwards."""
    cases = []
    for name, joint, rate, delay in itertools.product(controllers, joints, rates, delays):
        for condition in conditions:
            if condition == "nominal":
                labels = ["exact model, no noise"]
            elif condition == "model_error":
                labels = [corner_label(c) for c in CORNERS[:n_corners]]
            else:
                labels = [f"seed {s}" for s in range(first_seed, first_seed + n_seeds)]
            cases += [Case(name, joint, rate, delay, condition, label) for label in labels]
    return cases


def case_values(case: Case) -> tuple[tuple[str, Any], ...]:
    """The case as sweep key values: controller, joint, timing, and per condition the sensor
    noise and seed or the model-error factors of the design."""
    values = [("controller.name", case.controller), ("joint.name", case.joint),
              ("run.control_rate_Hz", case.rate_hz), ("run.delay_samples", case.delay_samples)]
    if case.condition == "nominal":
        values.append(("sensors.noise", False))
    elif case.condition == "noise":
        values += [("sensors.noise", True), ("run.seed", int(case.case.split()[-1]))]
    else:
        values += [(f"model_error.{name}", factor)
                   for name, factor in corner_factors(case.case).items()]
    return tuple(values)


def sweep_case(case: Case) -> SweepCase:
    """The case as a sweep case, labelled with its matrix fields and key."""
    return SweepCase(case_values(case), labels=(*asdict(case).items(), ("key", case.key)))


def evaluation_base(scenario: str | Path | None, overrides: Sequence[str]) -> Base:
    """The sweep base of an evaluation: the scenario file and the command line's --set."""
    return Base(None if scenario is None else Path(scenario), (), "evaluate",
                tuple(overrides))


def case_scenario(base: Base, case: Case) -> Scenario:
    """The scenario a case runs (its model-error factors apply to the design only)."""
    return sweep.case_scenario(base, case_values(case))[0]


def _evaluation_row(row: dict[str, Any]) -> dict[str, Any]:
    """A sweep row as an evaluation row: the case fields, the engine and the metrics."""
    return {k: v for k, v in row.items()
            if "." not in k and k not in ("run_id", "role", "case_wall_time_s")}


def run_case(base: Base, case: Case, engine: str = "mujoco") -> dict[str, Any]:
    """Simulate one case and return its row (the case fields, the engine that ran it and the
    metrics.json keys)."""
    return _evaluation_row(run_task(Task(base, sweep_case(case), engine)))


def _from_json(value: Any) -> Any:
    return float("nan") if value is None else value


def _check_configuration(out_dir: Path, configuration: dict[str, Any]) -> None:
    """Refuse to mix rows of a different evaluation into an existing folder."""
    path = out_dir / "configuration.json"
    if path.exists():
        previous = json.loads(path.read_text())
        if previous != configuration:
            raise ScenarioError(f"{out_dir}: holds an evaluation of a different scenario or "
                                f"options (see {path}); use another --out folder")
    else:
        path.write_text(json.dumps(configuration, indent=2) + "\n")


def run_matrix(base: Base, cases: Sequence[Case], out_dir: Path, executor: Any, engine: str,
               progress: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """Run every case not yet in out_dir/rows.jsonl (a sweep, `sweep.run_campaign`) and return
    all rows in `cases` order. Each row is stored the moment it arrives, so an interruption
    keeps every finished run."""
    out_dir.mkdir(parents=True, exist_ok=True)
    store = ResultStore(out_dir / ROWS)
    tasks = [Task(base, sweep_case(case), engine) for case in cases]
    done = store.load()
    finished = sum(row_id(t) in done for t in tasks)
    if finished:
        progress(f"  {finished} of {len(cases)} cases already in {store.path}")

    def report(row: dict[str, Any], count: int) -> None:
        progress(f"  [{count}/{len(cases)}] {row['key']}: {_outcome(row)}")

    done = run_campaign(tasks, store, executor, done, report)
    return [{k: _from_json(v) for k, v in _evaluation_row(done[row_id(t)]).items()}
            for t in tasks]


def _outcome(row: dict[str, Any]) -> str:
    if row["status"] != "completed":
        return row["status"]
    return f"max error {row['max_torque_error_after_snug_Nm']:.3f} Nm"


def write_results(rows: Sequence[dict[str, Any]], summary: Sequence[dict[str, Any]],
                  steps: Sequence[dict[str, Any]], out_dir: Path) -> list[Path]:
    """evaluate.csv (one row per run) and evaluate.json (rows, worst cases, torque steps)."""
    # Rows differ in their controller's own keys (an lqg's motor fit): every key, in order.
    extra = dict.fromkeys(k for row in rows for k in row if k not in ROW_KEYS and k != "key")
    keys = list(ROW_KEYS) + list(extra)
    csv_path, json_path = out_dir / "evaluate.csv", out_dir / "evaluate.json"
    with open(csv_path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(keys)
        for row in rows:
            writer.writerow([_csv_value(row.get(k, "")) for k in keys])
    clean = [{k: json_safe(row[k]) for k in keys if k in row} for row in rows]
    document = {"rows": clean,
                "worst": [{k: json_safe(v) for k, v in s.items()} for s in summary],
                "torque_step": [{k: json_safe(v) for k, v in s.items()} for s in steps]}
    json_path.write_text(json.dumps(document, indent=2) + "\n")
    return [csv_path, json_path]


def _csv_value(value: Any) -> str:
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _badness(row: dict[str, Any]) -> float:
    """Order of worseness: diverged/failed first, then the max error after snug."""
    if row["status"] != "completed":
        return math.inf
    value = row["max_torque_error_after_snug_Nm"]
    return math.inf if not math.isfinite(value) else value


def _largest(rows: Sequence[dict[str, Any]], key: str) -> float:
    """The largest finite value of `key` over the rows (NaN if none has one)."""
    values = [r.get(key) for r in rows]
    finite = [v for v in values if isinstance(v, float | int) and math.isfinite(v)]
    return max(finite) if finite else math.nan


def worst_cases(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (controller, joint, rate, delay, condition): the worst run, with counts, the
    group's largest error before snug (R0: the worst run is chosen by the error after snug)
    and, for noise seeds, the pass rates they support (`metrics.pass_rate_lower_bound`)."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for row in rows:
        key = tuple(row[k] for k in ROW_KEYS[:5])
        groups.setdefault(key, []).append(row)
    summary = []
    for key, members in groups.items():
        worst = max(members, key=_badness)
        entry = {**dict(zip(ROW_KEYS[:5], key, strict=True)), "runs": len(members),
                 "diverged_runs": sum(bool(r["diverged"]) for r in members),
                 "R0_passes": sum(bool(r.get("R0_pass")) for r in members),
                 "max_error_before_snug_Nm": _largest(members, "max_torque_error_before_snug_Nm"),
                 "R1_passes": sum(bool(r["R1_pass"]) for r in members),
                 "R2_passes": sum(bool(r["R2_pass"]) for r in members),
                 **{k: worst[k] for k in worst if k not in ROW_KEYS[:5] and k != "key"}}
        if entry["condition"] == "noise":  # seeds sample the noise; corners sample nothing
            for req in ("R0", "R1"):
                entry[f"{req}_pass_rate_lower_bound"] = pass_rate_lower_bound(
                    entry[f"{req}_passes"], entry["runs"])
        summary.append(entry)
    return summary


def _fmt(value: float, spec: str) -> str:
    """format(value, spec), or a right-aligned '-' of the same width for a missing value."""
    if not isinstance(value, float | int) or not math.isfinite(value):
        return "-".rjust(int(spec.split(".")[0]))
    return format(value, spec)


def _where(row: dict[str, Any]) -> str:
    """Where the worst case's error after snug peaks, as ' at +x.xx ms' from snug ('' if
    unknown)."""
    ms = worst_error_from_snug_ms(row, "after")
    return f" at {ms:+.2f} ms" if math.isfinite(ms) else ""


def _group_columns(s: dict[str, Any]) -> str:
    """The group's controller, joint, rate (kHz) and delay, as the tables' first columns."""
    return (f"{s['controller']:<11}{s['joint']:<6}{s['rate_hz'] / 1e3:>5g}"
            f"{s['delay_samples']:>4}")


def results_table(summary: Sequence[dict[str, Any]], final_target_Nm: float) -> str:
    """The terminal table: the worst case of each group, like a results chapter."""
    head = (f"{'controller':<11}{'joint':<6}{'kHz':>5}{'dly':>4} {'condition':<12}{'runs':>5}"
            f"{'err<snug':>9}{'max err':>9}{'% T_f':>7}{'rms':>7}{'stand':>7}{'peak V':>8}"
            f"{'sat %':>7}{'peak A':>8}{'R0':>6}{'R1':>6}{'R2':>6}{'div':>5}  worst case")
    lines = [f"Worst case per group; err<snug: the group's largest error before snug (R0 limit "
             f"{R0_FRACTION * final_target_Nm:.2f} Nm), the other errors after snug in Nm "
             f"(R1 limit {R1_FRACTION * final_target_Nm:.2f} Nm), standstill in deg (R2 limit "
             f"{R2_LIMIT_DEG:g} deg); R0/R1/R2 = runs passing / runs; the worst case's error after "
             f"snug peaks 'at' this long after snug.", head, "-" * len(head)]
    for s in summary:
        n = s["runs"]
        lines.append(
            f"{_group_columns(s)} {s['condition']:<12}{n:>5}"
            f"{_fmt(s['max_error_before_snug_Nm'], '9.3f')}"
            f"{_fmt(s['max_torque_error_after_snug_Nm'], '9.3f')}"
            f"{_fmt(s['max_torque_error_pct'], '7.2f')}"
            f"{_fmt(s['rms_torque_error_after_snug_Nm'], '7.3f')}"
            f"{_fmt(s['standstill_max_angle_error_deg'], '7.3f')}"
            f"{_fmt(s['peak_voltage_V'], '8.1f')}"
            f"{_fmt(100 * s['voltage_saturation_fraction'], '7.2f')}"
            f"{_fmt(s['peak_current_A'], '8.1f')}"
            f"{s['R0_passes']:>4}/{n:<1}{s['R1_passes']:>4}/{n:<1}{s['R2_passes']:>4}/{n:<1}"
            f"{s['diverged_runs']:>5}"
            f"  {s['case']}{'' if s['status'] == 'completed' else ' (' + s['status'] + ')'}"
            f"{_where(s)}")
    return "\n".join(lines)


def noise_confidence(summary: Sequence[dict[str, Any]]) -> str:
    """For each noise group, the share of tightenings meeting R0 and R1 that its seeds
    support (`metrics.pass_rate_lower_bound`); '' without a noise group."""
    lines = [f"{_group_columns(s)}  R0 >= {100 * s['R0_pass_rate_lower_bound']:.1f} %, R1 >= "
             f"{100 * s['R1_pass_rate_lower_bound']:.1f} % ({s['R0_passes']} and "
             f"{s['R1_passes']} of {s['runs']} seeds)"
             for s in summary if s["condition"] == "noise"]
    if not lines:
        return ""
    return "\n".join([f"Noise seeds: the share of tightenings meeting R0 and R1 that the seeds "
                      f"support at {100 * PASS_RATE_CONFIDENCE:g} % confidence (one-sided "
                      f"Clopper-Pearson; 5 seeds that all pass say >= "
                      f"{100 * pass_rate_lower_bound(5, 5):.1f} %)", *lines])


def ranking(summary: Sequence[dict[str, Any]]) -> str:
    """Controllers ordered by their worst max error over every group evaluated."""
    worst: dict[str, float] = {}
    for s in summary:
        worst[s["controller"]] = max(worst.get(s["controller"], 0.0), _badness(s))
    order = sorted(worst, key=lambda name: worst[name])
    parts = [f"{i}. {name} ({'diverged' if math.isinf(worst[name]) else f'{worst[name]:.3f} Nm'})"
             for i, name in enumerate(order, 1)]
    return "Ranking by worst max error after snug over all groups: " + ", ".join(parts)


# ---------------------------------------------------------------- torque-step check


@dataclass(frozen=True)
class ConstantLaw:
    """A joint law giving the same torque at every angle: with the tool held still, the
    reference torque is then whatever the torque schedule makes it."""

    torque_Nm: float
    snug_angle_rad: float = 0.0

    def torque(self, theta_rad: Any) -> np.ndarray:
        return np.full(np.shape(theta_rad), self.torque_Nm, dtype=float)

    def slope(self, theta_rad: Any) -> np.ndarray:
        return np.zeros(np.shape(theta_rad))

    def angle_at_torque(self, torque_Nm: float) -> float:
        raise ValueError("a constant-torque law reaches no target angle")

    def compiled_form(self) -> np.ndarray:
        return np.array([CONSTANT, self.torque_Nm, 0.0, self.snug_angle_rad])


@dataclass(frozen=True)
class StepSettings:
    """The torque-step check: tool held still, reference stepped from -> to at step_time_s."""

    from_Nm: float = 0.0
    to_Nm: float = 50.0
    step_time_s: float = 0.005
    duration_s: float = 0.05
    band: float = 0.02


class _Step:
    """The time-stepped reference torque (picklable, unlike a lambda)."""

    def __init__(self, settings: StepSettings):
        self.settings = settings

    def __call__(self, time_s: float) -> float:
        s = self.settings
        return s.to_Nm - s.from_Nm if time_s >= s.step_time_s else 0.0

    def compiled_form(self) -> np.ndarray:
        """[1 (a step), step time s, step size Nm] (see `controllers.design.scheduled_torque`)."""
        s = self.settings
        return np.array([1.0, s.step_time_s, s.to_Nm - s.from_Nm])


def step_response(time_s: np.ndarray, torque_Nm: np.ndarray, settings: StepSettings
                  ) -> dict[str, float]:
    """Rise time (10-90 %), settling time into the +-band around the target, overshoot (% of
    the step) and the final error, all measured from the step instant."""
    s = settings
    size = s.to_Nm - s.from_Nm
    after = time_s >= s.step_time_s
    t, y = time_s[after] - s.step_time_s, (torque_Nm[after] - s.from_Nm) / size
    def first_crossing(level: float) -> float:
        above = np.nonzero(y >= level)[0]
        return float(t[above[0]]) if above.size else math.nan
    outside = np.nonzero(np.abs(y - 1.0) > s.band)[0]
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == y.size - 1:
        settling = math.nan
    else:
        settling = float(t[outside[-1] + 1])
    return {"rise_time_s": first_crossing(0.9) - first_crossing(0.1),
            "settling_time_s": settling,
            "overshoot_pct": float(max(0.0, 100.0 * (y.max() - 1.0))),
            "final_error_Nm": float(torque_Nm[-1] - s.to_Nm)}


def torque_step_bench(scenario: Scenario, settings: StepSettings) -> Bench:
    """The scenario's drivetrain, controller, sensors and timing with the tool held still and
    the reference torque stepped. The scenario's tool, whatever it is, becomes the held speed
    source: a nutrunner's reaction never comes into it, so every engine can run the step."""
    held = replace(scenario, tool=replace(scenario.tool, kind="profile", program=None,
                                          model=None))
    bench = build_bench(held)
    law = ConstantLaw(settings.from_Nm)
    context = replace(bench.controller.context, law=law, torque_schedule=_Step(settings))
    bench.controller = build_controller(scenario.controller, scenario.controller_params, context)
    bench.law = law
    bench.profile = SpeedProfile([("hold", settings.duration_s, 0.0, 0.0)])
    size = abs(settings.to_Nm - settings.from_Nm)
    bench.run = replace(bench.run, divergence_error_Nm=max(bench.run.divergence_error_Nm,
                                                           2.0 * size))
    return bench


def run_torque_step(scenario: Scenario, settings: StepSettings) -> dict[str, Any]:
    """Simulate the torque step; the row holds the step metrics and the run's status."""
    bench = torque_step_bench(scenario, settings)
    trace = simulate_on_engine(bench)
    result = {"controller": scenario.controller, "rate_hz": scenario.run.control_rate_Hz,
              "delay_samples": scenario.run.delay_samples, "status": trace.status,
              "diverged": trace.status == "diverged", "from_Nm": settings.from_Nm,
              "to_Nm": settings.to_Nm}
    result.update(step_response(trace.fine["time_s"], trace.fine["spring_torque_Nm"], settings))
    result["peak_voltage_V"] = float(np.abs(trace.fine["voltage_V"]).max())
    return result


def step_table(steps: Sequence[dict[str, Any]]) -> str:
    head = (f"{'controller':<11}{'kHz':>5}{'dly':>4}{'rise ms':>9}{'settle ms':>11}"
            f"{'overshoot %':>13}{'final err Nm':>14}{'peak V':>8}  status")
    lines = [f"Torque step {steps[0]['from_Nm']:g} -> {steps[0]['to_Nm']:g} Nm, tool held "
             f"still (settling: 2 % band)", head, "-" * len(head)]
    for s in steps:
        lines.append(f"{s['controller']:<11}{s['rate_hz'] / 1e3:>5g}{s['delay_samples']:>4}"
                     f"{_fmt(1e3 * s['rise_time_s'], '9.3f')}"
                     f"{_fmt(1e3 * s['settling_time_s'], '11.3f')}"
                     f"{_fmt(s['overshoot_pct'], '13.2f')}{_fmt(s['final_error_Nm'], '14.4f')}"
                     f"{_fmt(s['peak_voltage_V'], '8.1f')}  {s['status']}")
    return "\n".join(lines)


def _step_case(base: Scenario, name: str, rate: float, delay: int,
               settings: StepSettings) -> dict[str, Any]:
    scenario = with_choices(base, controller=name)
    scenario = replace(scenario, run=replace(scenario.run, control_rate_Hz=rate,
                                             delay_samples=delay))
    return run_torque_step(scenario, settings)


# ---------------------------------------------------------------- command line


def parse_rate(text: str, option: str = "--rates") -> float:
    """A control rate given on the command line (Hz; "20k" is 20000)."""
    text = text.strip().lower()
    scale = 1e3 if text.endswith("k") else 1.0
    try:
        value = float(text.rstrip("k")) * scale
    except ValueError:
        raise ScenarioError(f"{option}: {text!r} is not a rate (e.g. 20k or 20000)") from None
    if not (math.isfinite(value) and value > 0):
        raise ScenarioError(f"{option}: {text!r} must be a finite rate > 0 Hz")
    return value


def parse_rates(text: str, option: str = "--rates") -> list[float]:
    """A comma-separated list of control rates (Hz; `parse_rate`)."""
    return [parse_rate(r, option) for r in text.split(",") if r.strip()]


def parse_delays(text: str, option: str = "--delays") -> list[int]:
    """A comma-separated list of computation delays, in samples: each 0 or 1."""
    delays = [d.strip() for d in text.split(",") if d.strip()]
    if not delays or any(d not in ("0", "1") for d in delays):
        raise ScenarioError(f"{option} {text}: each delay must be 0 or 1 (samples)")
    return [int(d) for d in delays]


def _names(text: str, allowed: Sequence[str], option: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in allowed]
    if bad or not names:
        raise ScenarioError(f"{option}: {bad[0] if bad else text!r} is not allowed; choose "
                            f"from {', '.join(allowed)}")
    return names


STEP_TORQUE_LIMIT_NM = 1000.0
"""|--from|, |--to| of the torque step: far beyond any bench, and keeps nan/inf out (Nm)."""


def _step_settings(from_Nm: float, to_Nm: float, duration_s: float) -> StepSettings:
    for option, value in (("--from", from_Nm), ("--to", to_Nm)):
        if not (math.isfinite(value) and abs(value) <= STEP_TORQUE_LIMIT_NM):
            raise ScenarioError(f"torque-step: {option} {value:g} Nm must be a number in "
                                f"[-{STEP_TORQUE_LIMIT_NM:g}, {STEP_TORQUE_LIMIT_NM:g}] Nm")
    if from_Nm == to_Nm:
        raise ScenarioError("torque-step: --from and --to must differ")
    if not 0.01 <= duration_s <= 10.0:
        raise ScenarioError(f"torque-step: --duration {duration_s:g} s must be in [0.01, 10] s")
    return StepSettings(from_Nm=from_Nm, to_Nm=to_Nm, duration_s=duration_s)


def cmd_torque_step(args: argparse.Namespace) -> int:
    settings = _step_settings(args.from_Nm, args.to_Nm, args.duration)
    scenario = load_scenario(args.scenario,
                             shortcut_overrides(controller=args.controller) + args.overrides)
    result = run_torque_step(scenario, settings)
    print(step_table([result]))
    return EXIT_OK if result["status"] == "completed" else EXIT_FAILED


def check_evaluation_folder(out: Path) -> None:
    """Refuse, before any run, an --out that is a file, cannot be created, or is a non-empty
    folder that holds no evaluation (rows would be mixed into someone else's files)."""
    check_creatable(out, "--out")
    if out.is_dir() and any(out.iterdir()) and not (out / "configuration.json").is_file():
        raise OutputError(f"{out}: folder is not empty and holds no evaluation "
                          f"(no configuration.json); choose an empty or new --out folder")


def _matrix_options(args: argparse.Namespace, base: Scenario) -> list[Any]:
    """[controllers, joints, rates, delays, conditions, corners, seeds, first seed],
    validated."""
    controllers = _names(args.controllers, list(CONTROLLERS), "--controllers")
    joints = _names(args.joints, ("hard", "soft", "stiffest", "custom"), "--joints")
    conditions = _names(args.conditions, CONDITIONS, "--conditions")
    rates = parse_rates(args.rates)
    delays = [base.run.delay_samples] if args.delays is None else parse_delays(args.delays)
    if not 0 <= args.corners <= len(CORNERS) or args.seeds < 0 or args.first_seed < 0 or \
            (args.workers is not None and args.workers < 1):
        raise ScenarioError(f"--corners must be in [0, {len(CORNERS)}], --seeds >= 0, "
                            f"--first-seed >= 0, --workers >= 1")
    return [controllers, joints, rates, delays, conditions, args.corners, args.seeds,
            args.first_seed]


def _recorded_options(options: list[Any], torque_step: bool) -> list[Any]:
    """The options configuration.json records; the first seed only where it is not 0, as
    folders written before --first-seed existed recorded none and must still resume."""
    *matrix, first_seed = options
    return matrix + [torque_step] + ([first_seed] if first_seed else [])


def cmd_evaluate(args: argparse.Namespace) -> int:
    from jointsim.io.workers import default_workers

    base = load_scenario(args.scenario, args.overrides)
    sweep_base = evaluation_base(args.scenario, args.overrides)
    options = _matrix_options(args, base)
    controllers, _, rates, delays = options[:4]
    cases = build_matrix(*options)
    if not cases:
        raise ScenarioError("evaluate: the options leave no case to run")
    for case in cases[:: max(1, len(cases) // len(controllers))]:
        case_scenario(sweep_base, case)  # refuse a bad combination before starting the pool
    out: Path = args.out
    check_evaluation_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    _check_configuration(out, {"scenario": resolved_toml(base), "cases": len(cases),
                               "options": _recorded_options(options, args.torque_step)})
    workers = min(args.workers or default_workers(), len(cases))
    print(f"jointsim evaluate: {len(cases)} runs into {out} on {workers} worker process"
          f"{'es' if workers > 1 else ''}, engine {base.run.engine}", flush=True)
    settings = StepSettings()
    step_args = [(base, name, rate, delay, settings)
                 for name, rate, delay in itertools.product(controllers, rates, delays)]
    try:
        with LocalExecutor(workers) as executor:
            rows = run_matrix(sweep_base, cases, out, executor, base.run.engine)
            steps = [] if not args.torque_step else \
                [step for _, step in sorted(executor.pool.imap_unordered(_step_case,
                                                                         step_args))]
    except KeyboardInterrupt:  # the workers are already gone (the pool ends them on exit)
        kept = len(ResultStore(out / ROWS).load())
        print(f"jointsim evaluate: interrupted; {kept} of {len(cases)} runs kept in "
              f"{out / 'rows.jsonl'} (the same command resumes)", flush=True)
        raise
    summary = worst_cases(rows)
    paths = write_results(rows, summary, steps, out)
    print(results_table(summary, base.joint.final_target_Nm))
    if confidence := noise_confidence(summary):
        print(confidence)
    print(ranking(summary))
    if steps:
        print(step_table(steps))
    print(f"  wrote {', '.join(str(p) for p in paths)}")
    return EXIT_OK
