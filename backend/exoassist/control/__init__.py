"""Force controllers sharing one step interface (see :mod:`exoassist.control.base`)."""

from .base import (
    ControlContext,
    Controller,
    ControllerConfig,
    ControllerError,
    Observation,
    Preview,
    choice,
    clip,
    controller_class,
    controller_names,
    make_controller,
    param,
)
from .fallback import FallbackConfig, FallbackController

__all__ = [
    "ControlContext",
    "Controller",
    "ControllerConfig",
    "ControllerError",
    "FallbackConfig",
    "FallbackController",
    "Observation",
    "Preview",
    "choice",
    "clip",
    "controller_class",
    "controller_names",
    "make_controller",
    "param",
]
