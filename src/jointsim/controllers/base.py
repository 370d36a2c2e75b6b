"""The controller interface: a discrete controller from a Measurement to a voltage command.

A controller never reads MuJoCo state. It is designed from a `DesignContext` (the plant
parameters it believes, the joint law it must emulate, its sample period) and then fed one
Measurement per sample.

Two ways to write one:
- plain Python: subclass `Controller`, implement `reset` and `update(measurement) -> volts`
  and fill `self.telemetry`; the simulation calls it once per sample (at Python speed);
- compiled: subclass `KernelController` and `set_kernel` a `ControllerKernel`, a numba function
  `update(params, state, measurement, telemetry) -> volts` on float arrays (measurement order
  MEASUREMENT_ORDER, telemetry in `telemetry_keys` order) with its parameter and initial state
  arrays. The simulation loop then runs it compiled without returning to Python; the class's
  own `update` calls the same function, so there is one implementation.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from jointsim.compiled import jit, python_twin, ready
from jointsim.controllers.chain import BenchChain
from jointsim.joints.laws import LAW_FORM_SIZE, JointLaw, law_form, python_law
from jointsim.physics.drivetrain import DrivetrainParameters
from jointsim.physics.sensors import Measurement


@dataclass(frozen=True)
class DesignContext:
    """What a controller is designed from.

    plant: the parameters the controller believes (possibly wrong on purpose, for model-error
    studies); law and screw_inertia_kgm2: the joint to emulate; period_s: sample period;
    delay_samples: 0 or 1, whether a command takes effect one sample after its measurement;
    torque_schedule: an extra reference torque (Nm) as a function of time (s), added to the
    joint's torque (the torque-step check holds the tool still and steps it); None: none.
    chain: the drivetrain's full linear mechanics (every mass, the transducer where it is), for
    the controllers designed on it where the two-mass model is not the bench; None: not known
    (the two-mass model is then all a controller has). sensor_variances: the variance of one
    sample's error on the current (A^2), motor angle (rad^2) and transducer torque (Nm^2)
    (`SensorSettings.error_variances`), what an estimator assumes where its parameters do not
    say; None: not known (`observer.assumed_variances`)."""

    plant: DrivetrainParameters
    law: JointLaw
    screw_inertia_kgm2: float
    period_s: float
    delay_samples: int
    torque_schedule: Callable[[float], float] | None = None
    chain: BenchChain | None = None
    sensor_variances: tuple[float, float, float] | None = None

    def scheduled_torque_Nm(self, time_s: float) -> float:
        """The extra reference torque at `time_s` (0 without a schedule)."""
        return 0.0 if self.torque_schedule is None else float(self.torque_schedule(time_s))

    def compiled_forms(self) -> tuple[np.ndarray, np.ndarray]:
        """The forms compiled code reads: the law's (`screw.law_torque`) and the schedule's
        (`scheduled_torque`: zeros = none); zeros where one has none (see
        `python_replacements`)."""
        law = law_form(self.law)
        schedule = self.torque_schedule
        form = getattr(schedule, "compiled_form", None)
        return (np.zeros(LAW_FORM_SIZE) if law is None else law,
                np.asarray(form(), dtype=float) if form is not None
                else np.zeros(SCHEDULE_SIZE))

    def python_replacements(self) -> dict[str, Callable]:
        """Python stand-ins (for `compiled.python_twin`) of the law and schedule functions
        where the law or the schedule has no compiled form; {} if both have one."""
        replacements = python_law(self.law)
        if self.torque_schedule is not None and \
                getattr(self.torque_schedule, "compiled_form", None) is None:
            replacements["scheduled_torque"] = lambda form, time_s: self.scheduled_torque_Nm(
                time_s)
        return replacements


SCHEDULE_SIZE = 3
"""A torque schedule's compiled form: [kind (0 none, 1 a step), step time s, step size Nm]."""


@jit(inline=True)
def scheduled_torque(schedule: np.ndarray, time_s: float) -> float:
    """The extra reference torque (Nm) of a schedule form at `time_s`."""
    if schedule[0] == 1.0 and time_s >= schedule[1]:
        return schedule[2]
    return 0.0


