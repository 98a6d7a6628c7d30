"""Pictures of a :class:`~nuplan_pidimt.viz.scene.ScenarioRun`: matplotlib (Agg canvas, no display), Pillow GIF.

One figure per run: the map is built once as static collections, each frame only moves the view and updates the
agents, the ego, the plan and the traffic lights. The axes fill the whole image and x / y have the same scale, so
a world point (x, y) in a frame of extent (xmin, xmax, ymin, ymax) and size W x H px is at column
``(x - xmin) / (xmax - xmin) * W`` and row ``(ymax - y) / (ymax - ymin) * H`` (:func:`world_to_pixel`); the
extent of every image written is in the run's ``render.json``. Colours are fixed (:data:`COLORS`), so a picture
can be read (and tested) by colour: the ego is orange, the plan magenta, the driven path purple, the expert dark
grey (dashed).
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PatchCollection, PolyCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, PathPatch
from matplotlib.path import Path as MplPath

from nuplan_pidimt.viz.scene import AGENT_BICYCLE, AGENT_OTHER, AGENT_PEDESTRIAN, AGENT_VEHICLE, LIGHT_GREEN, \
    LIGHT_RED, LIGHT_YELLOW, Frame, Polygon, ScenarioRun

COLORS: Dict[str, str] = {
    "background": "#ffffff",
    "drivable": "#e6e6e6",
    "lane": "#d4d4d4",
    "lane_edge": "#b0b0b0",
    "connector": "#dcdcdc",
    "centerline": "#a6a6a6",
    "crosswalk": "#b7c9dc",
    "stop_line": "#4d4d4d",
    "light_green": "#2ca02c",
    "light_yellow": "#ffbf00",
    "light_red": "#d62728",
    "ego": "#ff7f0e",
    "driven": "#9467bd",
    "expert": "#303030",
    "plan": "#e6007e",
    "model_plan": "#f4a3cf",
    "proposal": "#bcbd22",
    "chosen": "#6b6b00",
    "prediction": "#1f77b4",
    "vehicle": "#4a7fd4",
    "pedestrian": "#8e44ad",
    "bicycle": "#17becf",
    "other": "#8c8c8c",
    "edge": "#1a1a1a",
}
AGENT_COLORS = {AGENT_VEHICLE: COLORS["vehicle"], AGENT_PEDESTRIAN: COLORS["pedestrian"],
                AGENT_BICYCLE: COLORS["bicycle"], AGENT_OTHER: COLORS["other"]}
LIGHT_COLORS = {LIGHT_GREEN: COLORS["light_green"], LIGHT_YELLOW: COLORS["light_yellow"],
                LIGHT_RED: COLORS["light_red"]}

Extent = Tuple[float, float, float, float]  # xmin, xmax, ymin, ymax


def hex_rgb(color: str) -> np.ndarray:
    """'#rrggbb' -> uint8 [3]."""
    c = color.lstrip("#")
    return np.array([int(c[i:i + 2], 16) for i in (0, 2, 4)], dtype=np.uint8)


def world_to_pixel(xy: np.ndarray, extent: Extent, size: Tuple[int, int]) -> np.ndarray:
    """World points [..., 2] -> (column, row) [..., 2] in an image of ``size`` (width, height) px."""
    xmin, xmax, ymin, ymax = extent
    w, h = size
    p = np.asarray(xy, dtype=np.float64)
    return np.stack([(p[..., 0] - xmin) / (xmax - xmin) * w, (ymax - p[..., 1]) / (ymax - ymin) * h], axis=-1)


def _path(rings: Polygon) -> MplPath:
    verts, codes = [], []
    for ring in rings:
        if len(ring) < 3:
            continue
        verts.append(ring)
        c = np.full(len(ring), MplPath.LINETO, dtype=np.uint8)
        c[0] = MplPath.MOVETO
        codes.append(c)
    if not verts:
        return MplPath(np.zeros((1, 2)), [MplPath.MOVETO])
    return MplPath(np.concatenate(verts), np.concatenate(codes))


def _polys(polys: Sequence[Polygon], z: float, **kw: object) -> PatchCollection:
    return PatchCollection([PathPatch(_path(p)) for p in polys], zorder=z, **kw)


def _segments(lines: Optional[np.ndarray]) -> List[np.ndarray]:
    if lines is None:
        return []
    return [np.asarray(seg) for seg in lines if len(seg) >= 2]


class SceneRenderer:
    """Draws frames of one run. ``size_px``: square image side; ``radius_m``: half the side of the following view
    (centred ``lookahead`` x radius ahead of the ego centre)."""

    def __init__(self, run: ScenarioRun, size_px: int = 640, radius_m: float = 40.0, lookahead: float = 0.35,
                 legend: bool = True, dpi: int = 100) -> None:
        self.run, self.size_px, self.radius_m, self.lookahead = run, int(size_px), float(radius_m), float(lookahead)
        self.ego_path = run.ego_path  # [S, 2], once
        self.fig = Figure(figsize=(self.size_px / dpi, self.size_px / dpi), dpi=dpi,
                          facecolor=COLORS["background"])
        self.canvas = FigureCanvasAgg(self.fig)
        ax = self.ax = self.fig.add_axes((0.0, 0.0, 1.0, 1.0))
        ax.set_axis_off()
        ax.set_facecolor(COLORS["background"])
        ax.set_autoscale_on(False)
        self._static()
        self._dynamic()
        if legend:
            self._legend()

    # --- artists -----------------------------------------------------------------------------------------------
    def _static(self) -> None:
        ax, m = self.ax, self.run.map
        ax.add_collection(_polys(m.drivable, 0, facecolor=COLORS["drivable"], edgecolor="none"))
        ax.add_collection(_polys(m.lanes, 1, facecolor=COLORS["lane"], edgecolor=COLORS["lane_edge"], linewidth=0.5))
        ax.add_collection(_polys(m.connectors, 1, facecolor=COLORS["connector"], edgecolor="none"))
        ax.add_collection(_polys(m.crosswalks, 2, facecolor=COLORS["crosswalk"], edgecolor="#8ea6c0",
                                 linewidth=0.6))  # no hatch: it costs a third of a frame
        ax.add_collection(_polys(m.stop_lines, 3, facecolor=COLORS["stop_line"], edgecolor="none"))
        ax.add_collection(LineCollection(_segments(m.lane_centerlines), colors=COLORS["centerline"], linewidths=0.6,
                                         linestyles=(0, (4, 4)), zorder=4))
        ax.add_collection(LineCollection(_segments(m.connector_centerlines), colors=COLORS["centerline"],
                                         linewidths=0.4, linestyles=(0, (2, 3)), zorder=4))
        if self.run.expert_path is not None and len(self.run.expert_path):
            e = self.run.expert_path
            # dashed over the driven path: both stay visible where they coincide
            ax.plot(e[:, 0], e[:, 1], color=COLORS["expert"], linewidth=1.4, linestyle=(0, (5, 3)), zorder=7.5)

    def _dynamic(self) -> None:
        ax = self.ax
        self.lights = LineCollection([], linewidths=1.8, zorder=5, capstyle="butt")
        self.driven = Line2D([], [], color=COLORS["driven"], linewidth=2.0, zorder=7, solid_capstyle="butt")
        self.proposals = LineCollection([], colors=COLORS["proposal"], linewidths=1.2, zorder=8)
        self.chosen = Line2D([], [], color=COLORS["chosen"], linewidth=1.8, zorder=8.5)
        self.predictions = LineCollection([], colors=COLORS["prediction"], linewidths=1.0, alpha=0.8, zorder=8)
        self.model_plan = Line2D([], [], color=COLORS["model_plan"], linewidth=1.6, zorder=9)
        self.agents = PolyCollection([], edgecolors=COLORS["edge"], linewidths=0.5, zorder=10)
        self.plan = Line2D([], [], color=COLORS["plan"], linewidth=2.6, zorder=11, solid_capstyle="butt")
        self.ego = PolyCollection([], facecolors=COLORS["ego"], edgecolors=COLORS["edge"], linewidths=0.6,
                                  zorder=12)
        for a in (self.lights, self.proposals, self.predictions, self.agents, self.ego):
            ax.add_collection(a)
        for a in (self.driven, self.chosen, self.model_plan, self.plan):
            ax.add_line(a)
        self.caption: List[str] = []  # drawn with Pillow onto the image: matplotlib text costs 2/3 of a frame

    def _legend(self) -> None:
        handles = [Patch(facecolor=COLORS["ego"], edgecolor=COLORS["edge"], label="ego"),
                   Line2D([], [], color=COLORS["plan"], linewidth=2.6, label="plan"),
                   Line2D([], [], color=COLORS["driven"], linewidth=2.0, label="driven"),
                   Line2D([], [], color=COLORS["expert"], linestyle=(0, (5, 3)), label="expert"),
                   Patch(facecolor=COLORS["vehicle"], edgecolor=COLORS["edge"], label="vehicle"),
                   Patch(facecolor=COLORS["pedestrian"], edgecolor=COLORS["edge"], label="pedestrian")]
        if any(f.neighbours is not None for f in self.run.frames):
            handles.append(Line2D([], [], color=COLORS["prediction"], label="predictions"))
        if any(f.model_plan is not None for f in self.run.frames) and any(f.proposals is not None
                                                                            for f in self.run.frames):
            handles.append(Line2D([], [], color=COLORS["model_plan"], linewidth=1.6, label="network plan"))
        if any(f.proposals is not None for f in self.run.frames):
            handles += [Line2D([], [], color=COLORS["proposal"], label="proposals"),
                        Line2D([], [], color=COLORS["chosen"], linewidth=1.8, label="chosen proposal")]
        self.ax.legend(handles=handles, loc="lower left", fontsize=6, framealpha=0.85, ncol=2, handlelength=1.6,
                       borderpad=0.3, labelspacing=0.25, columnspacing=0.8).set_zorder(20)

    # --- views -------------------------------------------------------------------------------------------------
    def follow_extent(self, frame: Frame) -> Extent:
        """The following view of ``frame``: square of side 2 x radius, centred ahead of the ego centre."""
        cx, cy = frame.ego_corners.mean(axis=0)
        h = float(frame.ego_pose[2])
        ax_, ay_ = cx + self.lookahead * self.radius_m * np.cos(h), cy + self.lookahead * self.radius_m * np.sin(h)
        r = self.radius_m
        return (float(ax_ - r), float(ax_ + r), float(ay_ - r), float(ay_ + r))

    def overview_extent(self, margin_m: float = 15.0) -> Extent:
        """A square around the driven and the expert paths."""
        pts = [self.ego_path] + ([self.run.expert_path] if self.run.expert_path is not None else [])
        p = np.concatenate([q for q in pts if len(q)], axis=0)
        lo, hi = p.min(axis=0), p.max(axis=0)
        c, half = (lo + hi) / 2, max(float(max(hi - lo) / 2 + margin_m), self.radius_m)
        return (float(c[0] - half), float(c[0] + half), float(c[1] - half), float(c[1] + half))

    # --- drawing -----------------------------------------------------------------------------------------------
    def _set_frame(self, k: int, trail: bool = True) -> None:
        f = self.run.frames[k]
        segs, cols = [], []
        m = self.run.map
        for cid, line in zip(m.connector_ids, m.connector_centerlines):
            state = f.lights.get(cid)
            if state in LIGHT_COLORS and len(line) >= 2:
                segs.append(line)
                cols.append(LIGHT_COLORS[state])
        self.lights.set_segments(segs)
        self.lights.set_colors(cols)
        path = self.ego_path[:k + 1] if trail else np.zeros((0, 2))
        self.driven.set_data(path[:, 0], path[:, 1])
        self.proposals.set_segments(_segments(f.proposals))
        if f.proposals is not None and f.chosen is not None and 0 <= f.chosen < len(f.proposals):
            ch = f.proposals[f.chosen]
            self.chosen.set_data(ch[:, 0], ch[:, 1])
        else:
            self.chosen.set_data([], [])
        self.predictions.set_segments(_segments(f.neighbours))
        mp = f.model_plan if f.model_plan is not None and f.proposals is not None else np.zeros((0, 2))
        self.model_plan.set_data(mp[:, 0], mp[:, 1])
        self.agents.set_verts(list(f.agents_corners))
        self.agents.set_facecolors([AGENT_COLORS.get(int(k_), COLORS["other"]) for k_ in f.agents_kind])
        self.plan.set_data(f.plan[:, 0], f.plan[:, 1])
        self.ego.set_verts([f.ego_corners])
        score = "" if self.run.score is None else f"  score {self.run.score:.3f}"
        self.caption = [f"{self.run.scenario_type}  {self.run.token}", f"{self.run.planner_name}{score}",
                        f"step {f.iteration:3d}  t={f.time_s:5.1f} s  v={f.speed_mps:4.1f} m/s"]

    def _image(self, extent: Extent) -> np.ndarray:
        self.ax.set_xlim(extent[0], extent[1])
        self.ax.set_ylim(extent[2], extent[3])
        self.canvas.draw()
        img = np.array(np.asarray(self.canvas.buffer_rgba())[..., :3])
        return draw_caption(img, self.caption, max(7, self.size_px // 64))

    def frame_image(self, k: int, extent: Optional[Extent] = None) -> Tuple[np.ndarray, Extent]:
        """RGB uint8 [H, W, 3] of frame ``k`` (following view unless ``extent``) and the extent used."""
        self._set_frame(k)
        extent = extent or self.follow_extent(self.run.frames[k])
        return self._image(extent), extent

    def overview_image(self, steps: Sequence[int]) -> Tuple[np.ndarray, Extent]:
        """The whole run: the full driven path against the expert's, the ego and its plan at ``steps``."""
        last = len(self.run.frames) - 1
        self._set_frame(last)
        full = self.ego_path
        self.driven.set_data(full[:, 0], full[:, 1])
        for a in (self.proposals, self.predictions):
            a.set_segments([])
        for a in (self.chosen, self.model_plan):
            a.set_data([], [])
        self.lights.set_segments([])
        plans = [self.run.frames[k].plan for k in steps]
        nan = np.full((1, 2), np.nan)
        joined = np.concatenate([q for p in plans for q in (p, nan)], axis=0) if plans else np.zeros((0, 2))
        self.plan.set_data(joined[:, 0], joined[:, 1])
        self.ego.set_verts([self.run.frames[k].ego_corners for k in steps])
        self.agents.set_verts([])
        score = "" if self.run.score is None else f"  score {self.run.score:.3f}"
        self.caption = [f"{self.run.scenario_type}  {self.run.token}", f"{self.run.planner_name}{score}",
                        f"plans at steps {', '.join(str(self.run.frames[k].iteration) for k in steps)}"]
        extent = self.overview_extent()
        return self._image(extent), extent


