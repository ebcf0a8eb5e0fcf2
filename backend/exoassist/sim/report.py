"""report.md of ``exoassist reproduce``: each of the paper's claims, tested on the measured numbers.

The test of every claim is fixed here, before any number is seen, and printed in the report:

1. *NMPC gives lower tracking error than PID at omega = 3 rad/s* (Fig. 7b): confirmed when the
   NMPC's ISE on Traj.III is below the PID's.  The companion remark (both similar on Traj.I) is
   reported as the ISE ratio, "similar" meaning within a factor of 2.
2. *NMPC needs less control effort* (Fig. 8): confirmed when the NMPC's rms F_m is below the PID's
   on both Traj.I and Traj.III (max |F_m| is shown too).
3. *PID saturates the motor at omega = 3 rad/s, NMPC does not* (Fig. 8b): confirmed when the
   PID's saturated fraction on Traj.III is > 0 and the NMPC's is 0.
4. *tau_h scales with 1 - alpha* (Eq. 14, Fig. 5): for every alpha and trajectory the ratio
   rms(tau_h) / ((1 - alpha) rms(tau_req)) of the run; confirmed when every ratio lies within
   [0.95, 1.05] (alpha < 1).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .columns import INDEX
from .metrics import SATURATION_TOLERANCE, rms
from .reproduce import COMPARISON_ALPHA, FIG5_ALPHAS, FIG5_CONTROLLER, FIG5_TRAJECTORIES, Key, Result

TOLERANCE_TAU = 0.05
SIMILAR_FACTOR = 2.0


def _verdict(ok: bool | None) -> str:
    return {True: "**confirmed**", False: "**not confirmed**", None: "**not tested**"}[ok]


def _get(results: Mapping[Key, Result], c: str, traj: str, alpha: float = COMPARISON_ALPHA) -> Result | None:
    return results.get(Key(c, traj, alpha))


def _g(x: float) -> str:
    return f"{x:.4g}"


def tuning_provenance(tuning_path: Path | None) -> list[str]:
    """The ``made by`` / ISE comment lines of a tuning file (how each table was produced)."""
    if tuning_path is None or not tuning_path.is_file():
        return []
    lines = tuning_path.read_text(encoding="utf-8").splitlines()
    return [ln.lstrip("# ").rstrip() for ln in lines if re.match(r"^#\s*\[[A-Za-z0-9_-]+\]", ln)]


def claim_error(results: Mapping[Key, Result]) -> list[str]:
    n3, p3 = _get(results, "nmpc", "III"), _get(results, "pid", "III")
    n1, p1 = _get(results, "nmpc", "I"), _get(results, "pid", "I")
    out = ["## Claim 1: NMPC tracks the force with lower error than PID at ω = 3 rad/s (Fig. 7)", ""]
    if n3 is None or p3 is None:
        return [*out, f"{_verdict(None)}: the nmpc and pid runs on Traj.III are missing.", ""]
    ok = n3.metrics.ise < p3.metrics.ise
    out.append(f"Traj.III, α = {COMPARISON_ALPHA:g}: ISE NMPC {_g(n3.metrics.ise)} N² s vs PID {_g(p3.metrics.ise)} N² s "
               f"(rms error {_g(n3.metrics.rms_error)} N vs {_g(p3.metrics.rms_error)} N, max |e| "
               f"{_g(n3.metrics.max_abs_error)} N vs {_g(p3.metrics.max_abs_error)} N) → {_verdict(ok)}.")
    if n1 is not None and p1 is not None and n1.metrics.ise > 0:
        ratio = p1.metrics.ise / n1.metrics.ise
        similar = 1 / SIMILAR_FACTOR <= ratio <= SIMILAR_FACTOR
        out.append(f"The paper adds that both are similar on Traj.I: ISE NMPC {_g(n1.metrics.ise)} N² s vs PID "
                   f"{_g(p1.metrics.ise)} N² s, PID/NMPC = {ratio:.3g} → "
                   f"{'similar' if similar else 'not similar'} (within a factor {SIMILAR_FACTOR:g}: {similar}).")
    return [*out, ""]


def claim_effort(results: Mapping[Key, Result]) -> list[str]:
    out = ["## Claim 2: NMPC needs less control effort than PID (Fig. 8)", ""]
    oks: list[bool | None] = []
    for traj in ("I", "III"):
        n, p = _get(results, "nmpc", traj), _get(results, "pid", traj)
        if n is None or p is None:
            out.append(f"Traj.{traj}: runs missing.")
            oks.append(None)
            continue
        ok = n.metrics.rms_F_m < p.metrics.rms_F_m
        oks.append(ok)
        rel = (n.metrics.rms_F_m - p.metrics.rms_F_m) / p.metrics.rms_F_m if p.metrics.rms_F_m > 0 else math.nan
        out.append(f"- Traj.{traj}: rms F_m NMPC {_g(n.metrics.rms_F_m)} N vs PID {_g(p.metrics.rms_F_m)} N "
                   f"(NMPC {100 * rel:+.2f} %); "
                   f"max |F_m| {_g(n.metrics.max_abs_F_m)} N vs {_g(p.metrics.max_abs_F_m)} N → "
                   f"{'NMPC less' if ok else 'NMPC not less'}")
    verdict = None if None in oks else all(oks)
    return [*out, "", f"Both trajectories → {_verdict(verdict)}.", ""]


def claim_saturation(results: Mapping[Key, Result]) -> list[str]:
    n, p = _get(results, "nmpc", "III"), _get(results, "pid", "III")
    out = ["## Claim 3: PID saturates the motor at ω = 3 rad/s, NMPC does not (Fig. 8b)", ""]
    if n is None or p is None:
        return [*out, f"{_verdict(None)}: runs missing.", ""]
    ok = p.metrics.saturated_fraction > 0 and n.metrics.saturated_fraction == 0
    out.append(f"Traj.III: saturated fraction PID {100 * p.metrics.saturated_fraction:.2f} % of samples "
               f"(max |F_m| {_g(p.metrics.max_abs_F_m)} N), NMPC {100 * n.metrics.saturated_fraction:.2f} % "
               f"(max |F_m| {_g(n.metrics.max_abs_F_m)} N) → {_verdict(ok)}.")
    for c in ("dmc", "none"):
        r = _get(results, c, "III")
        if r is not None:
            out.append(f"({c}: {100 * r.metrics.saturated_fraction:.2f} %.)")
    return [*out, ""]


def claim_tau_h(results: Mapping[Key, Result]) -> list[str]:
    out = ["## Claim 4: τ_h scales with 1 − α (Eq. 14, Fig. 5)", "",
           f"Runs with {FIG5_CONTROLLER} force control; ratio = rms(τ_h) / ((1 − α) rms(τ_req)) — 1 for an ideal "
           "force controller and exact parameters; max |τ_h − (1 − α) τ_req| shown too.", "",
           "| trajectory | α | rms τ_h [N m] | (1 − α) rms τ_req [N m] | ratio | max abs dev. [N m] |",
           "|---|---|---|---|---|---|"]
    oks: list[bool] = []
    for traj in FIG5_TRAJECTORIES:
        for a in FIG5_ALPHAS:
            r = results.get(Key(FIG5_CONTROLLER, traj, a))
            if r is None:
                continue
            tau_h = r.rows[:, INDEX["tau_h"]]
            tau_req = r.rows[:, INDEX["tau_req"]]
            expected = (1 - a) * rms(tau_req)
            ratio = rms(tau_h) / expected if expected > 0 else math.nan
            dev = float(np.max(np.abs(tau_h - (1 - a) * tau_req)))
            oks.append(bool(abs(ratio - 1) <= TOLERANCE_TAU))
            out.append(f"| {traj} | {a:g} | {_g(rms(tau_h))} | {_g(expected)} | {ratio:.4f} | {_g(dev)} |")
    verdict = None if not oks else all(oks)
    return [*out, "", f"Every ratio within 1 ± {TOLERANCE_TAU:g} → {_verdict(verdict)}.", ""]


#: Start of the "after start-up" window of the table's extra column [s].
SETTLED_AFTER = 1.0


def settled_rms_error(r: Result) -> float:
    """rms of F_sr - F_s [N] over t >= SETTLED_AFTER (nan if the run is shorter)."""
    keep = r.rows[:, INDEX["t"]] >= SETTLED_AFTER
    return rms(r.rows[keep, INDEX["error"]]) if np.any(keep) else math.nan


def metrics_table(results: Mapping[Key, Result]) -> list[str]:
    out = ["## All runs", "",
           f"The metrics.csv columns plus rms F_m and the rms error after the start-up (t ≥ {SETTLED_AFTER:g} s; the "
           "spring starts unloaded, so the first samples carry the largest errors).", "",
           "| controller | trajectory | α | ISE [N² s] | rms e [N] | rms e, t ≥ 1 s [N] | max abs e [N] | rms F_m [N] "
           "| max abs F_m [N] | saturated | rms τ_h [N m] | wall [s] |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for k, r in results.items():
        m = r.metrics
        out.append(f"| {k.controller} | {k.trajectory} | {k.alpha:g} | {_g(m.ise)} | {_g(m.rms_error)} | "
                   f"{_g(settled_rms_error(r))} | {_g(m.max_abs_error)} | {_g(m.rms_F_m)} | {_g(m.max_abs_F_m)} | "
                   f"{100 * m.saturated_fraction:.2f} % | {_g(m.rms_tau_h)} | {r.seconds:.2f} |")
    return [*out, ""]


def build_report(results: Mapping[Key, Result], *, tuning_source: str, tuning_path: Path | None,
                 tuned_controllers: Sequence[str], params_source: str, wall_seconds: float, workers: int) -> str:
    """The whole report.md text."""
    any_r = next(iter(results.values()))
    T, dur = any_r.spec.control_period, any_r.spec.duration
    lo, hi = any_r.spec.params.F_m_min, any_r.spec.params.F_m_max
    tol = SATURATION_TOLERANCE * (hi - lo)
    prov = tuning_provenance(tuning_path)
    used = sorted({k.controller for k in results})
    untuned = [c for c in used if c != "none" and c not in tuned_controllers]
    lines = [
        "# Reproduction of the paper's Sec. V (Figs. 5-8)", "",
        "What this simulation measures, claim by claim. Nothing in the plant or the comparison was adjusted to "
        "make a claim come true; the verdict rules below were fixed in code before the runs.", "",
        "## Set-up", "",
        f"- Plant parameters: {params_source} (assumed values; the paper's Table I was lost).",
        f"- Every run: {dur:g} s, control period {T * 1e3:g} ms for every controller, spring unloaded at t = 0, "
        f"F_m limited to [{lo:g}, {hi:g}] N. Figs. 6-8 and claims 1-3 at α = {COMPARISON_ALPHA:g} "
        "(the paper does not state it).",
        f"- Controller settings: {tuning_source}.",
    ]
    if prov:
        lines.append("- How the tuning was made (from the tuning file):")
        lines += [f"  - `{p}`" for p in prov]
    if untuned:
        lines.append(f"- **Not tuned** (controller defaults, so not compared on equal terms): {', '.join(untuned)}.")
    lines += [
        "- ISE = Σ e_k² T (Eq. 24 by the rectangle rule of the zero-order hold), e = F_sr − F_s, over the whole "
        "run including the start-up transient.",
        f"- saturated fraction = fraction of samples with F_m ≤ F_m_min + tol or F_m ≥ F_m_max − tol, "
        f"tol = {SATURATION_TOLERANCE:g} × (F_m_max − F_m_min) = {tol:g} N.",
        "- Control effort = rms of F_m over the run.",
        f"- {len(results)} runs in {wall_seconds:.1f} s wall time on {workers} worker processes.", "",
    ]
    lines += claim_error(results) + claim_effort(results) + claim_saturation(results) + claim_tau_h(results)
    lines += metrics_table(results)
    lines += ["Figures: fig5.png (τ_h), fig6.png (F_sr and F_s), fig7.png (errors), fig8.png (F_m with limits); "
              "metrics.csv has one row per run.", ""]
    return "\n".join(lines)
