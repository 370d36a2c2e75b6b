"""Rerun recordings of runs: time series, events, a torque-over-angle chart and a 3D drivetrain.

Everything that touches rerun lives here; the physics never imports it. A `RunRecorder` is a
simulation listener: it receives the trace in chunks (live, while the run goes on, or the whole
trace at once afterwards) and logs each chunk with batched `send_columns` calls on an explicit
`RecordingStream`, on the `sim_time` timeline (seconds).

What is logged at which rate:
- time series at the control rate, one row per control sample: exactly the rows of trace.csv
  (true states at the control instants, reference, torque error), plus the sensor readings, the
  voltage command and every controller telemetry key. The physics-step trace (5 steps per sample
  by default) is not logged: the metrics are computed from it, and the R1 violation events below
  carry the peak error found on it.
- the 3D drivetrain and the torque-over-angle curve at FRAME_PERIOD_S (1 kHz), enough for
  playback; a viewer shows at most a few hundred frames per second.
- events once: profile segment ends (snug, targets, stops), voltage saturation and R1 violation
  intervals (from the signals, at the end of the run); then, static, the verdict (from the same
  `compute_metrics` as metrics.json) and the R0 / R1 peaks found on the physics steps.

The entity layout is described in README.md, section "Recordings (rerun)".
"""

from __future__ import annotations

import math
import re
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from jointsim.engines.simulation import Bench
from jointsim.errors import JointsimError
from jointsim.joints.laws import JointLaw
from jointsim.results.metrics import (
    R0_FRACTION,
    R1_FRACTION,
    R2_LIMIT_DEG,
    compute_metrics,
    hold_angle_error_rad,
    r0_window,
    r1_window,
    tool_windows,
)
from jointsim.results.trace import Trace
from jointsim.tools.profile import SpeedProfile

APP_ID = "jointsim"
TIMELINE = "sim_time"
RRD_NAME = "run.rrd"
FRAME_PERIOD_S = 1e-3
"""Period of the 3D frames and of the torque-over-angle curve pieces (s)."""
TWIST_GAIN = 10.0
"""The spring fibres in the 3D view show the twist magnified this many times."""
MERGE_GAP_S = 1e-3
"""Saturation or R1 violation intervals closer than this (s) are reported as one event."""
TORQUE_COLORMAP = np.array([[33, 102, 172], [77, 175, 74], [255, 127, 0], [215, 25, 28]],
                           dtype=float)
"""Spring colour from |T_m| = 0 (blue) over green and orange to T_final (red), evenly spaced."""
LEGEND_STEPS = 5
"""Boxes of the spring's colour legend (0 .. T_final)."""
LEGEND_OFFSET = 0.4
"""The legend stands this fraction of the model's size beside it."""
CAMERA_DISTANCE = 1.25
"""Eye distance in radii of the model's bounding sphere (fits a ~50 deg field of view)."""


class RecordingError(JointsimError):
    """A recording cannot be written, read or shown (missing file, viewer unavailable)."""


# --------------------------------------------------------------------------- time series

@dataclass(frozen=True)
class Series:
    """One time series: entity path (below the run prefix), source column, legend, colour."""

    path: str
    column: str
    name: str
    color: tuple[int, int, int]
    width_px: float | None = None


TABLE_SERIES = (
    Series("torque/spring", "spring_torque_Nm", "T_m (spring)", (31, 119, 180)),
    Series("torque/ideal", "ideal_torque_Nm", "T_ideal", (150, 150, 150), width_px=4.0),
    Series("torque/error", "torque_error_Nm", "T_m - T_ideal", (214, 39, 40)),
    Series("angle/tool", "tool_angle_rad", "tool", (44, 160, 44)),
    Series("angle/motor", "motor_angle_rad", "motor", (31, 119, 180)),
    Series("angle/reference", "reference_motor_angle_rad", "reference", (148, 103, 189)),
    Series("speed/tool", "tool_speed_rad_s", "tool", (44, 160, 44)),
    Series("speed/motor", "motor_speed_rad_s", "motor", (31, 119, 180)),
    Series("electrical/current", "current_A", "current [A]", (23, 190, 207)),
    Series("electrical/voltage", "voltage_V", "voltage [V]", (188, 189, 34)),
)
"""The trace.csv columns (control instants), from `Trace.control_table()`. Legends stay short
(the unit is in the view's title) so that they cover little of the plot. T_ideal is a wide
neutral grey line under T_m: where the bench misses the joint, T_m leaves the grey."""

CONTROL_SERIES = (
    Series("electrical/voltage_command", "voltage_command_V", "command [V]", (140, 86, 75)),
    Series("sensors/current", "measured_current_A", "current [A]", (23, 190, 207)),
    Series("sensors/motor_angle", "measured_motor_angle_rad", "motor angle [rad]",
           (31, 119, 180)),
    Series("sensors/motor_speed", "measured_motor_speed_rad_s", "motor speed [rad/s]",
           (44, 160, 44)),
    Series("sensors/spring_torque", "measured_spring_torque_Nm", "spring torque [Nm]",
           (214, 39, 40)),
)
"""Control-sample signals from `Trace.control`; every other key there is controller telemetry."""

HOLD_ERROR = Series("standstill/hold_error_deg", "", "motor - screw position", (31, 119, 180))
"""theta - (theta_t + T_ideal / k_s) in degrees at the control instants: the R2 quantity."""

NOT_TELEMETRY = {"time_s"} | {s.column for s in CONTROL_SERIES}
LIMIT_COLOR = (150, 150, 150)
PEAK_COLOR = (0, 0, 0)


def telemetry_keys(control: dict[str, np.ndarray]) -> list[str]:
    """The controller's telemetry keys in a control table (whatever the controller defines)."""
    return [key for key in control if key not in NOT_TELEMETRY]


def _time_column(times_s: np.ndarray) -> rr.TimeColumn:
    """sim_time in whole nanoseconds, rounded (rerun would truncate the accumulated float time,
    putting t = 0.00415 s at 4149999 ns)."""
    nanoseconds = np.rint(np.asarray(times_s, dtype=float) * 1e9).astype(np.int64)
    return rr.TimeColumn(TIMELINE, duration=nanoseconds.astype("timedelta64[ns]"))


def _send_scalars(rec: rr.RecordingStream, path: str, times_s: np.ndarray,
                  values: np.ndarray) -> None:
    if len(times_s):
        rec.send_columns(path, indexes=[_time_column(times_s)],
                         columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=float)))


# --------------------------------------------------------------------------- events

@dataclass(frozen=True)
class Event:
    """A marker on the timeline: time (s), level (INFO / WARN / ERROR) and text."""

    time_s: float
    level: str
    text: str


PROFILE_EVENTS = {
    "ramp up": "rundown speed reached",
    "rundown": "slow-down before snug starts",
    "snug slowdown": "snug: the joint starts tightening",
    "first stage": "first target reached, first stop starts",
    "first stop": "first stop: tool at standstill",
    "pause": "second stage ramp starts",
    "second ramp": "second speed reached",
    "second stage": "final target reached, final stop starts",
    "final stop": "final stop: tool at standstill",
    "final hold": "end of the tool profile",
}
"""Text of the event at the end of each profile segment (keyed by segment name)."""


def intervals(mask: np.ndarray, times_s: np.ndarray, merge_gap_s: float = MERGE_GAP_S
              ) -> list[tuple[int, int]]:
    """[first, last] index pairs of the runs of True in `mask`; runs separated by less than
    `merge_gap_s` are merged (so a chattering signal gives one interval, not hundreds)."""
    padded = np.concatenate(([False], np.asarray(mask, dtype=bool), [False]))
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    runs = [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2], strict=True)]
    merged: list[tuple[int, int]] = []
    for first, last in runs:
        if merged and times_s[first] - times_s[merged[-1][1]] < merge_gap_s:
            merged[-1] = (merged[-1][0], last)
        else:
            merged.append((first, last))
    return merged


