"""The command-line contract of ``simulate``, ``tune`` and ``reproduce``."""

from __future__ import annotations

import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from exoassist.cli.main import main
from exoassist.control.base import controller_names
from exoassist.sim.columns import COLUMNS, INDEX
from exoassist.sim.csvio import read_rows_csv

HEADER = "t,phi,dphi,ddphi,y_m,dy_m,F_m,F_s,F_sr,error,tau_req,tau_e,tau_h"
GOOD_PARAMS = """[parameters]
I_p = 0.6
B_p = 1.0
m_p = 6.0
L_gp = 0.25
g = 9.81
d_1 = 0.30
d_2 = 0.15
K_s = 30000.0
B_s = 50.0
M_m = 40.0
B_m = 800.0
F_cm = 30.0
F_m_min = -1500.0
F_m_max = 1500.0
"""


def cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """Run the CLI in-process: (exit code, stdout, stderr)."""
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse
        rc = int(exc.code or 0)
    out, err = capsys.readouterr()
    return rc, out, err


def sim_args(out: Path, *extra: str, controller: str = "none", traj: str = "III", alpha: str = "0.5",
             duration: str = "0.5") -> list[str]:
    return ["simulate", "--controller", controller, "--trajectory", traj, "--alpha", alpha, "--duration", duration,
            "--out", str(out), *extra]


# --- the CSV ----------------------------------------------------------------------------------

@pytest.mark.parametrize(("controller", "period", "duration", "n"), [
    ("none", "0.005", "0.5", 100), ("pid", "0.01", "0.5", 50), ("pid", "0.002", "0.1", 50)])
def test_csv_header_rows_and_columns(tmp_path: Path, capsys: pytest.CaptureFixture[str], controller: str,
                                     period: str, duration: str, n: int) -> None:
    out = tmp_path / "run.csv"
    rc, stdout, err = cli(sim_args(out, "--control-period", period, controller=controller, duration=duration), capsys)
    assert rc == 0, err
    assert out.read_text().splitlines()[0] == HEADER
    assert ",".join(COLUMNS) == HEADER
    _header, rows = read_rows_csv(out)
    assert rows.shape == (n, 13)
    T = float(period)
    np.testing.assert_allclose(rows[:, INDEX["t"]], np.arange(n) * T, atol=1e-9)
    assert rows[0, INDEX["t"]] == 0.0
    assert rows[0, INDEX["F_s"]] == 0.0  # the spring starts unloaded
    np.testing.assert_allclose(rows[:, INDEX["error"]], rows[:, INDEX["F_sr"]] - rows[:, INDEX["F_s"]],
                               rtol=1e-8, atol=1e-7)
    assert np.all(np.abs(rows[:, INDEX["F_m"]]) <= 1500.0)
    assert f"wrote {n} rows" in stdout


