"""`jointsim design DRIVETRAIN.xml`: lqg (or preview) designed for a drivetrain, joint and timing.

What `scripts/tune_controllers.py` did by hand for the default bench, automatically for any: the
LQ weights, the estimator's tool and disturbance models, the kink smoothing, the tool-jump
detector's threshold and precision, the braking anticipation's size where the start has one,
and preview's horizon (`SEARCHED`; `--controller preview`
designs preview, lqg with the LQ tracker's look along the law) are chosen to minimise the worst
max torque error, max(R0, R1) in Nm (`--objective r1`: R1's alone, the study's requirement,
where R0's stricter limit before snug would make the search give up R1), over a set of cases:
- tool profiles (`PROFILES`): the scenario's, a faster one (1000/400 rpm) and one where snug
  follows an acceleration (250 -> 400 rpm) instead of the default's slow-down; a profile the
  motor cannot drive at all (`jointsim check`'s quasi-static verdict) is left out, with a note;
- noise: the scenario's sensors, seeds 0..seeds-1, on every profile;
- model error: the controller designed with J_m, R, L, k_m off by +-10 % (the evaluation's
  corners), on the scenario's profile. All 16 are run with the starting weights and the
  `corners` worst are kept in the search; at the end the FINALISTS best candidates are run on
  every case and every corner, and the best of them (or the start, if none beats it) wins;
- the torque step of `jointsim evaluate` (tool held still, 0 -> 50 Nm), a guard: it does not
  enter the figure unless it diverges or fails, and then fails the candidate, so that no
  design diverges anywhere in the evaluation.
- timings (`--rate 20k,10k --delay 1,0`): every case above at each control rate and delay
  listed (the first is the scenario's), for weights that must serve them all.

The search is Nelder-Mead (scipy, derivative-free) in the logarithms of the searched values,
from the scenario's own [controller.<name>] (the defaults unless given), within `evaluations`
designs; each design is one full run per case on the exact engine (`run.engine = "exact"`) when
the drivetrain is linear and the tool is not a nutrunner, otherwise on MuJoCo. A case that
diverges or fails scores FAILED_SCORE_NM or more (more the earlier it stops). The winner is then
run on MuJoCo (the scenario's profile, seed 0) and the physical bound (`studies/bound.py`, with
and without anticipation) is printed beside it.

Output folder: `scenario.toml` (the scenario with the designed [controller.<name>]; `jointsim run
DIR/scenario.toml` runs it), `design.json` (every case's errors for the start and the winner,
the search history, the MuJoCo check, the bounds) and `design.txt` (the printed report).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from jointsim.controllers import CONTROLLERS, build_controller
from jointsim.controllers.lqg import LQGParams
from jointsim.engines.simulation import Bench
from jointsim.errors import EXIT_OK, DesignError, JointsimError, OutputError, ScenarioError
from jointsim.io.runs import check_creatable, run_bench, simulate_on_engine
from jointsim.io.scenario import (
    Scenario,
    build_bench,
    load_scenario,
    resolved_toml,
    run_label,
    shortcut_overrides,
    to_toml,
)
from jointsim.params import to_mapping
from jointsim.physics.sensors import SensorModel
from jointsim.studies.evaluation import (
    CORNERS,
    StepSettings,
    corner_factors,
    corner_label,
    parse_delays,
    parse_rates,
    torque_step_bench,
)

PROFILES: dict[str, tuple[str, ...]] = {
    "scenario": (),
    "fast": ("tool.rundown_speed_rpm=1000.0", "tool.first_speed_rpm=400.0",
             "tool.first_stop_s=0.005"),
    "accelerating": ("tool.rundown_speed_rpm=250.0", "tool.first_speed_rpm=400.0",
                     "tool.first_stop_s=0.005"),
}
"""The tool profiles designed for, as overrides of the scenario's [tool]: the scenario's own, a
fast one (1000/400 rpm) and one where snug follows an acceleration (250 -> 400 rpm); the 400 rpm
first stage stops in 5 ms, so that the stop does not carry the tool past the final target."""

SEARCHED: dict[str, tuple[float, float]] = {
    "weight_torque_Nm": (1e-3, 10.0),
    "weight_integral_Nms": (1e-5, 1.0),
    "weight_voltage_step_V": (1.0, 1e4),
    "tool_jerk_psd": (1e6, 1e13),
    "tool_accel_decay_per_s": (1.0, 1e5),
    "feedforward_accel_decay_per_s": (1.0, 1e5),
    "feedforward_jerk_psd": (1e8, 1e15),
    "voltage_psd": (1e-2, 1e6),
    "disturbance_psd": (1e-2, 1e8),
    "kink_smoothing_rad": (1e-4, 0.1),
    "jump_sigma": (3.0, 30.0),
    "jump_precision_rad_s2": (100.0, 1e4),
    "anticipation_bias_Nm": (1e-3, 1.0),
    "anticipation_speed_bias_Nms_per_rad": (1e-5, 0.01),
    "fitted_voltage_psd": (1e-4, 1e6),
    "fitted_disturbance_psd": (1e-2, 1e8),
    "fitted_jump_filter_voltage_psd": (1e-5, 1e6),
    "fitted_jump_filter_disturbance_psd": (1e-2, 1e8),
    "horizon_s": (5e-4, 2e-2),
}
"""The parameters searched and the range (their units) each is kept in (`horizon_s`: preview's
only). One that is 0 in the starting weights (a random-walk tool model, no feedforward filter
of its own, no tool-jump detector, no braking anticipation, no preview) or not set (no
filters of their own after the motor fit) is a choice of structure, kept as it is
(`searched_names`)."""
DESIGNED = ("lqg", "preview")
"""The controllers `jointsim design` designs."""

OBJECTIVES = {"both": "max(R0, R1)", "r1": "R1"}
"""What a case scores (Nm): its largest error before and after snug, or after snug only."""

STATISTICS = {"worst": "the worst case's score",
              "tail": "the mean of the worst tenth of the cases' scores"}
"""What a design's figure over its cases is (`figure`): with seeds among the cases, the worst
is one extreme draw of the noise, and a search on it fits those seeds (two_stage_hard_10k
designed on 60 seeds: 0.697 -> 0.624 Nm on them, but held out worst 0.707 -> 0.809 and R1 met
in 89 of 100 seeds against 98); the tail's mean moves with the spread of the errors, not with
one seed's draw."""
TAIL_FRACTION = 0.1
"""The share of the cases (the worst ones, at least one) the tail statistic averages."""

