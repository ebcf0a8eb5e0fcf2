"""The passive baseline: the motor does nothing (F_m = 0 N)."""

from __future__ import annotations

from dataclasses import dataclass

from .base import Controller, ControllerConfig, Observation


@dataclass(frozen=True)
class PassiveConfig(ControllerConfig):
    """No parameters."""


class PassiveController(Controller):
    """``none``: F_m = 0, the spring only follows the arm."""

    name = "none"
    Config = PassiveConfig

    def make_step(self, obs: Observation) -> float:
        return 0.0
