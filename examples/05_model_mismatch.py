"""Example 5: model mismatch, Eq. (3): what the user feels when the estimated parameters are wrong.

    python examples/05_model_mismatch.py

With exact parameters and good force tracking, tau_h = (1 - alpha) tau_req (Eq. 14).  If the
controller and F_sr use m_p_hat = m_p (1 + e), the assistance is off by alpha * e times the
gravity torque.  Prints rms(tau_h) / ((1 - alpha) rms(tau_req)) for several e.
"""

from __future__ import annotations

from exoassist.control.base import controller_names
from exoassist.model.params import default_parameters
from exoassist.model.trajectory import traj_I
from exoassist.sim.columns import INDEX
from exoassist.sim.metrics import rms
from exoassist.sim.runner import RunSpec, run
from exoassist.sim.tuning_file import default_tuning


def main() -> None:
    controller = "nmpc" if "nmpc" in controller_names() else "pid"
    params, alpha = default_parameters(), 0.65
    print(f"{controller}, Traj.I, alpha {alpha:g}, 6 s: ratio rms(tau_h) / ((1 - alpha) rms(tau_req))")
    for e in (-0.2, -0.1, 0.0, 0.1, 0.2):
        spec = RunSpec(controller=controller, params=params, trajectory=traj_I(), alpha=alpha, duration=6.0,
                       controller_config=default_tuning().get(controller, {}), mismatch={"m_p": e})
        rows = run(spec)
        ratio = rms(rows[:, INDEX["tau_h"]]) / ((1 - alpha) * rms(rows[:, INDEX["tau_req"]]))
        print(f"  m_p estimated {100 * e:+4.0f} %: ratio {ratio:.3f}")


if __name__ == "__main__":
    main()
