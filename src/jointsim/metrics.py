"""Requirement metrics of a run, computed from the signals at every physics step.

R1: after snug, while the tool turns, |T_m - T_ideal| <= 1 % of T_final.
R2: at standstill (tool speed zero, after the stop ramps) the motor holds the position the
    stopped screw demands: |theta - theta_r| <= 2 deg, with theta_r = theta_t + T_ideal / k_s.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .tool import SpeedProfile
from .trace import Trace
from .units import rad_to_deg

R1_FRACTION = 0.01
R2_LIMIT_DEG = 2.0
STANDSTILL_SEGMENTS = ("pause", "final hold")


def _window(t: np.ndarray, profile: SpeedProfile, names: tuple[str, ...]) -> np.ndarray:
    mask = np.zeros(t.shape, dtype=bool)
    for seg in profile.segments:
        if seg.name in names:
            mask |= (t >= seg.start_s) & (t <= seg.end_s)
    return mask


def r1_window(trace: Trace, profile: SpeedProfile) -> np.ndarray:
    """Physics steps after snug while the tool turns (standstill segments excluded)."""
    t = trace.fine["time_s"]
    snug = profile.segment("snug slowdown").end_s
    turning = (t >= snug) & (t <= profile.duration_s)
    return turning & ~_window(t, profile, STANDSTILL_SEGMENTS)


def compute_metrics(trace: Trace, profile: SpeedProfile, final_target_Nm: float,
                    spring_stiffness_Nm_per_rad: float, voltage_limit_V: float) -> dict[str, Any]:
    """The metrics of metrics.json (units in every key)."""
    f = trace.fine
    error = trace.torque_error_Nm
    after_snug = r1_window(trace, profile)
    standstill = _window(f["time_s"], profile, STANDSTILL_SEGMENTS)
    theta_r = f["tool_angle_rad"] + f["ideal_torque_Nm"] / spring_stiffness_Nm_per_rad
    hold_error = np.abs(f["motor_angle_rad"] - theta_r)[standstill]
    e1 = np.abs(error[after_snug])
    max_error = float(e1.max()) if e1.size else float("nan")
    rms_error = float(np.sqrt(np.mean(e1**2))) if e1.size else float("nan")
    standstill_deg = float(rad_to_deg(hold_error.max())) if hold_error.size else float("nan")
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
        "standstill_max_angle_error_deg": standstill_deg,
        "peak_voltage_V": float(np.abs(f["voltage_V"]).max()),
        "voltage_saturation_fraction": float(np.mean(np.abs(command) >= voltage_limit_V))
        if command.size else 0.0,
        "peak_current_A": float(np.abs(f["current_A"]).max()),
        "peak_tool_torque_Nm": float(np.abs(f["spring_torque_Nm"]).max()),
        "R1_pass": bool(complete and max_error <= R1_FRACTION * final_target_Nm),
        "R2_pass": bool(complete and standstill_deg <= R2_LIMIT_DEG),
        "sim_time_s": trace.sim_time_s,
        "wall_time_s": wall,
        "real_time_factor": trace.sim_time_s / wall if wall > 0 else float("nan"),
    }
    metrics.update(profile_times(profile))
    return metrics


def profile_times(profile: SpeedProfile) -> dict[str, float]:
    """Segment durations as `profile_<segment>_s`; dt2, dt4, dt8 are the solved plateaus."""
    return {f"profile_{s.name.replace(' ', '_')}_s": s.duration_s for s in profile.segments}
