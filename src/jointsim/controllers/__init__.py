"""The controller family. Each entry: the scenario section's parameter class and the class.

`build_controller(name, params, context)` is the one place a controller is made by name; a new
structure is a new module plus a line in CONTROLLERS."""

from __future__ import annotations

from typing import Any

from .base import Controller, DesignContext
from .constant import ConstantController, ConstantParams
from .ff import FFController, FFParams
from .ff_current import FFCurrentController, FFCurrentParams
from .lqg import LQGController, LQGParams
from .pid import PIDController, PIDParams

CONTROLLERS: dict[str, tuple[type, type[Controller]]] = {
    "constant": (ConstantParams, ConstantController),
    "pid": (PIDParams, PIDController),
    "ff": (FFParams, FFController),
    "ff_current": (FFCurrentParams, FFCurrentController),
    "lqg": (LQGParams, LQGController),
}


def build_controller(name: str, params: Any, context: DesignContext) -> Controller:
    """Design the named controller for `context` with its validated parameters."""
    return CONTROLLERS[name][1](context, params)


__all__ = ["CONTROLLERS", "Controller", "DesignContext", "build_controller"]