class Controller(ABC):
    """Discrete controller. `telemetry_keys` name the internal signals (with units in the name)
    that the simulation records every sample; `reference_motor_angle_rad` is always among them."""

    telemetry_keys: tuple[str, ...] = ("reference_motor_angle_rad",)

    def __init__(self, context: DesignContext):
        self.context = context
        self.telemetry: dict[str, float] = dict.fromkeys(self.telemetry_keys, 0.0)
        self.adaptation: dict[str, float | str] = {}

    @abstractmethod
    def reset(self) -> None:
        """Clear all internal state (integrators, filters, estimates)."""

    @abstractmethod
    def update(self, measurement: Measurement) -> float:
        """The voltage command (V) for this sample."""

    def kernel(self) -> ControllerKernel | None:
        """The compiled form of this controller, or None (plain Python)."""
        return None

    def adaptation_sample(self) -> int | None:
        """The control sample at which the run hands the controller what it measured so far
        (`adapt`); None: never."""
        return None

    def adapt(self, history: np.ndarray) -> np.ndarray | None:
        """Given every sample so far (rows: the measurement in MEASUREMENT_ORDER, then the
        command in V), change the controller in flight; returns the kernel's new parameter
        array (the same size) or None where nothing changed. `adaptation` reports what it did
        (flat values for a run's metrics)."""
        return None

    def state_vector(self) -> np.ndarray:
        """The controller's internal state as a flat vector (for the linear closed-loop analysis
        of `controllers.analysis`, which differentiates through `update`)."""
        raise NotImplementedError(f"{type(self).__name__} does not expose its state")

    def set_state_vector(self, state: np.ndarray) -> None:
        """Restore a state taken by `state_vector`."""
        raise NotImplementedError(f"{type(self).__name__} does not expose its state")


MEASUREMENT_ORDER = ("time_s", "current_A", "motor_angle_rad", "motor_speed_rad_s",
                     "spring_torque_Nm")
"""The order of a kernel's measurement array."""


@dataclass(frozen=True)
class ControllerKernel:
    """A compiled controller: `update(params, state, measurement, telemetry) -> volts`, a
    `compiled.jit(compiled.KERNEL_SIGNATURE)` function that may change `state` and writes
    `telemetry`; `params` and `initial_state` are float64 arrays (the state after `reset`)."""

    update: Callable
    params: np.ndarray
    initial_state: np.ndarray = field(repr=False)


class KernelController(Controller):
    """A controller whose update is a `ControllerKernel`, set by the subclass's constructor
    with `set_kernel` (`DesignContext.compiled_forms` gives the law and schedule forms it reads).

    A law or schedule without a compiled form makes the controller run the same kernel as
    plain Python on the Python law (`kernel()` is then None)."""

    def __init__(self, context: DesignContext):
        super().__init__(context)
        self._kernel: ControllerKernel | None = None
        self._update: Callable | None = None
        self.state = np.zeros(0)
        self._params_in_use = np.zeros(0)

    def set_kernel(self, kernel: ControllerKernel) -> None:
        replacements = self.context.python_replacements()
        self._kernel = replace(kernel, update=ready(kernel.update))
        self._update = python_twin(kernel.update, replacements) if replacements \
            else self._kernel.update
        self.reset()

    def kernel(self) -> ControllerKernel | None:
        """The kernel, unless it runs in Python: on a Python law or schedule, or where a
        subclass replaced `update` in Python (then that update runs)."""
        if self.context.python_replacements() or type(self).update is not KernelController.update:
            return None
        return self._kernel

    def reset(self) -> None:
        """Back to the designed state and parameters (an adaptation lasts one run)."""
        self.state = self._kernel.initial_state.copy()
        self._params_in_use = self._kernel.params.copy()
        self.adaptation = {}

    @property
    def kernel_params(self) -> np.ndarray:
        """The kernel's parameters as designed."""
        return self._kernel.params

    def use_params(self, params: np.ndarray) -> None:
        """Run this run's remaining samples on other kernel parameters (`adapt`)."""
        self._params_in_use[:] = params

    def update(self, measurement: Measurement) -> float:
        m = measurement
        values = np.array([m.time_s, m.current_A, m.motor_angle_rad, m.motor_speed_rad_s,
                           m.spring_torque_Nm], dtype=float)
        telemetry = np.zeros(len(self.telemetry_keys))
        command = self._update(self._params_in_use, self.state, values, telemetry)
        self.telemetry.update(zip(self.telemetry_keys, telemetry.tolist(), strict=True))
        return float(command)

