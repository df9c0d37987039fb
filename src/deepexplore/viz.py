"""Pictures: one frame of an exploration (belief, graph by utility, trajectory) and GIFs."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np
from PIL import Image, ImageDraw

from deepexplore.sensing.belief import FREE, OCCUPIED

if TYPE_CHECKING:  # types only: the fields a frame draws
    from deepexplore.graph.informative import InformativeGraph
    from deepexplore.sensing.frontiers import FrontierMap

_UNKNOWN_RGB = (128, 128, 128)
_FREE_RGB = (255, 255, 255)
_OCC_RGB = (30, 30, 30)


def _viridis(values: np.ndarray) -> np.ndarray:
    from matplotlib import colormaps
    return (colormaps["viridis"](values)[:, :3] * 255).astype(np.uint8)


class FrameView(Protocol):
    """What :func:`render_frame` reads: the simulator (``sim.explorer.Explorer``) and an engine
    episode (``online.closedloop.EngineView``) both have these fields, in cells of the belief."""

    @property
    def belief(self) -> np.ndarray: ...
    @property
    def frontiers(self) -> FrontierMap: ...
    @property
    def graph(self) -> InformativeGraph: ...
    @property
    def trajectory(self) -> Sequence[tuple[float, float]]: ...
    @property
    def position(self) -> tuple[float, float]: ...


def render_frame(sim: FrameView, scale: int = 1, draw_edges: bool = True) -> np.ndarray:
    """An RGB image of the robot's belief, frontiers, informative graph and trajectory.

    Nodes are coloured by utility (dark purple = none, yellow = most), visited nodes are
    drawn hollow, the trajectory is blue and the robot is a red disc.
    """
    b = sim.belief
    img = np.empty(b.shape + (3,), dtype=np.uint8)
    img[:] = _UNKNOWN_RGB
    img[b == FREE] = _FREE_RGB
    img[b == OCCUPIED] = _OCC_RGB
    pil = Image.fromarray(img)
    if scale != 1:
        pil = pil.resize((b.shape[1] * scale, b.shape[0] * scale), Image.NEAREST)
    draw = ImageDraw.Draw(pil)
    s = scale
    fr = sim.frontiers.points()
    for x, y in fr:
        draw.rectangle([x * s, y * s, (x + sim.frontiers.block) * s - 1, (y + sim.frontiers.block) * s - 1],
                       fill=(230, 60, 60))
    g = sim.graph
    n = g.n
    coords = g.coords[:n]
    if draw_edges:
        for i, j in g.edges():
            draw.line([tuple(coords[i] * s), tuple(coords[j] * s)], fill=(190, 200, 230), width=1)
    util = g.utility[:n].astype(float)
    colours = _viridis(util / max(1.0, util.max()))
    visited = g.visited
    r = max(2, 2 * s)
    for (x, y), c, v in zip(coords, colours, visited, strict=True):
        box = [x * s - r, y * s - r, x * s + r, y * s + r]
        if v:
            draw.ellipse(box, outline=tuple(int(t) for t in c), width=1)
        else:
            draw.ellipse(box, fill=tuple(int(t) for t in c))
    traj = [(x * s, y * s) for x, y in sim.trajectory]
    if len(traj) > 1:
        draw.line(traj, fill=(40, 90, 230), width=max(2, s))
    x, y = sim.position
    R = max(4, 3 * s)
    draw.ellipse([x * s - R, y * s - R, x * s + R, y * s + R], fill=(220, 30, 30))
    return np.asarray(pil)


def save_png(frame: np.ndarray, path: str | Path) -> None:
    Image.fromarray(frame).save(path)


#: The most frames an explore GIF keeps, and the most bytes its frames may take in memory
#: (a 3,132-step office episode held 7.4 GB of frames and wrote no GIF).
MAX_GIF_FRAMES = 400
MAX_GIF_BYTES = 1 << 30


class GifFrames:
    """The frames of an animation of an episode of unknown length, in bounded memory.

    Each step is offered (``offer``); every ``stride``-th is rendered and kept. When the frames
    reach the limit (``MAX_GIF_FRAMES``, fewer where the frames are so large that they would
    take more than ``MAX_GIF_BYTES``), every other one is dropped and the stride doubles, so the
    kept frames stay evenly spaced over the whole episode; ``finish`` adds the last state.
    """

    def __init__(self, max_frames: int | None = None, max_bytes: int | None = None) -> None:
        self.max_frames = max(2, int(MAX_GIF_FRAMES if max_frames is None else max_frames))
        self.max_bytes = int(MAX_GIF_BYTES if max_bytes is None else max_bytes)
        self.frames: list[np.ndarray] = []
        self.stride = 1
        self.steps = 0  # steps offered
        self._kept: list[int] = []  # the step of each frame

    def offer(self, render: Callable[[], np.ndarray]) -> None:
        """One step of the episode: ``render()`` is called only for a step that is kept."""
        i, self.steps = self.steps, self.steps + 1
        if i % self.stride:
            return
        frame = render()
        self.frames.append(frame)
        self._kept.append(i)
        limit = max(2, min(self.max_frames, self.max_bytes // max(1, frame.nbytes)))
        if len(self.frames) >= limit:  # steps 0, 2k, 4k, ... stay: multiples of the doubled stride
            self.frames, self._kept = self.frames[::2], self._kept[::2]
            self.stride *= 2

    def finish(self, render: Callable[[], np.ndarray]) -> list[np.ndarray]:
        """The kept frames with the episode's last state at the end."""
        if not self._kept or self._kept[-1] != self.steps - 1:
            self.frames.append(render())
            self._kept.append(self.steps - 1)
        return self.frames

    def describe(self) -> str:
        """How the frames were chosen, for explore's output line."""
        n = len(self.frames)
        if self.stride == 1:
            return f"{n} frames"
        return (f"{n} frames: one in {self.stride} of {self.steps:,} steps and the last; a GIF keeps at most "
                f"MAX_GIF_FRAMES = {self.max_frames} frames, in at most MAX_GIF_BYTES = {self.max_bytes >> 20} MB")


