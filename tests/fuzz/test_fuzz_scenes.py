"""Scene files fed malformed text and values by hypothesis: a SceneError whose one line names the file and
the key that is wrong, or a scene loaded whole; never another exception."""

from __future__ import annotations

import math
import tempfile
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kite.scene import DTYPES, INTEGRATORS, KITE_KEYS, SceneError, _toml, load_scene, parse_scene
from tests.rig import ROOT

FUZZ = settings(max_examples=100, derandomize=True, database=None, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])  # fmt: skip
SHIPPED = sorted((ROOT / "scenes").glob("*.toml"))
IGRID = ROOT / "scenes" / "igrid2002.toml"
GOOD = tomllib.loads(IGRID.read_text())


def scene_text(data: dict) -> str:
    """A scene's tables as TOML (kite.scene writes values as TOML for its own error messages)."""
    lines = []
    for table in ("scene", "wind", "kite"):
        if table in data:
            lines += [f"[{table}]", *(f"{k} = {_toml(v)}" for k, v in data[table].items())]
    for kite in data.get("kites", []):
        lines += ["[[kites]]", *(f"{k} = {_toml(v)}" for k, v in kite.items())]
    return "\n".join(lines) + "\n"


def load_text(text: str | bytes) -> None:
    """load_scene on a file holding ``text``: loaded whole, or a SceneError naming the file (asserted)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fuzz.toml"
        path.write_bytes(text.encode("utf-8", "surrogatepass") if isinstance(text, str) else text)
        try:
            load_scene(path)
        except SceneError as error:
            assert str(error).startswith(f"{path}: "), str(error)
            assert "\n" not in str(error) and error.key and error.reason


def test_the_shipped_scenes_load_and_survive_a_round_trip_through_scene_text():
    for path in SHIPPED:
        load_scene(path)
    assert parse_scene(scene_text(GOOD)).kites == load_scene(IGRID).kites


def test_every_truncation_of_a_scene_file_loads_whole_or_names_what_is_wrong():
    text = IGRID.read_text()
    for n in range(0, len(text), 7):
        try:
            parse_scene(text[:n], "cut.toml")
        except SceneError as error:
            assert str(error).startswith("cut.toml: ") and error.reason


@FUZZ
@given(st.one_of(st.binary(max_size=400), st.text(max_size=400)))
def test_any_bytes_as_a_scene_file_give_a_scene_or_an_error_naming_the_file(data):
    load_text(data)


@FUZZ
@given(st.integers(0, len(IGRID.read_text()) - 1), st.text(min_size=1, max_size=3))
def test_a_scene_file_with_a_few_characters_changed_gives_a_scene_or_an_error_naming_the_file(at, new):
    text = IGRID.read_text()
    load_text(text[:at] + new + text[at + len(new) :])


# Values no scene may hold, by where they go; each must be refused with that very key.
def _text(**kw):
    """Text that TOML can quote (no control characters: scene_text does not escape them)."""
    return st.text(st.characters(exclude_categories=("Cc", "Cs")), **kw)


_not_finite = st.sampled_from([math.nan, math.inf, -math.inf])
_not_a_number = st.one_of(_text(max_size=5), st.booleans(), st.lists(st.integers(0, 3), max_size=3))
_bad_name = st.one_of(_text(max_size=70).filter(lambda s: not __import__("re").fullmatch(r"[A-Za-z0-9_-]{1,64}", s)),
                      st.integers(-5, 5), st.lists(_text(max_size=2), max_size=2))  # fmt: skip
_bad_vector = st.one_of(
    st.lists(st.floats(-5, 5), max_size=6).filter(lambda v: len(v) != 3),
    st.tuples(st.floats(-5, 5), _not_finite).map(lambda t: [t[0], t[1], 0.0]),
    st.tuples(st.floats(-5, 5), _not_a_number.filter(lambda v: not isinstance(v, list))).map(lambda t: [*t, 0.0]),
    st.floats(-5, 5),
    _text(max_size=4),
)
BAD = {
    "scene.name": _bad_name,
    "scene.integrator": st.one_of(_text(max_size=12).filter(lambda s: s not in INTEGRATORS), st.integers(0, 9)),
    "scene.dt": st.one_of(
        st.floats(max_value=1e-7),
        st.floats(min_value=0.051),
        _text(max_size=5).filter(lambda s: s != "auto"),
        st.booleans(),
    ),  # fmt: skip
    "scene.dtype": st.one_of(_text(max_size=8).filter(lambda s: s not in DTYPES), st.integers(16, 64)),
    "scene.fps": st.one_of(st.floats(max_value=0.99), st.floats(min_value=240.01), _not_a_number),
    "wind.velocity": st.one_of(_bad_vector, st.floats(100.01, 1e300).map(lambda x: [0.0, x, 0.0])),
    "kites[1].name": st.one_of(_bad_name, st.just(GOOD["kites"][0]["name"])),  # or a duplicate
    "kites[1].head": _bad_vector,
    "kites[1].heading_deg": st.one_of(_not_finite, _not_a_number),
    "kites[1].rows": st.one_of(st.integers(-(2**40), 1), st.floats(2.5, 9.5), _not_a_number),
    "kite.k_bend": st.one_of(_not_finite, _not_a_number),
    "kites[2].k_structural": st.one_of(_not_finite, _not_a_number),
}


def _with(data: dict, key: str, value) -> dict:
    table, field = key.split(".")
    out = {**data, "kites": [dict(k) for k in data["kites"]]}
    if table.startswith("kites["):
        out["kites"][int(table[6:-1])][field] = value
    elif table == "wind":  # velocity, or direction and speed: the one given replaces the others
        out[table] = {field: value}
    else:
        out[table] = {**data.get(table, {}), field: value}
    return out


@pytest.mark.parametrize("key", sorted(BAD))
def test_a_bad_value_is_refused_with_an_error_naming_its_key(key):
    @FUZZ
    @given(BAD[key])
    def refused(value):
        with pytest.raises(SceneError) as caught:
            parse_scene(scene_text(_with(GOOD, key, value)), "bad.toml")
        assert caught.value.key == key, str(caught.value)
        assert str(caught.value).startswith(f"bad.toml: {key}: ")

    refused()


@FUZZ
@given(st.text(alphabet="abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=12).filter(lambda s: s not in KITE_KEYS))
def test_an_unknown_key_is_refused_by_its_name(name):
    with pytest.raises(SceneError) as caught:
        parse_scene(scene_text(_with(GOOD, f"kites[1].{name}", 1)), "bad.toml")
    assert caught.value.key == f"kites[1].{name}"
    assert "unknown key" in caught.value.reason
