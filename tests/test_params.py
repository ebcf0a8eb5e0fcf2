"""Parameter files: the shipped values, and every stated refusal naming the key and the rule."""

from __future__ import annotations

from pathlib import Path

import pytest

from exoassist.model import PARAM_NAMES, ParameterError, default_parameters, load_parameters

SHIPPED = {
    "I_p": 0.6, "B_p": 1.0, "m_p": 6.0, "L_gp": 0.25, "g": 9.81, "d_1": 0.30, "d_2": 0.15, "K_s": 30000.0,
    "B_s": 50.0, "M_m": 40.0, "B_m": 800.0, "F_cm": 30.0, "F_m_min": -1500.0, "F_m_max": 1500.0,
}
POSITIVE_KEYS = ("I_p", "m_p", "L_gp", "d_1", "d_2", "K_s", "M_m")


def write(tmp_path: Path, values: dict[str, object], raw_lines: tuple[str, ...] = ()) -> Path:
    lines = ["# test file", "[parameters]"]
    for k, v in values.items():
        lines.append(f"{k} = {v!r}" if not isinstance(v, str) else f'{k} = "{v}"')
    lines.extend(raw_lines)
    path = tmp_path / "params.toml"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def refused(path: Path) -> ParameterError:
    with pytest.raises(ParameterError) as info:
        load_parameters(path)
    return info.value


def test_shipped_file_has_the_issue_values() -> None:
    assert default_parameters().as_dict() == SHIPPED
    assert tuple(SHIPPED) == PARAM_NAMES


def test_a_copy_with_other_values_loads(tmp_path: Path) -> None:
    values = dict(SHIPPED, K_s=12000.0, M_m=20, F_m_max=900.0)  # an int is a number too
    p = load_parameters(write(tmp_path, values))
    assert p.K_s == 12000.0 and p.M_m == 20.0 and p.F_m_max == 900.0


@pytest.mark.parametrize("key", PARAM_NAMES)
def test_missing_key(tmp_path: Path, key: str) -> None:
    values = {k: v for k, v in SHIPPED.items() if k != key}
    err = refused(write(tmp_path, values))
    assert err.key == key
    assert "missing" in err.rule
    assert key in str(err)


def test_unknown_key(tmp_path: Path) -> None:
    err = refused(write(tmp_path, dict(SHIPPED, K_spring=1.0)))
    assert err.key == "K_spring"
    assert "unknown" in err.rule


@pytest.mark.parametrize("raw", ['"heavy"', "true", "[1.0, 2.0]"])
def test_non_number(tmp_path: Path, raw: str) -> None:
    values = {k: v for k, v in SHIPPED.items() if k != "m_p"}
    err = refused(write(tmp_path, values, (f"m_p = {raw}",)))
    assert err.key == "m_p"
    assert "number" in err.rule


@pytest.mark.parametrize("raw", ["nan", "inf", "-inf"])
def test_non_finite(tmp_path: Path, raw: str) -> None:
    values = {k: v for k, v in SHIPPED.items() if k != "B_s"}
    err = refused(write(tmp_path, values, (f"B_s = {raw}",)))
    assert err.key == "B_s"
    assert "finite" in err.rule


@pytest.mark.parametrize("key", POSITIVE_KEYS)
@pytest.mark.parametrize("value", [0.0, -1.0])
def test_non_positive_mass_inertia_length_stiffness(tmp_path: Path, key: str, value: float) -> None:
    err = refused(write(tmp_path, dict(SHIPPED, **{key: value})))
    assert err.key == key
    assert "> 0" in err.rule


@pytest.mark.parametrize("key", ["B_p", "B_s", "B_m", "F_cm", "g"])
def test_negative_damping_friction_gravity(tmp_path: Path, key: str) -> None:
    err = refused(write(tmp_path, dict(SHIPPED, **{key: -0.5})))
    assert err.key == key
    assert ">= 0" in err.rule


@pytest.mark.parametrize(("lo", "hi"), [(1500.0, 1500.0), (100.0, -100.0)])
def test_force_limits_must_be_ordered(tmp_path: Path, lo: float, hi: float) -> None:
    err = refused(write(tmp_path, dict(SHIPPED, F_m_min=lo, F_m_max=hi)))
    assert err.key == "F_m_min"
    assert "F_m_max" in err.rule


def test_no_parameters_table(tmp_path: Path) -> None:
    path = tmp_path / "p.toml"
    path.write_text("[params]\nI_p = 0.6\n", encoding="utf-8")
    err = refused(path)
    assert "[parameters]" in str(err)


def test_not_toml_and_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "p.toml"
    path.write_text("[parameters\nI_p = \n", encoding="utf-8")
    assert "TOML" in refused(path).rule
    assert "cannot read" in refused(tmp_path / "absent.toml").rule