def profile_events(events: dict[str, float], t_end_s: float) -> list[Event]:
    """The profile segment ends that the run reached."""
    return [Event(t, "INFO", PROFILE_EVENTS.get(name, f"end of segment '{name}'"))
            for name, t in events.items() if t <= t_end_s + 1e-12]


def program_events(events: dict[str, float], t_end_s: float) -> list[Event]:
    """A program tool's events (`ProgramOutcome.events`: shut-offs, snug found, the result, the
    stop), a NOK result as a warning."""
    return [Event(t, "WARN" if name.startswith("program NOK") else "INFO", name)
            for name, t in events.items() if t <= t_end_s + 1e-12]


def saturation_events(trace: Trace, voltage_limit_V: float) -> list[Event]:
    """Intervals where the controller commands at least the voltage limit (as in the metrics)."""
    t, command = trace.control["time_s"], trace.control["voltage_command_V"]
    result = []
    for first, last in intervals(np.abs(command) >= voltage_limit_V, t):
        sign = "+" if command[first] > 0 else "-"
        result.append(Event(float(t[first]), "WARN",
                            f"voltage saturation at {sign}{voltage_limit_V:g} V for "
                            f"{(t[last] - t[first]) * 1e3:.2f} ms"))
    return result


def r1_events(trace: Trace, profile: SpeedProfile, final_target_Nm: float) -> list[Event]:
    """Intervals of physics steps where R1 is violated: |T_m - T_ideal| > 1 % of T_final after
    snug while the tool turns. Each event names the peak error in its interval."""
    t, error = trace.fine["time_s"], trace.torque_error_Nm
    limit = R1_FRACTION * final_target_Nm
    result = []
    for first, last in intervals(r1_window(trace, profile) & (np.abs(error) > limit), t):
        peak = first + int(np.argmax(np.abs(error[first:last + 1])))
        result.append(Event(float(t[first]), "ERROR",
                            f"R1 violated for {(t[last] - t[first]) * 1e3:.2f} ms: "
                            f"|T_m - T_ideal| up to {abs(error[peak]):.3f} Nm at "
                            f"t = {t[peak]:.5f} s (limit {limit:.2f} Nm)"))
    return result


def run_events(trace: Trace, profile: SpeedProfile, final_target_Nm: float,
               voltage_limit_V: float) -> list[Event]:
    """Every event of a run, in time order."""
    t = trace.fine["time_s"]
    t_end = float(t[-1]) if len(t) else 0.0
    found = profile_events(trace.events, t_end) if not trace.tool_results else \
        program_events(trace.events, t_end)
    found += saturation_events(trace, voltage_limit_V)
    found += r1_events(trace, profile, final_target_Nm)
    if trace.status != "completed":
        found.append(Event(t_end, "ERROR", f"run {trace.status}: {trace.message}"))
    return sorted(found, key=lambda e: e.time_s)


# --------------------------------------------------------------------------- verdict

def _figure(value: float | None, unit: str, digits: int = 3) -> str:
    if value is None or not math.isfinite(value):
        return "n/a"
    return f"{value:.{digits}f} {unit}"


def _pass(ok: bool) -> str:
    return "pass" if ok else "**FAIL**"


def verdict_text(metrics: dict[str, Any], final_target_Nm: float) -> str:
    """The verdict panel (markdown): R0, R1, R2 with their max error against the limit, and the
    key figures of metrics.json, formatted from the same metrics dictionary."""
    m = metrics
    r0_limit = _figure(R0_FRACTION * final_target_Nm, "Nm", 2)
    r1_limit = _figure(R1_FRACTION * final_target_Nm, "Nm", 2)
    result = "OK" if m["R0_pass"] and m["R1_pass"] and m["R2_pass"] else "NOK"
    lines = [
        f"**{result}**, run {m['status']}" + (f" ({m['message']})" if m["message"] else "")
        + f"; rms error after snug {_figure(m['rms_torque_error_after_snug_Nm'], 'Nm')}, "
        f"peak tool torque {_figure(m['peak_tool_torque_Nm'], 'Nm', 2)}, "
        f"peak voltage {_figure(m['peak_voltage_V'], 'V', 1)} (saturated "
        f"{_figure(100 * m['voltage_saturation_fraction'], '%', 1)} of samples), "
        f"peak current {_figure(m['peak_current_A'], 'A', 1)}",
        "",
        "| requirement | verdict | max error | limit |",
        "|---|---|---|---|",
        f"| R0 before snug, abs(T_m - T_ideal) | {_pass(m['R0_pass'])} | "
        f"{_figure(m['max_torque_error_before_snug_Nm'], 'Nm')} | {r0_limit} |",
        f"| R1 after snug, abs(T_m - T_ideal) | {_pass(m['R1_pass'])} | "
        f"{_figure(m['max_torque_error_after_snug_Nm'], 'Nm')} "
        f"({_figure(m['max_torque_error_pct'], '%', 2)} of T_final) | {r1_limit} |",
        f"| R2 standstill, motor - screw position | {_pass(m['R2_pass'])} | "
        f"{_figure(m['standstill_max_angle_error_deg'], 'deg')} | "
        f"{_figure(R2_LIMIT_DEG, 'deg', 1)} |",
    ]
    if m.get("tool_kind") in ("program", "nutrunner"):
        lines += ["", _program_verdict(m)]
    return "\n".join(lines)


def _program_verdict(m: dict[str, Any]) -> str:
    """What the program tool (or a nutrunner run by a program) experienced: its result, snug
    found, final torque and angle."""
    reason = f" ({m['program_reason']})" if m["program_reason"] else ""
    snug = _figure(m["snug_angle_found_deg"], "deg", 2) if m["snug_found"] else "not found"
    return (f"Tool program **{m['program']}: {m['program_result']}**{reason}; snug found "
            f"{snug} (the joint's {_figure(m['law_snug_angle_deg'], 'deg', 2)}), peak reading "
            f"{_figure(m['peak_torque_reading_Nm'], 'Nm', 2)}, final torque "
            f"{_figure(m['final_torque_Nm'], 'Nm', 2)}, final angle "
            f"{_figure(m['final_angle_deg'], 'deg', 2)}")


# --------------------------------------------------------------------------- torque over angle

CHART_W, CHART_H = 160.0, 100.0
"""Size of the torque-over-angle chart in 2D view units (the axes are drawn by us)."""
CHART_MARGIN_LEFT, CHART_MARGIN_BOTTOM, CHART_MARGIN_TOP = 20.0, 26.0, 14.0
"""Room left of, below and above the chart frame for the tick labels and the axis titles."""
LABEL_HALF_HEIGHT = 6.5
"""Half a label's height in chart units when the chart fills its default view."""
CURVE_STYLE = {"ideal": ((150, 150, 150), 1.2, 1.0), "spring": ((31, 119, 180), 0.4, 2.0)}
"""Colour, radius (chart units) and draw order of the curves: T_m thin on a wide grey T_ideal."""
AXIS_COLOR, GRID_COLOR = (90, 90, 90), (175, 175, 175)
"""Mid greys: readable on the viewer's light and dark themes."""


def _program_end_angle(bench: Bench, final_target_Nm: float, trace: Trace | None
                       ) -> float | None:
    """A program tool's last angle for the chart (rad): the run's, or before the run is over
    where the joint reaches 1.05 x the final target; None for the profile's tool."""
    if bench.tool is None:
        return None
    if trace is not None and len(trace.fine["tool_angle_rad"]):
        return float(trace.fine["tool_angle_rad"][-1])
    try:
        return bench.law.angle_at_torque(1.05 * final_target_Nm)
    except ValueError:
        return None


def _nice_step(span: float, ticks: int = 6) -> float:
    raw = span / ticks
    power = 10.0 ** math.floor(math.log10(raw))
    return next(m * power for m in (1.0, 2.0, 5.0, 10.0) if m * power >= raw)


