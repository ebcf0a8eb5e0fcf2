"""The ISE tuner: its search on a known function, on real simulations, and tuning files."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exoassist.model.params import default_parameters
from exoassist.model.trajectory import traj_I
from exoassist.sim.runner import RunSpec
from exoassist.sim.tuning import Axis, TuningRunError, axes_for, evaluate, latin_hypercube, tune
from exoassist.sim.tuning_file import TuningError, load_tuning, merged_text, split_blocks, validate_tuning

OPT = {"kp": 37.0, "ki": 4200.0, "kd": 0.3}


def quadratic(spec: RunSpec) -> float:
    """A known bowl over the pid fields, minimum 0 at OPT (no simulation)."""
    c = spec.controller_config
    return ((c["kp"] - OPT["kp"]) / 200) ** 2 + ((c["ki"] - OPT["ki"]) / 1e4) ** 2 + (c["kd"] - OPT["kd"]) ** 2


def base(duration: float = 1.0) -> RunSpec:
    return RunSpec(controller="pid", params=default_parameters(), trajectory=traj_I(), alpha=0.5, duration=duration)


def test_axis_maps_linear_log_and_integer_fields() -> None:
    lin = Axis("x", 0.0, 200.0, log=False, integer=False)
    assert lin.decode(0.25) == pytest.approx(50.0)
    assert lin.encode(50.0) == pytest.approx(0.25)
    lg = Axis("w", 1e-3, 1e3, log=True, integer=False)
    assert lg.decode(0.5) == pytest.approx(1.0)
    assert lg.encode(10.0) == pytest.approx(4 / 6)
    it = Axis("n", 5, 40, log=False, integer=True)
    assert it.decode(0.5) == 22 and isinstance(it.decode(0.5), int)  # 22.5 rounds to even
    assert lin.decode(-1.0) == 0.0 and lin.decode(2.0) == 200.0  # clipped to the range


def test_pid_axes_come_from_its_config_metadata() -> None:
    names = [a.name for a in axes_for("pid")]
    assert names == ["kp", "ki", "kd"]  # tau_d is marked tune=False


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 40), st.integers(1, 5), st.integers(0, 2**32 - 1))
def test_latin_hypercube_has_one_point_in_every_slice_of_every_axis(n: int, d: int, seed: int) -> None:
    u = latin_hypercube(n, d, np.random.default_rng(seed))
    assert u.shape == (n, d)
    assert np.all((u >= 0) & (u < 1))
    for j in range(d):
        assert sorted(np.floor(u[:, j] * n).astype(int).tolist()) == list(range(n))


def test_search_finds_the_minimum_of_a_known_function() -> None:
    res = tune(base(), budget=200, workers=1, seed=3, objective=quadratic)
    assert res.n_runs <= 200
    assert res.best_ise < 1e-4, res.best_config
    assert res.best_config["kp"] == pytest.approx(OPT["kp"], abs=3.0)
    assert res.best_config["ki"] == pytest.approx(OPT["ki"], abs=150.0)
    assert res.best_config["kd"] == pytest.approx(OPT["kd"], abs=0.02)
    assert res.best_config["tau_d"] == 0.01  # untuned fields keep their values


def test_result_does_not_depend_on_the_worker_count() -> None:
    a = tune(base(), budget=30, workers=1, seed=5, objective=quadratic)
    b = tune(base(), budget=30, workers=2, seed=5, objective=quadratic)
    assert a.best_config == b.best_config
    assert [v for _, v in a.history] == [v for _, v in b.history]


def test_budget_is_respected_and_history_is_complete() -> None:
    res = tune(base(), budget=9, workers=1, seed=0, objective=quadratic)
    assert res.n_runs == len(res.history) <= 9
    assert res.best_ise == min(v for _, v in res.history)


def test_bad_budget_is_refused() -> None:
    with pytest.raises(TuningRunError, match="budget"):
        tune(base(), budget=0)


def test_controller_without_tunable_fields_is_refused() -> None:
    spec = RunSpec(controller="none", params=default_parameters(), trajectory=traj_I(), alpha=0.5, duration=1.0)
    with pytest.raises(TuningRunError, match="no tunable fields"):
        tune(spec, budget=3)


def test_tuning_real_simulations_improves_on_a_deliberately_bad_start() -> None:
    bad = {"kp": 0.5, "ki": 1.0, "kd": 0.0}  # almost no feedback: the spring force barely follows F_sr
    start_ise = evaluate(base().with_config(bad))
    res = tune(base(), budget=10, workers=2, seed=1, start=bad)
    assert res.start_ise == pytest.approx(start_ise)
    assert res.best_ise < 0.5 * start_ise
    assert evaluate(base().with_config(res.best_config)) == pytest.approx(res.best_ise)


def test_a_diverging_candidate_costs_infinity_not_an_exception(monkeypatch: pytest.MonkeyPatch) -> None:
    from exoassist.sim import tuning
    from exoassist.sim.simulation import SimulationError

    def boom(spec: RunSpec) -> np.ndarray:
        raise SimulationError("non-finite value")

    monkeypatch.setattr(tuning, "run", boom)
    assert evaluate(base()) == math.inf


# --- tuning files -----------------------------------------------------------------------------

def test_tuning_file_round_trip_keeps_other_tables_and_their_comments(tmp_path: Path) -> None:
    first = merged_text(None, "pid", {"kp": 10.0, "ki": 100.0, "kd": 0.0, "anti_windup": False},
                        ["[pid] made by: exoassist tune --controller pid"], "# preamble\n")
    second = merged_text(first, "none", {}, ["[none] nothing to tune"])
    third = merged_text(second, "pid", {"kp": 12.5}, ["[pid] made by: a second run"])
    doc = tomllib.loads(third)
    assert doc == {"pid": {"kp": 12.5}, "none": {}}
    assert third.startswith("# preamble\n")
    assert "# [none] nothing to tune\n[none]" in third
    assert "a second run" in third and "exoassist tune --controller pid" not in third
    _pre, blocks = split_blocks(third)
    assert list(blocks) == ["pid", "none"]
    p = tmp_path / "t.toml"
    p.write_text(third)
    assert load_tuning(p) == {"pid": {"kp": 12.5}, "none": {}}


@pytest.mark.parametrize(("doc", "needle"), [
    ({"nosuch": {}}, "unknown controller 'nosuch'"),
    ({"pid": {"kq": 1.0}}, "[pid] kq: unknown field"),
    ({"pid": {"kp": -1.0}}, "[pid] kp: must lie in"),
    ({"pid": {"kp": "fast"}}, "[pid] kp: must be a finite number"),
    ({"pid": 3}, "must be a [controller] table"),
])
def test_bad_tuning_tables_are_refused_by_name(doc: dict, needle: str) -> None:
    with pytest.raises(TuningError) as exc:
        validate_tuning(doc, "f.toml")
    assert needle in str(exc.value)


def test_unreadable_or_invalid_tuning_files_are_refused(tmp_path: Path) -> None:
    with pytest.raises(TuningError, match="cannot read"):
        load_tuning(tmp_path / "missing.toml")
    p = tmp_path / "bad.toml"
    p.write_text("[pid\nkp = 1")
    with pytest.raises(TuningError, match="not valid TOML"):
        load_tuning(p)


def test_shipped_tuning_loads_and_every_table_was_made_by_the_same_procedure() -> None:
    import re
    import shlex

    from exoassist.sim.tuning_file import DEFAULT_TUNING_PATH, default_tuning

    tuning = default_tuning()
    assert {"pid", "dmc", "nmpc"} <= set(tuning)
    text = DEFAULT_TUNING_PATH.read_text()
    procedures = {}
    for name in ("pid", "dmc", "nmpc"):
        m = re.search(rf"^# \[{name}\] made by: (.+)$", text, re.M)
        assert m, f"[{name}] has no 'made by' comment"
        words = shlex.split(m.group(1))
        assert words[:4] == ["exoassist", "tune", "--controller", name]
        opts = dict(zip(words[4::2], words[5::2], strict=True))
        assert opts["--trajectory"] == "I"
        assert set(tuning[name]) == {a.name for a in axes_for(name)}  # only the tuned fields are pinned
        procedures[name] = {k: v for k, v in opts.items() if k != "--controller"}
    assert procedures["pid"] == procedures["dmc"] == procedures["nmpc"]
