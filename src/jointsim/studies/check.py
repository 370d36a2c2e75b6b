"""`jointsim check MODEL.xml`: validate a drivetrain and print what a bench designer asks first.

Loading the file checks the naming contract and the physics (models/README.md); any fault is a
ModelError naming the element. Then: the inertia the tool sees, the spring path's stiffness, the
resonances of the linearised bench, the motor's limits at the voltage limit, and whether the
drivetrain can follow the default tightening at all. That last verdict is quasi-static: the motor
follows theta_r = theta_t + T_ideal / k_path exactly, L di/dt and the spring's own dynamics are
left out, so a "yes" is necessary, not sufficient. On a linear drivetrain the verdict then uses
the physical bound (`studies/bound.py`, unless --no-bound): the smallest max torque error any
controller could reach at the voltage limit, with and without anticipating the snug kink; a bound
above the R1 limit means no controller can meet R1 on this bench, whatever the peak torque and
speed say. Exit status 0 if it can, 3 if it cannot.
Last, whether the drivetrain is linear enough for the exact engine (`linearise.linearity`); a
nonlinear one still runs on MuJoCo, so that verdict does not change the exit status.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jointsim.errors import EXIT_OK, EXIT_REQUIREMENT_FAILED, JointsimError
from jointsim.io.scenario import Scenario, load_scenario
from jointsim.joints.laws import TwoZoneJoint, build_joint, ideal_torque
from jointsim.physics.drivetrain import (
    DrivetrainParameters,
    dof_inertia,
    held_tool_modes_hz,
    load_drivetrain,
    read_parameters,
    rotor_compliance_rad_per_Nm,
)
from jointsim.physics.linearise import Linearity, Mode, held_tool_system, linearity, modes
from jointsim.results.metrics import R1_FRACTION
from jointsim.tools.profile import SpeedProfile, two_stage_profile
from jointsim.units import rpm_to_rad_s

RPM_PER_RAD_S = 1.0 / rpm_to_rad_s(1.0)
SAMPLE_S = 1e-4
"""Time grid of the quasi-static feasibility check (s)."""


@dataclass(frozen=True)
class Demand:
    """The voltage (V) and current (A) one operating condition needs, and where it happens."""

    what: str
    voltage_V: float
    current_A: float


@dataclass(frozen=True)
class CurrentStep:
    """The largest current jump the tool's acceleration jumps ask for, and how long the circuit
    needs for it with the voltage left over at that instant (L di/dt = headroom)."""

    time_s: float
    segment: str
    step_A: float
    slew_time_s: float


@dataclass(frozen=True)
class CheckReport:
    source: str
    plant: DrivetrainParameters
    tool_side_inertia_kgm2: float
    bench_inertia_kgm2: float
    screw_inertia_kgm2: float
    path_stiffness_Nm_per_rad: float
    mechanical_modes_Hz: tuple[float, ...]
    electromechanical_modes: tuple[Mode, ...]
    demands: tuple[Demand, ...]
    current_step: CurrentStep
    scenario: Scenario
    linearity: Linearity
    bounds: tuple[dict, ...] = ()
    bound_note: str = ""

    @property
    def torque_per_amp(self) -> float:
        """Torque on the rotor joint per ampere (Nm/A): gear x k_m."""
        return self.plant.torque_constant_Nm_per_A * self.plant.gear_ratio

    @property
    def stall_torque_Nm(self) -> float:
        """Peak torque at the voltage limit (standing still, current v_max / R), rotor side."""
        return self.torque_per_amp * self.plant.voltage_limit_V / self.plant.resistance_ohm

    @property
    def no_load_speed_rad_s(self) -> float:
        """Speed of the rotor joint at which the back-emf equals v_max (rad/s)."""
        return self.plant.voltage_limit_V / self.torque_per_amp

    @property
    def r1_limit_Nm(self) -> float:
        return R1_FRACTION * self.scenario.joint.final_target_Nm

    @property
    def within_bound(self) -> bool:
        """Whether the physical bound (with anticipation) lets some controller meet R1 (true
        when no bound was computed)."""
        return all(b["bound_Nm"] <= self.r1_limit_Nm for b in self.bounds if b["anticipation"])

    @property
    def sensed_tool_bound_Nm(self) -> float | None:
        """The unknown-tool figure (a controller that learns of the tool's jumps through its
        sensors), Nm; None when not computed."""
        figures = [b["bound_Nm"] for b in self.bounds if b["figure"] == "unknown_tool"]
        return max(figures) if figures else None

    @property
    def feasible(self) -> bool:
        limit = self.plant.voltage_limit_V
        return all(abs(d.voltage_V) <= limit for d in self.demands) and self.within_bound


def _segment_at(profile: SpeedProfile, time_s: float) -> str:
    for segment in profile.segments:
        if segment.start_s <= time_s <= segment.end_s:
            return segment.name
    return "end"


def _profile(scenario: Scenario) -> tuple[TwoZoneJoint, SpeedProfile]:
    law = build_joint(scenario.joint)
    joint = scenario.joint
    return law, two_stage_profile(scenario.tool, law, joint.first_target_Nm,
                                  joint.final_target_Nm)


def _current_step(scenario: Scenario, plant: DrivetrainParameters, path_stiffness: float,
                  demand: Demand) -> CurrentStep:
    """At each jump of the tool's acceleration the current must jump by J da_r / K."""
    law, profile = _profile(scenario)
    gear = plant.gear_ratio
    J = plant.rotor_inertia_kgm2 * gear**2
    K = plant.torque_constant_Nm_per_A * gear
    ends = np.array([seg.end_s for seg in profile.segments[:-1]])
    angle, _, before = profile.sample(ends - 1e-9)
    _, _, after = profile.sample(ends + 1e-9)
    steps = J * (after - before) * (1.0 + law.slope(angle) / path_stiffness) / K
    worst = int(np.argmax(np.abs(steps)))
    headroom = plant.voltage_limit_V - abs(demand.voltage_V)
    slew = plant.inductance_H * abs(steps[worst]) / headroom if headroom > 0 else np.inf
    return CurrentStep(time_s=float(ends[worst]), segment=profile.segments[worst].name,
                       step_A=float(steps[worst]), slew_time_s=float(slew))