class TorqueAngleChart:
    """Torque (Nm) over tool angle after snug (deg), drawn as 2D line strips with our own axes.

    The 2D view of rerun has image coordinates (y down, equal scales), so data are mapped into
    a CHART_W x CHART_H frame; the tick labels give the real values."""

    def __init__(self, law: JointLaw, profile: SpeedProfile, final_target_Nm: float,
                 end_angle_rad: float | None = None):
        """`end_angle_rad`: the tool's last angle when the profile does not say (a program)."""
        self.snug_rad = law.snug_angle_rad
        end = profile.segments[-1].end_angle_rad if end_angle_rad is None else end_angle_rad
        max_angle_deg = math.degrees(end - self.snug_rad)
        span = max(max_angle_deg, 1.0)
        self.x0, self.x1 = -0.25 * span, 1.05 * span
        peak = float(np.max(law.torque(np.array([end]))))
        self.y1 = 1.15 * max(final_target_Nm, peak)

    def to_chart(self, tool_angle_rad: np.ndarray, torque_Nm: np.ndarray) -> np.ndarray:
        x = (np.degrees(tool_angle_rad - self.snug_rad) - self.x0) / (self.x1 - self.x0)
        y = np.asarray(torque_Nm) / self.y1
        return np.column_stack([x * CHART_W, (1.0 - y) * CHART_H])

    def inside(self, tool_angle_rad: np.ndarray) -> np.ndarray:
        return np.degrees(tool_angle_rad - self.snug_rad) >= self.x0

    def log_axes(self, rec: rr.RecordingStream, root: str) -> None:
        """Frame, grid lines, tick labels and axis titles (static)."""
        x_step, y_step = _nice_step(self.x1 - self.x0), _nice_step(self.y1)
        x_ticks = np.arange(math.ceil(self.x0 / x_step), math.floor(self.x1 / x_step) + 1) * x_step
        y_ticks = np.arange(0.0, self.y1 + 1e-9, y_step)
        frame = [[0, 0], [CHART_W, 0], [CHART_W, CHART_H], [0, CHART_H], [0, 0]]
        grid = [self._vertical(x) for x in x_ticks] + [self._horizontal(y) for y in y_ticks]
        rec.log(f"{root}/frame", rr.LineStrips2D([frame], colors=[AXIS_COLOR], radii=0.3),
                static=True)
        rec.log(f"{root}/grid", rr.LineStrips2D(grid, colors=[GRID_COLOR], radii=0.12),
                static=True)
        # rerun draws a point's label centred *below* the point: the y tick labels are put half
        # a label height above their grid line, the titles below the tick labels.
        positions = [self._vertical(x)[0] + [0.0, 1.0] for x in x_ticks]
        positions += [self._horizontal(y)[0] - [9.0, LABEL_HALF_HEIGHT] for y in y_ticks]
        labels = [f"{x:g}" for x in x_ticks] + [f"{y:g}" for y in y_ticks]
        positions += [[CHART_W / 2, CHART_H + 13.0], [8.0, -CHART_MARGIN_TOP]]
        labels += ["tool angle after snug [deg]", "torque [Nm]"]
        rec.log(f"{root}/labels", rr.Points2D(positions, labels=labels, radii=0.01,
                                              colors=[AXIS_COLOR], show_labels=True),
                static=True)
        # the legend, in the top left corner (the curves start low on the left)
        names = {"ideal": "T_ideal (wide grey)", "spring": "T_m"}
        rec.log(f"{root}/legend", rr.Points2D(
            [[45.0, 3.0 + 10.0 * i] for i in range(len(names))], labels=list(names.values()),
            colors=[CURVE_STYLE[key][0] for key in names], radii=0.01, show_labels=True),
            static=True)

    def _vertical(self, x_deg: float) -> np.ndarray:
        u = (x_deg - self.x0) / (self.x1 - self.x0) * CHART_W
        return np.array([[u, CHART_H], [u, 0.0]])

    def _horizontal(self, torque_Nm: float) -> np.ndarray:
        v = (1.0 - torque_Nm / self.y1) * CHART_H
        return np.array([[0.0, v], [CHART_W, v]])


# --------------------------------------------------------------------------- 3D drivetrain

def _entity_name(name: str, fallback: str) -> str:
    return rr.escape_entity_path_part(name) if name else fallback


def _xyzw(wxyz: np.ndarray) -> np.ndarray:
    """MuJoCo quaternions are (w, x, y, z); rerun wants (x, y, z, w)."""
    return np.asarray(wxyz)[..., [1, 2, 3, 0]]


def _geom_archetype(model: mujoco.MjModel, g: int) -> Any | None:
    """The rerun primitive of a geom in its own frame (MuJoCo sizes are half sizes)."""
    kind, size = mujoco.mjtGeom(int(model.geom_type[g])), model.geom_size[g]
    color = np.clip(model.geom_rgba[g] * 255, 0, 255).astype(np.uint8)
    if model.geom_matid[g] >= 0:
        color = np.clip(model.mat_rgba[model.geom_matid[g]] * 255, 0, 255).astype(np.uint8)
    g_t = mujoco.mjtGeom
    if kind == g_t.mjGEOM_CYLINDER:
        return rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], colors=[color],
                              fill_mode="solid")
    if kind == g_t.mjGEOM_CAPSULE:
        return rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]],
                             translations=[[0, 0, -size[1]]], colors=[color])
    if kind == g_t.mjGEOM_BOX:
        return rr.Boxes3D(half_sizes=[size], colors=[color], fill_mode="solid")
    if kind in (g_t.mjGEOM_SPHERE, g_t.mjGEOM_ELLIPSOID):
        radii = [size[0]] * 3 if kind == g_t.mjGEOM_SPHERE else size
        return rr.Ellipsoids3D(half_sizes=[radii], colors=[color], fill_mode="solid")
    if kind == g_t.mjGEOM_PLANE:
        half = [size[0] or 1.0, size[1] or 1.0, 1e-4]
        return rr.Boxes3D(half_sizes=[half], colors=[color], fill_mode="solid")
    if kind == g_t.mjGEOM_MESH:
        mesh = model.geom_dataid[g]
        v0, nv = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        f0, nf = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
        return rr.Mesh3D(vertex_positions=model.mesh_vert[v0:v0 + nv],
                         triangle_indices=model.mesh_face[f0:f0 + nf], albedo_factor=color)
    return None  # height fields and SDFs are not drawn


