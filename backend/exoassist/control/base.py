"""The step interface every force controller shares.

Lifecycle (as in do-mpc): configure with a ``Config`` dataclass, :meth:`Controller.setup`
with the :class:`ControlContext`, :meth:`Controller.reset` at the start of a run, then
:meth:`Controller.make_step` once per control period.  A controller sees only what a real
one would: measurements, the reference and (if it wants it) a preview of the reference.

Adding a controller touches one file: subclass :class:`Controller` with a unique ``name``
in a module of this package; it registers itself and is found by :func:`controller_names`.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import numpy as np
from numpy.typing import NDArray

from ..model.params import Parameters

FloatArray = NDArray[np.float64]


class ControllerError(ValueError):
    """Bad controller name or configuration; the message names the field."""


class Preview(Protocol):
    """The reference ahead of now, as the paper's F_sr(k+i)."""

    def sample(self, times: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """(phi [rad], phi' [rad/s], phi'' [rad/s^2], F_sr [N]) at absolute times ``times`` [s]."""
        ...


@dataclass(frozen=True)
class ControlContext:
    """What a controller is built for: its model's parameters and the control period [s]."""

    params_est: Parameters
    control_period: float

    @property
    def F_m_min(self) -> float:
        return self.params_est.F_m_min

    @property
    def F_m_max(self) -> float:
        return self.params_est.F_m_max


@dataclass(frozen=True)
class Observation:
    """Measurements at sample time t_k.

    t [s]; y_m [m], dy_m [m/s] motor nut position and velocity; phi [rad], dphi [rad/s],
    ddphi [rad/s^2] arm motion from the robot's encoder; F_s [N] measured spring force;
    F_sr [N] the reference of Eq. (13); alpha the assistance coefficient; F_m_prev [N]
    the command applied over the previous period; preview the reference ahead.
    """

    k: int
    t: float
    y_m: float
    dy_m: float
    phi: float
    dphi: float
    ddphi: float
    F_s: float
    F_sr: float
    alpha: float
    F_m_prev: float
    preview: Preview


def choice(default: str, options: tuple[str, ...], *, doc: str = "") -> Any:
    """A configuration field taking one of ``options`` (never tuned)."""
    return dataclasses.field(default=default, metadata={"options": options, "doc": doc, "tune": False})


def param(default: float, lo: float, hi: float, *, unit: str = "", doc: str = "", tune: bool = True,
          log: bool = False, integer: bool = False) -> Any:
    """A controller configuration field with its allowed range [lo, hi] (checked) and tuning hints."""
    return dataclasses.field(
        default=default,
        metadata={"lo": lo, "hi": hi, "unit": unit, "doc": doc, "tune": tune, "log": log, "integer": integer},
    )


@dataclass(frozen=True)
class ControllerConfig:
    """Base of every controller's configuration; subclasses add :func:`param` fields."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            meta = f.metadata
            if not meta:
                continue
            if "options" in meta:
                if v not in meta["options"]:
                    raise ControllerError(f"{f.name}: must be one of {', '.join(meta['options'])}, got {v!r}")
                continue
            if isinstance(v, bool) and not isinstance(f.default, bool):
                raise ControllerError(f"{f.name}: must be a number, got {v!r}")
            if isinstance(f.default, bool):
                if not isinstance(v, bool):
                    raise ControllerError(f"{f.name}: must be true or false, got {v!r}")
                continue
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ControllerError(f"{f.name}: must be a finite number, got {v!r}")
            if meta.get("integer") and int(v) != v:
                raise ControllerError(f"{f.name}: must be an integer, got {v!r}")
            if not meta["lo"] <= v <= meta["hi"]:
                raise ControllerError(f"{f.name}: must lie in [{meta['lo']:g}, {meta['hi']:g}], got {v:g}")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> ControllerConfig:
        """Build from a ``{field: value}`` mapping; unknown fields are refused by name."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ControllerError(f"{unknown[0]}: unknown field; expected some of {', '.join(sorted(names))}")
        return cls(**dict(values))

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def tunable(cls) -> list[dataclasses.Field[Any]]:
        """Fields marked for the ISE tuner."""
        return [f for f in dataclasses.fields(cls) if f.metadata.get("tune")]


_REGISTRY: dict[str, type[Controller]] = {}


class Controller(ABC):
    """A force controller: measurements in, motor force F_m [N] out, always within bounds."""

    name: ClassVar[str]
    Config: ClassVar[type[ControllerConfig]]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        name = getattr(cls, "name", None)
        if name:
            if name in _REGISTRY and _REGISTRY[name] is not cls:
                raise ControllerError(f"controller name {name!r} registered twice")
            _REGISTRY[name] = cls

    def __init__(self, config: ControllerConfig | None = None) -> None:
        self.config = config if config is not None else self.Config()
        if not isinstance(self.config, self.Config):
            raise ControllerError(f"{self.name}: expected a {self.Config.__name__}, got {type(self.config).__name__}")
        self.ctx: ControlContext | None = None

    def setup(self, ctx: ControlContext) -> None:
        """Build whatever the controller needs (solvers, matrices) for ``ctx``; called once."""
        self.ctx = ctx

    def reset(self) -> None:
        """Forget the past (integrators, warm starts) at the start of a run; nothing by default."""
        return None

    @abstractmethod
    def make_step(self, obs: Observation) -> float:
        """The motor force F_m [N] to hold over the next control period."""

    def stats(self) -> dict[str, float]:
        """Counters worth showing (solver iterations, fallbacks, ...); empty by default."""
        return {}


def controller_class(name: str) -> type[Controller]:
    """The registered controller class called ``name``."""
    _discover()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ControllerError(f"unknown controller {name!r}; choose one of {', '.join(controller_names())}") from None


def controller_names() -> list[str]:
    """Names of every registered controller, sorted."""
    _discover()
    return sorted(_REGISTRY)


def make_controller(name: str, config: Mapping[str, Any] | None = None) -> Controller:
    """A new, not yet set-up controller ``name`` with ``config`` overrides of its defaults."""
    cls = controller_class(name)
    return cls(cls.Config.from_mapping(config or {}))


def clip(F_m: float, ctx: ControlContext) -> float:
    """Saturate F_m to [F_m_min, F_m_max] (Eq. 20)."""
    return min(max(F_m, ctx.F_m_min), ctx.F_m_max)


def _discover() -> None:
    import importlib
    import pkgutil

    from .. import control

    for mod in pkgutil.iter_modules(control.__path__):
        if not mod.name.startswith("_"):
            importlib.import_module(f"{control.__name__}.{mod.name}")
