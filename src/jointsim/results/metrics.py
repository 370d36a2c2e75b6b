"""Requirement metrics of a run, computed from the signals at every physics step.

R0: before snug, |T_m - T_ideal| <= 1 % of T_final (a tool detecting snug from its own torque
    sees these errors).
R1: after snug, while the tool turns, |T_m - T_ideal| <= 1 % of T_final.
R2: at standstill (tool speed zero, after the stop ramps) the motor holds the position the
    stopped screw demands: |theta - theta_r| <= 2 deg, with theta_r = theta_t + T_ideal / k_s.

The windows (snug, standstill) are the profile's segments, or, with a program tool, what the
program did (`Trace.windows`); a program run's own results (`Trace.tool_results`: OK/NOK,
shut-off instants, snug found, final torque and angle) join the metrics.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from jointsim.results.trace import Trace
from jointsim.tools.profile import SpeedProfile, ToolWindows
from jointsim.units import rad_to_deg

R0_FRACTION = 0.01
R1_FRACTION = 0.01
R2_LIMIT_DEG = 2.0


def tool_windows(profile: SpeedProfile | ToolWindows, trace: Trace | None = None
                 ) -> ToolWindows:
    """The requirement windows of a run: the trace's own (a program tool's, from what it did),
    else the profile's."""
    if trace is not None and trace.windows is not None:
        return trace.windows
    return profile if isinstance(profile, ToolWindows) else profile.windows()


def r1_mask(time_s: np.ndarray, profile: SpeedProfile | ToolWindows) -> np.ndarray:
    """The instants of `time_s` after snug while the tool turns (standstill excluded)."""
    windows = tool_windows(profile)
    turning = (time_s >= windows.snug_s) & (time_s <= windows.end_s)
    return turning & ~windows.standstill(time_s)


def r1_window(trace: Trace, profile: SpeedProfile | ToolWindows) -> np.ndarray:
    """Physics steps after snug while the tool turns (standstill excluded)."""
    return r1_mask(trace.fine["time_s"], tool_windows(profile, trace))


def r0_window(trace: Trace, profile: SpeedProfile | ToolWindows) -> np.ndarray:
    """Physics steps before snug (the end of the snug slow-down; a program's snug)."""
    return trace.fine["time_s"] < tool_windows(profile, trace).snug_s


def hold_angle_error_rad(signals: dict[str, np.ndarray],
                         spring_stiffness_Nm_per_rad: float) -> np.ndarray:
    """theta - theta_r (rad), theta_r = theta_t + T_ideal / k_s: how far the motor is from where
    the screw demands it (the R2 quantity, meaningful at standstill)."""
    theta_r = signals["tool_angle_rad"] + signals["ideal_torque_Nm"] / spring_stiffness_Nm_per_rad
    return signals["motor_angle_rad"] - theta_r


def _max_abs(values: np.ndarray) -> float:
    return float(np.abs(values).max()) if values.size else float("nan")


def _peak_time_s(time_s: np.ndarray, magnitudes: np.ndarray) -> float:
    """When the magnitudes are largest (s; the first such instant), nan where there are none."""
    return float(time_s[np.argmax(magnitudes)]) if magnitudes.size else float("nan")


def worst_error_from_snug_ms(metrics: dict[str, Any], side: str) -> float:
    """When the worst error on one side of snug ('before' or 'after') is, in ms from snug (nan
    where there is none, or in rows written before the metric existed)."""
    at = metrics.get(f"max_torque_error_{side}_snug_at_s", math.nan)
    snug = metrics.get("snug_s", math.nan)
    return 1e3 * (at - snug) if isinstance(at, float | int) and isinstance(snug, float | int) \
        else math.nan


