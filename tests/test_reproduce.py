"""The reproduction's plan and the report's verdicts on synthetic results (each verdict can flip)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from exoassist.model.params import default_parameters
from exoassist.model.trajectory import traj_I
from exoassist.sim.columns import COLUMNS, INDEX
from exoassist.sim.metrics import compute_metrics
from exoassist.sim.report import build_report, claim_effort, claim_error, claim_saturation, claim_tau_h
from exoassist.sim.reproduce import FIG5_ALPHAS, Key, Result, plan
from exoassist.sim.runner import RunSpec

N, T = 400, 0.005


def result(controller: str, traj: str, alpha: float, error: float, F_m: float, tau_h_factor: float = 1.0) -> Result:
    t = np.arange(N) * T
    rows = np.zeros((N, len(COLUMNS)))
    rows[:, INDEX["t"]] = t
    rows[:, INDEX["error"]] = error * np.sin(7 * t)
    rows[:, INDEX["F_m"]] = F_m * np.sin(3 * t)
    tau_req = 5 + np.sin(t)
    rows[:, INDEX["tau_req"]] = tau_req
    rows[:, INDEX["tau_h"]] = tau_h_factor * (1 - alpha) * tau_req
    p = default_parameters()
    spec = RunSpec(controller, p, traj_I(), alpha, N * T)
    return Result(Key(controller, traj, alpha), spec, rows, compute_metrics(rows, T, p.F_m_min, p.F_m_max), 0.1)


def results(nmpc_err: float = 0.1, pid_err: float = 1.0, nmpc_F: float = 100.0, pid_F: float = 200.0,
            tau_factor: float = 1.0) -> dict[Key, Result]:
    out = {}
    for traj in ("I", "III"):
        for c, e, F in (("nmpc", nmpc_err, nmpc_F), ("pid", pid_err, pid_F)):
            r = result(c, traj, 0.5, e, F)
            out[r.key] = r
    for traj in ("I", "II"):
        for a in FIG5_ALPHAS:
            r = result("nmpc", traj, a, nmpc_err, nmpc_F, tau_factor)
            out.setdefault(r.key, r)
    return out


def verdict(lines: list[str]) -> str:
    text = "\n".join(lines)
    return "not confirmed" if "**not confirmed**" in text else ("confirmed" if "**confirmed**" in text else "?")


def test_claim_1_follows_the_ise() -> None:
    assert verdict(claim_error(results(nmpc_err=0.1, pid_err=1.0))) == "confirmed"
    assert verdict(claim_error(results(nmpc_err=1.0, pid_err=0.1))) == "not confirmed"


def test_claim_2_follows_the_rms_effort() -> None:
    assert verdict(claim_effort(results(nmpc_F=100, pid_F=200))) == "confirmed"
    assert verdict(claim_effort(results(nmpc_F=200, pid_F=100))) == "not confirmed"


def test_claim_3_needs_pid_at_a_limit_and_nmpc_never() -> None:
    assert verdict(claim_saturation(results(nmpc_F=100, pid_F=200))) == "not confirmed"
    res = results(nmpc_F=100, pid_F=5000)  # a sine of 5000 N clipped at 1500 N is at a limit often
    for k, r in list(res.items()):
        if k.controller == "pid":
            rows = r.rows.copy()
            rows[:, INDEX["F_m"]] = np.clip(rows[:, INDEX["F_m"]], -1500, 1500)
            res[k] = replace(r, rows=rows, metrics=compute_metrics(rows, T, -1500, 1500))
    assert verdict(claim_saturation(res)) == "confirmed"


def test_claim_4_ratio_of_tau_h_to_one_minus_alpha() -> None:
    assert verdict(claim_tau_h(results(tau_factor=1.0))) == "confirmed"
    assert verdict(claim_tau_h(results(tau_factor=1.2))) == "not confirmed"
    assert "| I | 0.5 | " in "\n".join(claim_tau_h(results()))


def test_report_states_its_definitions_and_untuned_controllers() -> None:
    text = build_report(results(), tuning_source="x", tuning_path=None, tuned_controllers=["pid"],
                        params_source="p", wall_seconds=1.0, workers=2)
    assert "saturated fraction = fraction of samples with F_m ≤ F_m_min + tol or F_m ≥ F_m_max − tol" in text
    assert "**Not tuned**" in text and "nmpc" in text.split("**Not tuned**")[1].splitlines()[0]
    for n in range(1, 5):
        assert f"## Claim {n}" in text


def test_plan_has_every_run_once_at_one_period() -> None:
    runs = plan(default_parameters(), {"pid": {"kp": 3.0}}, duration=2.0, control_period=0.004)
    keys = set(runs)
    for traj in ("I", "II"):
        for a in FIG5_ALPHAS:
            assert Key("nmpc", traj, a) in keys
    for traj in ("I", "III"):
        for c in ("nmpc", "dmc", "pid", "none"):
            assert Key(c, traj, 0.5) in keys
    assert len(runs) == 15  # nmpc on Traj.I at 0.5 is shared by Fig. 5 and the comparison
    assert {s.control_period for s in runs.values()} == {0.004}
    assert runs[Key("pid", "I", 0.5)].controller_config == {"kp": 3.0}
    assert runs[Key("nmpc", "III", 0.5)].trajectory.name == "III"
    with pytest.raises(ValueError):
        plan(default_parameters(), {}, duration=0.0)