def _geom_in_world(model: mujoco.MjModel, data: mujoco.MjData, g: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Centre and rotation (world frame) of a geom's bounding box (half sizes: geom_aabb[3:])."""
    rot = data.geom_xmat[g].reshape(3, 3)
    return data.geom_xpos[g] + rot @ model.geom_aabb[g, :3], rot


def _axial_extent(model: mujoco.MjModel, data: mujoco.MjData, body: int,
                  direction: np.ndarray) -> tuple[float, float] | None:
    """(min, max) of a body's geoms projected on `direction` (world frame), from their AABBs."""
    lo, hi = math.inf, -math.inf
    for g in np.flatnonzero(model.geom_bodyid == body):
        center, rot = _geom_in_world(model, data, g)
        half = float(np.abs(rot.T @ direction) @ model.geom_aabb[g, 3:])
        along = float(center @ direction)
        lo, hi = min(lo, along - half), max(hi, along + half)
    return (lo, hi) if lo <= hi else None


def geom_box(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """World-frame (min, max) corners of every geom's box at qpos = 0 (planes excluded: they are
    infinite to MuJoCo)."""
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for g in range(model.ngeom):
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            continue
        center, rot = _geom_in_world(model, data, g)
        half = np.abs(rot) @ model.geom_aabb[g, 3:]
        lo, hi = np.minimum(lo, center - half), np.maximum(hi, center + half)
    if not np.all(np.isfinite(lo)):
        lo, hi = np.full(3, -0.05), np.full(3, 0.05)
    return lo, hi


def view_direction(model: mujoco.MjModel) -> np.ndarray:
    """Unit vector the MJCF's free camera looks along (<visual><global azimuth elevation>)."""
    azimuth = math.radians(model.vis.global_.azimuth)
    elevation = math.radians(model.vis.global_.elevation)
    return np.array([math.cos(elevation) * math.cos(azimuth),
                     math.cos(elevation) * math.sin(azimuth), math.sin(elevation)])


def camera(model: mujoco.MjModel) -> rrb.EyeControls3D:
    """The MJCF's own free camera direction, aimed at the centre of the geoms and far enough
    for them (and the colour legend beside them) to fill the view."""
    forward = view_direction(model)
    lo, hi = geom_box(model)
    center = 0.5 * (lo + hi)
    radius = 0.5 * float(np.linalg.norm(hi - lo)) * (1.0 + LEGEND_OFFSET)
    return rrb.EyeControls3D(position=center - CAMERA_DISTANCE * radius * forward,
                             look_target=center, eye_up=[0.0, 0.0, 1.0])


def torque_colors(torque_Nm: np.ndarray, final_target_Nm: float) -> np.ndarray:
    """RGBA (uint8) of the spring by |T_m| / T_final on TORQUE_COLORMAP (clipped at T_final)."""
    fraction = np.clip(np.abs(np.asarray(torque_Nm, dtype=float)) / final_target_Nm, 0.0, 1.0)
    stops = np.linspace(0.0, 1.0, len(TORQUE_COLORMAP))
    rgb = np.column_stack([np.interp(fraction, stops, TORQUE_COLORMAP[:, c]) for c in range(3)])
    return np.column_stack([np.rint(rgb), np.full(len(rgb), 255)]).astype(np.uint8)


class DrivetrainScene:
    """The drivetrain drawn from its own MJCF: every body with its geoms, turning over time, and
    the spring as fibres between the bodies of the spring tendon's first two joints, twisted by
    TWIST_GAIN x the spring twist and coloured by |T_m| on TORQUE_COLORMAP, with a colour legend
    beside the model, a label giving T_m and the twist, and each body's name."""

    FIBRES, POINTS = 8, 12

    def __init__(self, model: mujoco.MjModel, spring_tendon: int, spring_stiffness: float,
                 final_target_Nm: float):
        self.model = model
        self.data = mujoco.MjData(model)
        self.k_s, self.final = spring_stiffness, final_target_Nm
        self.bodies = list(range(1, model.nbody))
        self.body_paths = [f"bodies/{_entity_name(model.body(b).name, f'body_{b}')}"
                           for b in self.bodies]
        adr, num = model.tendon_adr[spring_tendon], model.tendon_num[spring_tendon]
        self.coef = np.zeros(model.nq)
        joints = []
        for w in range(adr, adr + num):
            joint = int(model.wrap_objid[w])
            self.coef[model.jnt_qposadr[joint]] += model.wrap_prm[w]
            joints.append(joint)
        self.joints = joints[:2] if len(joints) >= 2 else joints * 2
        self.sign = float(np.sign(model.wrap_prm[adr]) or 1.0)
        mujoco.mj_kinematics(model, self.data)
        self.box = geom_box(model)
        self._fibre_geometry()

    def _fibre_geometry(self) -> None:
        """End points and radius of the spring fibres, from the pose at qpos = 0: they span the
        gap between the geoms of the two bodies (or the bodies' origins if the geoms overlap)."""
        m, d = self.model, self.data
        body_a, body_b = (int(m.jnt_bodyid[j]) for j in self.joints)
        self.body_a, self.body_b = body_a, body_b
        start, end = d.xpos[body_a].copy(), d.xpos[body_b].copy()
        if np.linalg.norm(end - start) < 1e-9:
            end = start + 0.05 * d.xaxis[self.joints[0]]
        direction = (end - start) / np.linalg.norm(end - start)
        ext_a, ext_b = (_axial_extent(m, d, b, direction) for b in (body_a, body_b))
        s0 = ext_a[1] if ext_a else float(start @ direction)
        s1 = ext_b[0] if ext_b else float(end @ direction)
        if s1 - s0 < 1e-3:
            s0, s1 = float(start @ direction), float(end @ direction)
        base = start - (start @ direction) * direction
        # Fibre ends in body frames, so they follow the bodies if these move (not only turn).
        self.ends_world = (base + s0 * direction, base + s1 * direction)
        self.direction = direction
        self.radius = max(0.2 * (s1 - s0), 2e-3)
        helper = np.array([1.0, 0, 0]) if abs(direction[0]) < 0.9 else np.array([0, 1.0, 0])
        self.u = np.cross(direction, helper)
        self.u /= np.linalg.norm(self.u)
        self.v = np.cross(direction, self.u)
        axis = d.xaxis[self.joints[0]]
        self.turn = 1.0 if axis @ direction >= 0 else -1.0

    def log_static(self, rec: rr.RecordingStream, root: str) -> None:
        m = self.model
        rec.log(root, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._log_labels(rec, root)
        self._log_legend(rec, root)
        for g in range(m.ngeom):
            shape = _geom_archetype(m, g)
            if shape is None:
                continue
            body = int(m.geom_bodyid[g])
            parent = "world" if body == 0 else self.body_paths[self.bodies.index(body)]
            path = f"{root}/{parent}/{_entity_name(m.geom(g).name, f'geom_{g}')}"
            rec.log(path, rr.Transform3D(translation=m.geom_pos[g],
                                         quaternion=_xyzw(m.geom_quat[g])), static=True)
            rec.log(path, shape, static=True)

    def _log_labels(self, rec: rr.RecordingStream, root: str) -> None:
        """Each body's name beside its geoms (in the body frame, so it turns with the body)."""
        m = self.model
        for body, path in zip(self.bodies, self.body_paths, strict=True):
            geoms = np.flatnonzero(m.geom_bodyid == body)
            reach = max((float(np.linalg.norm(m.geom_pos[g][:2]) + np.max(m.geom_aabb[g, 3:5]))
                         for g in geoms), default=0.0)
            rec.log(f"{root}/{path}/name", rr.Points3D([[reach * 1.1, 0.0, 0.0]], radii=1e-4,
                                                        labels=[m.body(body).name or path],
                                                        colors=[AXIS_COLOR], show_labels=True),
                    static=True)

    def _log_legend(self, rec: rr.RecordingStream, root: str) -> None:
        """The spring's colour scale: LEGEND_STEPS boxes beside the model, from |T_m| = 0 at one
        end of the model to T_final at the other, labelled in Nm."""
        lo, hi = self.box
        size = float(np.linalg.norm(hi - lo))
        side = self._side()
        start = 0.5 * (lo + hi) - 0.5 * (hi - lo) @ self.direction * self.direction
        base = start + LEGEND_OFFSET * size * side
        length = float((hi - lo) @ self.direction)
        steps = np.arange(LEGEND_STEPS)
        centers = base + ((steps + 0.5) / LEGEND_STEPS * length)[:, None] * self.direction
        torques = steps / (LEGEND_STEPS - 1) * self.final
        half = np.abs(self.direction) * 0.5 * length / LEGEND_STEPS + 0.03 * size * (
            1 - np.abs(self.direction))
        labels = [f"{t:g} Nm" + (" = T_final" if i == LEGEND_STEPS - 1 else "")
                  for i, t in enumerate(torques)]
        rec.log(f"{root}/spring_legend", rr.Boxes3D(centers=centers, half_sizes=[half],
                                                    colors=torque_colors(torques, self.final),
                                                    fill_mode="solid"), static=True)
        # the labels beside the boxes (rerun centres a label below its point)
        rec.log(f"{root}/spring_legend/labels",
                rr.Points3D(centers + 0.2 * size * side, radii=1e-4, labels=labels,
                            colors=[AXIS_COLOR], show_labels=True), static=True)

    def _side(self) -> np.ndarray:
        """Unit vector across the view, normal to the spring axis (the legend's side)."""
        side = np.cross(self.direction, -view_direction(self.model))
        norm = np.linalg.norm(side)
        return side / norm if norm > 1e-9 else self.u

    def log_frames(self, rec: rr.RecordingStream, root: str, times_s: np.ndarray,
                   qpos: np.ndarray) -> None:
        """Body poses and spring fibres at the given instants (one row per instant)."""
        if not len(times_s):
            return
        m, d = self.model, self.data
        n = len(times_s)
        pos = np.zeros((len(self.bodies), n, 3))
        quat = np.zeros((len(self.bodies), n, 4))
        angles = np.zeros((2, n))
        for k in range(n):
            d.qpos[:] = qpos[k]
            mujoco.mj_kinematics(m, d)
            pos[:, k] = d.xpos[1:]
            quat[:, k] = d.xquat[1:]
            angles[:, k] = [d.qpos[m.jnt_qposadr[j]] for j in self.joints]
        index = [_time_column(times_s)]
        for i, path in enumerate(self.body_paths):
            rec.send_columns(f"{root}/{path}", indexes=index, columns=rr.Transform3D.columns(
                translation=pos[i], quaternion=_xyzw(quat[i])))
        twist = qpos @ self.coef
        strips, colors = self._fibres(angles[0], twist)
        columns = rr.LineStrips3D.columns(strips=strips.reshape(-1, self.POINTS, 3),
                                          colors=colors.repeat(self.FIBRES, axis=0))
        rec.send_columns(f"{root}/spring_twist", indexes=index,
                         columns=columns.partition([self.FIBRES] * n))
        a, b = self.ends_world
        lo, hi = self.box
        where = 0.5 * (a + b) - 0.5 * float(np.linalg.norm(hi - lo)) * self._side()
        labels = [f"T_m {self.k_s * x:.1f} Nm, twist {math.degrees(x):.2f} deg" for x in twist]
        rec.send_columns(f"{root}/spring_torque", indexes=index, columns=rr.Points3D.columns(
            positions=np.tile(where, (n, 1)), labels=labels, radii=np.full(n, 1e-4),
            colors=np.tile(AXIS_COLOR, (n, 1)),
            show_labels=np.ones(n, dtype=bool)).partition([1] * n))

    def _fibres(self, angle_a: np.ndarray, twist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, FIBRES, POINTS, 3) fibre points and (n, 4) colours."""
        s = np.linspace(0.0, 1.0, self.POINTS)
        phase = 2 * np.pi * np.arange(self.FIBRES) / self.FIBRES
        psi = self.turn * (angle_a[:, None, None] + phase[None, :, None]
                           - TWIST_GAIN * self.sign * twist[:, None, None] * s[None, None, :])
        a, b = self.ends_world
        axial = a + s[:, None] * (b - a)
        ring = self.radius * (np.cos(psi)[..., None] * self.u + np.sin(psi)[..., None] * self.v)
        return axial[None, None] + ring, torque_colors(twist * self.k_s, self.final)


# --------------------------------------------------------------------------- the recorder

def _entity_prefix(prefix: str) -> str:
    prefix = prefix.strip("/")
    return f"/{prefix}/" if prefix else "/"


class RunRecorder:
    """Logs one run into `rec` under `prefix` (e.g. "" for a run, "pid/" in a comparison).

    Call it with each trace chunk (it is a simulation `Listener`), then `finish(trace)` with the
    whole trace for the events."""

    def __init__(self, rec: rr.RecordingStream, bench: Bench, final_target_Nm: float,
                 prefix: str = "", trace: Trace | None = None):
        """`trace`: the finished run when it is known before logging (its program's windows
        then place the marks, and its last angle the chart)."""
        self.rec, self.bench, self.final = rec, bench, final_target_Nm
        self.root = _entity_prefix(prefix)
        plant = bench.drivetrain.parameters()
        self.v_max, self.k_s = plant.voltage_limit_V, plant.spring_stiffness_Nm_per_rad
        self.marks = Marks.of(bench, final_target_Nm, trace)
        self.period_s = bench.run.substeps() * bench.run.timestep_s
        self.frame_stride = max(1, round(FRAME_PERIOD_S / self.period_s))
        self.samples_seen = 0
        self.chart = TorqueAngleChart(bench.law, bench.profile, final_target_Nm,
                                      _program_end_angle(bench, final_target_Nm, trace))
        self.scene = DrivetrainScene(bench.drivetrain.model, bench.drivetrain.spring_tendon,
                                     self.k_s, final_target_Nm)
        self._last_chart_point: dict[str, tuple[float, float]] = {}
        self._styled_telemetry: set[str] = set()
        self._log_static()

    def path(self, relative: str) -> str:
        return f"{self.root}{relative}"

    def _log_static(self) -> None:
        rec, p = self.rec, self.path
        for s in TABLE_SERIES + CONTROL_SERIES:
            widths = None if s.width_px is None else [s.width_px]
            rec.log(p(s.path), rr.SeriesLines(colors=[s.color], names=[s.name], widths=widths),
                    static=True)
        limits = {"torque/r1_band": f"{R1_FRACTION * 100:g} % T_final",
                  "electrical/voltage_limit": "v_max",
                  "standstill/r2_limit": f"{R2_LIMIT_DEG:g} deg"}
        for path, what in limits.items():
            for side, sign in (("upper", "+"), ("lower", "-")):
                rec.log(p(f"{path}/{side}"), rr.SeriesLines(colors=[LIMIT_COLOR],
                                                            names=[f"{sign}{what}"]), static=True)
        rec.log(p("torque/events"), rr.SeriesPoints(colors=[(255, 215, 0)], markers=["diamond"],
                                                    marker_sizes=[8.0], names=["events"]),
                static=True)
        rec.log(p("torque/peaks"), rr.SeriesPoints(colors=[PEAK_COLOR], markers=["cross"],
                                                   marker_sizes=[6.0],
                                                   names=["max error (R0, R1)"]), static=True)
        rec.log(p(HOLD_ERROR.path), rr.SeriesLines(colors=[HOLD_ERROR.color],
                                                   names=[HOLD_ERROR.name]), static=True)
        rec.log(p(MARKS_PATH), self.marks.as_components(), static=True)
        self.chart.log_axes(rec, p("torque_angle").rstrip("/"))
        self.scene.log_static(rec, p("drivetrain").rstrip("/"))

    def __call__(self, chunk: Trace) -> None:
        """Log one chunk of trace (only its control samples; see the module docstring)."""
        table = chunk.control_table()
        t = table["time_s"]
        if not len(t):
            return
        rec, p = self.rec, self.path
        for s in TABLE_SERIES:
            _send_scalars(rec, p(s.path), t, table[s.column])
        for s in CONTROL_SERIES:
            _send_scalars(rec, p(s.path), t, chunk.control[s.column])
        hold = np.degrees(hold_angle_error_rad(table, self.k_s))
        _send_scalars(rec, p(HOLD_ERROR.path), t, hold)
        for key in telemetry_keys(chunk.control):
            if key not in self._styled_telemetry:
                rec.log(p(f"controller/{key}"), rr.SeriesLines(names=[key]), static=True)
                self._styled_telemetry.add(key)
            _send_scalars(rec, p(f"controller/{key}"), t, chunk.control[key])
        self._log_limits(t)
        first = self.samples_seen
        self.samples_seen += len(t)
        frames = np.flatnonzero((first + np.arange(len(t))) % self.frame_stride == 0)
        # the bench's own joints come first (a coupled tool's follow): the scene is the bench's
        self.scene.log_frames(rec, p("drivetrain").rstrip("/"), t[frames],
                              chunk.qpos[chunk.control_index[frames],
                                         :self.bench.drivetrain.model.nq])
        for name, column in (("ideal", "ideal_torque_Nm"), ("spring", "spring_torque_Nm")):
            self._log_curve(name, t, table["tool_angle_rad"], table[column])

    def _log_limits(self, t: np.ndarray) -> None:
        """Constant lines as two points per chunk (chunks follow each other, so they join)."""
        ends = np.array([t[0], t[-1]])
        for side, sign in (("upper", 1.0), ("lower", -1.0)):
            _send_scalars(self.rec, self.path(f"electrical/voltage_limit/{side}"), ends,
                          np.full(2, sign * self.v_max))
            _send_scalars(self.rec, self.path(f"standstill/r2_limit/{side}"), ends,
                          np.full(2, sign * R2_LIMIT_DEG))
        snug = self.marks.snug_s
        if t[-1] >= snug:
            band = np.array([max(t[0], snug), t[-1]])
            for side, sign in (("upper", 1.0), ("lower", -1.0)):
                _send_scalars(self.rec, self.path(f"torque/r1_band/{side}"), band,
                              np.full(2, sign * R1_FRACTION * self.final))

    def _log_curve(self, name: str, t: np.ndarray, angle: np.ndarray, torque: np.ndarray) -> None:
        """The torque-over-angle curve as one strip per frame period, each logged at its first
        instant: with the view's time range (-inf, cursor] the curve grows during playback."""
        previous = self._last_chart_point.get(name)
        self._last_chart_point[name] = (float(angle[-1]), float(torque[-1]))
        if previous is not None:
            angle, torque = np.r_[previous[0], angle], np.r_[previous[1], torque]
            t = np.r_[t[0], t]
        keep = self.chart.inside(angle)
        if not keep.any():
            return
        angle, torque, t = angle[keep], torque[keep], t[keep]
        points = self.chart.to_chart(angle, torque)
        starts = np.arange(0, max(len(points) - 1, 1), self.frame_stride)
        strips = [points[i:i + self.frame_stride + 1] for i in starts]
        # Colour and width go with every strip: a static value would hide the temporal strips.
        color, radius, order = CURVE_STYLE[name]
        n = len(strips)
        columns = rr.LineStrips2D.columns(strips=strips, colors=[color] * n, radii=[radius] * n,
                                          draw_order=[order] * n)
        self.rec.send_columns(self.path(f"torque_angle/{name}"),
                              indexes=[_time_column(t[starts])],
                              columns=columns.partition([1] * len(strips)))

    def finish(self, trace: Trace) -> list[Event]:
        """Log the events, the verdict and the error peaks of the whole run; returns the events.
        The verdict comes from the same `compute_metrics` as metrics.json."""
        plant = self.bench.drivetrain.parameters()
        metrics = compute_metrics(trace, self.bench.profile, self.final, self.k_s,
                                  plant.voltage_limit_V)
        self.rec.log(self.path("verdict"), rr.TextDocument(verdict_text(metrics, self.final),
                                                           media_type="text/markdown"),
                     static=True)
        self._log_peaks(trace)
        events = run_events(trace, self.bench.profile, self.final, self.v_max)
        if not events or trace.fine["time_s"].size == 0:  # a run that failed at its start
            return events
        times = np.array([e.time_s for e in events])
        self.rec.send_columns(self.path("events"), indexes=[_time_column(times)],
                              columns=rr.TextLog.columns(text=[e.text for e in events],
                                                         level=[e.level for e in events]))
        fine = trace.fine
        marker = np.interp(times, fine["time_s"], fine["spring_torque_Nm"])
        _send_scalars(self.rec, self.path("torque/events"), times, marker)
        return events

    def _log_peaks(self, trace: Trace) -> None:
        """The largest |T_m - T_ideal| before and after snug, found on the physics steps (the
        metrics' R0 and R1 figures), as markers on the error plots."""
        t, error = trace.fine["time_s"], trace.torque_error_Nm
        peaks = []
        for window in (r0_window(trace, self.bench.profile), r1_window(trace, self.bench.profile)):
            if window.any():
                inside = np.flatnonzero(window)
                peaks.append(inside[np.argmax(np.abs(error[inside]))])
        if peaks:
            _send_scalars(self.rec, self.path("torque/peaks"), t[peaks], error[peaks])


# --------------------------------------------------------------------------- blueprints

AGGREGATION = rr.components.AggregationPolicy.MinMax
"""How a time series view draws the samples that fall on one pixel: their min and max, so that a
plotted peak is the sample's peak (the default, averaging, halves a one-sample spike)."""
ERROR_RANGE = 3.0
"""The error views show +-ERROR_RANGE x the R1 limit, so the band is always readable."""
R2_RANGE = 1.5
"""The R2 view shows +-R2_RANGE x the R2 limit."""
VOLTAGE_RANGE = 1.15
"""The electrical views show +-VOLTAGE_RANGE x v_max: the limit lines stay in sight."""
ZOOM_MARGIN_S = 5e-3
"""The zoomed views start this long before snug and end this long after the final stop (s)."""
MARKS_PATH = "marks"


@dataclass(frozen=True)
class Marks:
    """What the layout needs from the run: snug (s), the end of the final stop (s), the R1
    limit (Nm) and the voltage limit (V). Also logged (static, `marks`), so that a comparison
    can lay out runs it only reads."""

    snug_s: float
    final_stop_s: float
    r1_limit_Nm: float
    voltage_limit_V: float

    @classmethod
    def of(cls, bench: Bench, final_target_Nm: float, trace: Trace | None = None) -> Marks:
        """The profile's marks, or a program run's from what it did (`trace`; before the run
        is over: snug at 0 and the stop at the longest the program can last)."""
        windows = tool_windows(bench.profile, trace)
        return cls(windows.snug_s, windows.final_stop_s, R1_FRACTION * final_target_Nm,
                   bench.drivetrain.parameters().voltage_limit_V)

    def as_components(self) -> rr.AnyValues:
        return rr.AnyValues(**{f.name: getattr(self, f.name) for f in fields(self)})

    @classmethod
    def read(cls, chunks: Sequence[Any]) -> Marks | None:
        """The marks logged in a recording's chunks (None in a recording without them)."""
        for chunk in chunks:
            if chunk.is_static and str(chunk.entity_path).strip("/") == MARKS_PATH:
                batch = chunk.to_record_batch()
                values = {}
                for name in (f.name for f in fields(cls)):
                    column = next(c for c in batch.schema.names if c.split(":")[-1] == name)
                    values[name] = float(batch.column(column).to_pylist()[0][0])
                return cls(**values)
        return None

    @staticmethod
    def spanning(marks: Sequence[Marks | None]) -> Marks | None:
        """One set of marks for runs shown together: the earliest snug, the latest stop."""
        known = [m for m in marks if m is not None]
        if not known:
            return None
        return Marks(min(m.snug_s for m in known), max(m.final_stop_s for m in known),
                     min(m.r1_limit_Nm for m in known), max(m.voltage_limit_V for m in known))

    def zoom(self) -> tuple[float, float]:
        return self.snug_s - ZOOM_MARGIN_S, self.final_stop_s + ZOOM_MARGIN_S


def _time_series(origin: str, contents: Sequence[str], name: str,
                 y_range: tuple[float, float] | None = None,
                 x_range: tuple[float, float] | None = None) -> rrb.TimeSeriesView:
    """A time series view with min/max aggregation and the legend in the top left corner (where
    the torque, angle and speed curves start low); optional fixed y and time ranges."""
    axis_x = None
    if x_range is not None:
        axis_x = rrb.TimeAxis(view_range=rr.TimeRange(
            start=rrb.TimeRangeBoundary.absolute(seconds=x_range[0]),
            end=rrb.TimeRangeBoundary.absolute(seconds=x_range[1])))
    return rrb.TimeSeriesView(
        origin=origin, contents=list(contents), name=name,
        defaults=[rr.SeriesLines.from_fields(aggregation_policy=AGGREGATION)],
        plot_legend=rrb.PlotLegend(corner="LeftTop"),
        axis_y=rrb.ScalarAxis(range=y_range) if y_range is not None else None,
        axis_x=axis_x)


def _symmetric(limit: float | None, factor: float) -> tuple[float, float] | None:
    return None if limit is None else (-factor * limit, factor * limit)


def _error_range(marks: Marks | None) -> tuple[float, float] | None:
    return _symmetric(marks.r1_limit_Nm if marks else None, ERROR_RANGE)


def _voltage_range(marks: Marks | None) -> tuple[float, float] | None:
    return _symmetric(marks.voltage_limit_V if marks else None, VOLTAGE_RANGE)


def _signal_views(r: str, marks: Marks | None, zoomed: bool) -> list[rrb.TimeSeriesView]:
    """Torque, torque error (with the R1 band and the R0/R1 peaks) and electrical views of the
    run under root `r`, over the whole run or zoomed on snug -> final stop."""
    x_range = marks.zoom() if zoomed and marks is not None else None
    where = ", snug -> final stop" if zoomed else ""
    return [
        _time_series(f"{r}torque", ["$origin/spring", "$origin/ideal", "$origin/events"],
                     f"torque [Nm]{where}", x_range=x_range),
        _time_series(f"{r}torque", ["$origin/error", "$origin/r1_band/**", "$origin/peaks"],
                     f"torque error [Nm], limit +-1 % T_final{where}", _error_range(marks),
                     x_range),
        _time_series(f"{r}electrical", ["$origin/**"], f"electrical{where}",
                     _voltage_range(marks), x_range),
    ]


def _verdict_view(r: str, name: str = "verdict") -> rrb.TextDocumentView:
    return rrb.TextDocumentView(origin=f"{r}verdict", name=name)


def run_views(prefix: str = "", title: str = "", eye: rrb.EyeControls3D | None = None,
              marks: Marks | None = None) -> rrb.Container:
    """The default layout of one run: the verdict and the event log on top; below, the whole run
    (torque, error, electrical, then R2 / angles / speeds tabs), the same zoomed on snug ->
    final stop (with `marks`), and the 3D drivetrain, the torque-over-angle chart and sensors /
    controller tabs."""
    r = _entity_prefix(prefix)
    r2_range = (-R2_RANGE * R2_LIMIT_DEG, R2_RANGE * R2_LIMIT_DEG)
    whole = rrb.Vertical(
        *_signal_views(r, marks, zoomed=False),
        rrb.Tabs(_time_series(f"{r}standstill", ["$origin/**"],
                              "R2: motor - screw position [deg]", r2_range),
                 _time_series(f"{r}angle", ["$origin/**"], "angles [rad]"),
                 _time_series(f"{r}speed", ["$origin/**"], "speeds [rad/s]")),
        row_shares=[3, 4, 3, 3])
    chart = rrb.Spatial2DView(
        origin=f"{r}torque_angle", name="torque over tool angle",
        visual_bounds=rrb.VisualBounds2D(x_range=[-CHART_MARGIN_LEFT, CHART_W + 4.0],
                                         y_range=[-CHART_MARGIN_TOP - 2.0,
                                                  CHART_H + CHART_MARGIN_BOTTOM]),
        time_ranges=[rrb.VisibleTimeRange(TIMELINE, start=rrb.TimeRangeBoundary.infinite(),
                                          end=rrb.TimeRangeBoundary.cursor_relative())])
    side = rrb.Vertical(
        rrb.Spatial3DView(origin=f"{r}drivetrain", eye_controls=eye,
                          name=f"drivetrain (spring twist x{TWIST_GAIN:g})"),
        chart,
        rrb.Tabs(_time_series(f"{r}sensors", ["$origin/**"], "sensors"),
                 _time_series(f"{r}controller", ["$origin/**"], "controller / observer")),
        row_shares=[3, 3, 2])
    columns: list[rrb.Container] = [whole]
    if marks is not None:
        columns.append(rrb.Vertical(*_signal_views(r, marks, zoomed=True), row_shares=[3, 4, 3]))
    top = rrb.Horizontal(_verdict_view(r), rrb.TextLogView(origin=f"{r}events", name="events"))
    return rrb.Vertical(top, rrb.Horizontal(*columns, side), row_shares=[1.15, 4],
                        name=title or None)


def run_blueprint(model: mujoco.MjModel | None = None, marks: Marks | None = None
                  ) -> rrb.Blueprint:
    """The blueprint of one run; with the drivetrain model, the 3D view starts at a camera
    fitted to it; with the run's `marks`, the error views have a fixed range and the zoomed
    column exists. Rerun's own side and time panels start collapsed."""
    eye = camera(model) if model is not None else None
    return rrb.Blueprint(run_views(eye=eye, marks=marks), collapse_panels=True)


def comparison_blueprint(labels: Sequence[str], marks: Marks | None = None) -> rrb.Blueprint:
    """The verdicts side by side; errors, torques and voltages of all runs overlaid (whole run
    and zoomed on snug -> final stop); then one tab per run with its usual layout."""
    roots = [_entity_prefix(label) for label in labels]

    def overlays(zoomed: bool) -> rrb.Vertical:
        x_range = marks.zoom() if zoomed and marks is not None else None
        where = ", snug -> final stop" if zoomed else ""
        return rrb.Vertical(
            _time_series("/", [f"{r}torque/error" for r in roots]
                         + [f"{roots[0]}torque/r1_band/**"] + [f"{r}torque/peaks" for r in roots],
                         f"torque error [Nm], all runs{where}", _error_range(marks), x_range),
            _time_series("/", [f"{r}torque/spring" for r in roots] + [f"{roots[0]}torque/ideal"],
                         f"spring torque [Nm], all runs{where}", x_range=x_range),
            _time_series("/", [f"{r}electrical/voltage" for r in roots]
                         + [f"{roots[0]}electrical/voltage_limit/**"],
                         f"voltage [V], all runs{where}", _voltage_range(marks), x_range),
            row_shares=[4, 3, 3])

    columns = [overlays(False)] + ([overlays(True)] if marks is not None else [])
    overlay = rrb.Vertical(
        rrb.Horizontal(*[_verdict_view(r, label) for r, label in zip(roots, labels, strict=True)]),
        rrb.Horizontal(*columns),
        rrb.TextLogView(origin="/", contents=[f"{r}events" for r in roots], name="events"),
        row_shares=[3, 8, 2], name="overlay")
    tabs = [overlay] + [run_views(label, title=label, marks=marks) for label in labels]
    return rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=True)


# --------------------------------------------------------------------------- streams and files

def new_stream(name: str) -> rr.RecordingStream:
    """An explicit (non-global) stream with a fresh recording id, so that streams created in one
    process (tests, comparisons) never merge in a viewer."""
    rec = rr.RecordingStream(APP_ID, recording_id=str(uuid.uuid4()))
    rec.send_recording_name(name)
    return rec


def write_recording(bench: Bench, trace: Trace, final_target_Nm: float, path: Path,
                    name: str = "run") -> list[Event]:
    """Write the recording of a finished run (all of its trace as one chunk) to `path`."""
    rec = new_stream(name)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec.save(path, default_blueprint=run_blueprint(bench.drivetrain.model,
                                                   Marks.of(bench, final_target_Nm, trace)))
    recorder = RunRecorder(rec, bench, final_target_Nm, trace=trace)
    recorder(trace)
    events = recorder.finish(trace)
    rec.flush()
    rec.disconnect()
    return events


def _run_label(run_dir: Path, taken: set[str]) -> str:
    label = re.sub(r"[^A-Za-z0-9_-]+", "_", run_dir.resolve().name) or "run"
    unique, n = label, 1
    while unique in taken:
        n += 1
        unique = f"{label}_{n}"
    taken.add(unique)
    return unique


def rrd_of(path: Path) -> Path:
    """The recording of a run folder, or `path` itself if it is an .rrd file."""
    rrd = path / RRD_NAME if path.is_dir() else path
    if not rrd.is_file():
        hint = " (was it run with --no-rrd?)" if path.is_dir() else ""
        raise RecordingError(f"{rrd}: no recording found{hint}")
    return rrd


RUN_FAMILIES = (
    ((8, 69, 148), (49, 130, 189), (107, 174, 214)),     # blues
    ((0, 109, 44), (49, 163, 84), (116, 196, 118)),      # greens
    ((84, 39, 143), (117, 107, 177), (158, 154, 200)),   # purples
    ((166, 54, 3), (230, 85, 13), (253, 141, 60)),       # oranges
    ((1, 108, 89), (28, 144, 153), (103, 169, 207)),     # teals
    ((152, 0, 67), (221, 28, 119), (223, 101, 176)),     # magentas
)
"""One colour family per run in a comparison: (error, T_m, voltage) in dark, mid, light shades.
T_ideal and the limits stay neutral grey; no family is red (a single run's error colour)."""
OVERLAY_WIDTH_PX = 1.5
"""Line width of the run drawn last in a comparison's overlays; each run drawn before it gets
this much more."""


def compare_runs(paths: Sequence[Path], out: Path) -> list[str]:
    """One recording with each run's recording under its own prefix (the run folder's name);
    returns the prefixes. Runs keep their layout; each run gets its own colour family."""
    if not paths:
        raise RecordingError("compare: give at least one run folder or .rrd file")
    taken: set[str] = set()
    sources = [(rrd_of(Path(p)), _run_label(Path(p), taken)) for p in paths]
    labels = [label for _, label in sources]
    recordings = []
    for rrd, _ in sources:
        try:
            recordings.append(RrdReader(rrd).stream().to_chunks())
        except Exception as exc:  # noqa: BLE001 - rerun raises several types for bad files
            raise RecordingError(f"{rrd}: not a readable rerun recording: {exc}") from None
    marks = Marks.spanning([Marks.read(chunks) for chunks in recordings])
    rec = new_stream("comparison: " + ", ".join(labels))
    out.parent.mkdir(parents=True, exist_ok=True)
    rec.save(out, default_blueprint=comparison_blueprint(labels, marks))
    # The viewer draws the runs in entity-path order, the later ones on top: the earlier a run
    # is drawn, the wider its lines, so that it stays visible around the others.
    draw_rank = {label: rank for rank, label in enumerate(sorted(labels))}
    for i, (chunks, label) in enumerate(zip(recordings, labels, strict=True)):
        rec.send_chunks(c.with_entity_path(f"/{label}{c.entity_path}") for c in chunks)
        family = RUN_FAMILIES[i % len(RUN_FAMILIES)]
        width = OVERLAY_WIDTH_PX * (1 + len(labels) - 1 - draw_rank[label])
        for series, what, color in (("torque/error", "error", family[0]),
                                    ("torque/spring", "T_m", family[1]),
                                    ("electrical/voltage", "voltage", family[2])):
            rec.log(f"/{label}/{series}", rr.SeriesLines(colors=[color], widths=[width],
                                                         names=[f"{label}: {what}"]),
                    static=True)
        rec.log(f"/{label}/torque/peaks", rr.SeriesPoints(colors=[family[0]],
                                                          names=[f"{label}: max error"]),
                static=True)
    rec.flush()
    rec.disconnect()
    return labels


# --------------------------------------------------------------------------- fidelity

FIDELITY_COLORS = {0: (150, 150, 150), 1: (31, 119, 180)}
"""The first run (the real screw) wide and grey, the second (the bench) thin and blue over it."""
FIDELITY_DECIMATION = 5
"""Physics steps per logged row (20 kHz at the default 10 us step)."""


def _fidelity_axes(rec: rr.RecordingStream, angle_deg: tuple[float, float],
                   torque_Nm: float) -> None:
    """Frame and labelled ticks of the torque-over-angle chart (static)."""
    frame = [[0, 0], [CHART_W, 0], [CHART_W, CHART_H], [0, CHART_H], [0, 0]]
    rec.log("torque_angle/frame", rr.LineStrips2D([frame], colors=[AXIS_COLOR], radii=0.3),
            static=True)
    x_step, y_step = _nice_step(angle_deg[1] - angle_deg[0]), _nice_step(torque_Nm)
    x_ticks = np.arange(math.ceil(angle_deg[0] / x_step), math.floor(angle_deg[1] / x_step) + 1)
    x_ticks = x_ticks * x_step
    y_ticks = np.arange(0.0, torque_Nm + 1e-9, y_step)
    u = (x_ticks - angle_deg[0]) / (angle_deg[1] - angle_deg[0]) * CHART_W
    v = (1.0 - y_ticks / torque_Nm) * CHART_H
    grid = [[[x, CHART_H], [x, 0.0]] for x in u] + [[[0.0, y], [CHART_W, y]] for y in v]
    rec.log("torque_angle/grid", rr.LineStrips2D(grid, colors=[GRID_COLOR], radii=0.12),
            static=True)
    positions = [[x, CHART_H + 1.0] for x in u] + [[-9.0, y - LABEL_HALF_HEIGHT] for y in v]
    positions += [[CHART_W / 2, CHART_H + 13.0], [8.0, -CHART_MARGIN_TOP]]
    labels = [f"{x:g}" for x in x_ticks] + [f"{y:g}" for y in y_ticks]
    labels += ["socket angle after snug [deg]", "shaft torque [Nm]"]
    rec.log("torque_angle/labels", rr.Points2D(positions, labels=labels, radii=0.01,
                                               colors=[AXIS_COLOR], show_labels=True),
            static=True)


def record_fidelity(path: Path, law: JointLaw, final_target_Nm: float,
                    runs: dict[str, Any], report: str) -> None:
    """One recording of a fidelity study: each run's tool (a `ToolRecord`) under its own name
    (shaft torque, socket angle and speed, motor current, speed reference, the program's torque
    reading) overlaid in time, their torque-over-angle curves after snug overlaid in one chart,
    and the report as text."""
    rec = new_stream("fidelity")
    path.parent.mkdir(parents=True, exist_ok=True)
    names = {name: _entity_name(name, f"run{k}") for k, name in enumerate(runs)}
    signals = {"torque": ("shaft_torque_Nm", "torque_reading_Nm"),
               "angle": ("output_angle_rad",), "speed": ("output_speed_rad_s",
                                                         "reference_rad_s"),
               "current": ("current_A",)}
    views = [rrb.TextDocumentView(origin="report", name="fidelity")]
    for group, keys in signals.items():
        contents = [f"{names[n]}/{group}/{key}" for n in runs for key in keys]
        views.append(_time_series("/", contents, group))
    chart = rrb.Spatial2DView(
        origin="torque_angle", name="shaft torque over socket angle after snug",
        visual_bounds=rrb.VisualBounds2D(x_range=[-CHART_MARGIN_LEFT, CHART_W + 4.0],
                                         y_range=[-CHART_MARGIN_TOP - 2.0,
                                                  CHART_H + CHART_MARGIN_BOTTOM]))
    rec.save(path, default_blueprint=rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(*views[:3]), rrb.Vertical(chart, *views[3:])),
        collapse_panels=True))
    rec.log("report", rr.TextDocument(f"```\n{report}\n```", media_type="text/markdown"),
            static=True)
    snug = law.snug_angle_rad
    end_deg = max(math.degrees(float(np.max(r.output_angle_rad)) - snug) for r in runs.values())
    top = 1.15 * max(final_target_Nm, max(float(np.max(r.shaft_torque_Nm)) for r in runs.values()))
    span = (-0.25 * max(end_deg, 1.0), 1.05 * max(end_deg, 1.0))
    _fidelity_axes(rec, span, top)
    for k, (name, record) in enumerate(runs.items()):
        color, width = FIDELITY_COLORS.get(k, (214, 39, 40)), 1.2 if k == 0 else 0.4
        every = slice(None, None, FIDELITY_DECIMATION)
        t = record.time_s[every]
        for group, keys in signals.items():
            for key in keys:
                values = getattr(record, key)[every]
                if key == "output_angle_rad":
                    values = np.degrees(values)
                entity = f"{names[name]}/{group}/{key}"
                rec.log(entity, rr.SeriesLines(colors=[color], widths=[2 * width],
                                               names=[f"{name} {key}"]), static=True)
                _send_scalars(rec, entity, t, values)
        angle = np.degrees(record.output_angle_rad[every] - snug)
        inside = angle >= span[0]
        x = (angle[inside] - span[0]) / (span[1] - span[0]) * CHART_W
        y = (1.0 - record.shaft_torque_Nm[every][inside] / top) * CHART_H
        rec.log(f"torque_angle/{names[name]}", rr.LineStrips2D(
            [np.column_stack([x, y])], colors=[color], radii=width, draw_order=1.0 + k),
            static=True)
    rec.flush()
    rec.disconnect()
