"""Control requests (add or remove a kite) are validated like a scene file's [[kites]] table."""

import math

import msgpack
import pytest

from kite import codec
from kite.scene import parse_scene
from sim.control import AddKite, RemoveKite, decode_control

SCENE = parse_scene(
    """
[scene]
integrator = "verlet"
[kite]
k_bend = 500.0
[[kites]]
name = "a"
head = [0, 0, 2]
"""
)
DEFAULTS = {"k_bend": 500.0}


def add(kite) -> bytes:
    return codec.encode_map({"op": "add", "kite": kite})


def test_an_added_kite_gets_the_scene_defaults_and_its_own_fields():
    request = decode_control(
        add({"name": "b", "head": [1, 2, 3], "heading_deg": 90, "imagery": "matisse-waves", "rows": 3}),
        SCENE,
        DEFAULTS,
    )
    assert isinstance(request, AddKite)
    kite = request.kite
    assert (kite.name, kite.head, kite.heading) == ("b", (1.0, 2.0, 3.0), pytest.approx(math.pi / 2))
    assert (kite.spec.k_bend, kite.spec.rows, kite.spec.imagery) == (500.0, 3, "matisse-waves")


def test_null_fields_mean_the_default():
    kite = decode_control(add({"name": "b", "head": [0, 0, 1], "drag": None}), SCENE, DEFAULTS).kite
    assert kite.spec.drag is None


@pytest.mark.parametrize(
    ("kite", "error"),
    [
        ({"name": "b", "head": [0, 0, 1], "k_bend": -1.0}, "kite.k_bend: must be a finite number > 0"),
        ({"name": "b"}, "kite.head: is required"),
        ({"name": "b c", "head": [0, 0, 1]}, "kite.name: must be 1 to 64 of"),
        ({"name": "b", "head": [0, 0, float("nan")]}, "kite.head: must be 3 finite numbers"),
        ({"name": "b", "head": [0, 0, 1], "colour": "red"}, "kite.colour: unknown key"),
        ({"name": "b", "head": [0, 0, 1], "rows": {"x": 1}}, "kite.rows: must be a number, string, boolean or list"),
        ({"name": "b", "head": [0, 0, 1], "rows": b"\x05"}, "kite.rows: must be a number, string, boolean or list"),
        ({"name": "b", "head": [0, 0, 1], "preset": "nope"}, "kite.preset"),
    ],
)
def test_a_bad_kite_is_rejected_naming_the_field(kite, error):
    with pytest.raises(codec.Rejected) as caught:
        decode_control(add(kite), SCENE, DEFAULTS)
    assert caught.value.reason == "spec"
    assert error in str(caught.value)


def test_a_kite_added_through_the_scenes_floor_is_refused_and_one_above_it_flies():
    floored = parse_scene(
        """
[scene]
integrator = "verlet"
[[planes]]
point = [0.0, 0.0, 0.0]
normal = [0.0, 0.0, 1.0]
friction = 0.3
[[kites]]
name = "a"
head = [0, 0, 2]
"""
    )
    with pytest.raises(codec.Rejected, match=r"kite.head: the kite is released 0.5 m through planes\[0\]"):
        decode_control(add({"name": "b", "head": [0, 0, -0.5]}), floored, {})
    kite = decode_control(add({"name": "b", "head": [0, 0, 0.5]}), floored, {}).kite
    assert kite.head == (0.0, 0.0, 0.5)
    assert decode_control(add({"name": "b", "head": [0, 0, -0.5]}), SCENE, DEFAULTS).kite  # no floor: it may


def test_a_remove_names_a_kite():
    assert decode_control(codec.encode_map({"op": "remove", "kite": "a"}), SCENE) == RemoveKite("a")


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xc1 not msgpack", "not-msgpack"),
        (msgpack.packb({"op": "add"}), "version"),
        (codec.encode_map({"op": "fly"}), "field:op"),
        (codec.encode_map({"op": "add", "kite": "b"}), "field:kite"),
        (codec.encode_map({"op": "remove", "kite": 3}), "field:kite"),
    ],
)
def test_a_malformed_request_is_rejected(payload, reason):
    with pytest.raises(codec.Rejected) as caught:
        decode_control(payload, SCENE)
    assert caught.value.reason == reason
