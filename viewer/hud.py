"""The network, made visible: a HUD per worker and for the picked kite, with live uPlot charts.

Each worker gets a folder: its site, what its own status says (steps per second, real-time
factor), and per kite the frames per second received, latency, loss and jitter
(``viewer.link``); a chart shows the worker's frames per second and mean latency over the
last ``HISTORY_S`` seconds. The picked kite gets the same numbers and its own chart. The
viewer's own line says how often it draws and what that costs, so a slow viewer is not
mistaken for a slow link: it is written from the viewer's status (``codec.DisplayStatus``,
which the viewer publishes on ``kites/display/<viewer>/status`` as it updates the HUD), so
what the HUD says and what a harness reads cannot disagree.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from kite import codec
from viewer.link import EMPTY, LinkSummary

HISTORY_S = 30.0  # s of history in the charts
PERIOD_S = 0.5  # s between HUD updates
ROWS_MAX = 12  # kites listed per worker
FPS_COLOUR, LATENCY_COLOUR = "#1d3f8f", "#d9412b"


@dataclass(frozen=True)
class KiteLine:
    kite: str
    worker: str
    site: str
    link: LinkSummary


def _num(value: float | None, spec: str, scale: float = 1.0) -> str:
    return "–" if value is None else format(value * scale, spec)


def kite_row(line: KiteLine) -> str:
    s = line.link
    return (f"| {line.kite} | {_num(s.fps, '.0f')} | {_num(s.latency_ms, '.1f')} | {_num(s.loss, '.1f', 100)} "
            f"| {_num(s.jitter_ms, '.1f')} |")  # fmt: skip


def viewer_line(s: codec.DisplayStatus) -> str:
    """The viewer's own line, from its status."""
    line = (f"viewer **{s.viewer}** · {s.kites} kites in {s.meshes} meshes · drawing {s.draw_hz:.0f} Hz"
            f" · decode {s.decode_load * 100:.1f} % and draw {s.draw_load * 100:.1f} % of a core"
            f" · {s.rejected_total} rejected · {s.clients} browsers")  # fmt: skip
    if s.clients_dropped:
        line += f" · {s.clients_dropped} dropped (frozen)"
    return line


TABLE_HEAD = "| kite | fps | latency ms | loss % | jitter ms |\n|---|--:|--:|--:|--:|"


