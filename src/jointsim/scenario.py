"""Scenarios: a TOML file naming a drivetrain MJCF plus the joint, tool, controller and run.

    [model]       drivetrain = "../test_joint.xml"    (relative to the scenario file)
    [joint]       JointSettings       [tool]    ToolSettings
    [controller]  name = "pid", and the parameters of that controller in [controller.pid]
    [sensors]     SensorSettings      [run]     RunSettings

Every key is checked: unknown keys, wrong types and out-of-range values are errors naming the
file, the section and the key. `resolved_toml` writes the scenario back with every default filled.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .controllers import CONTROLLERS, DesignContext, build_controller
from .drivetrain import load_drivetrain
from .errors import DesignError, ScenarioError
from .params import from_mapping, to_mapping
from .screw import JointSettings, build_joint
from .sensors import SensorModel, SensorSettings
from .simulation import Bench, RunSettings
from .tool import ToolSettings, two_stage_profile

MODELS_DIR = Path(__file__).resolve().parents[2] / "models"
DEFAULT_SCENARIO = MODELS_DIR / "scenarios" / "two_stage_hard.toml"
SECTIONS = {"joint": JointSettings, "tool": ToolSettings, "sensors": SensorSettings,
            "run": RunSettings}


@dataclass(frozen=True)
class Scenario:
    """A validated scenario; `source` is the file it came from (for messages and names)."""

    source: str
    name: str
    drivetrain: Path
    joint: JointSettings
    tool: ToolSettings
    controller: str
    controller_params: Any
    sensors: SensorSettings
    run: RunSettings


def _read_toml(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ScenarioError(f"{path}: scenario file not found")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None


def _parse_override(text: str) -> tuple[list[str], Any]:
    """'section.key=value' -> (['section', 'key'], value); the value is read as TOML."""
    if "=" not in text:
        raise ScenarioError(f"--set {text!r}: expected section.key=value")
    dotted, raw = (part.strip() for part in text.split("=", 1))
    keys = dotted.split(".")
    if len(keys) < 2 or not all(keys):
        raise ScenarioError(f"--set {text!r}: expected section.key=value, e.g. joint.name=soft")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return keys, value


def apply_overrides(raw: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """A copy of the raw scenario with each --set applied at its dotted path."""
    result = {k: dict(v) if isinstance(v, Mapping) else v for k, v in raw.items()}
    for text in overrides:
        keys, value = _parse_override(text)
        node = result
        for key in keys[:-1]:
            child = node.setdefault(key, {})
            if not isinstance(child, dict):
                raise ScenarioError(f"--set {text!r}: '{key}' is not a section")
            node[key] = child = dict(child)
            node = child
        node[keys[-1]] = value
    return result


def _section(raw: Mapping[str, Any], name: str, where: str) -> Mapping[str, Any]:
    value = raw.get(name, {})
    if not isinstance(value, Mapping):
        raise ScenarioError(f"{where}: '{name}' must be a section [{name}]")
    return value


def parse_scenario(raw: Mapping[str, Any], source: Path, base_dir: Path) -> Scenario:
    """Validate a raw scenario mapping (as read from TOML) into a Scenario."""
    where = str(source)
    unknown = sorted(set(raw) - set(SECTIONS) - {"model", "controller", "name"})
    if unknown:
        raise ScenarioError(f"{where}: unknown section '{unknown[0]}'; allowed: model, joint, "
                            f"tool, controller, sensors, run")
    model = dict(_section(raw, "model", where))
    drivetrain = model.pop("drivetrain", str(MODELS_DIR / "test_joint.xml"))
    if model:
        raise ScenarioError(f"{where} [model]: unknown key '{sorted(model)[0]}'; allowed: "
                            f"drivetrain")
    if not isinstance(drivetrain, str):
        raise ScenarioError(f"{where} [model]: 'drivetrain' must be a path string")
    sections = {name: from_mapping(cls, _section(raw, name, where), f"{where} [{name}]")
                for name, cls in SECTIONS.items()}
    name, params = _controller_section(_section(raw, "controller", where), where)
    _check_consistency(sections, where)
    return Scenario(
        source=where,
        name=str(raw.get("name", source.stem)),
        drivetrain=(base_dir / drivetrain).resolve(),
        controller=name,
        controller_params=params,
        **sections,
    )


def _controller_section(section: Mapping[str, Any], where: str) -> tuple[str, Any]:
    """The chosen controller and its parameters. A scenario may carry parameter sections for
    several controllers ([controller.pid], [controller.lqg]); each is validated, `name` picks."""
    section = dict(section)
    name = section.pop("name", "pid")
    if name not in CONTROLLERS:
        raise ScenarioError(f"{where} [controller]: 'name' = {name!r} is not allowed; it must be "
                            f"one of {', '.join(CONTROLLERS)}")
    chosen = None
    for key, values in section.items():
        if key not in CONTROLLERS or not isinstance(values, Mapping):
            raise ScenarioError(f"{where} [controller]: unknown key '{key}' (controller "
                                f"parameters go in [controller.<name>], name one of "
                                f"{', '.join(CONTROLLERS)})")
        params = from_mapping(CONTROLLERS[key][0], values, f"{where} [controller.{key}]")
        if key == name:
            chosen = params
    if chosen is None:
        chosen = from_mapping(CONTROLLERS[name][0], {}, f"{where} [controller.{name}]")
    return name, chosen


def shortcut_overrides(joint: str | None = None, controller: str | None = None,
                       seed: int | None = None) -> list[str]:
    """The CLI's --joint, --controller and --seed as --set overrides (given before the user's
    own --set, so that `--controller lqg --set controller.lqg.x=...` works)."""
    values = {"joint.name": joint, "controller.name": controller, "run.seed": seed}
    return [f"{key}={value!r}".replace("'", '"') for key, value in values.items()
            if value is not None]


def _check_consistency(sections: Mapping[str, Any], where: str) -> None:
    """Checks that involve more than one key: target ordering, control period vs time step."""
    try:
        build_joint(sections["joint"])
        sections["run"].substeps()
    except ScenarioError as exc:
        raise ScenarioError(f"{where} {exc}") from None


def load_scenario(path: str | Path | None = None, overrides: Sequence[str] = ()) -> Scenario:
    """Load a scenario TOML (default: two_stage_hard), or a drivetrain MJCF with the default
    scenario's settings, and apply --set overrides."""
    path = DEFAULT_SCENARIO if path is None else Path(path)
    if path.suffix.lower() == ".xml":
        raw = _read_toml(DEFAULT_SCENARIO)
        raw["model"] = {"drivetrain": str(path.resolve())}
        raw["name"] = path.stem
        source = path
    else:
        raw, source = _read_toml(path), path
    raw = apply_overrides(raw, overrides)
    return parse_scenario(raw, source, path.resolve().parent)


