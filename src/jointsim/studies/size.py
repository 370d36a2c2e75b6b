"""`jointsim size SIZE.toml`: a motor sizing map. Which motor (rotor inertia, inductance, torque
constant, voltage limit) and which control rate make the bench meet R1 for a joint, with margin?

A size file is a grid sweep file (studies/sweep.py) whose head section is [size]:

    [size]
    scenario = "../models/scenarios/two_stage_hard.toml"   # the joint and tool (default)
    margin = 0.2              # R1 met with margin: max error <= (1 - margin) x the R1 limit
    bound = true              # also the physical bound at each point (a linear program)
    bound_after_snug_ms = 1   # its window: 20 ms before snug to this long after (where it binds)
    map = ["motor.rotor_inertia_kgm2", "motor.inductance_H"]   # the heat map's x and y keys

    [[axis]]
    key = "motor.rotor_inertia_kgm2"
    start = 6e-4
    stop = 4.8e-3
    num = 4
    scale = "log"

At each point the controller is designed for that motor (build_bench: the scenario's controller,
`lqg` by default, through the design cache, controllers/cache.py) and the tightening run, on the
exact engine where the drivetrain is linear. The bound beside it is the causal figure of
studies/bound.py (no anticipation, the scenario's delay, no noise): what no controller can beat
with that motor, so a point where even the bound misses R1 needs another motor, and one where
only the controller misses needs a better controller.

Writes, besides the sweep's results.jsonl: size.csv (one row per point) and size.png (heat maps
of the achieved max error and of the bound over the two map keys, as multiples of the R1 limit;
cells that meet R1 with margin are outlined).
"""

from __future__ import annotations

import argparse
import csv
import itertools
import math
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from jointsim.errors import EXIT_OK, ScenarioError
from jointsim.io.results import write_parquet
from jointsim.results.metrics import R1_FRACTION
from jointsim.storage import json_safe
from jointsim.studies.sweep import (
    PARQUET,
    SweepSpec,
    choose_engine,
    expand,
    head_table,
    parse_sweep,
    run_sweep,
    sweep_tasks,
    validate,
)

SIZE_KEYS = {"margin": float, "bound": bool, "bound_after_snug_ms": float, "map": list,
             "panels": str}
DEFAULT_MARGIN = 0.2
DEFAULT_BOUND_AFTER_SNUG_MS = 1.0
"""The bound binds at the snug kink: a window ending 1 ms after snug gives the whole run's
(README: Physical bound)."""
COLOUR_SPAN = 4.0
"""The colour scale runs from 1/4 to 4 x the R1 limit (log, centred on the limit)."""
CELL_TEXT_LIMIT = 12
"""Cells are labelled with their value up to this many per side."""
PANELS_LIMIT = 6
"""Most panels (values of the `panels` key) a map has."""


def size_options(path: Path, spec: SweepSpec) -> dict[str, Any]:
    """margin, bound, bound_after_snug_ms and map of the [size] section, checked."""
    head = head_table(path, "size")
    where = f"{path} [size]"
    if spec.mode != "grid":
        raise ScenarioError(f"{where}: 'mode' must be grid (a map needs a grid)")
    margin = head.get("margin", DEFAULT_MARGIN)
    if not 0.0 <= margin < 1.0:
        raise ScenarioError(f"{where}: 'margin' = {margin:g} must be in [0, 1)")
    after = head.get("bound_after_snug_ms", DEFAULT_BOUND_AFTER_SNUG_MS)
    if not 0.0 < after <= 1000.0:
        raise ScenarioError(f"{where}: 'bound_after_snug_ms' = {after:g} must be in (0, 1000]")
    keys = [a.key for a in spec.axes]
    chosen = head.get("map", keys[:2])
    if len(keys) < 2:
        raise ScenarioError(f"{where}: a sizing map needs at least two [[axis]] keys")
    if len(chosen) != 2 or len(set(chosen)) != 2 or any(k not in keys for k in chosen):
        raise ScenarioError(f"{where}: 'map' must name two different swept keys, of "
                            f"{', '.join(keys)}")
    by = head.get("panels")
    if by is not None and (by not in keys or by in chosen):
        raise ScenarioError(f"{where}: 'panels' = {by!r} must be a swept key off the map, of "
                            f"{', '.join(k for k in keys if k not in chosen)}")
    by = panel_key(spec, chosen, by)
    if by is not None and len(spec.axes[keys.index(by)].grid_values()) > PANELS_LIMIT:
        raise ScenarioError(f"{where}: 'panels' = {by!r} has more than {PANELS_LIMIT} values")
    return {"margin": margin, "bound": head.get("bound", True),
            "bound_after_snug_ms": after, "map": list(chosen), "panels": by}