def test_none_applies_no_force_and_pid_does(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert cli(sim_args(a, "--no-tuning"), capsys)[0] == 0
    assert cli(sim_args(b, "--no-tuning", controller="pid"), capsys)[0] == 0
    ra, rb = read_rows_csv(a)[1], read_rows_csv(b)[1]
    assert np.all(ra[:, INDEX["F_m"]] == 0.0)
    assert np.max(np.abs(rb[:, INDEX["F_m"]])) > 1.0
    # the same prescribed motion in both
    np.testing.assert_array_equal(ra[:, INDEX["phi"]], rb[:, INDEX["phi"]])
    # tracking: pid's error well below none's
    assert np.sqrt(np.mean(rb[:, INDEX["error"]] ** 2)) < 0.2 * np.sqrt(np.mean(ra[:, INDEX["error"]] ** 2))


def test_row_k_holds_the_force_applied_over_the_next_period(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """F_m of row k moves the state of row k+1: with F_m = 0 the motor starts from rest (none)."""
    out = tmp_path / "a.csv"
    assert cli(sim_args(out, "--no-tuning", controller="pid", duration="0.05"), capsys)[0] == 0
    rows = read_rows_csv(out)[1]
    # row 0 is the initial state: y_m' = d(Delta L_s)/dt at t = 0 (Traj.III starts at rest) -> 0
    assert rows[0, INDEX["dy_m"]] == pytest.approx(0.0, abs=1e-12)
    # the sign of the first motor force decides the sign of the next nut velocity
    assert np.sign(rows[1, INDEX["dy_m"]]) == np.sign(rows[0, INDEX["F_m"]])


def test_harmonic_and_tuning_file_inputs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "h.csv"
    rc, _, err = cli(["simulate", "--controller", "none", "--trajectory", "harmonics", "--harmonic", "0.3,1",
                      "--harmonic", "0.1,4,0.5", "--offset", "-0.4", "--alpha", "0", "--duration", "0.2",
                      "--out", str(out)], capsys)
    assert rc == 0, err
    rows = read_rows_csv(out)[1]
    t = rows[:, INDEX["t"]]
    np.testing.assert_allclose(rows[:, INDEX["phi"]], -0.4 + 0.3 * np.sin(t) + 0.1 * np.sin(4 * t + 0.5), atol=1e-9)
    np.testing.assert_allclose(rows[:, INDEX["F_sr"]], 0.0, atol=1e-12)  # alpha = 0

    tuning = tmp_path / "t.toml"
    tuning.write_text("[pid]\nkp = 1.0\nki = 0.0\nkd = 0.0\n")
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert cli(sim_args(a, "--tuning", str(tuning), controller="pid"), capsys)[0] == 0
    assert cli(sim_args(b, "--no-tuning", controller="pid"), capsys)[0] == 0
    ra, rb = read_rows_csv(a)[1], read_rows_csv(b)[1]
    # a pure P of gain 1: F_m = e exactly, within the CSV's 10 significant digits
    np.testing.assert_allclose(ra[:, INDEX["F_m"]], ra[:, INDEX["error"]], rtol=1e-8, atol=1e-8)
    assert not np.allclose(ra[:, INDEX["F_m"]], rb[:, INDEX["F_m"]])


def test_csv_trajectory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("exoassist.model.trajectory_csv")
    src = tmp_path / "traj.csv"
    t = np.linspace(0, 2, 401)
    src.write_text("t,phi\n" + "".join(f"{a:.6f},{-0.3 + 0.2 * math.sin(a):.9f}\n" for a in t))
    out = tmp_path / "o.csv"
    rc, _, err = cli(["simulate", "--controller", "none", "--trajectory-csv", str(src), "--alpha", "0.5",
                      "--duration", "1", "--out", str(out)], capsys)
    assert rc == 0, err
    rows = read_rows_csv(out)[1]
    np.testing.assert_allclose(rows[:, INDEX["phi"]], -0.3 + 0.2 * np.sin(rows[:, INDEX["t"]]), atol=1e-4)


# --- refusals ---------------------------------------------------------------------------------

BAD_ARGS = [
    (["--alpha", "1.5"], "--alpha"),
    (["--alpha", "-0.1"], "--alpha"),
    (["--alpha", "nan"], "--alpha"),
    (["--alpha", "inf"], "--alpha"),
    (["--alpha", "half"], "--alpha"),
    (["--duration", "0"], "--duration"),
    (["--duration", "-1"], "--duration"),
    (["--duration", "nan"], "--duration"),
    (["--duration", "1e9"], "--duration"),
    (["--duration", "0.001"], "--duration"),  # shorter than one control period
    (["--control-period", "0"], "--control-period"),
    (["--control-period", "0.5"], "--control-period"),
    (["--control-period", "inf"], "--control-period"),
    (["--trajectory", "IV"], "--trajectory"),
    (["--trajectory", "I", "--omega", "nan"], "--omega"),
    (["--trajectory", "I", "--omega", "-1"], "--omega"),
    (["--omega", "2"], "--omega"),  # Traj.III has its own omega
    (["--trajectory", "harmonics"], "--harmonic"),
    (["--trajectory", "harmonics", "--harmonic", "1,x"], "--harmonic"),
    (["--trajectory", "harmonics", "--harmonic", "0.1,500"], "--harmonic"),
    (["--harmonic", "0.1,1"], "--harmonic"),
    (["--offset", "0.1"], "--offset"),
    (["--trajectory-csv", "/nonexistent/traj.csv"], "--trajectory-csv"),
    (["--controller", "mpc"], "--controller"),
    (["--mismatch", "K_x=0.1"], "--mismatch"),
    (["--mismatch", "m_p=2"], "--mismatch"),
    (["--mismatch", "m_p"], "--mismatch"),
]


@pytest.mark.parametrize(("extra", "flag"), BAD_ARGS, ids=[" ".join(a) for a, _ in BAD_ARGS])
def test_each_bad_argument_gives_one_line_naming_it(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                    extra: list[str], flag: str) -> None:
    out = tmp_path / "run.csv"
    args = sim_args(out)
    # later occurrences override the defaults in sim_args
    rc, _stdout, err = cli([*args, *extra], capsys)
    assert rc != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert flag in lines[0]
    assert not out.exists()


@pytest.mark.parametrize("where", ["missing-dir", "is-dir"])
def test_unwritable_out_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str], where: str) -> None:
    out = tmp_path / "nope" / "run.csv" if where == "missing-dir" else tmp_path
    rc, _, err = cli(sim_args(out), capsys)
    assert rc != 0
    assert len(err.strip().splitlines()) == 1 and "--out" in err


