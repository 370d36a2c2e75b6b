"""Scenarios: a TOML file naming a drivetrain MJCF plus the joint, tool, controller and run.

    [model]       drivetrain = "../test_joint.xml"    (relative to the scenario file)
    [joint]       JointSettings       [tool]    ToolSettings (kind = "program": its transducer
                                                in [tool.transducer], TransducerSettings)
    [controller]  name = "lqg" (the default), and that controller's parameters in [controller.lqg]
    [sensors]     SensorSettings      [run]     RunSettings

Every key is checked: unknown keys, wrong types and out-of-range values are errors naming the
file, the section and the key; a value given on the command line (--set, --joint, ...) is blamed
on the command line, not on the file. A path given on the command line is relative to the current
directory, a path in a file relative to that file. `resolved_toml` writes the scenario back with
every default filled.
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from jointsim.controllers import CONTROLLERS, DesignContext
from jointsim.controllers.cache import cached_controller
from jointsim.controllers.chain import BenchChain
from jointsim.engines.simulation import Bench, RunSettings
from jointsim.errors import DesignError, ProfileError, ScenarioError
from jointsim.joints.laws import JointLaw, JointSettings, build_joint
from jointsim.joints.reaction import ReactionLaw
from jointsim.params import from_mapping, read_toml, to_mapping
from jointsim.physics.drivetrain import load_drivetrain
from jointsim.physics.sensors import SensorModel, SensorSettings
from jointsim.tools.nutrunner import NutrunnerTool, load_tool
from jointsim.tools.profile import SpeedProfile, ToolSettings, two_stage_profile
from jointsim.tools.program import ProgramTool, load_program
from jointsim.tools.transducer import TransducerSettings

MODELS_DIR = Path(__file__).resolve().parents[3] / "models"
DEFAULT_SCENARIO = MODELS_DIR / "scenarios" / "two_stage_hard.toml"
SECTIONS = {"joint": JointSettings, "tool": ToolSettings, "sensors": SensorSettings,
            "run": RunSettings}
DEFAULT_CONTROLLER = "lqg"
JOINT_SCENARIOS = {"stiffest": MODELS_DIR / "scenarios" / "two_stage_stiffest.toml"}
"""Shipped scenarios whose tool profile fits a named joint the default profile cannot drive."""

Override = str | tuple[str, str]
"""A command-line override: 'section.key=value' (given as --set), or (origin, 'section.key=value')
when another option stands for it (e.g. ('--joint soft', 'joint.name="soft"'))."""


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
    transducer: TransducerSettings = TransducerSettings()


def _read_toml(path: Path) -> dict[str, Any]:
    if path.is_dir():
        raise ScenarioError(f"{path}: is a folder, not a scenario file (.toml) or drivetrain "
                            f"(.xml)")
    return read_toml(path, "scenario file")


def _origin_and_text(override: Override) -> tuple[str, str]:
    return override if isinstance(override, tuple) else (f"--set {override}", override)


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
    if keys in (["model", "drivetrain"], ["joint", "curve"], ["tool", "program"]) and \
            isinstance(value, str):
        value = str(Path(value).resolve())  # given on the command line: relative to the cwd
    return keys, value


def apply_overrides(raw: dict[str, Any], overrides: Sequence[Override]) -> dict[str, Any]:
    """A copy of the raw scenario with each --set applied at its dotted path."""
    result = {k: dict(v) if isinstance(v, Mapping) else v for k, v in raw.items()}
    for override in overrides:
        _, text = _origin_and_text(override)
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


def parse_scenario(raw: Mapping[str, Any], source: Path | str, base_dir: Path) -> Scenario:
    """Validate a raw scenario mapping (as read from TOML) into a Scenario; `source` names
    where it came from in messages."""
    where = str(source)
    # [capability] is jointsim capability's (the tool's scatter), read and checked there
    unknown = sorted(set(raw) - set(SECTIONS) - {"model", "controller", "name", "capability"})
    if unknown:
        raise ScenarioError(f"{where}: unknown section '{unknown[0]}'; allowed: model, joint, "
                            f"tool, controller, sensors, run, capability")
    model = dict(_section(raw, "model", where))
    drivetrain = model.pop("drivetrain", str(MODELS_DIR / "test_joint.xml"))
    if model:
        raise ScenarioError(f"{where} [model]: unknown key '{sorted(model)[0]}'; allowed: "
                            f"drivetrain")
    if not isinstance(drivetrain, str):
        raise ScenarioError(f"{where} [model]: 'drivetrain' must be a path string")
    tool = dict(_section(raw, "tool", where))
    transducer = tool.pop("transducer", {})
    if not isinstance(transducer, Mapping):
        raise ScenarioError(f"{where} [tool]: 'transducer' must be a section [tool.transducer]")
    sections = {name: from_mapping(cls, tool if name == "tool" else _section(raw, name, where),
                                   f"{where} [{name}]")
                for name, cls in SECTIONS.items()}
    sections["joint"] = _curve_resolved(sections["joint"], base_dir)
    sections["tool"] = _program_resolved(sections["tool"], base_dir, where)
    sections["transducer"] = from_mapping(TransducerSettings, transducer,
                                          f"{where} [tool.transducer]")
    name, params = _controller_section(_section(raw, "controller", where), where)
    _check_consistency(sections, where)
    return Scenario(
        source=where,
        name=str(raw.get("name", Path(source).stem)),
        drivetrain=(base_dir / drivetrain).resolve(),
        controller=name,
        controller_params=params,
        **sections,
    )


def _program_resolved(tool: ToolSettings, base_dir: Path, where: str) -> ToolSettings:
    """The tool with its program's (and a nutrunner's model's) path made absolute: relative to
    the scenario file, or else to models/ (`program = "programs/two_stage.toml"` from any
    scenario). The profile takes neither, a program tool needs a program, a nutrunner a model."""
    if tool.kind == "profile":
        extra = next((key for key in ("program", "model") if getattr(tool, key) is not None),
                     None)
        if extra is not None:
            raise ScenarioError(f"{where} [tool]: '{extra}' needs kind = "
                                f"\"{'nutrunner' if extra == 'model' else 'program'}\" (kind "
                                f"is \"profile\", the speed-source profile)")
        return tool
    if tool.kind == "program" and tool.model is not None:
        raise ScenarioError(f"{where} [tool]: 'model' needs kind = \"nutrunner\" (a program "
                            f"tool is an ideal speed source)")
    if tool.kind == "program" and tool.program is None:
        raise ScenarioError(f"{where} [tool]: kind = \"program\" needs 'program', a program "
                            f"file such as \"programs/two_stage.toml\" (models/programs/)")
    if tool.kind == "nutrunner" and tool.model is None:
        raise ScenarioError(f"{where} [tool]: kind = \"nutrunner\" needs 'model', the tool's "
                            f"MJCF file such as \"tools/nutrunner_50Nm/tool.xml\"")
    resolved = {key: str(_model_file(tool, key, base_dir, where))
                for key in ("program", "model") if getattr(tool, key) is not None}
    if "program" in resolved:
        load_program(resolved["program"])  # refused here, before anything is built
    return dataclasses.replace(tool, **resolved)


def _model_file(tool: ToolSettings, key: str, base_dir: Path, where: str) -> Path:
    """A file the tool names, relative to the scenario or else to models/."""
    candidates = [base_dir / getattr(tool, key), MODELS_DIR / getattr(tool, key)]
    found = next((path for path in candidates if path.is_file()), None)
    if found is None:
        raise ScenarioError(f"{where} [tool]: '{key}' = {getattr(tool, key)!r}: no such file "
                            f"relative to the scenario ({base_dir}) or to {MODELS_DIR}")
    return found.resolve()


def _curve_resolved(joint: JointSettings, base_dir: Path) -> JointSettings:
    """The joint with its measured curve's path made absolute (a path in a file is relative to
    the file)."""
    if joint.curve is None:
        return joint
    return dataclasses.replace(joint, curve=str((base_dir / joint.curve).resolve()))


def _controller_section(section: Mapping[str, Any], where: str) -> tuple[str, Any]:
    """The chosen controller and its parameters. A scenario may carry parameter sections for
    several controllers ([controller.pid], [controller.lqg]); each is validated, `name` picks."""
    section = dict(section)
    name = section.pop("name", DEFAULT_CONTROLLER)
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
                       seed: int | None = None) -> list[Override]:
    """The CLI's --joint, --controller and --seed as overrides (given before the user's own
    --set, so that `--controller lqg --set controller.lqg.x=...` works), each with its option."""
    values = {"joint": ("joint.name", joint), "controller": ("controller.name", controller),
              "seed": ("run.seed", seed)}
    return [(f"--{option} {value}", f"{key}={value!r}".replace("'", '"'))
            for option, (key, value) in values.items() if value is not None]


def _check_consistency(sections: Mapping[str, Any], where: str) -> None:
    """Checks that involve more than one key: target ordering, control period vs time step."""
    try:
        build_joint(sections["joint"])
        sections["run"].substeps()
        tool = program_tool(sections["tool"], sections["transducer"])
        if tool is not None:
            tool.substeps(sections["run"].timestep_s)
    except ScenarioError as exc:
        raise ScenarioError(f"{where} {exc}") from None


def load_scenario(path: str | Path | None = None, overrides: Sequence[Override] = ()
                  ) -> Scenario:
    """Load a scenario TOML (default: two_stage_hard), or a drivetrain MJCF with the default
    scenario's settings, and apply command-line overrides."""
    path = DEFAULT_SCENARIO if path is None else Path(path)
    if path.suffix.lower() == ".xml":
        if not path.is_file():
            raise ScenarioError(f"{path}: drivetrain file not found")
        raw = _read_toml(DEFAULT_SCENARIO)
        raw["model"] = {"drivetrain": str(path.resolve())}
        raw["name"] = path.stem
        source = path
    else:
        raw, source = _read_toml(path), path
    try:
        return parse_scenario(apply_overrides(raw, overrides), source, path.resolve().parent)
    except ScenarioError as exc:
        raise _blame_command_line(exc, raw, overrides, source, path.resolve().parent) from None


