"""The key space: every Zenoh key and key expression Kites uses, built in this one module.

QUANTA, the 2002 system's middleware, kept binary values under keys shaped like Unix paths and
reflected stored values to every client. Zenoh key expressions are the same idea, with
wildcards (``*`` one chunk, ``**`` any number) and storages that answer ``get``.

| key                                   | kind                   | payload (kite.codec)  |
|---------------------------------------|------------------------|-----------------------|
| ``kites/wind``                        | stored                 | Wind                  |
| ``kites/scene/<kite>``                | stored                 | SceneEntry            |
| ``kites/sim/<worker>/<kite>/frame``   | stream, best effort    | Frame                 |
| ``kites/sim/<worker>/stream``         | stream, best effort    | Batch (of frames)     |
| ``kites/sim/<worker>/status``         | stream, 2 Hz           | Status                |
| ``kites/sim/<worker>/<kite>/anchor``  | command (put)          | Anchor                |
| ``kites/sim/<worker>/<kite>/imagery`` | command (put)          | Imagery               |
| ``kites/sim/<worker>/control``        | queryable (get)        | Control -> Reply      |
| ``kites/display/<client>/camera``     | stream, <= 10 Hz       | Camera                |
| ``kites/display/<viewer>/status``     | stream, 2 Hz           | DisplayStatus         |
| ``kites/display/<cave>/head``         | stream, tracker rate   | HeadPose              |
| ``kites/contact/<worker>``            | stream, every frame    | ContactHeader         |
| ``kites/contact/<worker>/<peer>``     | stream, every frame    | ContactStates         |
| ``kites/alive/sim/<worker>``          | liveliness token       | (none)                |
| ``kites/alive/display/<client>``      | liveliness token       | (none)                |

Worker, kite, viewer and client names are one key chunk each: ``[A-Za-z0-9_-]{1,64}``. A viewer
(``kites viewer --viewer-id``) names each browser connected to it ``<viewer>-<n>``: the viewer
reports under its own name, its browsers' cameras under theirs.
"""

from __future__ import annotations

import re

ROOT = "kites"
NAME_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")

WIND = f"{ROOT}/wind"
SCENE_ALL = f"{ROOT}/scene/**"
# What the storage keeps (the router's own storage and zenohd's storage-manager alike).
STORED = (WIND, SCENE_ALL)
FRAMES_ALL = f"{ROOT}/sim/*/*/frame"
STREAMS_ALL = f"{ROOT}/sim/*/stream"
STATUS_ALL = f"{ROOT}/sim/*/status"
CAMERAS_ALL = f"{ROOT}/display/*/camera"
DISPLAY_STATUS_ALL = f"{ROOT}/display/*/status"
HEADS_ALL = f"{ROOT}/display/*/head"
ANCHORS_ALL = f"{ROOT}/sim/*/*/anchor"
IMAGERY_ALL = f"{ROOT}/sim/*/*/imagery"
DISPLAY_ALL = f"{ROOT}/display/**"
ALIVE_ALL = f"{ROOT}/alive/**"
ALIVE_SIMS = f"{ROOT}/alive/sim/*"
ALIVE_DISPLAYS = f"{ROOT}/alive/display/*"
CONTACTS_ALL = f"{ROOT}/contact/*"  # every worker's contact header (not the states: one chunk more)


# The fixed chunks of the keys above and below; every other chunk of a Kites key is a name.
WORDS = frozenset({ROOT, "wind", "scene", "sim", "frame", "stream", "status", "anchor", "imagery", "control", "display",
                   "camera", "alive", "head", "contact"})  # fmt: skip


def shape(key: str) -> str:
    """``key`` with its names as ``*``: kites/sim/w/k-9/anchor -> kites/sim/*/*/anchor (to count many keys as one)."""
    return "/".join(c if c in WORDS or c in ("*", "**") else "*" for c in str(key).split("/"))


class BadKey(ValueError):
    """A name that cannot be one key chunk, or a key that is not of the expected shape."""


def name_for_site(site: str, index: int) -> str:
    """A worker's name made from its site ("Chicago" -> "chicago"): lower case, other characters
    than letters, digits, - and _ as -, at most 48; ``worker-<index + 1>`` if nothing is left."""
    slug = "".join(c if c.isalnum() or c in "-_" else "-" for c in site.lower()).strip("-")[:48]
    return slug or f"worker-{index + 1}"


def check_name(name: str, what: str = "name") -> str:
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise BadKey(f"{what}: must match [A-Za-z0-9_-]{{1,64}}, got {name!r}")
    return name


def scene(kite: str) -> str:
    return f"{ROOT}/scene/{check_name(kite, 'kite')}"


def _of_worker(worker: str, *rest: str) -> str:
    """``kites/sim/<worker>/<rest...>``, the worker's name checked."""
    return "/".join((ROOT, "sim", check_name(worker, "worker"), *rest))


