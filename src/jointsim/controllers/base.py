"""The controller interface: a discrete controller from a Measurement to a voltage command.

A controller never reads MuJoCo state. It is designed from a `DesignContext` (the plant
parameters it believes, the joint law it must emulate, its sample period) and then fed one
Measurement per sample.

Two ways to write one:
- plain Python: subclass `Controller`, implement `reset` and `update(measurement) -> volts`
  and fill `self.telemetry`; the simulation calls it once per sample (at Python speed);
- compiled: subclass `KernelController` and give it a `ControllerKernel`, a numba function
  `update(params, state, measurement, telemetry) -> volts` on float arrays (measurement order
  MEASUREMENT_ORDER, telemetry in `telemetry_keys` order) with its parameter and initial state
  arrays. The simulation loop then runs it compiled without returning to Python; the class's
  own `update` calls the same function, so there is one implementation.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..compiled import python_of
from ..drivetrain import DrivetrainParameters
from ..screw import JointLaw
from ..sensors import Measurement


@dataclass(frozen=True)
class DesignContext:
    """What a controller is designed from.

    plant: the parameters the controller believes (possibly wrong on purpose, for model-error
    studies); law and screw_inertia_kgm2: the joint to emulate; period_s: sample period;
    delay_samples: 0 or 1, whether a command takes effect one sample after its measurement;
    torque_schedule: an extra reference torque (Nm) as a function of time (s), added to the
    joint's torque (the torque-step check holds the tool still and steps it); None: none."""

    plant: DrivetrainParameters
    law: JointLaw
    screw_inertia_kgm2: float
    period_s: float
    delay_samples: int
    torque_schedule: Callable[[float], float] | None = None

    def scheduled_torque_Nm(self, time_s: float) -> float:
        """The extra reference torque at `time_s` (0 without a schedule)."""
        return 0.0 if self.torque_schedule is None else float(self.torque_schedule(time_s))


class Controller(ABC):
    """Discrete controller. `telemetry_keys` name the internal signals (with units in the name)
    that the simulation records every sample; `reference_motor_angle_rad` is always among them."""

    telemetry_keys: tuple[str, ...] = ("reference_motor_angle_rad",)

    def __init__(self, context: DesignContext):
        self.context = context
        self.telemetry: dict[str, float] = dict.fromkeys(self.telemetry_keys, 0.0)

    @abstractmethod
    def reset(self) -> None:
        """Clear all internal state (integrators, filters, estimates)."""

    @abstractmethod
    def update(self, measurement: Measurement) -> float:
        """The voltage command (V) for this sample."""

    def kernel(self) -> ControllerKernel | None:
        """The compiled form of this controller, or None (plain Python)."""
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

    def __reduce__(self):
        # Pickled by the update function's module and name: unpickling a numba dispatcher
        # itself recompiles it from scratch (tens of seconds), the module's one is cached.
        function = python_of(self.update)
        return (_kernel_from_name, (function.__module__, function.__qualname__, self.params,
                                    self.initial_state))


def _kernel_from_name(module: str, name: str, params: np.ndarray,
                      initial_state: np.ndarray) -> ControllerKernel:
    return ControllerKernel(getattr(importlib.import_module(module), name), params, initial_state)


class KernelController(Controller):
    """A controller whose update is a `ControllerKernel`; subclasses set `self._kernel` in their
    constructor (`design.compiled_law_and_schedule` gives the law and schedule forms it reads)."""

    def __init__(self, context: DesignContext):
        super().__init__(context)
        self._kernel: ControllerKernel | None = None
        self.state = np.zeros(0)

    def kernel(self) -> ControllerKernel | None:
        """The kernel, unless a subclass replaced `update` in Python: then that update runs."""
        return self._kernel if type(self).update is KernelController.update else None

    def reset(self) -> None:
        self.state = self._kernel.initial_state.copy()

    def update(self, measurement: Measurement) -> float:
        m = measurement
        values = np.array([m.time_s, m.current_A, m.motor_angle_rad, m.motor_speed_rad_s,
                           m.spring_torque_Nm], dtype=float)
        telemetry = np.zeros(len(self.telemetry_keys))
        command = self._kernel.update(self._kernel.params, self.state, values, telemetry)
        self.telemetry.update(zip(self.telemetry_keys, telemetry.tolist(), strict=True))
        return float(command)