def _demands(scenario: Scenario, plant: DrivetrainParameters, path_stiffness: float
             ) -> tuple[Demand, ...]:
    """Voltage and current the motor needs to make the spring follow the ideal torque."""
    law, profile = _profile(scenario)
    joint, tool = scenario.joint, scenario.tool
    gear = plant.gear_ratio
    K = plant.torque_constant_Nm_per_A * gear
    J, b = plant.rotor_inertia_kgm2 * gear**2, plant.rotor_damping_Nms_per_rad * gear**2
    R = plant.resistance_ohm

    def need(speed: np.ndarray, accel: np.ndarray, torque: np.ndarray):
        current = (J * accel + b * speed + torque) / K
        return R * current + K * speed, current

    times = np.arange(0.0, profile.duration_s, SAMPLE_S)
    angle, speed, accel = profile.sample(times)
    torque = ideal_torque(law, joint.screw_inertia_kgm2, angle, accel)
    stretch = 1.0 + law.slope(angle) / path_stiffness  # d theta_r / d theta_t
    voltage, current = need(speed * stretch, accel * stretch, torque)
    worst = int(np.argmax(np.abs(voltage)))
    rundown = rpm_to_rad_s(tool.rundown_speed_rpm)
    v_run, i_run = need(np.array(rundown), np.array(0.0), law.torque(0.0))
    second = rpm_to_rad_s(tool.second_speed_rpm)
    final = joint.final_target_Nm
    v_fin, i_fin = need(np.array(second * (1.0 + law.slope(law.angle_at_torque(final))
                                           / path_stiffness)), np.array(0.0), np.array(final))
    return (
        Demand(f"rundown at {tool.rundown_speed_rpm:g} rpm against {float(law.torque(0.0)):g} "
               f"Nm", float(v_run), float(i_run)),
        Demand(f"target {final:g} Nm at {tool.second_speed_rpm:g} rpm", float(v_fin),
               float(i_fin)),
        Demand(f"whole profile (peak V at {times[worst]:.4f} s, "
               f"{_segment_at(profile, times[worst])})", float(voltage[worst]),
               float(np.max(np.abs(current)))),
    )


