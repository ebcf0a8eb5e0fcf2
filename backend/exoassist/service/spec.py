"""What a session simulates (:class:`SimSpec`), how it is checked, and how it is built.

Checking runs in the server process (cheap, pure Python: registry look-ups and the
controller's own ``Config`` validation); building runs where the session is stepped (a
worker), because a controller's set-up may take solver time.  Only the public controller API
is used: :func:`controller_names`, :func:`controller_class` and ``Config.from_mapping``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..control import (
    ControllerError,
    FallbackConfig,
    FallbackController,
    controller_class,
    controller_names,
    make_controller,
)
from ..control.base import ControlContext
from ..model.numeric import check_trajectory
from ..model.params import DEFAULT_PARAMS_PATH, ParameterError, Parameters, load_parameters
from ..model.trajectory import TrajectoryError, builtin_trajectory
from ..sim import Simulation, SimulationConfig
from ..sim.simulation import CHECK_HORIZON

log = logging.getLogger(__name__)

#: Wall-time budget of a live controller step, in control periods (beyond it: fallback).
FALLBACK_BUDGET_PERIODS = 1.0


class SpecError(ValueError):
    """A setting that cannot be simulated; ``field`` names it (dotted path)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


@dataclass(frozen=True)
class SimSpec:
    """The simulated part of a session's settings (picklable: it travels to worker processes).

    controller_params holds every field of the controller's Config (defaults filled in).
    """

    controller: str
    controller_params: Mapping[str, Any]
    trajectory: str
    omega: float
    alpha: float
    mismatch: Mapping[str, float] = field(default_factory=dict)
    control_period: float = 0.005
    params_path: str = str(DEFAULT_PARAMS_PATH)



def check_controller(name: str, params: Mapping[str, Any], *, field_prefix: str = "controller_params") -> dict[str, Any]:
    """All Config fields of controller ``name`` with ``params`` applied, or SpecError naming the field."""
    if name not in controller_names():
        raise SpecError("controller", f"unknown controller {name!r}; choose one of {', '.join(controller_names())}")
    cls = controller_class(name)
    values = {**tuned_defaults(name), **params}
    for f in dataclasses.fields(cls.Config):
        v = values.get(f.name)
        # An integral float for an integer field is that integer (JSON has one number type).
        if f.metadata.get("integer") and isinstance(v, float) and math.isfinite(v) and v.is_integer():
            values[f.name] = int(v)
    try:
        config = cls.Config.from_mapping(values)
    except ControllerError as exc:
        msg = str(exc)
        fname, _, rest = msg.partition(": ")
        if fname in {f.name for f in dataclasses.fields(cls.Config)} or fname in values:
            raise SpecError(f"{field_prefix}.{fname}", rest or msg) from None
        raise SpecError(field_prefix, msg) from None
    except (TypeError, ValueError) as exc:
        raise SpecError(field_prefix, str(exc)) from None
    return config.as_dict()


_TUNING: dict[str, dict[str, Any]] | None = None


def tuned_defaults(name: str) -> dict[str, Any]:
    """The shipped tuned values (``models/tuning.toml``) for controller ``name``, or {}."""
    global _TUNING
    if _TUNING is None:
        from ..sim.tuning_file import TuningError, default_tuning

        try:
            _TUNING = default_tuning()
        except (TuningError, ControllerError) as exc:
            log.error("ignoring the shipped tuning: %s", exc)
            _TUNING = {}
    return dict(_TUNING.get(name, {}))


def controller_fields(name: str) -> list[dict[str, Any]]:
    """Describe each Config field of controller ``name`` (for GET /api/controllers); ``default``
    is the shipped tuned value where there is one."""
    out = []
    tuned = tuned_defaults(name)
    for f in dataclasses.fields(controller_class(name).Config):
        meta = f.metadata
        default = f.default if f.default is not dataclasses.MISSING else None
        default = tuned.get(f.name, default)
        item: dict[str, Any] = {"name": f.name, "default": default, "unit": meta.get("unit", ""),
                                "doc": meta.get("doc", "")}
        if "options" in meta:
            item.update(kind="choice", options=list(meta["options"]))
        elif isinstance(default, bool):
            item["kind"] = "bool"
        else:
            item["kind"] = "integer" if meta.get("integer") else "number"
            if "lo" in meta:
                item.update(lo=float(meta["lo"]), hi=float(meta["hi"]))
        out.append(item)
    return out


_PARAMS: dict[str, Parameters] = {}


def parameters(path: str) -> Parameters:
    """The (cached) true model parameters from ``path``."""
    p = _PARAMS.get(path)
    if p is None:
        p = _PARAMS[path] = load_parameters(Path(path))
    return p