def compute_metrics(trace: Trace, profile: SpeedProfile | ToolWindows, final_target_Nm: float,
                    spring_stiffness_Nm_per_rad: float, voltage_limit_V: float) -> dict[str, Any]:
    """The metrics of metrics.json (units in every key)."""
    f = trace.fine
    error = trace.torque_error_Nm
    after_snug = r1_window(trace, profile)
    before_snug = r0_window(trace, profile)
    windows = tool_windows(profile, trace)
    standstill = windows.standstill(f["time_s"])
    hold_error = hold_angle_error_rad(f, spring_stiffness_Nm_per_rad)[standstill]
    e1 = np.abs(error[after_snug])
    e0 = np.abs(error[before_snug])
    max_error = _max_abs(e1)
    max_error_before_snug = _max_abs(e0)
    rms_error = float(np.sqrt(np.mean(e1**2))) if e1.size else float("nan")
    standstill_deg = float(rad_to_deg(_max_abs(hold_error)))
    command = trace.control["voltage_command_V"]
    complete = trace.status == "completed"
    wall = trace.extra.get("wall_time_s", float("nan"))
    metrics = {
        "status": trace.status,
        "diverged": trace.status == "diverged",
        "message": trace.message,
        "max_torque_error_after_snug_Nm": max_error,
        "max_torque_error_pct": 100.0 * max_error / final_target_Nm,
        "rms_torque_error_after_snug_Nm": rms_error,
        "max_torque_error_before_snug_Nm": max_error_before_snug,
        "max_torque_error_after_snug_at_s": _peak_time_s(f["time_s"][after_snug], e1),
        "max_torque_error_before_snug_at_s": _peak_time_s(f["time_s"][before_snug], e0),
        "snug_s": windows.snug_s,
        "standstill_max_angle_error_deg": standstill_deg,
        "peak_voltage_V": _max_abs(f["voltage_V"]),
        "voltage_saturation_fraction": float(np.mean(np.abs(command) >= voltage_limit_V))
        if command.size else 0.0,
        "peak_current_A": _max_abs(f["current_A"]),
        "peak_tool_torque_Nm": _max_abs(f["spring_torque_Nm"]),
        "R0_pass": bool(complete and max_error_before_snug <= R0_FRACTION * final_target_Nm),
        "R1_pass": bool(complete and max_error <= R1_FRACTION * final_target_Nm),
        "R2_pass": bool(complete and standstill_deg <= R2_LIMIT_DEG),
        "sim_time_s": trace.sim_time_s,
        "wall_time_s": wall,
        "real_time_factor": trace.sim_time_s / wall if wall > 0 else float("nan"),
    }
    metrics.update(trace.extra.get("adaptation", {}))
    if trace.tool_results:
        metrics.update(trace.tool_results)
    else:
        metrics.update(profile_times(profile))
    return metrics


def profile_times(profile: SpeedProfile) -> dict[str, float]:
    """Segment durations as `profile_<segment>_s`; dt2, dt4, dt8 are the solved plateaus."""
    return {f"profile_{s.name.replace(' ', '_')}_s": s.duration_s for s in profile.segments}


PASS_RATE_CONFIDENCE = 0.95


def pass_rate_lower_bound(passes: int, runs: int, confidence: float = PASS_RATE_CONFIDENCE
                          ) -> float:
    """The smallest share of tightenings meeting a limit that `passes` of `runs` independent
    noise seeds support at `confidence` (one-sided Clopper-Pearson): the rate p at which
    seeing `passes` or more would happen only 1 - confidence of the time. 0 for no passes;
    (1 - confidence)^(1/runs) when every seed passes, so 5 seeds say little (>= 54.9 %) and
    400 seeds say >= 99.25 %."""
    if not 0 <= passes <= runs or runs == 0:
        raise ValueError(f"passes must be in [0, runs] and runs > 0, got {passes} of {runs}")
    if passes == 0:
        return 0.0
    from scipy.stats import beta  # only here: scipy.stats costs a fraction of a second

    return float(beta.ppf(1.0 - confidence, passes, runs - passes + 1))
