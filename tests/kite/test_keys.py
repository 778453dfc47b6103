"""The key space: every builder gives the documented key, names are one chunk, parsers invert builders,
and the wildcard expressions cover exactly the keys they are meant for (checked by zenoh itself)."""

from __future__ import annotations

import pytest
import zenoh

from kite import keys

W, K, C = "w-1", "Kite_2", "cave"

# builder, its arguments, the key the module docstring's table documents
BUILT = [
    (keys.scene, (K,), f"kites/scene/{K}"),
    (keys.frame, (W, K), f"kites/sim/{W}/{K}/frame"),
    (keys.frames_of, (W,), f"kites/sim/{W}/*/frame"),
    (keys.status, (W,), f"kites/sim/{W}/status"),
    (keys.anchor, (W, K), f"kites/sim/{W}/{K}/anchor"),
    (keys.anchors_of, (W,), f"kites/sim/{W}/*/anchor"),
    (keys.imagery, (W, K), f"kites/sim/{W}/{K}/imagery"),
    (keys.imagery_of, (W,), f"kites/sim/{W}/*/imagery"),
    (keys.control, (W,), f"kites/sim/{W}/control"),
    (keys.camera, (C,), f"kites/display/{C}/camera"),
    (keys.display_status, (C,), f"kites/display/{C}/status"),
    (keys.alive_sim, (W,), f"kites/alive/sim/{W}"),
    (keys.alive_display, (C,), f"kites/alive/display/{C}"),
]
BUILDERS = [b for b, _, _ in BUILT]
BAD_NAMES = ["", "a/b", "a*", "x" * 65, "a b", "**", "a$b", "é", "a\n", None, 5, b"ab", ("a",)]

# every concrete key, by role, for the coverage checks
CONCRETE = {
    "wind": keys.WIND,
    "scene": keys.scene(K),
    "frame": keys.frame(W, K),
    "status": keys.status(W),
    "anchor": keys.anchor(W, K),
    "imagery": keys.imagery(W, K),
    "control": keys.control(W),
    "camera": keys.camera(C),
    "display_status": keys.display_status(C),
    "alive_sim": keys.alive_sim(W),
    "alive_display": keys.alive_display(C),
}


def intersects(a: str, b: str) -> bool:
    return zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))


@pytest.mark.parametrize(("build", "args", "expected"), BUILT, ids=[b.__name__ for b in BUILDERS])
def test_builder_gives_the_documented_key(build, args, expected):
    key = build(*args)
    assert key == expected
    assert str(zenoh.KeyExpr(key)) == key, "keys are already in zenoh's canonical form"


def test_constants_are_the_documented_keys():
    assert keys.WIND == "kites/wind"
    assert keys.SCENE_ALL == "kites/scene/**"
    assert keys.STORED == ("kites/wind", "kites/scene/**")
    assert keys.FRAMES_ALL == "kites/sim/*/*/frame"
    assert keys.STATUS_ALL == "kites/sim/*/status"
    assert keys.CAMERAS_ALL == "kites/display/*/camera"
    assert keys.DISPLAY_STATUS_ALL == "kites/display/*/status"
    assert keys.ALIVE_SIMS == "kites/alive/sim/*"
    assert keys.ALIVE_DISPLAYS == "kites/alive/display/*"
    for expr in (keys.WIND, *keys.STORED, keys.FRAMES_ALL, keys.STATUS_ALL, keys.CAMERAS_ALL, keys.DISPLAY_STATUS_ALL,
                 keys.ALIVE_SIMS):  # fmt: skip
        assert str(zenoh.KeyExpr(expr)) == expr


@pytest.mark.parametrize("name", ["a", "A-z_0", "x" * 64, "-", "_", "0"])
def test_good_names_pass(name):
    assert keys.check_name(name) == name
    assert keys.parse_frame(keys.frame(name, name)) == (name, name)


@pytest.mark.parametrize("name", BAD_NAMES, ids=repr)
@pytest.mark.parametrize("build", BUILDERS, ids=[b.__name__ for b in BUILDERS])
def test_every_builder_rejects_bad_names(build, name):
    n_args = len(next(args for b, args, _ in BUILT if b is build))
    for i in range(n_args):
        args = [W] * n_args
        args[i] = name
        with pytest.raises(keys.BadKey):
            build(*args)


def test_bad_key_says_what_was_wrong():
    with pytest.raises(keys.BadKey, match=r"^worker: must match \[A-Za-z0-9_-\]\{1,64\}, got 'a/b'$"):
        keys.frame("a/b", K)
    with pytest.raises(keys.BadKey, match=r"^kite: "):
        keys.frame(W, "a*")
    assert issubclass(keys.BadKey, ValueError)