def _bounds(scenario: Scenario) -> tuple[tuple[dict, ...], str]:
    """The physical bound's figures for the scenario (studies/bound.py), or none and why."""
    from jointsim.io.scenario import build_bench
    from jointsim.studies.bound import bench_figures

    try:
        return tuple(bound.as_json() for bound in bench_figures(build_bench(scenario))), ""
    except JointsimError as exc:
        return (), str(exc)


def assess(path: str | Path, overrides: Sequence[str] = (), bound: bool = True) -> CheckReport:
    """Load and validate the drivetrain, linearise it and rate it against the default
    tightening (the default scenario's joint and tool, with --set overrides), or against a
    scenario's when `path` is one (.toml: its drivetrain); with `bound`, on a linear
    drivetrain, the physical bound too."""
    if Path(path).suffix.lower() == ".toml":
        scenario = load_scenario(Path(path), overrides)
        train = load_drivetrain(scenario.drivetrain)
    else:
        train = load_drivetrain(path)
        scenario = load_scenario(Path(path), overrides)
    plant = read_parameters(train)
    path_stiffness = 1.0 / rotor_compliance_rad_per_Nm(train)
    demands = _demands(scenario, plant, path_stiffness)
    verdict = linearity(train)
    bounds, note = ((), "not computed (--no-bound)") if not bound else \
        ((), "needs a linear drivetrain") if not verdict.linear else _bounds(scenario)
    return CheckReport(
        source=str(path),
        plant=plant,
        tool_side_inertia_kgm2=dof_inertia(train.model, train.tool_dof),
        bench_inertia_kgm2=plant.rotor_inertia_kgm2 * plant.gear_ratio**2,
        screw_inertia_kgm2=scenario.joint.screw_inertia_kgm2,
        path_stiffness_Nm_per_rad=path_stiffness,
        mechanical_modes_Hz=tuple(float(f) for f in held_tool_modes_hz(train)),
        electromechanical_modes=tuple(modes(held_tool_system(train))),
        demands=demands,
        current_step=_current_step(scenario, plant, path_stiffness, demands[-1]),
        scenario=scenario,
        linearity=verdict,
        bounds=bounds,
        bound_note=note,
    )


def _mode_text(mode: Mode) -> str:
    return f"{mode.frequency_Hz:.1f} Hz (zeta {mode.damping_ratio:.3f})"