class _History:
    """(t, fps, latency) samples for one chart."""

    def __init__(self) -> None:
        self.samples: deque[tuple[float, float, float]] = deque(maxlen=int(HISTORY_S / PERIOD_S) + 1)

    def add(self, t: float, s: LinkSummary) -> None:
        self.samples.append((t, s.fps, np.nan if s.latency_ms is None else s.latency_ms))

    def data(self, now: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a = np.array(self.samples, float).reshape(-1, 3)
        return a[:, 0] - now, a[:, 1], a[:, 2]


def _chart(gui, title: str):
    import viser.uplot as uplot

    empty = np.zeros(0)
    return gui.add_uplot(
        (empty, empty, empty),
        (
            uplot.Series(label="s"),
            uplot.Series(label="fps", stroke=FPS_COLOUR, width=2, scale="fps"),
            uplot.Series(label="latency ms", stroke=LATENCY_COLOUR, width=2, scale="ms"),
        ),
        title=title,
        # x is seconds before now, locked to the history's span: an auto x range would be pinned
        # to the empty data the chart starts with, and later samples would fall outside it.
        scales={
            "x": uplot.Scale(time=False, range=(-HISTORY_S, 0.0)),
            "fps": uplot.Scale(auto=True),
            "ms": uplot.Scale(auto=True),
        },  # fmt: skip
        axes=(uplot.Axis(), uplot.Axis(scale="fps"), uplot.Axis(scale="ms", side=1)),
        height=160,
    )


class _WorkerPanel:
    def __init__(self, gui, parent, worker: str):
        with parent:
            self.folder = gui.add_folder(worker)
        with self.folder:
            self.text = gui.add_markdown("")
            self.chart = _chart(gui, f"{worker}: fps, latency")
        self.history = _History()

    def remove(self) -> None:
        self.folder.remove()


class Hud:
    def __init__(self, server):
        self._gui = gui = server.gui
        with gui.add_folder("Picked kite"):
            self.kite_text = gui.add_markdown("no kite picked")
            self.kite_chart = _chart(gui, "picked kite: fps, latency")
        self.workers_folder = gui.add_folder("Workers")
        with self.workers_folder:
            self.none_text = gui.add_markdown("no worker is alive yet")
        self.viewer_text = gui.add_markdown("")
        self._workers: dict[str, _WorkerPanel] = {}
        self._kite_history: dict[str, _History] = {}
        self._picked_shown: str | None = None

    def update(self, now: float, lines: list[KiteLine], status: dict[str, codec.Status], picked: str | None,
               display: codec.DisplayStatus) -> None:  # fmt: skip
        by_worker: dict[str, list[KiteLine]] = {}
        for line in lines:
            by_worker.setdefault(line.worker, []).append(line)
        for worker in list(self._workers):
            if worker not in by_worker and worker not in status:
                self._workers.pop(worker).remove()
        for worker in sorted(set(by_worker) | set(status)):
            panel = self._workers.get(worker)
            if panel is None:
                panel = self._workers[worker] = _WorkerPanel(self._gui, self.workers_folder, worker)
            mine = sorted(by_worker.get(worker, []), key=lambda x: x.kite)
            total = LinkSummary.merge([x.link for x in mine]) if mine else EMPTY
            panel.history.add(now, total)
            panel.text.content = self._worker_text(worker, mine, total, status.get(worker))
            panel.chart.data = panel.history.data(now)
        self.none_text.visible = not self._workers
        for line in lines:
            history = self._kite_history.get(line.kite)
            if history is None:
                history = self._kite_history[line.kite] = _History()
            history.add(now, line.link)
        listed = {x.kite for x in lines}
        for kite in [k for k in self._kite_history if k not in listed]:
            del self._kite_history[kite]
        picked_line = next((x for x in lines if x.kite == picked), None)
        if picked_line is None:
            if self._picked_shown is not None:
                self.kite_text.content = "no kite picked"
                self.kite_chart.data = (np.zeros(0), np.zeros(0), np.zeros(0))
                self._picked_shown = None
        else:
            s = picked_line.link
            self.kite_text.content = (
                f"**{picked_line.kite}** of {picked_line.worker}"
                + (f" at *{picked_line.site}*" if picked_line.site else "")
                + f"\n\n{_num(s.fps, '.0f')} fps · latency {_num(s.latency_ms, '.1f')} ms · loss"
                f" {_num(s.loss, '.1f', 100)} % · jitter {_num(s.jitter_ms, '.1f')} ms"
            )
            self.kite_chart.data = self._kite_history[picked_line.kite].data(now)
            self._picked_shown = picked_line.kite
        self.viewer_text.content = viewer_line(display)

    @staticmethod
    def _worker_text(worker: str, mine: list[KiteLine], total: LinkSummary, status: codec.Status | None) -> str:
        sites = sorted({x.site for x in mine if x.site})
        head = f"**{worker}**" + (f" at *{', '.join(sites)}*" if sites else "") + f" · {len(mine)} kites"
        parts = [head]
        if status is not None:
            asleep = f" · {status.kites_asleep} asleep" if status.kites_asleep else ""
            if status.collisions:
                asleep += f" · touching: {_num(status.contacts_per_s, ',.0f')} contacts/s"
            if status.collisions in ("async", "sync"):
                asleep += (f" · {status.collisions}: {status.remote_kites} kites of other workers near, "
                           f"{_num(status.remote_penetrating, '.0f', 100)} % of frames inside them")  # fmt: skip
            if status.lockstep_group:
                asleep += (f" · in lockstep with {', '.join(status.lockstep_group)}, waiting "
                           f"{_num(status.lockstep_wait_ms, '.1f')} ms a frame")  # fmt: skip
            parts.append(f"reports {_num(status.steps_per_s, ',.0f')} steps/s, "
                         f"{_num(status.realtime_factor, '.2f')}x real time{asleep}")  # fmt: skip
        parts.append(f"receiving {_num(total.fps, '.0f')} fps · latency {_num(total.latency_ms, '.1f')} ms · loss "
                     f"{_num(total.loss, '.1f', 100)} % · jitter {_num(total.jitter_ms, '.1f')} ms")  # fmt: skip
        if mine:
            rows = [kite_row(x) for x in mine[:ROWS_MAX]]
            more = f"\n\n… and {len(mine) - ROWS_MAX} more" if len(mine) > ROWS_MAX else ""
            parts.append(TABLE_HEAD + "\n" + "\n".join(rows) + more)
        return "\n\n".join(parts)