FAILED_SCORE_NM = 10.0
"""The least score of a case that diverged or failed (Nm)."""


@dataclass(frozen=True)
class DesignCase:
    """One run of the design's objective: a profile of PROFILES, a noise seed, or a corner, at
    the scenario's timing or another one (`timing`: `timing_label`, "" for the scenario's)."""

    profile: str
    seed: int
    corner: str = ""
    timing: str = ""

    @property
    def variant(self) -> str:
        """The key of the case's scenario and bench in the Problem."""
        return variant(self.profile, self.timing)

    @property
    def label(self) -> str:
        if self.profile == TORQUE_STEP:
            step = StepSettings()
            text = f"{TORQUE_STEP} {step.from_Nm:g} -> {step.to_Nm:g} Nm, tool held still"
        else:
            text = f"{self.profile}, {self.corner or f'seed {self.seed}'}"
        return f"{text} @ {self.timing}" if self.timing else text


def timing_label(rate_Hz: float, delay_samples: int) -> str:
    """A control timing as the report names it, e.g. "10 kHz d1"."""
    return f"{rate_Hz / 1e3:g} kHz d{delay_samples}"


def variant(profile: str, timing: str) -> str:
    """A profile's key at a timing: the profile's name at the scenario's own."""
    return f"{profile} @ {timing}" if timing else profile


TORQUE_STEP = "torque step"
"""The guard case's profile: `jointsim evaluate`'s torque step on the scenario's bench."""