def format_report(r: CheckReport) -> str:
    p = r.plant
    s = r.scenario
    limit = p.voltage_limit_V
    reduction = p.reduction if p.reduction == "exact" else \
        (f"{p.reduction}, error {100 * p.reduction_error:.2f} %, leaves out the mode at "
         f"{p.neglected_mode_Hz:.0f} Hz")
    ratio = r.bench_inertia_kgm2 / r.screw_inertia_kgm2 if r.screw_inertia_kgm2 > 0 else np.inf
    lines = [
        f"jointsim check: {r.source}",
        "  controllers: all accept it (constant, pid, ff, ff_current, lqg)" if
        p.transducer_at_tool else
        "  controllers: ff and ff_current REFUSE it: its torque transducer is away from the "
        "tool; lqg (the default, designed on the full chain), pid and constant accept it",
        "  naming contract and parameters ok",
        "  inertia the tool sees",
        f"    moved by the tool itself (joint tool)      {r.tool_side_inertia_kgm2:.3e} kg m^2",
        f"    bench behind the spring, at the tool      {r.bench_inertia_kgm2:.3e} kg m^2 "
        f"({ratio:.0f} x the screw's {r.screw_inertia_kgm2:g})",
        f"  spring path: tendon spring {p.spring_stiffness_Nm_per_rad:g} Nm/rad, rotor to tool "
        f"in series {r.path_stiffness_Nm_per_rad:.1f} Nm/rad",
        f"  two-mass model for the controllers: {reduction}",
        "  torque transducer: in the spring at the tool" if p.transducer_at_tool else
        "  torque transducer: away from the tool; ff and ff_current refuse this drivetrain",
        "  resonances with the tool held",
        "    current-driven, undamped: " + ", ".join(f"{f:.1f} Hz"
                                                    for f in r.mechanical_modes_Hz),
        "    voltage-driven (linearised with the circuit): "
        + ", ".join(_mode_text(m) for m in r.electromechanical_modes),
        f"  motor: k_m {p.torque_constant_Nm_per_A:g} Nm/A x gear {p.gear_ratio:g} = "
        f"{r.torque_per_amp:g} Nm/A on the rotor joint, R {p.resistance_ohm:g} ohm, "
        f"L {p.inductance_H * 1e3:g} mH, v_max {limit:g} V",
        f"    peak torque at v_max (stall) {r.stall_torque_Nm:.0f} Nm at "
        f"{limit / p.resistance_ohm:.0f} A; no-load speed at v_max "
        f"{RPM_PER_RAD_S * r.no_load_speed_rad_s:.0f} rpm"
        + (f" (motor shaft {RPM_PER_RAD_S * r.no_load_speed_rad_s * p.gear_ratio:.0f} rpm)"
           if p.gear_ratio != 1.0 else ""),
        f"  can it drive the tightening (joint {s.joint.name}, tool {s.tool.rundown_speed_rpm:g}/"
        f"{s.tool.first_speed_rpm:g}/{s.tool.second_speed_rpm:g} rpm, target "
        f"{s.joint.final_target_Nm:g} Nm)? quasi-static, L di/dt neglected:",
    ]
    for d in r.demands:
        verdict = "yes" if abs(d.voltage_V) <= limit else "NO"
        lines.append(f"    {d.what:<52s} needs {abs(d.voltage_V):6.1f} V of {limit:g} V, "
                     f"{abs(d.current_A):6.1f} A   {verdict}")
    step = r.current_step
    lines.append(f"    largest current step (acceleration jump at {step.time_s:.4f} s, end of "
                 f"{step.segment}): {abs(step.step_A):.1f} A, at least "
                 f"{step.slew_time_s * 1e3:.2f} ms with the voltage left over")
    lines.append(_linearity_text(r.linearity))
    lines += _bound_text(r)
    if not r.within_bound:
        lines.append(f"  verdict: no controller can meet R1 on this bench: the physical bound is "
                     f"above the {r.r1_limit_Nm:g} Nm limit")
    elif not r.feasible:
        lines.append("  verdict: this drivetrain cannot follow the tightening at its voltage limit")
    elif (r.sensed_tool_bound_Nm or 0.0) > r.r1_limit_Nm:
        lines.append(f"  verdict: R1 only for a controller that knows the tool's motion in "
                     f"advance: one that learns of its jumps through the sensors cannot keep "
                     f"within {r.r1_limit_Nm:g} Nm (unknown_tool {r.sensed_tool_bound_Nm:.3f} Nm)")
    return "\n".join(lines)


def _bound_text(r: CheckReport) -> list[str]:
    if not r.bounds:
        return [f"  physical bound (jointsim bound): {r.bound_note}"]
    lines = [f"  physical bound (jointsim bound; R1 limit {r.r1_limit_Nm:g} Nm; no noise, but "
             f"for unknown_tool, which has the sensors'):"]
    for b in r.bounds:
        knows = "with anticipation   " if b["anticipation"] else "without anticipation"
        verdict = "reachable" if b["bound_Nm"] <= r.r1_limit_Nm else "OUT OF REACH"
        lines.append(f"    {knows} ({b['figure']}): max |T_m - T_ideal| >= "
                     f"{b['bound_Nm']:.3f} Nm   {verdict}")
    return lines


def _linearity_text(verdict: Linearity) -> str:
    if verdict.linear:
        return (f"  exact engine (run.engine = \"exact\"): yes, linear: no contact, limits, "
                f"friction loss or nonlinear stiffness; the model agrees with MuJoCo at "
                f"{verdict.points} operating points to {verdict.deviation:.1e}")
    return f"  exact engine (run.engine = \"exact\"): NO, not linear: {verdict.reason()}"


def cmd_check(args: argparse.Namespace) -> int:
    report = assess(args.model, args.overrides, bound=not args.no_bound)
    print(format_report(report))
    return EXIT_OK if report.feasible else EXIT_REQUIREMENT_FAILED
