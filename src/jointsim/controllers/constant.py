"""`constant`: a fixed voltage, optionally stepped once; for identifying the plant open loop."""

from __future__ import annotations

from dataclasses import dataclass

from ..params import param
from ..sensors import Measurement
from .base import Controller, DesignContext


@dataclass(frozen=True)
class ConstantParams:
    voltage_V: float = param(0.0, unit="V", lo=-1e4, hi=1e4, doc="voltage before the step")
    step_time_s: float = param(None, unit="s", lo=0.0, kind=float,
                               doc="when the step happens; none: no step")
    step_voltage_V: float = param(0.0, unit="V", lo=-1e4, hi=1e4, doc="voltage after the step")


class ConstantController(Controller):
    def __init__(self, context: DesignContext, params: ConstantParams):
        super().__init__(context)
        self.params = params

    def reset(self) -> None:
        pass

    def update(self, measurement: Measurement) -> float:
        p = self.params
        stepped = p.step_time_s is not None and measurement.time_s >= p.step_time_s
        return p.step_voltage_V if stepped else p.voltage_V