@dataclass
class Problem:
    """The benches the design runs (one per profile, built once), its cases and the controller
    it designs (DESIGNED)."""

    scenarios: dict[str, Scenario]
    """By `variant` (profile and timing)."""
    benches: dict[str, Bench]
    """By `variant`; the torque step's too."""
    cases: list[DesignCase]
    searched: tuple[str, ...]
    controller: str = "lqg"
    objective: str = "both"
    statistic: str = "worst"
    max_saturation: float = 1.0
    """The largest share of a run's samples whose voltage command may be at the limit; a run
    above it scores as failed (`score`)."""
    timings: tuple[str, ...] = ("",)
    """The timings designed for (`timing_label`; "" first, the scenario's own)."""

    def every_corner(self, seed: int) -> list[DesignCase]:
        """The scenario's profile at each model-error corner and timing, noise seed `seed`."""
        return [DesignCase("scenario", seed, corner_label(c), timing)
                for timing in self.timings for c in CORNERS]

    @property
    def profiles(self) -> list[str]:
        """The tool profiles designed for (the scenario's first)."""
        return list(dict.fromkeys(case.profile for case in self.cases
                                  if case.profile != TORQUE_STEP))

    def params(self, start: LQGParams, logs: np.ndarray) -> LQGParams:
        """The start with the searched values set from their logarithms (kept in range)."""
        values = {}
        for name, log in zip(self.searched, logs, strict=True):
            lo, hi = SEARCHED[name]
            # 9 significant digits: the start comes back as itself, the TOML stays readable
            values[name] = float(f"{np.clip(math.exp(float(log)), lo, hi):.9g}")
        return replace(start, **values)


def searched_names(start: LQGParams) -> tuple[str, ...]:
    """The SEARCHED parameters the search varies from `start`: those it has that are set and
    not 0 there (it searches logarithms)."""
    return tuple(name for name in SEARCHED if (getattr(start, name, 0.0) or 0.0) > 0.0)


def profile_scenarios(source: Path, user: Sequence, engine: str, profiles: Sequence[str],
                      timings: Sequence[tuple[float, int]] = ()) -> dict[str, Scenario]:
    """The scenario of every profile named, on `engine`, at its own timing and at each of
    `timings` (control rate Hz, delay samples), by `variant`."""
    chosen = {}
    for name in profiles:
        settings = PROFILES[name]
        extra = [("design", s) for s in settings] + [("design", f'run.engine="{engine}"')]
        chosen[name] = load_scenario(source, [*user, *extra])
        for rate, delay in timings:
            timed = [("--rate", f"run.control_rate_Hz={rate!r}"),
                     ("--delay", f"run.delay_samples={delay}")]
            chosen[variant(name, timing_label(rate, delay))] = load_scenario(
                source, [*user, *extra, *timed])
    return chosen


def run_case(problem: Problem, params: LQGParams, case: DesignCase,
             designs: dict[tuple[str, str], Any]) -> dict[str, Any]:
    """The metrics of one case with `params` (designs: the controllers made so far for these
    params, by timing and corner, the torque step's by timing and its profile's name; a
    timing's profiles share a design: the profile does not enter it)."""
    step = case.profile == TORQUE_STEP
    scenario = problem.scenarios[variant("scenario", case.timing) if step else case.variant]
    bench = problem.benches[case.variant]
    key = (case.timing, TORQUE_STEP if step else case.corner)
    if key not in designs:
        context = bench.controller.context
        if case.corner:
            context = replace(context, plant=context.plant.scaled(**corner_factors(case.corner)))
        designs[key] = build_controller(problem.controller, params, context)
    sensors = SensorModel(scenario.sensors, np.random.default_rng(case.seed))
    run = replace(bench, controller=designs[key], sensors=sensors)
    if step:
        trace = simulate_on_engine(run)
        metrics = {"status": trace.status, "sim_time_s": trace.sim_time_s,
                   "max_torque_error_after_snug_Nm": math.nan,
                   "max_torque_error_before_snug_Nm": math.nan}
    else:
        metrics = run_bench(scenario, run).metrics
    if metrics["status"] == "interrupted":  # Ctrl-C or SIGTERM ends the design, not the run
        raise KeyboardInterrupt
    return metrics


