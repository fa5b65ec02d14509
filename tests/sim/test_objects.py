"""The object set: 43 objects in 5 categories with valid fields; validation names object and field."""

from __future__ import annotations

import statistics
from pathlib import Path

import pytest

from gentlegrasp.sim.contact import HandGeometry, Placement, finger_geometry
from gentlegrasp.sim.objects import (
    CATEGORIES,
    ObjectSpecError,
    load_objects,
    object_by_id,
    parse_objects,
)


@pytest.fixture(scope="module")
def specs():
    return load_objects()


def good_entry(**kw):
    e = dict(id=1, name="ball", category="rigid", shape="sphere", size=[50], mass_g=50,
             stiffness_n_per_mm=100, friction=0.5)
    e.update(kw)
    return e


def test_43_objects_in_5_categories(specs) -> None:
    assert len(specs) == 43
    assert [s.id for s in specs] == list(range(1, 44))
    assert {s.category for s in specs} == set(CATEGORIES) and len(CATEGORIES) == 5
    for cat in CATEGORIES:
        assert sum(s.category == cat for s in specs) >= 5
    assert len({s.name.lower() for s in specs}) == 43


def test_fields_are_plausible(specs) -> None:
    for s in specs:
        assert 1 <= s.mass_g <= 2000, s
        assert 0.05 <= s.stiffness_n_per_mm <= 1e4, s
        assert 0.2 <= s.friction <= 1.5, s
        assert all(5 <= v <= 300 for v in s.extent_mm), s


def test_paper_items_keep_their_roles(specs) -> None:
    by = {s.id: s for s in specs}
    masses = [s.mass_g for s in specs]
    assert by[9].mass_g == max(masses) and by[9].mass_g > 3 * statistics.median(masses)  # heavy
    hand = HandGeometry()
    closure = {s.id: finger_geometry(s, Placement.nominal(s), hand).contact_closure[1:4].mean() for s in specs}
    assert closure[11] == min(closure.values())  # large for the grasp envelope: touches first
    small = sorted(closure, key=closure.get)[-6:]  # the objects the hand must close most on
    assert 13 in small and 34 in small
    assert by[43].shape == "cluster" and by[43].size[1] == 3


def test_object_by_id(specs) -> None:
    assert object_by_id(22, specs).name == "tennis ball"
    with pytest.raises(KeyError):
        object_by_id(99, specs)


@pytest.mark.parametrize(
    "bad, words",
    [
        (dict(category="metal"), ["'category'", "id 1", "'ball'"]),
        (dict(shape="cone"), ["'shape'"]),
        (dict(size=[50, 20]), ["'size'", "sphere"]),
        (dict(mass_g=-3), ["'mass_g'"]),
        (dict(friction="high"), ["'friction'"]),
        (dict(stiffness_n_per_mm=0), ["'stiffness_n_per_mm'"]),
        (dict(id=0), ["'id'"]),
        (dict(colour="red"), ["'colour'"]),
    ],
)
def test_validation_names_object_and_field(bad, words) -> None:
    with pytest.raises(ObjectSpecError) as e:
        parse_objects({"object": [good_entry(**bad)]})
    for w in words:
        assert w in str(e.value)


def test_missing_field_and_duplicates() -> None:
    e = good_entry()
    del e["mass_g"]
    with pytest.raises(ObjectSpecError, match="missing field 'mass_g'"):
        parse_objects({"object": [e]})
    with pytest.raises(ObjectSpecError, match="'id' duplicates"):
        parse_objects({"object": [good_entry(), good_entry(name="other")]})
    with pytest.raises(ObjectSpecError, match="'name'"):
        parse_objects({"object": [good_entry(), good_entry(id=2)]})


def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ObjectSpecError, match="not found"):
        load_objects(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[[object]]\nid = 1\nname = \n")
    with pytest.raises(ObjectSpecError, match="not valid TOML"):
        load_objects(bad)
    wrong = tmp_path / "wrong.toml"
    wrong.write_text('[[object]]\nid = 7\nname = "x"\n')
    with pytest.raises(ObjectSpecError, match=r"wrong.toml: object #1 \(id 7, 'x'\): missing field"):
        load_objects(wrong)