def point_rows(rows: Sequence[Mapping[str, Any]], keys: Sequence[str], limit_Nm: float,
               margin: float) -> list[dict[str, Any]]:
    """One row per point: the key values, the achieved max error after snug, the bound, and
    whether R1 is met with margin (by the controller, and possible at all by the bound)."""
    points = []
    for row in rows:
        if row["role"] != "run":
            continue
        error = row.get("max_torque_error_after_snug_Nm") if row["status"] == "completed" \
            else None
        bound = row.get("bound_Nm")
        points.append({**{k: row[k] for k in keys}, "status": row["status"],
                       "max_error_Nm": error, "bound_Nm": bound, "R1_limit_Nm": limit_Nm,
                       "R1_with_margin": error is not None and error <= (1 - margin) * limit_Nm,
                       "bound_with_margin": None if bound is None
                       else bound <= (1 - margin) * limit_Nm,
                       "run_id": row["run_id"]})
    return points


def write_csv(points: Sequence[Mapping[str, Any]], path: Path) -> Path:
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(list(points[0]))
        for point in points:
            writer.writerow(["" if v is None else (repr(v) if isinstance(v, float) else v)
                             for v in (json_safe(x) for x in point.values())])
    return path


def _best(points: Sequence[Mapping[str, Any]], field: str) -> float:
    values = [p[field] for p in points if p[field] is not None and math.isfinite(p[field])]
    return min(values) if values else math.nan


def panel_key(spec: SweepSpec, map_keys: Sequence[str], chosen: str | None) -> str | None:
    """The key whose values get panels of their own: the one chosen, else the control rate if
    swept off the map, else the only other key if it has few values; None: one panel."""
    axes = {a.key: a.grid_values() for a in spec.axes}
    others = [k for k in axes if k not in map_keys]
    if chosen is not None:
        return chosen
    if "run.control_rate_Hz" in others:
        return "run.control_rate_Hz"
    if len(others) == 1 and len(axes[others[0]]) <= PANELS_LIMIT:
        return others[0]
    return None


def grids(points: Sequence[Mapping[str, Any]], spec: SweepSpec, map_keys: Sequence[str],
          by: str | None) -> tuple[list, list, list[tuple[str, dict[str, np.ndarray]]]]:
    """The map axes' values and, per panel (a value of the key `by`, or one panel), the best
    achieved error and the best bound over the remaining keys, as (y, x) arrays."""
    axes = {a.key: a.grid_values() for a in spec.axes}
    xs, ys = axes[map_keys[0]], axes[map_keys[1]]
    rest = [k for k in axes if k not in map_keys and k != by]
    panels = []
    for value in ([None] if by is None else axes[by]):
        fields = {"max_error_Nm": np.full((len(ys), len(xs)), np.nan),
                  "bound_Nm": np.full((len(ys), len(xs)), np.nan)}
        cells: dict[tuple, list] = {}
        for p in points:
            if by is None or p[by] == value:
                cells.setdefault((p[map_keys[0]], p[map_keys[1]]), []).append(p)
        for (j, y), (i, x) in itertools.product(enumerate(ys), enumerate(xs)):
            for field, grid in fields.items():
                grid[j, i] = _best(cells.get((x, y), []), field)
        parts = ([] if by is None else [f"{by} = {value:g}" if isinstance(value, float | int)
                                        else f"{by} = {value}"])
        parts += [f"best over {', '.join(rest)}"] if rest else []
        panels.append(("; ".join(parts), fields))
    return xs, ys, panels


def text_map(xs: Sequence[Any], ys: Sequence[Any], panels: Sequence, map_keys: Sequence[str],
             limit_Nm: float, margin: float) -> str:
    """The map as text: achieved max error (Nm) per cell, '*' where R1 holds with margin,
    the bound in brackets."""
    lines = []
    bound = any(np.isfinite(f["bound_Nm"]).any() for _, f in panels)
    width = 18 if bound else 11
    for title, fields in panels:
        lines.append(f"max |T_m - T_ideal| after snug, Nm{' [bound]' if bound else ''}; * = "
                     f"R1 with {margin:.0%} "
                     f"margin (<= {(1 - margin) * limit_Nm:.3f} Nm)"
                     + (f"; {title}" if title else ""))
        corner = f"{map_keys[1]} | {map_keys[0]}"
        lines.append(f"{corner:>34}"
                     + "".join(f"{x:>{width}.4g}" for x in xs))
        for j, y in enumerate(ys):
            cells = []
            for i in range(len(xs)):
                error, cell_bound = fields["max_error_Nm"][j, i], fields["bound_Nm"][j, i]
                mark = "*" if error <= (1 - margin) * limit_Nm else " "
                text = "-" if not math.isfinite(error) else f"{error:.3f}{mark}"
                if math.isfinite(cell_bound):
                    text += f"[{cell_bound:.3f}]"
                cells.append(f"{text:>{width}}")
            lines.append(f"{y:>34.4g}" + "".join(cells))
    return "\n".join(lines)