def _blame_command_line(error: ScenarioError, raw: dict[str, Any],
                        overrides: Sequence[Override], source: Path, base_dir: Path
                        ) -> ScenarioError:
    """The error with the override that caused it named instead of the file: the first
    override after which the scenario fails as it does with all of them (the file itself parses
    alone). An earlier failure with another message is a key still waiting for the next
    override (e.g. `joint.law="yield"` before its `joint.yield_torque_Nm`)."""
    if not overrides:
        return error
    try:
        parse_scenario(raw, source, base_dir)
    except ScenarioError:
        return error  # the file is at fault by itself
    complaint = str(error).removeprefix(str(source))
    for n in range(1, len(overrides) + 1):
        origin, _ = _origin_and_text(overrides[n - 1])
        try:
            parse_scenario(apply_overrides(raw, overrides[:n]), origin, base_dir)
        except ScenarioError as exc:
            message = str(exc)
            if n < len(overrides) and message.removeprefix(origin) != complaint:
                continue
            if message.startswith(origin):
                message = f"command line {message}"
            return ScenarioError(message)
    return error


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
    if scenario.tool.kind == "program" or (scenario.tool.kind == "nutrunner"
                                           and scenario.tool.program is not None):
        raw["tool"]["transducer"] = to_mapping(scenario.transducer)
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