def score(metrics: dict[str, Any], duration_s: float, objective: str = "both",
          max_saturation: float = 1.0) -> float:
    """The error (Nm) of a run the objective (OBJECTIVES) names; a run that did not complete
    scores FAILED_SCORE_NM plus as much again the earlier it stopped (so that the search can
    tell a run that diverges at the end from one that diverges at once), and one whose voltage
    was at the limit in more than `max_saturation` of its samples FAILED_SCORE_NM plus its
    error (a drive in saturation that often is too near the limit cycles it ends in)."""
    value = metrics["max_torque_error_after_snug_Nm"]
    if objective == "both":
        value = max(value, metrics["max_torque_error_before_snug_Nm"])
    if metrics["status"] == "completed" and math.isfinite(value):
        if metrics.get("voltage_saturation_fraction", 0.0) > max_saturation:
            return FAILED_SCORE_NM + float(value)
        return float(value)
    reached = metrics.get("sim_time_s", 0.0) / duration_s
    return FAILED_SCORE_NM * (2.0 - min(max(reached, 0.0), 1.0))


def evaluate(problem: Problem, params: LQGParams, cases: Sequence[DesignCase] | None = None
             ) -> list[dict[str, Any]]:
    """One row per case: its label, R0 and R1 errors (Nm), status and score."""
    designs: dict[tuple[str, str], Any] = {}
    rows = []
    for case in problem.cases if cases is None else cases:
        try:
            metrics = run_case(problem, params, case, designs)
        except (ArithmeticError, np.linalg.LinAlgError, ValueError, DesignError) as exc:
            # a design the Riccati solvers reject is a failed candidate, not a crash
            metrics = {"status": f"design failed: {exc}".splitlines()[0],
                       "max_torque_error_after_snug_Nm": math.nan,
                       "max_torque_error_before_snug_Nm": math.nan}
        rows.append({"case": case.label, "status": metrics["status"],
                     "R0_Nm": metrics["max_torque_error_before_snug_Nm"],
                     "R1_Nm": metrics["max_torque_error_after_snug_Nm"],
                     "R0_pass": metrics.get("R0_pass", False),
                     "R1_pass": metrics.get("R1_pass", False),
                     "saturation": metrics.get("voltage_saturation_fraction", math.nan),
                     "score_Nm": score(metrics, problem.benches[case.variant].profile.duration_s,
                                       problem.objective, problem.max_saturation)})
        if case.profile == TORQUE_STEP:
            rows[-1]["guard"] = True
            if metrics["status"] == "completed":
                rows[-1]["score_Nm"] = 0.0
    return rows


def worst(rows: Sequence[dict[str, Any]]) -> float:
    return max(row["score_Nm"] for row in rows)


def figure(rows: Sequence[dict[str, Any]], statistic: str = "worst") -> float:
    """A design's figure over its cases' rows (Nm; STATISTICS): the worst score, or the mean
    of the worst TAIL_FRACTION of the scores; a guard (the torque step) that failed is the
    figure where its score is higher, one that passed (score 0) is not counted."""
    cases = [row for row in rows if not row.get("guard")]
    failed = [row["score_Nm"] for row in rows if row.get("guard")]
    if statistic == "worst":
        return max([worst(cases), *failed])
    scores = sorted((row["score_Nm"] for row in cases), reverse=True)
    tail = float(np.mean(scores[:max(1, math.ceil(TAIL_FRACTION * len(scores)))]))
    return max([tail, *failed])


def nelder_mead(objective: Callable[[np.ndarray], float], start: np.ndarray,
                evaluations: int, step: float = math.log(3.0)) -> tuple[np.ndarray, float]:
    """Minimise `objective` from `start` (logarithms) by Nelder-Mead within `evaluations`
    calls; the initial simplex steps every coordinate by `step` (a factor 3)."""
    import scipy.optimize  # only when designing

    simplex = np.vstack([start] + [start + step * np.eye(len(start))[k]
                                   for k in range(len(start))])
    result = scipy.optimize.minimize(objective, start, method="Nelder-Mead",
                                     options={"maxfev": evaluations, "initial_simplex": simplex,
                                              "xatol": 1e-2, "fatol": 1e-4})
    return np.asarray(result.x), float(result.fun)


@dataclass
class Search:
    """The objective with its history: every candidate's searched values and figure
    (`figure`, the problem's statistic)."""

    problem: Problem
    start: LQGParams
    history: list[dict[str, Any]]
    report: Callable[[str], None]

    def __call__(self, logs: np.ndarray) -> float:
        params = self.problem.params(self.start, logs)
        value = figure(evaluate(self.problem, params), self.problem.statistic)
        entry = {name: getattr(params, name) for name in self.problem.searched}
        self.history.append({**entry, "figure_Nm": value})
        self.report(f"  design {len(self.history):3d}: {self.problem.statistic} {value:.4f} Nm")
        return value

    def best(self) -> LQGParams:
        entry = min(self.history, key=lambda e: e["figure_Nm"])
        return replace(self.start, **{name: entry[name] for name in self.problem.searched})