def with_choices(scenario: Scenario, joint: str | None = None, controller: str | None = None,
                 seed: int | None = None) -> Scenario:
    """Apply the --joint, --controller and --seed shortcuts to a parsed scenario; a new joint
    drops a custom joint rate."""
    raw = scenario_mapping(scenario)
    if joint is not None:
        raw["joint"].pop("rate_Nm_per_rad", None)
    raw = apply_overrides(raw, shortcut_overrides(joint, controller, seed))
    return parse_scenario(raw, Path(scenario.source), scenario.drivetrain.parent)


def scenario_mapping(scenario: Scenario) -> dict[str, Any]:
    """The scenario as a plain nested mapping with every default filled in."""
    raw: dict[str, Any] = {"name": scenario.name,
                           "model": {"drivetrain": str(scenario.drivetrain)}}
    for name in SECTIONS:
        raw[name] = to_mapping(getattr(scenario, name))
    raw["controller"] = {"name": scenario.controller,
                         scenario.controller: to_mapping(scenario.controller_params)}
    return raw


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if value == float("inf"):
            return "inf"
        return repr(value)
    if isinstance(value, int):
        return str(value)
    return '"' + str(value).replace("\\", "\\\\").replace('"', '\\"') + '"'


def to_toml(mapping: Mapping[str, Any], prefix: str = "") -> str:
    """Write a nested mapping of scalars as TOML (tables for nested mappings)."""
    scalars = [f"{k} = {_toml_value(v)}" for k, v in mapping.items()
               if not isinstance(v, Mapping)]
    parts = ["\n".join(scalars)] if scalars else []
    for key, value in mapping.items():
        if isinstance(value, Mapping):
            table = f"{prefix}{key}"
            parts.append(f"[{table}]\n" + to_toml(value, table + ".").lstrip("\n"))
    return "\n\n".join(p for p in parts if p) + "\n"


def resolved_toml(scenario: Scenario) -> str:
    return to_toml(scenario_mapping(scenario))


def build_bench(scenario: Scenario) -> Bench:
    """Turn a validated scenario into a ready-to-run Bench (model compiled, profile solved,
    controller designed from the drivetrain's own parameters)."""
    train = load_drivetrain(scenario.drivetrain)
    law = build_joint(scenario.joint)
    profile = two_stage_profile(scenario.tool, law, scenario.joint.first_target_Nm,
                                scenario.joint.final_target_Nm)
    run = scenario.run
    context = DesignContext(plant=train.parameters(), law=law,
                            screw_inertia_kgm2=scenario.joint.screw_inertia_kgm2,
                            period_s=1.0 / run.control_rate_Hz, delay_samples=run.delay_samples)
    try:
        controller = build_controller(scenario.controller, scenario.controller_params, context)
    except DesignError as exc:
        raise DesignError(f"{scenario.drivetrain}: controller '{scenario.controller}': {exc}"
                          ) from None
    rng = np.random.default_rng(run.seed)
    return Bench(drivetrain=train, law=law, screw_inertia_kgm2=scenario.joint.screw_inertia_kgm2,
                 profile=profile, controller=controller,
                 sensors=SensorModel(scenario.sensors, rng), run=run)