def _of_kite(worker: str, kite: str, leaf: str) -> str:
    """``kites/sim/<worker>/<kite>/<leaf>``, both names checked."""
    return _of_worker(worker, check_name(kite, "kite"), leaf)


def frame(worker: str, kite: str) -> str:
    return _of_kite(worker, kite, "frame")


def frames_of(worker: str) -> str:
    return _of_worker(worker, "*", "frame")


def stream(worker: str) -> str:
    return _of_worker(worker, "stream")


def status(worker: str) -> str:
    return _of_worker(worker, "status")


def anchor(worker: str, kite: str) -> str:
    return _of_kite(worker, kite, "anchor")


def anchors_of(worker: str) -> str:
    return _of_worker(worker, "*", "anchor")


def imagery(worker: str, kite: str) -> str:
    return _of_kite(worker, kite, "imagery")


def imagery_of(worker: str) -> str:
    return _of_worker(worker, "*", "imagery")


def control(worker: str) -> str:
    return _of_worker(worker, "control")


def camera(client: str) -> str:
    return f"{ROOT}/display/{check_name(client, 'client')}/camera"


def display_status(viewer: str) -> str:
    return f"{ROOT}/display/{check_name(viewer, 'viewer')}/status"


def head(cave: str) -> str:
    """The tracked head of CAVE ``cave``: its pose drives every wall of that CAVE."""
    return f"{ROOT}/display/{check_name(cave, 'cave')}/head"


def contact(worker: str) -> str:
    """A worker's contact header (kite.codec.ContactHeader), every frame in [collisions] async or sync."""
    return f"{ROOT}/contact/{check_name(worker, 'worker')}"


def contact_states(worker: str, peer: str) -> str:
    """What ``worker`` sends ``peer``: the states of its kites near the peer's (kite.codec.ContactStates)."""
    return f"{contact(worker)}/{check_name(peer, 'worker')}"


def contact_states_to(peer: str) -> str:
    """Every worker's states for ``peer``."""
    return f"{ROOT}/contact/*/{check_name(peer, 'worker')}"


def parse_contact(key: str) -> str:
    return _chunks(key, (ROOT, "contact", ""))[0]


def parse_contact_states(key: str) -> tuple[str, str]:
    """(sender, peer) of a states key."""
    worker, peer = _chunks(key, (ROOT, "contact", "", ""))
    return worker, peer


def alive_sim(worker: str) -> str:
    return f"{ROOT}/alive/sim/{check_name(worker, 'worker')}"


def alive_display(client: str) -> str:
    return f"{ROOT}/alive/display/{check_name(client, 'client')}"


def _chunks(key: str, shape: tuple[str, ...]) -> list[str]:
    """The named chunks of ``key`` if it has ``shape`` ('' marks a name chunk), else BadKey."""
    parts = str(key).split("/")
    if len(parts) != len(shape) or any(s and p != s for p, s in zip(parts, shape, strict=True)):
        raise BadKey(f"not a {'/'.join(s or '<name>' for s in shape)} key: {key!r}")
    names = [p for p, s in zip(parts, shape, strict=True) if not s]
    for n in names:
        check_name(n)
    return names


def parse_frame(key: str) -> tuple[str, str]:
    """(worker, kite) of a frame key."""
    worker, kite = _chunks(key, (ROOT, "sim", "", "", "frame"))
    return worker, kite


def parse_stream(key: str) -> str:
    """The worker of a stream key."""
    return _chunks(key, (ROOT, "sim", "", "stream"))[0]


def parse_kite_command(key: str) -> tuple[str, str, str]:
    """(worker, kite, command) of an anchor or imagery key."""
    parts = str(key).split("/")
    command = parts[-1] if parts else ""
    if command not in ("anchor", "imagery"):
        raise BadKey(f"not a kite command key: {key!r}")
    worker, kite = _chunks(key, (ROOT, "sim", "", "", command))
    return worker, kite, command


def parse_status(key: str) -> str:
    return _chunks(key, (ROOT, "sim", "", "status"))[0]


def parse_scene(key: str) -> str:
    return _chunks(key, (ROOT, "scene", ""))[0]


def parse_camera(key: str) -> str:
    return _chunks(key, (ROOT, "display", "", "camera"))[0]


def parse_display_status(key: str) -> str:
    return _chunks(key, (ROOT, "display", "", "status"))[0]


def parse_head(key: str) -> str:
    return _chunks(key, (ROOT, "display", "", "head"))[0]


def parse_alive_sim(key: str) -> str:
    return _chunks(key, (ROOT, "alive", "sim", ""))[0]


def parse_alive_display(key: str) -> str:
    return _chunks(key, (ROOT, "alive", "display", ""))[0]