def design(problem: Problem, start: LQGParams, evaluations: int,
           report: Callable[[str], None] = lambda text: None) -> tuple[LQGParams, list[dict]]:
    """The searched parameters that minimise the figure over the problem's cases (the
    best candidate evaluated; the start is the first) and the search's history."""
    search = Search(problem, start, [], report)
    logs = np.array([math.log(getattr(start, name)) for name in problem.searched])
    search(logs)
    if evaluations > 1:
        nelder_mead(search, logs, evaluations - 1)
    return search.best(), search.history


HELD_OUT_SEED = 1000
"""The first noise seed of the held-out check (`held_out`), far from the searched 0..n-1."""
FINALISTS = 5
"""How many of the search's best designs are run on every case (all corners) at the end."""


def finalists(problem: Problem, start: LQGParams, start_rows: list[dict[str, Any]],
              history: Sequence[dict[str, Any]], every: Sequence[DesignCase], count: int
              ) -> tuple[LQGParams, list[dict[str, Any]]]:
    """The best of the start and the search's `count` best candidates on every case: the
    search saw only the worst corners of the start, another corner may fail a candidate."""
    best, best_rows = start, start_rows
    ranked = sorted(history, key=lambda entry: entry["figure_Nm"])[:count]
    for entry in ranked:
        params = replace(start, **{name: entry[name] for name in problem.searched})
        if params == start:
            continue
        rows = evaluate(problem, params, every)
        if figure(rows, problem.statistic) < figure(best_rows, problem.statistic):
            best, best_rows = params, rows
    return best, best_rows


@dataclass(frozen=True)
class HeldOut:
    """Weights on noise seeds the search never saw: per profile, how many runs meet R0 and R1
    and the worst errors (Nm); figure_Nm, the search's figure (its statistic) over them all."""

    profiles: dict[str, dict[str, Any]]
    figure_Nm: float


def held_out(problem: Problem, params: LQGParams, count: int) -> HeldOut:
    """`params` on `count` noise seeds per profile that the search never saw (HELD_OUT_SEED
    on), so that a design fitted to the noise of its few seeds shows it."""
    cases = [DesignCase(profile, HELD_OUT_SEED + k, timing=timing)
             for profile in problem.profiles for timing in problem.timings for k in range(count)]
    rows = evaluate(problem, params, cases)
    summary = {}
    for key in dict.fromkeys(case.variant for case in cases):
        mine = [row for row, case in zip(rows, cases, strict=True) if case.variant == key]
        summary[key] = {"runs": len(mine),
                        "R0_pass": sum(row["R0_pass"] for row in mine),
                        "R1_pass": sum(row["R1_pass"] for row in mine),
                        "worst_R0_Nm": max(row["R0_Nm"] for row in mine),
                        "worst_R1_Nm": max(row["R1_Nm"] for row in mine)}
    return HeldOut(summary, figure(rows, problem.statistic))


def held_out_verdict(start: HeldOut, designed: HeldOut, statistic: str) -> str:
    """The report's line on whether the design beats its start where the search never
    looked; a design that does not fits the noise of the searched seeds."""
    figures = f"{statistic} {designed.figure_Nm:.4f} Nm against the start's {start.figure_Nm:.4f}"
    if designed.figure_Nm < start.figure_Nm:
        return f"  on those seeds the design is better than its start: {figures}"
    return (f"  warning: on those seeds the design is no better than its start ({figures}): it "
            f"fits the noise of the searched seeds; search on more of them (--seeds) or keep "
            f"the start")