def test_missing_required_arguments_are_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = cli(["simulate", "--controller", "none", "--trajectory", "I", "--out", str(tmp_path / "a.csv")],
                     capsys)
    assert rc != 0 and len(err.strip().splitlines()) == 1
    assert "--alpha" in err and "--duration" in err


BAD_PARAMS = [
    ("K_s = 30000.0", "K_s = -5.0", "K_s"),
    ("M_m = 40.0", "", "M_m"),  # missing key
    ("g = 9.81", "g = 9.81\nfoo = 1.0", "foo"),  # unknown key
    ("F_m_min = -1500.0", "F_m_min = 2000.0", "F_m_min"),
    ("B_m = 800.0", "B_m = nan", "B_m"),
    ("I_p = 0.6", 'I_p = "heavy"', "I_p"),
    ("d_2 = 0.15", "d_2 = 0.0", "d_2"),
]


@pytest.mark.parametrize(("old", "new", "key"), BAD_PARAMS, ids=[k for _, _, k in BAD_PARAMS])
def test_bad_params_file_names_the_key_before_anything_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                            old: str, new: str, key: str) -> None:
    p = tmp_path / "p.toml"
    p.write_text(GOOD_PARAMS.replace(old, new))
    out = tmp_path / "run.csv"
    rc, _, err = cli(sim_args(out, "--params", str(p)), capsys)
    assert rc != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "--params" in lines[0] and f"'{key}'" in lines[0]
    assert not out.exists()