def heat_map(xs: Sequence[Any], ys: Sequence[Any], panels: Sequence, map_keys: Sequence[str],
             limit_Nm: float, margin: float, path: Path, bound: bool) -> Path:
    """size.png: per panel the achieved error and the bound, as multiples of the R1 limit on
    a log colour scale centred on 1; cells meeting R1 with margin outlined."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm
    from matplotlib.patches import Rectangle

    fields = [("max_error_Nm", "achieved max error, Nm")] + \
        ([("bound_Nm", "physical bound (causal), Nm")] if bound else [])
    fig, grid = plt.subplots(len(panels), len(fields), squeeze=False, layout="constrained",
                             figsize=(5.5 * len(fields) + 1.5, 4.6 * len(panels) + 0.6))
    norm = LogNorm(vmin=1 / COLOUR_SPAN, vmax=COLOUR_SPAN)
    image = None
    for row, (title, values) in enumerate(panels):
        for col, (field, name) in enumerate(fields):
            ax = grid[row][col]
            ratio = values[field] / limit_Nm
            image = ax.imshow(np.clip(ratio, 1 / COLOUR_SPAN, COLOUR_SPAN), origin="lower",
                              cmap="RdYlGn_r",
                              norm=norm, aspect="auto")
            _label_cells(ax, values[field], ratio, margin, Rectangle)
            ax.set_xticks(range(len(xs)), [f"{x:.2g}" for x in xs], rotation=30)
            ax.set_yticks(range(len(ys)), [f"{y:.2g}" for y in ys])
            ax.set_xlabel(map_keys[0])
            ax.set_ylabel(map_keys[1])
            ax.set_title(f"{name}" + (f"\n{textwrap.fill(title, 60)}" if title else ""),
                         fontsize=9)
    bar = fig.colorbar(image, ax=grid.ravel().tolist(), shrink=0.9,
                       label=f"max |T_m - T_ideal| after snug / R1 limit ({limit_Nm:g} Nm)")
    ticks = [COLOUR_SPAN ** (k / 2) for k in range(-2, 3)]
    bar.set_ticks(ticks, labels=[f"{t:g}" for t in ticks])
    bar.minorticks_off()
    fig.suptitle(f"Sizing map: outlined cells meet R1 with {margin:.0%} margin", fontsize=11)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _label_cells(ax: Any, values_Nm: np.ndarray, ratio: np.ndarray, margin: float,
                 rectangle: Any) -> None:
    ny, nx = values_Nm.shape
    for j, i in itertools.product(range(ny), range(nx)):
        if not math.isfinite(ratio[j, i]):
            continue
        if ratio[j, i] <= 1 - margin:
            ax.add_patch(rectangle((i - 0.5, j - 0.5), 1, 1, fill=False, lw=2.0, ec="black"))
        if max(nx, ny) <= CELL_TEXT_LIMIT:
            ax.text(i, j, f"{values_Nm[j, i]:.2f}", ha="center", va="center", fontsize=7)


def cmd_size(args: argparse.Namespace) -> int:
    path = Path(args.size)
    spec = parse_sweep(path, "size", SIZE_KEYS)
    options = size_options(path, spec)
    base = validate(spec)
    cases = expand(spec)
    tasks = sweep_tasks(spec, cases, choose_engine(spec, base, cases))
    if options["bound"]:
        after = options["bound_after_snug_ms"] * 1e-3
        tasks = [replace(t, bound_after_snug_s=after) if t.role == "run" else t for t in tasks]
    out = args.out or Path("runs") / f"size-{path.stem}"
    results_depend_on = {k: options[k] for k in ("bound", "bound_after_snug_ms")}
    rows = run_sweep("size", spec, tasks, out, args, extra=results_depend_on)
    keys = [a.key for a in spec.axes]
    limit = R1_FRACTION * base.joint.final_target_Nm
    points = point_rows(rows, keys, limit, options["margin"])
    xs, ys, panels = grids(points, spec, options["map"], options["panels"])
    print(text_map(xs, ys, panels, options["map"], limit, options["margin"]))
    passing = sum(p["R1_with_margin"] for p in points)
    possible = sum(bool(p["bound_with_margin"]) for p in points)
    print(f"{passing} of {len(points)} points meet R1 with {options['margin']:.0%} margin"
          + (f"; the physical bound allows it at {possible}" if options["bound"] else ""))
    written = [write_csv(points, out / "size.csv"),
               heat_map(xs, ys, panels, options["map"], limit, options["margin"],
                        out / "size.png", options["bound"])]
    parquet = write_parquet(rows, out / PARQUET)
    written += [out / "results.jsonl"] + ([parquet] if parquet else [])
    print(f"  wrote {', '.join(str(p) for p in written)}")
    return EXIT_OK