def force_limits(spec: SimSpec) -> tuple[float, float]:
    """(F_m_min, F_m_max) [N]: the motor force saturation limits of the plant ``spec`` simulates
    (its true parameters; a mismatch never touches them)."""
    p = parameters(spec.params_path)
    return (p.F_m_min, p.F_m_max)


def _config(spec: SimSpec) -> SimulationConfig:
    try:
        params = parameters(spec.params_path)
        params.with_mismatch(spec.mismatch)
    except ParameterError as exc:
        raise SpecError(f"mismatch.{exc.key}", exc.rule) from None
    try:
        traj = builtin_trajectory(spec.trajectory, spec.omega if spec.trajectory == "I" else None)
    except TrajectoryError as exc:
        raise SpecError("omega" if "omega" in str(exc) else "trajectory", str(exc)) from None
    try:
        return SimulationConfig(params, traj, alpha=spec.alpha,  # type: ignore[arg-type]
                                control_period=spec.control_period, mismatch=dict(spec.mismatch))
    except ValueError as exc:
        raise SpecError("alpha", str(exc)) from None


#: One full period [s] of each built-in trajectory (Traj.I: 2 pi / omega; Traj.II: the
#: common period of its harmonics 3, 1/3, 1/2, 2, 1 rad/s is 12 pi; Traj.III: 2 pi / 3).
def trajectory_period(name: str, omega: float) -> float:
    return {"I": 2 * math.pi / omega, "II": 12 * math.pi, "III": 2 * math.pi / 3}[name]


_CHECKED: set[tuple[Any, ...]] = set()


def _check_motion(spec: SimSpec, config: SimulationConfig) -> None:
    """The moment-arm check of the trajectory with the true and estimated parameters, over one
    period (the motion repeats, so that covers the whole live run; at most CHECK_HORIZON),
    done once per worker for each motion and mismatch."""
    key = (spec.trajectory, spec.omega if spec.trajectory == "I" else None,
           tuple(sorted(spec.mismatch.items())), spec.params_path)
    if key in _CHECKED:
        return
    span = min(CHECK_HORIZON, trajectory_period(spec.trajectory, spec.omega) + 0.1)
    try:
        check_trajectory(config.trajectory, config.params, span)
        check_trajectory(config.trajectory, config.params_est, span)
    except TrajectoryError as exc:
        raise SpecError("trajectory", f"{exc} (with these settings)") from None
    _CHECKED.add(key)


def build_simulation(spec: SimSpec) -> Simulation:
    """A set-up, reset :class:`Simulation` for ``spec``; SpecError if it cannot be simulated."""
    config = _config(spec)
    _check_motion(spec, config)
    controller = _controller(spec)
    sim = Simulation(config, controller)
    try:
        # The motion was checked above over a whole period; setup's own check can be minimal.
        sim.setup(check_duration=spec.control_period)
    except TrajectoryError as exc:
        raise SpecError("trajectory", f"{exc} (with these settings)") from None
    except (ControllerError, ParameterError, ValueError) as exc:
        raise SpecError("controller", f"set-up failed: {exc}") from None
    return sim


def _controller(spec: SimSpec) -> Any:
    """The session's controller inside a :class:`FallbackController` (issue 4, faults).

    Every live session's command is guarded the same way: a controller that raises, answers
    NaN or overruns one control period of wall time is replaced for that sample by its shifted
    previous plan, then a saturated PID; the events are counted in the session's ``events``.
    """
    try:
        inner = make_controller(spec.controller, spec.controller_params)
    except ControllerError as exc:
        raise SpecError("controller_params", str(exc)) from None
    return FallbackController(inner, FallbackConfig(budget_periods=FALLBACK_BUDGET_PERIODS))


def swap_controller(sim: Simulation, spec: SimSpec) -> None:
    """Give ``sim`` a new controller built for ``spec`` (the run goes on); ``sim`` unchanged on error."""
    controller = _controller(spec)
    try:
        controller.setup(ControlContext(sim.config.params_est, sim.config.control_period))
        controller.reset()
    except (ControllerError, ParameterError, ValueError) as exc:
        raise SpecError("controller", f"set-up failed: {exc}") from None
    sim.controller = controller


def warm_up(control_period: float = 0.005) -> float:
    """Build every registered controller on each built-in trajectory once, so that solver
    set-up and trajectory checks are cached before the first session; seconds taken."""
    import time

    t0 = time.perf_counter()
    for name in controller_names():
        for traj in ("I", "II", "III"):
            try:
                build_simulation(SimSpec(name, check_controller(name, {}), traj, 1.0, 0.5,
                                         control_period=control_period))
            except Exception as exc:  # a controller that cannot be built is reported when used
                log.warning("warm-up of %s on Traj.%s failed: %s", name, traj, exc)
    return time.perf_counter() - t0