_FONTS: Dict[int, object] = {}


def _font(size: int) -> object:
    from PIL import ImageFont

    if size not in _FONTS:
        try:
            from matplotlib import font_manager

            _FONTS[size] = ImageFont.truetype(font_manager.findfont("DejaVu Sans Mono"), size)
        except Exception:  # noqa: BLE001 - Pillow's own bitmap font
            _FONTS[size] = ImageFont.load_default()
    return _FONTS[size]


def draw_caption(img: np.ndarray, lines: Sequence[str], size: int = 8) -> np.ndarray:
    """``lines`` in black on white at the image's top left (Pillow: ~1 ms)."""
    if not lines:
        return img
    from PIL import Image, ImageDraw

    pil = Image.fromarray(img)
    draw = ImageDraw.Draw(pil)
    font = _font(size)
    text = "\n".join(lines)
    box = draw.multiline_textbbox((3, 2), text, font=font, spacing=1)
    draw.rectangle((0, 0, box[2] + 3, box[3] + 3), fill=(255, 255, 255))
    draw.multiline_text((3, 2), text, fill=(0, 0, 0), font=font, spacing=1)
    return np.asarray(pil)


def gif_palette() -> "object":
    """A fixed 256-colour palette: every colour of :data:`COLORS`, then greys and blends (no per-frame quantising
    search, stable colours across frames)."""
    from PIL import Image

    base = [hex_rgb(c) for c in dict.fromkeys(COLORS.values())]
    white = np.array([255, 255, 255])
    blends = [(0.6 * c + 0.4 * white).astype(np.uint8) for c in base] + [(0.3 * c + 0.7 * white).astype(np.uint8)
                                                                         for c in base]
    greys = [np.array([v, v, v], dtype=np.uint8) for v in np.linspace(0, 255, 256 - 3 * len(base)).astype(int)]
    colors = np.array((base + blends + greys)[:256], dtype=np.uint8)
    pal = Image.new("P", (1, 1))
    pal.putpalette(colors.reshape(-1).tolist() + [0] * (768 - colors.size))
    return pal


def write_gif(images: Sequence[np.ndarray], path: str, fps: float = 10.0) -> None:
    from PIL import Image

    pal = gif_palette()
    frames = [Image.fromarray(im).quantize(palette=pal, dither=Image.Dither.NONE) for im in images]
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(round(1000 / fps)), loop=0,
                   optimize=False, disposal=1)


def write_png(image: np.ndarray, path: str) -> None:
    from PIL import Image

    Image.fromarray(image).save(path, optimize=True)