def test_good_params_file_is_used(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "p.toml"
    p.write_text(GOOD_PARAMS.replace("m_p = 6.0", "m_p = 3.0"))
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert cli(sim_args(a, "--params", str(p), traj="I", alpha="0"), capsys)[0] == 0
    assert cli(sim_args(b, traj="I", alpha="0"), capsys)[0] == 0
    ra, rb = read_rows_csv(a)[1], read_rows_csv(b)[1]
    # tau_req = I_p phi'' + B_p phi' + m_p g L_gp sin(phi): only the gravity term changes, by half
    grav_a = ra[:, INDEX["tau_req"]] - 0.6 * ra[:, INDEX["ddphi"]] - 1.0 * ra[:, INDEX["dphi"]]
    grav_b = rb[:, INDEX["tau_req"]] - 0.6 * rb[:, INDEX["ddphi"]] - 1.0 * rb[:, INDEX["dphi"]]
    np.testing.assert_allclose(grav_a, 0.5 * grav_b, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize(("text", "needle"), [
    ("[pid]\nkq = 1.0\n", "kq"), ("[pid]\nkp = 1e9\n", "kp"), ("[turbo]\n", "turbo"), ("[pid\n", "TOML")])
def test_bad_tuning_file_is_refused_naming_the_field(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                     text: str, needle: str) -> None:
    t = tmp_path / "t.toml"
    t.write_text(text)
    rc, _, err = cli(sim_args(tmp_path / "a.csv", "--tuning", str(t)), capsys)
    assert rc != 0
    assert len(err.strip().splitlines()) == 1 and "--tuning" in err and needle in err


@pytest.mark.parametrize("command", ["simulate", "tune", "reproduce"])
def test_help_on_every_command(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = cli([command, "--help"], capsys)
    assert rc == 0
    assert out.startswith(f"usage: exoassist {command}")


def test_the_installed_entry_point_runs(tmp_path: Path) -> None:
    out = tmp_path / "e.csv"
    exe = Path(sys.executable).with_name("exoassist")
    r = subprocess.run([str(exe), *sim_args(out, duration="0.05")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert out.read_text().startswith(HEADER + "\n")
    r = subprocess.run([str(exe), *sim_args(out, "--alpha", "2")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--alpha" in r.stderr


# --- tune -------------------------------------------------------------------------------------

def test_tune_writes_a_file_simulate_accepts(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "tuning.toml"
    out.write_text("# [none] kept\n[none]\n")
    rc, stdout, err = cli(["tune", "--controller", "pid", "--trajectory", "I", "--duration", "0.5", "--budget", "4",
                           "--workers", "1", "--out", str(out)], capsys)
    assert rc == 0, err
    text = out.read_text()
    doc = tomllib.loads(text)
    assert set(doc) == {"none", "pid"} and set(doc["pid"]) == {"kp", "ki", "kd"}
    assert "# [none] kept" in text
    made_by = [ln for ln in text.splitlines() if ln.startswith("# [pid] made by: ")]
    assert made_by and "--budget 4" in made_by[0] and "--control-period 0.005" in made_by[0]
    assert "ISE" in stdout
    rc, _, err = cli(sim_args(tmp_path / "s.csv", "--tuning", str(out), controller="pid"), capsys)
    assert rc == 0, err


@pytest.mark.parametrize(("extra", "flag"), [
    (["--budget", "0"], "--budget"), (["--workers", "0"], "--workers"), (["--controller", "none"], "--controller"),
    (["--alpha", "3"], "--alpha"), (["--duration", "inf"], "--duration")])
def test_tune_refuses_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str],
                                    flag: str) -> None:
    out = tmp_path / "t.toml"
    rc, _, err = cli(["tune", "--controller", "pid", "--trajectory", "I", "--out", str(out), *extra], capsys)
    assert rc != 0 and len(err.strip().splitlines()) == 1 and flag in err
    assert not out.exists()


# --- reproduce --------------------------------------------------------------------------------

def test_reproduce_refuses_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "file"
    f.write_text("")
    for args, flag in [(["--out", str(f)], "--out"), (["--out", str(tmp_path), "--duration", "0"], "--duration"),
                       (["--out", str(tmp_path), "--tuning", str(tmp_path / "missing.toml")], "--tuning")]:
        rc, _, err = cli(["reproduce", *args], capsys)
        assert rc != 0 and len(err.strip().splitlines()) == 1 and flag in err, (args, err)


@pytest.mark.skipif(not {"nmpc", "dmc", "pid"} <= set(controller_names()), reason="needs nmpc, dmc and pid")
def test_reproduce_writes_every_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = cli(["reproduce", "--out", str(tmp_path), "--duration", "0.5", "--quiet"], capsys)
    assert rc == 0, err
    for name in ("fig5.png", "fig6.png", "fig7.png", "fig8.png", "metrics.csv", "report.md"):
        assert (tmp_path / name).stat().st_size > 0, name
    lines = (tmp_path / "metrics.csv").read_text().splitlines()
    assert lines[0] == "controller,trajectory,alpha,ise,rms_error,max_abs_error,max_abs_F_m,saturated_fraction,rms_tau_h"
    rows = {(ln.split(",")[0], ln.split(",")[1]) for ln in lines[1:]}
    for c in ("nmpc", "dmc", "pid"):
        assert (c, "I") in rows and (c, "III") in rows
    report = (tmp_path / "report.md").read_text()
    for claim in ("Claim 1", "Claim 2", "Claim 3", "Claim 4"):
        assert claim in report
    assert "saturated fraction = fraction of samples" in report


def test_tune_refuses_to_overwrite_an_unparsable_out_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "t.toml"
    out.write_text("[pid\nnot toml")
    rc, _, err = cli(["tune", "--controller", "pid", "--trajectory", "I", "--duration", "0.1", "--budget", "2",
                      "--workers", "1", "--quiet", "--out", str(out)], capsys)
    assert rc != 0 and len(err.strip().splitlines()) == 1 and "--out" in err
    assert out.read_text() == "[pid\nnot toml"


def test_reproduce_creates_nothing_when_refusing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "new" / "dir"
    bad = tmp_path / "bad.toml"
    bad.write_text("[pid]\nkp = -1.0\n")
    rc, _, err = cli(["reproduce", "--out", str(target), "--tuning", str(bad)], capsys)
    assert rc != 0 and "--tuning" in err and "kp" in err
    assert not (tmp_path / "new").exists()