def _held_out_lines(checks: dict[str, HeldOut], count: int) -> list[str]:
    """The held-out check's report: a line per weights and profile."""
    lines = [f"  held-out check, noise seeds {HELD_OUT_SEED}-{HELD_OUT_SEED + count - 1} (not "
             f"searched): runs meeting R0 / R1, worst R0 / R1 Nm"]
    for title, check in checks.items():
        for profile, s in check.profiles.items():
            lines.append(f"    {title:9s} {profile:24s} R0 {s['R0_pass']:3d}/{s['runs']:<3d} "
                         f"R1 {s['R1_pass']:3d}/{s['runs']:<3d} worst {s['worst_R0_Nm']:.4f} / "
                         f"{s['worst_R1_Nm']:.4f}")
    return lines


def _held_out_report(checks: dict[str, HeldOut], count: int) -> dict[str, Any]:
    """design.json's held-out check: per profile and weights, and both figures."""
    report: dict[str, Any] = {"first_seed": HELD_OUT_SEED, "seeds": count}
    for title, check in checks.items():
        report[title] = check.profiles
        report[f"figure_{title}_Nm"] = check.figure_Nm
    if checks:
        report["designed_better"] = checks["designed"].figure_Nm < checks["starting"].figure_Nm
    return report


def _engine_for(scenario: Scenario) -> str:
    """The exact engine where it can run the scenario: a linear drivetrain and no dynamic
    tool (a nutrunner's drive limits are not linear)."""
    from jointsim.physics.drivetrain import load_drivetrain
    from jointsim.physics.linearise import linearity

    linear = linearity(load_drivetrain(scenario.drivetrain)).linear
    return "exact" if linear and scenario.tool.kind != "nutrunner" else "mujoco"


def _drivable(source: Path, user: Sequence, profile: str, report: Callable[[str], None]
              ) -> bool:
    """Whether the drivetrain can drive a profile at all (`jointsim check`'s quasi-static
    verdict); one it cannot is left out of the design, with a note."""
    from jointsim.studies.check import assess

    overrides = [*user, *[("design", setting) for setting in PROFILES[profile]]]
    if assess(source, overrides, bound=False).feasible:
        return True
    report(f"  profile '{profile}' left out: the motor cannot drive it at its voltage limit "
           f"(jointsim check {source} {' '.join('--set ' + s for s in PROFILES[profile])})")
    return False


def build_problem(source: Path, user: Sequence, seeds: int, corners: int,
                  start: LQGParams, searched: Sequence[str],
                  report: Callable[[str], None], profiles: Sequence[str] = tuple(PROFILES),
                  controller: str = "lqg", objective: str = "both", statistic: str = "worst",
                  max_saturation: float = 1.0, timings: Sequence[tuple[float, int]] = ()
                  ) -> tuple[Problem, list[dict[str, Any]]]:
    """The problem, with the `corners` worst corners of the start kept (and their rows);
    `timings`: (control rate Hz, delay samples) designed for besides the scenario's own, each
    with every profile, seed, corner and the torque step."""
    probe = load_scenario(source, list(user))
    engine = _engine_for(probe)
    profiles = [name for name in dict.fromkeys(["scenario", *profiles])  # the scenario's always
                if name == "scenario" or _drivable(source, user, name, report)]
    own = (probe.run.control_rate_Hz, probe.run.delay_samples)
    timings = [t for t in dict.fromkeys((float(r), int(d)) for r, d in timings) if t != own]
    scenarios = profile_scenarios(source, user, engine, profiles, timings)
    labels = ("", *(timing_label(*t) for t in timings))
    benches = {name: build_bench(s) for name, s in scenarios.items()}
    for timing in labels:
        benches[variant(TORQUE_STEP, timing)] = torque_step_bench(
            scenarios[variant("scenario", timing)], StepSettings())
    seed = probe.run.seed
    cases = [DesignCase(profile, s, timing=timing) for timing in labels
             for profile in profiles for s in range(seeds)]
    cases += [DesignCase(TORQUE_STEP, seed, timing=timing) for timing in labels]
    problem = Problem(scenarios, benches, cases, tuple(searched), controller, objective,
                      statistic, max_saturation, labels)
    everything = problem.every_corner(seed)
    if corners == 0:
        return problem, []
    rows = evaluate(problem, start, everything)
    ranked = sorted(range(len(everything)), key=lambda k: -rows[k]["score_Nm"])
    problem.cases += [everything[k] for k in sorted(ranked[:corners])]
    report(f"  corners with the starting weights: worst {worst(rows):.4f} Nm "
           f"({rows[ranked[0]]['case']}); the {corners} worst are searched")
    return problem, rows