def test_parsers_invert_the_builders():
    assert keys.parse_frame(keys.frame(W, K)) == (W, K)
    assert keys.parse_kite_command(keys.anchor(W, K)) == (W, K, "anchor")
    assert keys.parse_kite_command(keys.imagery(W, K)) == (W, K, "imagery")
    assert keys.parse_status(keys.status(W)) == W
    assert keys.parse_scene(keys.scene(K)) == K
    assert keys.parse_camera(keys.camera(C)) == C
    assert keys.parse_display_status(keys.display_status(C)) == C
    assert keys.parse_alive_sim(keys.alive_sim(W)) == W
    assert keys.parse_alive_display(keys.alive_display(C)) == C


def test_parsers_accept_a_zenoh_key_expr():
    assert keys.parse_frame(zenoh.KeyExpr(keys.frame(W, K))) == (W, K)


WRONG_SHAPES = {
    keys.parse_frame: [
        "kites/sim/w/k",
        "kites/sim/w/k/frame/x",
        "kites/sim/w/k/anchor",
        "kites/sim/*/*/frame",
        "kites/sim/w//frame",
        "kites/sim/w/k/frame/",
        "/kites/sim/w/k/frame",
        "other/sim/w/k/frame",
        "kites/display/w/k/frame",
        "kites/sim/w/a b/frame",
        "",
        "kites",
        None,
    ],
    keys.parse_kite_command: [
        "kites/sim/w/k/frame",
        "kites/sim/w/k/control",
        "kites/sim/w/anchor",
        "kites/sim/w/k/anchor/x",
        "kites/sim/*/k/imagery",
        "kites/x/w/k/anchor",
        "anchor",
        "",
    ],
    keys.parse_status: ["kites/sim/w", "kites/sim/w/k/status", "kites/sim/*/status", "kites/sim/w/control", ""],
    keys.parse_scene: ["kites/scene", "kites/scene/a/b", "kites/scene/**", "kites/wind", "kites/scenes/a"],
    keys.parse_camera: ["kites/display/c", "kites/display/c/camera/x", "kites/display/*/camera", "kites/sim/c/camera"],
    keys.parse_display_status: [
        "kites/display/v",
        "kites/display/v/status/x",
        "kites/display/*/status",
        "kites/sim/v/status",
        "kites/display/v/camera",
    ],
    keys.parse_alive_sim: ["kites/alive/sim", "kites/alive/sim/w/x", "kites/alive/display/w", "kites/alive/sim/*"],
    keys.parse_alive_display: ["kites/alive/display", "kites/alive/sim/c", "kites/alive/display/c/x"],
}


@pytest.mark.parametrize(
    ("parse", "key"),
    [(p, k) for p, ks in WRONG_SHAPES.items() for k in ks],
    ids=[f"{p.__name__}:{k!r}" for p, ks in WRONG_SHAPES.items() for k in ks],
)
def test_parsers_reject_wrong_shapes(parse, key):
    with pytest.raises(keys.BadKey):
        parse(key)


# wildcard expression -> the roles of CONCRETE it must cover; it must miss every other role
COVERAGE = {
    keys.FRAMES_ALL: {"frame"},
    keys.STATUS_ALL: {"status"},
    keys.CAMERAS_ALL: {"camera"},
    keys.DISPLAY_STATUS_ALL: {"display_status"},
    keys.ALIVE_SIMS: {"alive_sim"},
    keys.ALIVE_DISPLAYS: {"alive_display"},
    keys.SCENE_ALL: {"scene"},
    keys.frames_of(W): {"frame"},
    keys.anchors_of(W): {"anchor"},
    keys.imagery_of(W): {"imagery"},
}


@pytest.mark.parametrize("expr", list(COVERAGE))
def test_wildcards_cover_exactly_their_keys(expr):
    for role, key in CONCRETE.items():
        assert intersects(expr, key) == (role in COVERAGE[expr]), (expr, key)
        if role in COVERAGE[expr]:
            assert zenoh.KeyExpr(expr).includes(zenoh.KeyExpr(key))


def test_stored_expressions_cover_the_wind_and_the_scene_only():
    stored = [role for role, key in CONCRETE.items() if any(intersects(e, key) for e in keys.STORED)]
    assert stored == ["wind", "scene"]


def test_per_worker_wildcards_miss_other_workers():
    for of, build in ((keys.frames_of, keys.frame), (keys.anchors_of, keys.anchor), (keys.imagery_of, keys.imagery)):
        assert intersects(of(W), build(W, "any"))
        assert not intersects(of(W), build("other", K))
        assert intersects(keys.FRAMES_ALL, of(W)) == (of is keys.frames_of)


def test_names_that_are_words_of_the_key_space_stay_in_their_chunk():
    """A kite called "frame" or a worker called "status" must not make keys of one role match another."""
    tricky = keys.frame("status", "anchor")
    assert keys.parse_frame(tricky) == ("status", "anchor")
    assert not intersects(keys.STATUS_ALL, tricky)
    assert not intersects(keys.anchors_of("status"), tricky)
    with pytest.raises(keys.BadKey):
        keys.parse_kite_command(tricky)
