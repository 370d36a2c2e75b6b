"""The controller family. Each entry: the scenario section's parameter class and the class.

`build_controller(name, params, context)` is the one place a controller is made by name; a new
structure is a new module plus a line in CONTROLLERS."""

from __future__ import annotations

from typing import Any

from jointsim.controllers.base import Controller, DesignContext
from jointsim.controllers.constant import ConstantController, ConstantParams
from jointsim.controllers.design import single_blas_thread
from jointsim.controllers.ff import FFController, FFParams
from jointsim.controllers.ff_current import FFCurrentController, FFCurrentParams
from jointsim.controllers.lqg import LQGController, LQGParams
from jointsim.controllers.pid import PIDController, PIDParams
from jointsim.controllers.preview import PreviewController, PreviewParams

CONTROLLERS: dict[str, tuple[type, type[Controller]]] = {
    "constant": (ConstantParams, ConstantController),
    "pid": (PIDParams, PIDController),
    "ff": (FFParams, FFController),
    "ff_current": (FFCurrentParams, FFCurrentController),
    "lqg": (LQGParams, LQGController),
    "preview": (PreviewParams, PreviewController),
}


def build_controller(name: str, params: Any, context: DesignContext) -> Controller:
    """Design the named controller for `context` with its validated parameters, on one BLAS
    thread (`design.single_blas_thread`: the same design in every process)."""
    with single_blas_thread():
        return CONTROLLERS[name][1](context, params)


__all__ = ["CONTROLLERS", "Controller", "DesignContext", "build_controller"]
