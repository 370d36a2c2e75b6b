"""Validated parameter dataclasses: every field carries its unit and allowed range.

A section of a scenario file maps onto one frozen dataclass; `from_mapping` refuses unknown keys,
wrong types and out-of-range values with a message naming where the value came from.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from jointsim.errors import ScenarioError

T = TypeVar("T")

_KINDS = {float: "a number", int: "an integer", bool: "true or false", str: "a string"}


def param(
    default: Any,
    *,
    unit: str = "",
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    choices: tuple[str, ...] | None = None,
    kind: type | None = None,
    doc: str = "",
) -> Any:
    """A dataclass field with a unit, a range [lo, hi] (or (lo, hi] if lo_open) and a doc string.

    `kind` is needed only when the default is None (an optional value)."""
    meta = {
        "unit": unit,
        "lo": lo,
        "hi": hi,
        "lo_open": lo_open,
        "choices": choices,
        "kind": kind or type(default),
        "doc": doc,
    }
    return dataclasses.field(default=default, metadata=meta)


def with_defaults(base: type, defaults: Mapping[str, Any], name: str) -> type:
    """A frozen dataclass subclass of `base` whose fields named in `defaults` have those
    defaults, their units, ranges and docs kept."""
    fields = {f.name: f for f in dataclasses.fields(base)}
    changed = [(key, fields[key].type,
                dataclasses.field(default=value, metadata=fields[key].metadata))
               for key, value in defaults.items()]
    return dataclasses.make_dataclass(name, changed, bases=(base,), frozen=True)


def _range_text(meta: Mapping[str, Any]) -> str:
    if meta["choices"]:
        return "one of " + ", ".join(meta["choices"])
    lo, hi = meta["lo"], meta["hi"]
    left = "(" if meta["lo_open"] else "["
    lo_text = "-inf" if lo is None else f"{lo:g}"
    hi_text = "inf" if hi is None else f"{hi:g}"
    unit = f" {meta['unit']}" if meta["unit"] else ""
    return f"in {left}{lo_text}, {hi_text}]{unit}"


def check_value(name: str, value: Any, meta: Mapping[str, Any], where: str) -> Any:
    """Return `value` converted to the field's kind, or raise ScenarioError naming the field."""
    kind = meta["kind"]
    if value is None and meta.get("optional", False):
        return None
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise ScenarioError(
            f"{where}: '{name}' must be {_KINDS.get(kind, kind.__name__)}, got {value!r}"
        )
    if kind is float and not math.isfinite(value):
        raise ScenarioError(f"{where}: '{name}' must be finite, got {value!r}")
    ok = True
    if meta["choices"]:
        ok = value in meta["choices"]
    elif kind in (int, float):
        lo, hi = meta["lo"], meta["hi"]
        if lo is not None:
            ok = value > lo if meta["lo_open"] else value >= lo
        if hi is not None:
            ok = ok and value <= hi
    if not ok:
        raise ScenarioError(f"{where}: '{name}' = {value!r} is not allowed; it must be "
                            f"{_range_text(meta)}")
    return value


def from_mapping(cls: type[T], values: Mapping[str, Any], where: str) -> T:
    """Build the dataclass `cls` from a mapping, checking every key against the field list."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ScenarioError(
            f"{where}: unknown key '{unknown[0]}'; allowed keys: {', '.join(sorted(fields))}"
        )
    checked = {}
    for name, value in values.items():
        meta = dict(fields[name].metadata)
        meta["optional"] = fields[name].default is None
        checked[name] = check_value(name, value, meta, where)
    return cls(**checked)


def to_mapping(obj: Any) -> dict[str, Any]:
    """The dataclass as a plain dict, dropping None (TOML has no null)."""
    return {k: v for k, v in dataclasses.asdict(obj).items() if v is not None}


def whole_steps(rate_Hz: float, timestep_s: float, what: str) -> int:
    """Physics steps of `timestep_s` (s) in one period 1/rate_Hz (Hz); a period that is not a
    whole number (>= 1) of steps is refused, naming `what` (the field and its section)."""
    ratio = 1.0 / (rate_Hz * timestep_s)
    steps = round(ratio)
    if steps < 1 or abs(ratio - steps) > 1e-9 * ratio:
        raise ScenarioError(f"{what}: the period 1/rate = {1 / rate_Hz:g} s must be a whole "
                            f"number (>= 1) of the physics step timestep_s = {timestep_s:g} s")
    return steps


def read_toml(path: Path, what: str) -> dict[str, Any]:
    """The TOML file `path` as a mapping; a folder, a missing file, a file that is not UTF-8
    text or not TOML is refused in one line naming the file and `what` it should be."""
    if path.is_dir():
        raise ScenarioError(f"{path}: is a folder, not a {what}")
    if not path.is_file():
        raise ScenarioError(f"{path}: {what} not found")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{path}: not a text file in UTF-8 (byte {exc.start}: "
                            f"{exc.reason}); a {what} is a TOML text file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot be read: {exc.strerror}") from None