def program_tool(tool: ToolSettings, transducer: TransducerSettings) -> ProgramTool | None:
    """The program tool of a `[tool]` section (its program path already resolved), or None for
    the speed-source profile."""
    if tool.kind != "program":
        return None
    return ProgramTool(load_program(tool.program), transducer, tool.final_hold_s)


def program_run_bound(tool: ProgramTool) -> SpeedProfile:
    """The stand-in profile of a program tool's bench: one segment, as long as the program can
    last (it sizes the run; the tool's motion comes from the program)."""
    return SpeedProfile([("program", tool.longest_run_s(), 0.0, 0.0)])


def tool_profile(scenario: Scenario, law: JointLaw) -> SpeedProfile:
    """The scenario's two-stage profile; refused for a joint it cannot drive, with the shipped
    scenario that can when there is one."""
    try:
        return two_stage_profile(scenario.tool, law, scenario.joint.first_target_Nm,
                                 scenario.joint.final_target_Nm)
    except ProfileError as exc:
        fitting = JOINT_SCENARIOS.get(scenario.joint.name)
        if fitting is None or Path(scenario.source).resolve() == fitting:
            raise
        raise ProfileError(f"{exc}; the shipped scenario {_shown(fitting)} has a slower tool "
                           f"profile that fits joint '{scenario.joint.name}'") from None