def save_gif(frames: list[np.ndarray], path: str | Path, fps: int = 4) -> None:
    import imageio.v3 as iio
    iio.imwrite(path, np.stack(frames), duration=1000 / fps, loop=0)


def plot_trajectories(gridmap, records: list[dict], path: str | Path, title: str = "",
                      panel_inches: float = 3.2, dpi: int = 90, columns: int = 3) -> None:
    """One panel per planner on the same map (the paper's Fig. 5): the ground-truth floor plan
    with the robot's path coloured by progress (dark = start), path length and time in the title.

    ``records`` are benchmark records with a ``trajectory`` (points in cells); continuous ones
    give metres and seconds, discrete ones path length in cells. Panels fill rows of
    ``columns``; the picture is kept small (``panel_inches`` per panel at ``dpi``) so that it
    can live in the docs.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    runs = [r for r in records if r.get("trajectory")]
    if not runs:
        raise ValueError("no record carries a trajectory; run the benchmark with trajectories kept")
    h, w = gridmap.shape
    aspect = h / w
    ncol = min(columns, len(runs))
    nrow = -(-len(runs) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(panel_inches * ncol, (panel_inches * aspect + 0.35) * nrow + 0.3),
                             squeeze=False)
    for ax in axes.flat[len(runs):]:
        ax.set_axis_off()
    floor = np.where(gridmap.free, 1.0, 0.25)
    for ax, r in zip(axes.flat, runs, strict=False):
        ax.imshow(floor, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
        pts = np.asarray(r["trajectory"], dtype=float)
        seg = np.stack([pts[:-1], pts[1:]], axis=1)
        lc = LineCollection(seg, cmap="plasma", linewidths=0.8)
        lc.set_array(np.linspace(0, 1, len(seg)))
        ax.add_collection(lc)
        ax.plot(*pts[0], "o", color="tab:green", ms=4)
        if "makespan_s" in r:
            label = f"{r['planner']}: {r['distance_m']:.0f} m, {r['makespan_s']:.0f} s"
        else:
            label = f"{r['planner']}: {r['distance']:.0f} cells, {r['steps']} steps"
        if not r["success"]:
            label += f" ({100 * r['explored']:.0f} %, not done)"
        ax.set_title(label, fontsize=8)
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
