"""Example 3: write your own force controller and compare it with the built-in ones.

    python examples/03_custom_controller.py

A controller is a subclass of ``exoassist.control.base.Controller`` with a unique ``name`` and a
``Config`` dataclass of ``param(...)`` fields; it sees only measurements (``Observation``).  This one
is a static model inversion plus proportional feedback:

    F_m = F_sr + B_m v_ref + F_cm tanh(v_ref / 1 mm/s) + kp (F_sr - F_s),
    v_ref = d(F_sr)/dt / K_s + d(Delta L_s)/dt

i.e. Eq. (12) without the inertia term, where the nut must move with the arm's length change plus
the spring's compression rate (F_sr's rate is taken from the reference preview).
Defining the class in a module inside ``exoassist/control/`` would register it for the CLI too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from exoassist.control.base import Controller, ControllerConfig, Observation, clip, controller_names, param
from exoassist.model import equations as eq
from exoassist.model.params import default_parameters
from exoassist.model.trajectory import traj_III
from exoassist.sim.metrics import compute_metrics
from exoassist.sim.runner import RunSpec, run
from exoassist.sim.tuning_file import default_tuning


@dataclass(frozen=True)
class FeedforwardPConfig(ControllerConfig):
    kp: float = param(2.0, 0.0, 100.0, unit="N/N", doc="feedback gain on F_sr - F_s")


class FeedforwardP(Controller):
    """``example_ffp``: model-based feed-forward plus P feedback."""

    name = "example_ffp"
    Config = FeedforwardPConfig

    def make_step(self, obs: Observation) -> float:
        assert self.ctx is not None
        p = self.ctx.params_est
        T = self.ctx.control_period
        _, _, _, F_sr = obs.preview.sample(np.array([obs.t, obs.t + T]))
        dF_sr = (F_sr[1] - F_sr[0]) / T
        v_ref = dF_sr / p.K_s + float(eq.length_change_rate(p, obs.phi, obs.dphi))
        cfg: FeedforwardPConfig = self.config  # type: ignore[assignment]
        friction = p.F_cm * float(np.tanh(v_ref / 1e-3))
        return clip(obs.F_sr + p.B_m * v_ref + friction + cfg.kp * (obs.F_sr - obs.F_s), self.ctx)


def main() -> None:
    params = default_parameters()
    tuning = default_tuning()
    print("Traj.III, alpha 0.5, 4 s, control period 5 ms")
    for name in ["none", "example_ffp", *[c for c in ("pid", "dmc", "nmpc") if c in controller_names()]]:
        spec = RunSpec(controller=name, params=params, trajectory=traj_III(), alpha=0.5, duration=4.0,
                       controller_config=tuning.get(name, {}))
        m = compute_metrics(run(spec), spec.control_period, params.F_m_min, params.F_m_max)
        print(f"  {name:12s} ISE {m.ise:10.4g} N^2 s   rms error {m.rms_error:8.4g} N   rms F_m {m.rms_F_m:8.4g} N")


if __name__ == "__main__":
    main()
