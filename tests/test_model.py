"""The robot model files load, and a bad field is named in the error."""

from __future__ import annotations

import copy
import tomllib

import pytest

from common.model import ROBOTS_DIR, ModelError, load_model, model_from_dict


@pytest.mark.parametrize("name", ["phantomx", "phantomx_long"])
def test_models_load(name: str) -> None:
    m = load_model(name)
    assert m.name == name
    assert len(m.servos.ids) == 18
    assert m.links.femur == pytest.approx(0.065)


def test_long_tibia() -> None:
    assert load_model("phantomx_long").links.tibia == pytest.approx(0.405)
    assert load_model("phantomx").links.tibia == pytest.approx(0.144)


def _raw() -> dict:
    return tomllib.loads((ROBOTS_DIR / "phantomx.toml").read_text())


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda r: r["links"].pop("femur_mm"), "links.femur_mm"),
        (lambda r: r["links"].__setitem__("tibia_mm", -3), "links.tibia_mm"),
        (lambda r: r["links"].__setitem__("coxa_mm", "long"), "links.coxa_mm"),
        (lambda r: r["mounts"]["xyz_mm"].pop(), "mounts.xyz_mm"),
        (lambda r: r["servos"]["ids"].__setitem__(3, 2), "servos.ids"),
        (lambda r: r["servos"]["direction"].__setitem__(0, 2), "servos.direction"),
        (lambda r: r["constraints"].__setitem__("body_height_mm", [-50, -110]),
         "constraints.body_height_mm"),
        (lambda r: r["joints"]["nominal_tips_mm"][0].__setitem__(0, 900.0),
         "joints.nominal_tips_mm[0]"),
        (lambda r: r["critical"].__setitem__("orientation_margin_deg", 9.0),
         "critical.orientation_margin_deg"),
        (lambda r: r["joints"].__setitem__("limit_deg", [10, -10]), "joints.limit_deg"),
        (lambda r: r.__setitem__("legs", ["a"] * 6), "legs"),
    ],
)
def test_bad_field_is_named(mutate, field: str) -> None:
    raw = copy.deepcopy(_raw())
    mutate(raw)
    with pytest.raises(ModelError, match=field.replace("[", r"\[").replace("]", r"\]")):
        model_from_dict(raw)


def test_unknown_robot() -> None:
    with pytest.raises(ModelError, match="unknown robot"):
        load_model("nope")


@pytest.mark.parametrize(
    "section, key",
    [("", "colour"), ("servos", "offsets_deg"), ("sim", "floor_frction"),
     ("safety", "joint_speed_max"), ("terrain", "max_slope")],
)
def test_unknown_key_is_named_with_its_section(section: str, key: str) -> None:
    raw = copy.deepcopy(_raw())
    (raw[section] if section else raw)[key] = 1.0
    where = f"in \\[{section}\\]" if section else "at the top level"
    with pytest.raises(ModelError, match=f"unknown key '{key}' {where}"):
        model_from_dict(raw)


def test_every_shipped_model_has_only_known_keys() -> None:
    from common.model import ROBOTS_DIR, available_robots, check_keys

    assert available_robots()
    for name in available_robots():
        check_keys(tomllib.loads((ROBOTS_DIR / f"{name}.toml").read_text()))
        load_model(name)


def test_hashes_differ_between_platforms() -> None:
    a, b = load_model("phantomx"), load_model("phantomx_long")
    assert a.geometry_hash() != b.geometry_hash()
    assert a.constraints_hash() != b.constraints_hash()