def _shown(path: Path) -> str:
    """`path` relative to the current directory when it is below it (shorter to read)."""
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def run_label(scenario: Scenario) -> str:
    """What a run is: scenario, joint, controller and control rate, e.g.
    'two_stage_hard-soft-pid-20kHz' (folder names, summaries, recordings)."""
    rate = scenario.run.control_rate_Hz
    rate_text = f"{rate / 1e3:g}kHz" if rate >= 1e3 else f"{rate:g}Hz"
    name = scenario.name
    if scenario.tool.program is not None:
        name = f"{name}+{Path(scenario.tool.program).stem}"
    return f"{name}-{joint_label(scenario.joint)}-{scenario.controller}-{rate_text}"


def joint_label(joint: JointSettings) -> str:
    """The joint in a name: 'hard' for the two-zone law, 'hard+yield', 'measured_<curve>'."""
    if joint.law == "measured":
        return f"measured_{Path(joint.curve).stem}"
    return joint.name if joint.law == "two_zone" else f"{joint.name}+{joint.law}"


def build_bench(scenario: Scenario) -> Bench:
    """Turn a validated scenario into a ready-to-run Bench (model compiled, profile solved,
    controller designed from the drivetrain's own parameters)."""
    train = load_drivetrain(scenario.drivetrain)
    law = build_joint(scenario.joint)
    program = program_tool(scenario.tool, scenario.transducer)
    profile = tool_profile(scenario, law) if program is None else program_run_bound(program)
    run = scenario.run
    screw_inertia = scenario.joint.screw_inertia_kgm2
    nutrunner = _nutrunner(scenario)
    if nutrunner is not None:  # a tool that can be pushed back: the bench emulates the reaction
        law, screw_inertia = ReactionLaw(law), -screw_inertia
    # The sensors' noise levels count whether or not the noise is on: a noise-free run keeps
    # the design of the noisy one.
    context = DesignContext(plant=train.parameters(), law=law, screw_inertia_kgm2=screw_inertia,
                            period_s=1.0 / run.control_rate_Hz, delay_samples=run.delay_samples,
                            chain=BenchChain.from_drivetrain(train),
                            sensor_variances=scenario.sensors.error_variances())
    try:
        controller = cached_controller(scenario.controller, scenario.controller_params, context)
    except DesignError as exc:
        raise DesignError(f"{scenario.drivetrain}: controller '{scenario.controller}': {exc}"
                          ) from None
    rng = np.random.default_rng(run.seed)
    return Bench(drivetrain=train, law=law, screw_inertia_kgm2=screw_inertia,
                 profile=profile, controller=controller,
                 sensors=SensorModel(scenario.sensors, rng), run=run, tool=program,
                 nutrunner=nutrunner)


def _nutrunner(scenario: Scenario) -> NutrunnerTool | None:
    """The scenario's dynamic tool (None for the speed-source profile)."""
    tool = scenario.tool
    if tool.kind != "nutrunner":
        return None
    if scenario.run.engine != "mujoco":
        raise ScenarioError(f"{scenario.source} [run]: engine = \"{scenario.run.engine}\" "
                            f"cannot simulate [tool] kind = \"nutrunner\" (its drive's current "
                            f"and voltage limits are not linear); use engine = \"mujoco\"")
    program = None if tool.program is None else load_program(tool.program)
    return load_tool(tool.model, program, scenario.transducer, tool.final_hold_s)
