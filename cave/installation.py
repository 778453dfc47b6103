"""An installation file: the screens of a room, as rectangles in scene coordinates (TOML).

    [installation]
    name = "cave"                      # the CAVE's name in the key space: its head is kites/display/<name>/head
    eye = [0.0, 0.0, 1.6]              # m: where the walls are drawn from until a head pose arrives

    [[screens]]
    name = "front"
    lower_left = [-1.524, 1.524, 0.0]  # m, as a visitor inside facing the screen sees its corners
    lower_right = [1.524, 1.524, 0.0]
    upper_left = [-1.524, 1.524, 3.048]

Each screen is its lower left, lower right and upper left corner; the two edges from the lower left
must be at right angles (a projected rectangle) and the screen's normal (right x up) points at the
viewer. Without a file, ``DEFAULT`` is the 10 ft CAVE of the scenes (viewer/scene.py: x and y
centred, floor at z = 0), entered from -y: its front wall at y = +1.524 m, its left and right walls
at x = -1.524 and +1.524 m, and its floor, drawn with the front wall at its top. Errors name the
file, the key and what is allowed, and nothing is half-read (as kite.scene does).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kite import keys

from .projection import Screen, extents

FT10 = 3.048  # m
H = FT10 / 2


class BadInstallation(ValueError):
    """An installation file that cannot be used, with where and why."""


EYE = (0.0, 0.0, 1.6)  # m: a standing visitor in the middle of the room (the default ``eye``)


@dataclass(frozen=True)
class Installation:
    name: str
    screens: tuple[Screen, ...]
    eye: tuple[float, float, float] = EYE  # where the walls are drawn from before any head pose

    def screen(self, name: str) -> Screen:
        for s in self.screens:
            if s.name == name:
                return s
        raise KeyError(name)


DEFAULT = Installation("cave", (
    Screen("front", (-H, H, 0.0), (H, H, 0.0), (-H, H, FT10)),
    Screen("left", (-H, -H, 0.0), (-H, H, 0.0), (-H, -H, FT10)),
    Screen("right", (H, H, 0.0), (H, -H, 0.0), (H, H, FT10)),
    Screen("floor", (-H, -H, 0.0), (H, -H, 0.0), (-H, H, 0.0)),
))  # fmt: skip

LIMIT = 1e3  # m: a corner farther out is not in any room


def _corner(where: str, value) -> tuple[float, float, float]:
    if (not isinstance(value, list) or len(value) != 3
            or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in value)):  # fmt: skip
        raise BadInstallation(f"{where}: must be [x, y, z] in m, got {value!r}")
    if not all(math.isfinite(c) and abs(c) <= LIMIT for c in value):
        raise BadInstallation(f"{where}: each coordinate finite and within {LIMIT:g} m, got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


def parse(text: str, source: str = "<installation>") -> Installation:
    """An installation from TOML text; BadInstallation naming ``source`` and the key if it is wrong."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise BadInstallation(f"{source}: not TOML: {e}") from None
    unknown = sorted(set(data) - {"installation", "screens"})
    if unknown:
        raise BadInstallation(f"{source}: unknown section {unknown[0]!r} (allowed: installation, screens)")
    head = data.get("installation", {})
    if not isinstance(head, dict) or sorted(set(head) - {"name", "eye"}):
        raise BadInstallation(f"{source}: [installation] takes only name and eye")
    name = head.get("name", DEFAULT.name)
    try:
        keys.check_name(name, "installation.name")
    except keys.BadKey as e:
        raise BadInstallation(f"{source}: {e}") from None
    raw = data.get("screens")
    if not isinstance(raw, list) or not raw:
        raise BadInstallation(f"{source}: needs at least one [[screens]] table")
    screens, names = [], set()
    for i, table in enumerate(raw):
        where = f"{source}: screens[{i}]"
        if not isinstance(table, dict):
            raise BadInstallation(f"{where}: must be a table")
        extra = sorted(set(table) - {"name", "lower_left", "lower_right", "upper_left"})
        if extra:
            raise BadInstallation(f"{where}: unknown key {extra[0]!r} (allowed: name, lower_left, lower_right, "
                                  "upper_left)")  # fmt: skip
        screen_name = table.get("name")
        try:
            keys.check_name(screen_name, f"screens[{i}].name")
        except keys.BadKey as e:
            raise BadInstallation(f"{source}: {e}") from None
        if screen_name in names:
            raise BadInstallation(f"{where}.name: {screen_name!r} is the name of an earlier screen")
        names.add(screen_name)
        for key in ("lower_left", "lower_right", "upper_left"):
            if key not in table:
                raise BadInstallation(f"{where}: missing {key}")
        pa, pb, pc = (_corner(f"{where}.{k}", table[k]) for k in ("lower_left", "lower_right", "upper_left"))
        right, up = np.subtract(pb, pa), np.subtract(pc, pa)
        if np.linalg.norm(right) < 1e-3 or np.linalg.norm(up) < 1e-3:
            raise BadInstallation(f"{where}: a screen at least 1 mm across and high")
        cosine = float(right @ up / np.linalg.norm(right) / np.linalg.norm(up))
        if abs(cosine) > 1e-3:
            angle = math.degrees(math.acos(max(-1.0, min(1.0, cosine))))
            raise BadInstallation(f"{where}: its edges from lower_left meet at {angle:.2f} degrees, not 90")
        screens.append(Screen(screen_name, pa, pb, pc))
    eye = _corner(f"{source}: installation.eye", head["eye"]) if "eye" in head else EYE
    for screen in screens:
        if extents(screen, eye).distance <= 0:
            raise BadInstallation(f"{source}: installation.eye {list(eye)} is behind screen {screen.name!r}: "
                                  "give an eye in front of every screen")  # fmt: skip
    return Installation(name, tuple(screens), eye)


def load(path: Path) -> Installation:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise BadInstallation(f"{path}: {e.strerror or e}") from None
    return parse(text, str(path))


def from_option(value: str) -> Installation:
    """The installation a ``--cave`` option names: ``default`` (the option without a file) or a file's path."""
    return DEFAULT if value == "default" else load(Path(value).expanduser())


def from_option_or_reason(value: str | None) -> Installation | str | None:
    """``from_option`` for a command line: None without the option, else the installation or the one line
    (``--cave: ...``) saying why it cannot be had."""
    if value is None:
        return None
    try:
        return from_option(value)
    except BadInstallation as e:
        return f"--cave: {e}"
