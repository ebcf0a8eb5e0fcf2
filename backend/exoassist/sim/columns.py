"""The sample columns, shared by the CSV writer, the service's stream and the records."""

from __future__ import annotations

#: One row per control period; row k is the state at t_k and the F_m applied from t_k on.
COLUMNS: tuple[str, ...] = (
    "t",        # s
    "phi",      # rad
    "dphi",     # rad/s
    "ddphi",    # rad/s^2
    "y_m",      # m
    "dy_m",     # m/s
    "F_m",      # N
    "F_s",      # N
    "F_sr",     # N
    "error",    # N, F_sr - F_s
    "tau_req",  # N m
    "tau_e",    # N m
    "tau_h",    # N m
)

UNITS: dict[str, str] = {
    "t": "s", "phi": "rad", "dphi": "rad/s", "ddphi": "rad/s^2", "y_m": "m", "dy_m": "m/s",
    "F_m": "N", "F_s": "N", "F_sr": "N", "error": "N", "tau_req": "N m", "tau_e": "N m", "tau_h": "N m",
}

INDEX: dict[str, int] = {c: i for i, c in enumerate(COLUMNS)}