def _table(rows: Sequence[dict[str, Any]], title: str, objective: str) -> list[str]:
    lines = [f"  {title}", f"    {'case':58s} {'R0 Nm':>8s} {'R1 Nm':>8s} {'sat %':>6s}  status"]
    for row in rows:
        lines.append(f"    {row['case']:58s} {row['R0_Nm']:8.4f} {row['R1_Nm']:8.4f} "
                     f"{100 * row.get('saturation', math.nan):6.1f}  {row['status']}")
    lines.append(f"    worst {OBJECTIVES[objective]}: {worst(rows):.4f} Nm (score)")
    return lines


def _bounds(bench: Bench) -> tuple[list[dict[str, Any]], str]:
    """The bound's figures, or none and why (a linear program that fails is reported, the
    design is kept)."""
    from jointsim.studies.bound import bench_figures

    try:
        return [bound.as_json() for bound in bench_figures(bench)], ""
    except JointsimError as exc:
        return [], str(exc)


def cmd_design(args: argparse.Namespace) -> int:
    source = Path(args.drivetrain)
    if source.suffix.lower() not in (".xml", ".toml"):
        raise ScenarioError(f"{source}: jointsim design takes a drivetrain MJCF (.xml) or a "
                            f"scenario (.toml)")
    if not 1 <= args.evaluations <= 10000 or not 1 <= args.seeds <= 100 or \
            not 0 <= args.corners <= len(CORNERS) or not 0 <= args.check_seeds <= 1000 or \
            not 0.0 < args.max_saturation <= 1.0:
        raise ScenarioError(f"--evaluations must be in [1, 10000], --seeds in [1, 100], "
                            f"--corners in [0, {len(CORNERS)}], --check-seeds in [0, 1000], "
                            f"--max-saturation in (0, 1]")
    unknown = set(args.profiles.split(",")) - set(PROFILES)
    if unknown:
        raise ScenarioError(f"--profiles {args.profiles}: {', '.join(sorted(unknown))} unknown; "
                            f"choose among {', '.join(PROFILES)}")
    rates = [] if args.rate is None else parse_rates(args.rate, "--rate")
    delays = [] if args.delay is None else parse_delays(args.delay, "--delay")
    user = shortcut_overrides(joint=args.joint) + [
        (f"--{option}", f"run.{key}={values[0]!r}") for option, key, values in
        (("rate", "control_rate_Hz", rates), ("delay", "delay_samples", delays))
        if values] + list(args.overrides)
    probe = load_scenario(source, user)
    timings = [(rate, delay) for rate in rates or [probe.run.control_rate_Hz]
               for delay in delays or [probe.run.delay_samples]]
    out = args.out or Path("runs") / f"design-{run_label(probe)}"
    check_creatable(out)
    if out.is_dir() and any(out.iterdir()):
        raise OutputError(f"{out}: --out must be a new or empty folder")
    started = time.perf_counter()
    lines: list[str] = []

    def say(text: str) -> None:
        lines.append(text)
        print(text, flush=True)

    name = args.controller
    start = probe.controller_params if probe.controller == name else CONTROLLERS[name][0]()
    say(f"jointsim design: {name} for {run_label(probe)} (drivetrain {probe.drivetrain.name}, "
        f"delay {probe.run.delay_samples} sample), minimising "
        f"{STATISTICS[args.statistic]} ({OBJECTIVES[args.objective]})"
        + (f", a case whose voltage is at the limit in more than {100 * args.max_saturation:g} % "
           f"of its samples scored as failed" if args.max_saturation < 1.0 else ""))
    profiles = [p.strip() for p in args.profiles.split(",") if p.strip()]
    searched = searched_names(start)
    problem, corner_rows = build_problem(source, user, args.seeds, args.corners, start,
                                         searched, say, profiles, name, args.objective,
                                         args.statistic, args.max_saturation, timings)
    # The report names the scenario's own timing, which the problem keys as "".
    timing_names = [timing_label(probe.run.control_rate_Hz, probe.run.delay_samples),
                    *problem.timings[1:]]
    if len(timing_names) > 1:
        say(f"  timings: {', '.join(timing_names)} (the first is the "
            f"written scenario's)")
    engine = problem.scenarios["scenario"].run.engine
    kept = [f"{key} {'unset' if getattr(start, key) is None else getattr(start, key)}"
            for key in SEARCHED if key not in searched and hasattr(start, key)]
    say(f"  {len(problem.cases)} cases per design on the {engine} engine; searching "
        f"{', '.join(searched)}" + (f" (kept as they are: {', '.join(kept)})" if kept else ""))
    _, history = design(problem, start, args.evaluations, say)
    every = list(dict.fromkeys(problem.cases + problem.every_corner(probe.run.seed)))
    start_rows = evaluate(problem, start, every)
    best, best_rows = finalists(problem, start, start_rows, history, every, FINALISTS)
    say(f"  the {FINALISTS} best designs on every case (all 16 corners at every timing): the "
        f"winner's {problem.statistic} {figure(best_rows, problem.statistic):.4f} Nm, the start's "
        f"{figure(start_rows, problem.statistic):.4f} Nm")
    mujoco = replace(problem.scenarios["scenario"],
                     run=replace(problem.scenarios["scenario"].run, engine="mujoco"))
    check = run_bench(mujoco, replace(build_bench(mujoco), controller=build_controller(
        name, best, problem.benches["scenario"].controller.context))).metrics
    bounds, why = ([], "not computed (--no-bound)") if args.no_bound else \
        _bounds(problem.benches["scenario"]) if engine == "exact" else \
        ([], "needs a linear drivetrain (jointsim bound)")
    for rows, title in ((start_rows, "starting weights:"), (best_rows, "designed weights:")):
        for line in _table(rows, title, args.objective):
            say(line)
    checks = {}
    if args.check_seeds:
        checks["starting"] = held_out(problem, start, args.check_seeds)
        # A winner that is the start has the start's figures: not run again.
        checks["designed"] = checks["starting"] if best == start else \
            held_out(problem, best, args.check_seeds)
    if checks:
        for line in _held_out_lines(checks, args.check_seeds):
            say(line)
        if best != start:
            say(held_out_verdict(checks["starting"], checks["designed"], problem.statistic))
    say(f"  MuJoCo check (scenario's profile, seed {probe.run.seed}): R0 "
        f"{check['max_torque_error_before_snug_Nm']:.4f} Nm, R1 "
        f"{check['max_torque_error_after_snug_Nm']:.4f} Nm, {check['status']}")
    for bound in bounds:
        knows = "without anticipation" if not bound["anticipation"] else "with anticipation"
        say(f"  physical bound {knows} ({bound['figure']}): {bound['bound_Nm']:.4f} Nm")
    if not bounds:
        say(f"  physical bound: {why}")
    section = {"controller": {"name": name, name: to_mapping(best)}}
    say("  designed section:\n" + to_toml(section).rstrip())
    out.mkdir(parents=True, exist_ok=True)
    designed = replace(probe, controller=name, controller_params=best)
    (out / "scenario.toml").write_text(resolved_toml(designed))
    report = {"drivetrain": str(probe.drivetrain), "label": run_label(probe), "engine": engine,
              "controller": name, "objective": OBJECTIVES[args.objective],
              "statistic": STATISTICS[args.statistic], "max_saturation": args.max_saturation,
              "searched": list(searched),
              "profiles": {k: list(PROFILES[k]) for k in problem.profiles},
              "timings": timing_names,
              "start": to_mapping(start), "designed": to_mapping(best),
              "corners_with_start": corner_rows, "start_rows": start_rows,
              "designed_rows": best_rows, "worst_start_Nm": worst(start_rows),
              "held_out": _held_out_report(checks, args.check_seeds),
              "worst_designed_Nm": worst(best_rows), "history": history,
              "mujoco_check": {k: check[k] for k in ("status", "max_torque_error_before_snug_Nm",
                                                     "max_torque_error_after_snug_Nm")},
              "bounds": bounds, "wall_s": time.perf_counter() - started}
    (out / "design.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    say(f"  wrote {out / 'scenario.toml'}, {out / 'design.json'}, {out / 'design.txt'} "
        f"({time.perf_counter() - started:.0f} s)")
    (out / "design.txt").write_text("\n".join(lines) + "\n")
    return EXIT_OK
