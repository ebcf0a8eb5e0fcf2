"""Model parameters of the FUM-Physio arm and the FUM-LSEA actuator.

The parameter set is loaded from a TOML file whose table ``[parameters]`` holds
exactly the keys of :data:`PARAM_NAMES` (SI units).  Every value is validated
before anything runs; a bad file raises :class:`ParameterError` naming the key
and the rule it broke.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path

#: Parameter keys, in the order used by every CasADi parameter vector.
PARAM_NAMES: tuple[str, ...] = (
    "I_p",
    "B_p",
    "m_p",
    "L_gp",
    "g",
    "d_1",
    "d_2",
    "K_s",
    "B_s",
    "M_m",
    "B_m",
    "F_cm",
    "F_m_min",
    "F_m_max",
)

#: Keys that must be strictly positive (masses, inertias, lengths, stiffness).
POSITIVE = frozenset({"I_p", "m_p", "L_gp", "d_1", "d_2", "K_s", "M_m"})
#: Keys that must be non-negative (damping, friction, gravity).
NON_NEGATIVE = frozenset({"B_p", "g", "B_s", "B_m", "F_cm"})
#: Keys a model mismatch may scale (the force limits are known exactly).
ESTIMABLE: tuple[str, ...] = tuple(k for k in PARAM_NAMES if k not in ("F_m_min", "F_m_max"))

#: Largest absolute value any parameter may take: beyond this the model is not physical.
MAX_ABS_VALUE = 1e9

DEFAULT_PARAMS_PATH = Path(__file__).resolve().parents[3] / "models" / "fum_physio.toml"


class ParameterError(ValueError):
    """A parameter set that breaks a rule; ``key`` names the offending parameter."""

    def __init__(self, key: str, rule: str) -> None:
        super().__init__(f"parameter '{key}': {rule}")
        self.key = key
        self.rule = rule


@dataclass(frozen=True)
class Parameters:
    """Physical parameters (SI units).

    I_p [kg m^2] arm inertia about the joint; B_p [N m s/rad] joint damping;
    m_p [kg] arm mass; L_gp [m] joint to centre of gravity; g [m/s^2] gravity;
    d_1 [m] joint to actuator base; d_2 [m] joint to actuator attachment on the arm;
    K_s [N/m], B_s [N s/m] spring stiffness and damping; M_m [kg], B_m [N s/m],
    F_cm [N] reflected motor mass, viscous and dry friction; F_m_min, F_m_max [N]
    motor force limits.
    """

    I_p: float
    B_p: float
    m_p: float
    L_gp: float
    g: float
    d_1: float
    d_2: float
    K_s: float
    B_s: float
    M_m: float
    B_m: float
    F_cm: float
    F_m_min: float
    F_m_max: float

    def __post_init__(self) -> None:
        validate(self.as_dict())

    def as_dict(self) -> dict[str, float]:
        """The parameters as a ``{name: value}`` dict in :data:`PARAM_NAMES` order."""
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}

    def vector(self) -> list[float]:
        """The parameters as a list in :data:`PARAM_NAMES` order (the CasADi ``p`` input)."""
        return [float(getattr(self, k)) for k in PARAM_NAMES]

    def with_mismatch(self, mismatch: Mapping[str, float]) -> Parameters:
        """Estimated parameters: each named value scaled by ``1 + e`` (Eq. 3's hats).

        ``mismatch`` maps parameter names to relative errors ``e`` with ``|e| < 1``.
        """
        changes: dict[str, float] = {}
        for key, e in mismatch.items():
            if key not in ESTIMABLE:
                raise ParameterError(key, f"no model mismatch allowed; estimable keys are {', '.join(ESTIMABLE)}")
            if isinstance(e, bool) or not isinstance(e, (int, float)) or not math.isfinite(e):
                raise ParameterError(key, f"mismatch must be a finite number, got {e!r}")
            if not -0.9 <= e <= 0.9:
                raise ParameterError(key, f"mismatch must lie in [-0.9, 0.9], got {e}")
            changes[key] = getattr(self, key) * (1.0 + float(e))
        return replace(self, **changes)


def validate(values: Mapping[str, object]) -> dict[str, float]:
    """Check a raw ``{name: value}`` mapping; return it as floats or raise ParameterError."""
    unknown = sorted(set(values) - set(PARAM_NAMES))
    if unknown:
        raise ParameterError(unknown[0], f"unknown key; expected exactly {', '.join(PARAM_NAMES)}")
    out: dict[str, float] = {}
    for key in PARAM_NAMES:
        if key not in values:
            raise ParameterError(key, "missing key")
        raw = values[key]
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise ParameterError(key, f"must be a number, got {type(raw).__name__} {raw!r}")
        v = float(raw)
        if not math.isfinite(v):
            raise ParameterError(key, f"must be finite, got {v}")
        if abs(v) > MAX_ABS_VALUE:
            raise ParameterError(key, f"magnitude must not exceed {MAX_ABS_VALUE:g}, got {v:g}")
        if key in POSITIVE and v <= 0.0:
            raise ParameterError(key, f"must be > 0 (mass, inertia, length or stiffness), got {v:g}")
        if key in NON_NEGATIVE and v < 0.0:
            raise ParameterError(key, f"must be >= 0 (damping, friction or gravity), got {v:g}")
        out[key] = v
    if out["F_m_min"] >= out["F_m_max"]:
        raise ParameterError("F_m_min", f"must be < F_m_max, got F_m_min={out['F_m_min']:g} >= F_m_max={out['F_m_max']:g}")
    if out["d_1"] == out["d_2"]:
        raise ParameterError("d_2", "must differ from d_1 (the actuator length L_s would vanish at phi = 0)")
    return out


def load_parameters(path: str | Path | None = None) -> Parameters:
    """Load and validate a parameter TOML file (default: ``models/fum_physio.toml``)."""
    p = Path(path) if path is not None else DEFAULT_PARAMS_PATH
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ParameterError("<file>", f"cannot read {p}: {exc}") from exc
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError("<file>", f"{p} is not valid TOML: {exc}") from exc
    table = doc.get("parameters")
    if not isinstance(table, dict):
        raise ParameterError("[parameters]", f"{p} has no [parameters] table")
    return Parameters(**validate(table))


def default_parameters() -> Parameters:
    """The shipped (assumed) parameter set."""
    return load_parameters(DEFAULT_PARAMS_PATH)
