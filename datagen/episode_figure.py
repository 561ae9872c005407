"""``datagen render``: one episode drawn into one picture, without a viewer or a display.

The figure holds, under a title with the episode id and its formula, the top-down map (arena,
racks and other obstacles, the named zones, the camera positions and the start pose), the
expert path and, optionally, a predicted path (from a predictions file of ``smsp predict``,
the files ``smsp eval --predictions`` scores), beside the episode's camera views at t = 0,
each labelled above its image. A ``.gif`` animates the steps: the robots move along their
paths and the camera tiles show the latest stream image with the robot.

Drawn with Pillow (the ``gen`` extra); the episode is read by
:func:`schemas.episode_reader.read_episode`.
"""

from __future__ import annotations

import argparse
import functools
import io
import math
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from schemas.certify import Certificate
from schemas.episode_model import Episode
from schemas.episode_reader import read_episode
from schemas.errors import WarehouseSTLError
from schemas.manifest import write_atomic
from schemas.predictions_file import PredictionsError, load_predictions

if TYPE_CHECKING:
    from PIL import Image as PILImage

FloatArray = NDArray[np.float64]

#: File name suffixes ``--out`` accepts: a still picture, or an animation over the steps.
OUT_SUFFIXES: tuple[str, ...] = (".png", ".gif")
#: Side of the top-down map, pixels.
MAP_SIZE = 600
#: Width of one camera tile, pixels (smaller when the views need more than two rows).
TILE_WIDTH = 300
#: Space between panels and tiles, and around the figure, pixels.
GAP = 16
#: Milliseconds per step of an animation.
FRAME_MS = 100

_SUPERSAMPLE = 2  # the map is drawn this much larger, then scaled down (smooth edges)
_BACKGROUND = (255, 255, 255)
_TEXT = (20, 20, 20)
_MUTED = (90, 90, 90)
_OUTSIDE = (235, 235, 235)
_FLOOR = (200, 200, 196)
_WALL = (60, 60, 60)
_START = (255, 235, 60)
_OBSTACLE_RGB = {
    "rack": (205, 120, 50),
    "shelf": (80, 140, 220),
    "pallet": (160, 115, 70),
    "wall": (120, 120, 120),
}
#: Path colours (RGB), as ``smsp rollout`` draws them.
PATH_RGB = {"expert": (30, 90, 230), "prediction": (230, 60, 40)}


class FigureError(WarehouseSTLError, ValueError):
    """An episode figure that cannot be made: bad input file, predictions or output name."""


def _pil() -> Any:
    try:  # Pillow is the [gen] extra, and the parser of `datagen render` loads this module
        from PIL import Image, ImageDraw, ImageFont
    except ImportError:
        raise FigureError("datagen render needs Pillow: pip install 'warehouse-stl[gen]'") from None
    return Image, ImageDraw, ImageFont


@functools.cache
def _font(size: int, bold: bool = False) -> Any:
    """DejaVu Sans when the system has it, else Pillow's own font."""
    _, _, font = _pil()
    name = "DejaVuSans-Bold.ttf" if bold else "DejaVuSans.ttf"
    try:
        return font.truetype(name, size)
    except OSError:
        return font.load_default(size)


# -- inputs --------------------------------------------------------------------------------------


def check_out(path: str | os.PathLike[str]) -> Path:
    """``--out`` as a path: a ``.png`` or ``.gif`` in an existing, writable folder."""
    out = Path(path)
    if out.suffix.lower() not in OUT_SUFFIXES:
        raise FigureError(f"--out must end in .png or .gif (an animation), got {out}")
    parent = out.parent if str(out.parent) else Path(".")
    if out.is_dir():
        raise FigureError(f"{out} is a directory")
    if not parent.is_dir():
        raise FigureError(f"directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise FigureError(f"directory {parent} is not writable")
    return out


def _poses(raw: Any, episode: Episode, where: str) -> FloatArray:
    """``raw`` as float64 poses of t = 0..T: a trajectory of t = 1..T gets the start pose in
    front."""
    traj = np.asarray(raw)
    if traj.dtype not in (np.float32, np.float64):
        raise FigureError(f"{where}: poses must be float32 or float64, got {traj.dtype}")
    traj = traj.astype(np.float64)
    if traj.shape == (episode.horizon, 3):
        traj = np.vstack([np.asarray(episode.start_pose, dtype=np.float64), traj])
    if traj.shape != (episode.horizon + 1, 3):
        raise FigureError(
            f"{where}: expected poses of shape ({episode.horizon + 1}, 3), got {traj.shape}"
        )
    if not np.all(np.isfinite(traj)):
        raise FigureError(f"{where}: the poses are not all finite")
    return traj


def load_prediction(path: str | os.PathLike[str], episode: Episode) -> FloatArray:
    """The predicted poses ``[T+1, 3]`` of ``episode`` from a predictions file.

    A predictions file (``.npz`` or ``.parquet``, as ``smsp predict`` writes them, read by
    :func:`schemas.predictions_file.load_predictions`) maps episode ids to poses ``(T+1, 3)``;
    pose 0 is the start pose. Poses ``(T, 3)`` of t = 1..T get the start pose put in front.

    Raises:
        FigureError: the file is missing, unreadable, or has no valid entry for the episode.
    """
    try:
        poses = load_predictions(path, [episode.episode_id])
    except PredictionsError as exc:
        raise FigureError(str(exc)) from None
    if episode.episode_id not in poses:
        raise FigureError(f"{path} holds no prediction for {episode.episode_id}")
    return _poses(poses[episode.episode_id], episode, f"{path}: {episode.episode_id}")


def _read(path: str | os.PathLike[str]) -> Episode:
    file = Path(path)
    if not file.is_file():
        raise FigureError(f"no such episode file: {file}")
    return read_episode(file)


# -- drawing -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Path:
    """One trajectory to draw: its name in the legend, poses and certificate."""

    label: str
    color: tuple[int, int, int]
    poses: FloatArray
    certificate: Certificate


class _MapFrame:
    """World metres to map pixels (north up), at :data:`_SUPERSAMPLE` times the map size."""

    def __init__(self, episode: Episode, size: int) -> None:
        a = episode.arena
        xs = [a.x_min, a.x_max, *(c.position[0] for c in episode.cameras)]
        ys = [a.y_min, a.y_max, *(c.position[1] for c in episode.cameras)]
        margin = 1.0
        self.x0, self.y1 = min(xs) - margin, max(ys) + margin
        span = max(max(xs) - min(xs), max(ys) - min(ys)) + 2 * margin
        self.scale = size * _SUPERSAMPLE / span  # pixels per metre
        self.size = size * _SUPERSAMPLE

    def px(self, xy: Any) -> list[tuple[float, float]]:
        q = np.atleast_2d(np.asarray(xy, dtype=np.float64))[:, :2]
        u = (q[:, 0] - self.x0) * self.scale
        v = (self.y1 - q[:, 1]) * self.scale
        return list(zip(u.tolist(), v.tolist(), strict=True))

    def metres(self, m: float) -> float:
        return m * self.scale


def _disc(draw: Any, centre: tuple[float, float], r: float, **kw: Any) -> None:
    x, y = centre
    draw.ellipse([x - r, y - r, x + r, y + r], **kw)


def _robot(
    draw: Any, frame: _MapFrame, pose: Sequence[float], radius: float, fill: Any, outline: Any
) -> None:
    """The robot's footprint disc with a heading line."""
    (c,) = frame.px(pose)
    r = frame.metres(radius)
    _disc(draw, c, r, fill=fill, outline=outline, width=2 * _SUPERSAMPLE)
    tip = (c[0] + 1.6 * r * math.cos(pose[2]), c[1] - 1.6 * r * math.sin(pose[2]))
    draw.line([c, tip], fill=outline, width=3 * _SUPERSAMPLE)


def _map_base(episode: Episode, frame: _MapFrame) -> PILImage.Image:
    """The static map: outside, floor, obstacles, zones with names, cameras, scale bar."""
    image_mod, draw_mod, _ = _pil()
    s = _SUPERSAMPLE
    img = image_mod.new("RGB", (frame.size, frame.size), _OUTSIDE)
    draw = draw_mod.Draw(img)
    a = episode.arena
    corners = [(a.x_min, a.y_min), (a.x_max, a.y_min), (a.x_max, a.y_max), (a.x_min, a.y_max)]
    draw.polygon(frame.px(corners), fill=_FLOOR, outline=_WALL, width=3 * s)
    for ob in episode.obstacles:
        color = _OBSTACLE_RGB.get(ob.kind, (150, 150, 150))
        draw.polygon(frame.px(ob.polygon), fill=color, outline=(40, 40, 40), width=s)
    name_font = _font(15 * s, bold=True)
    for region in episode.regions:
        rgb = tuple(int(round(255 * c)) for c in region.color[:3])
        draw.polygon(frame.px(region.as_polygon()), fill=rgb, outline=(30, 30, 30), width=2 * s)
    for region in episode.regions:  # names on top of every zone
        (c,) = frame.px(region.center)
        draw.text(
            c,
            region.name,
            fill=_TEXT,
            font=name_font,
            anchor="mm",
            stroke_width=2 * s,
            stroke_fill=(255, 255, 255),
        )
    cam_font = _font(11 * s)
    for cam in episode.cameras:
        (c,) = frame.px(cam.position)
        half = 5 * s
        draw.rectangle([c[0] - half, c[1] - half, c[0] + half, c[1] + half], fill=(40, 40, 40))
        draw.text((c[0], c[1] + half + 2 * s), cam.name, fill=_TEXT, font=cam_font, anchor="ma")
    # a 5 m scale bar in the bottom left corner, outside the arena where the margin allows
    x, y = 10 * s, frame.size - 12 * s
    length = frame.metres(5.0)
    draw.line([(x, y), (x + length, y)], fill=_TEXT, width=2 * s)
    for end in (x, x + length):
        draw.line([(end, y - 4 * s), (end, y + 4 * s)], fill=_TEXT, width=2 * s)
    draw.text((x + length / 2, y - 5 * s), "5 m", fill=_TEXT, font=cam_font, anchor="mb")
    return img


def _draw_paths(
    img: PILImage.Image,
    episode: Episode,
    frame: _MapFrame,
    paths: Sequence[_Path],
    step: int | None,
) -> PILImage.Image:
    """Paths and robots on a copy of the map (supersampled), scaled to its size.

    ``step`` None: the whole paths and the start pose; else the robots at pose ``step``.
    """
    image_mod, draw_mod, _ = _pil()
    s = _SUPERSAMPLE
    img = img.copy()
    draw = draw_mod.Draw(img)
    start = episode.start_pose
    for path in paths:
        pts = frame.px(path.poses)
        draw.line(pts, fill=path.color, width=3 * s, joint="curve")
        for p in pts[1:]:
            _disc(draw, p, 2.5 * s, fill=path.color)
        end = pts[-1]
        half = 5 * s
        draw.rectangle(
            [end[0] - half, end[1] - half, end[0] + half, end[1] + half],
            fill=path.color,
            outline=(0, 0, 0),
            width=s,
        )
    if step is None:
        _robot(draw, frame, start, episode.robot_radius, _START, (0, 0, 0))
    else:
        (c,) = frame.px(start)
        r = frame.metres(episode.robot_radius)
        _disc(draw, c, r, fill=_START, outline=(0, 0, 0), width=s)
        for path in reversed(paths):
            _robot(draw, frame, path.poses[step], episode.robot_radius, path.color, (0, 0, 0))
    size = frame.size // s
    return img.resize((size, size), image_mod.Resampling.LANCZOS)


def _decode(data: bytes) -> PILImage.Image:
    image_mod, _, _ = _pil()
    with image_mod.open(io.BytesIO(data)) as im:
        return im.convert("RGB")


def _latest_images(episode: Episode, step: int) -> dict[str, tuple[bytes, int]]:
    """Per camera: the latest image at or before ``step`` (t = 0: the static view) and its t."""
    chosen: dict[str, tuple[bytes, int]] = {n: (i.data, 0) for n, i in episode.images.items()}
    for f in episode.stream:
        if f.t <= step and f.camera in chosen and f.t >= chosen[f.camera][1]:
            chosen[f.camera] = (f.data, f.t)
    return chosen


@dataclass(frozen=True)
class _Layout:
    """Where the parts of the figure go."""

    width: int
    height: int
    title_lines: list[str]
    title_h: int
    map_xy: tuple[int, int]
    legend_y: int
    tile_w: int
    tile_h: int
    label_h: int
    cols: int
    tiles_x: int


def _wrap(text: str, font: Any, width: int) -> list[str]:
    """``text`` broken at spaces into lines of at most ``width`` pixels."""
    lines: list[str] = []
    current = ""
    for word in text.split(" "):
        trial = f"{current} {word}" if current else word
        if current and font.getlength(trial) > width:
            lines.append(current)
            current = word
        else:
            current = trial
    return [*lines, current]


def _layout(episode: Episode, title: str, legend_lines: int) -> _Layout:
    cams = episode.cameras
    cols = 1 if len(cams) == 1 else 2
    rows = math.ceil(len(cams) / cols)
    label_h = 22
    aspect = cams[0].height / cams[0].width
    tile_w = TILE_WIDTH
    # views of more than two rows shrink to stay within the map's height
    fit = (MAP_SIZE - (rows - 1) * GAP) / rows - label_h
    if tile_w * aspect > fit:
        tile_w = int(fit / aspect)
    tile_h = int(round(tile_w * aspect))
    grid_w = cols * tile_w + (cols - 1) * GAP
    width = GAP + MAP_SIZE + 2 * GAP + grid_w + GAP
    title_font = _font(18, bold=True)
    lines = _wrap(title, title_font, width - 2 * GAP)
    title_h = GAP + 26 * len(lines) + 20 + GAP // 2  # the title, then one line of details
    legend_y = title_h + MAP_SIZE + GAP // 2
    grid_h = rows * (label_h + tile_h) + (rows - 1) * GAP
    height = max(legend_y + 20 * legend_lines, title_h + grid_h) + GAP
    return _Layout(
        width,
        height,
        lines,
        title_h,
        (GAP, title_h),
        legend_y,
        tile_w,
        tile_h,
        label_h,
        cols,
        GAP + MAP_SIZE + 2 * GAP,
    )


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"


def _legend(paths: Sequence[_Path], expert_name: str) -> list[tuple[Any, str]]:
    rows: list[tuple[Any, str]] = [(_START, "start pose (disc = robot footprint)")]
    for p in paths:
        c = p.certificate
        what = (
            "certified expert"
            if p.label == expert_name
            else f"success={_yes(c.success)} collision-free={_yes(c.collision_free)} (strict)"
        )
        rows.append((p.color, f"{p.label}: rho={c.robustness:+.3f}, {what}"))
    return rows


def _compose(
    episode: Episode,
    layout: _Layout,
    map_img: PILImage.Image,
    cameras: dict[str, tuple[PILImage.Image, int]],
    legend: list[tuple[Any, str]],
    details: str,
) -> PILImage.Image:
    image_mod, draw_mod, _ = _pil()
    fig = image_mod.new("RGB", (layout.width, layout.height), _BACKGROUND)
    draw = draw_mod.Draw(fig)
    title_font, small = _font(18, bold=True), _font(13)
    y = GAP
    for line in layout.title_lines:
        draw.text((GAP, y), line, fill=_TEXT, font=title_font)
        y += 26
    draw.text((GAP, y), details, fill=_MUTED, font=small)
    fig.paste(map_img, layout.map_xy)
    mx, my = layout.map_xy
    draw.rectangle([mx - 1, my - 1, mx + MAP_SIZE, my + MAP_SIZE], outline=(150, 150, 150))
    y = layout.legend_y
    for color, text in legend:
        draw.rectangle([GAP, y + 3, GAP + 22, y + 13], fill=color, outline=(0, 0, 0))
        draw.text((GAP + 30, y), text, fill=_TEXT, font=small)
        y += 20
    label_font = _font(14, bold=True)
    for i, cam in enumerate(episode.cameras):
        r, c = divmod(i, layout.cols)
        x = layout.tiles_x + c * (layout.tile_w + GAP)
        top = layout.title_h + r * (layout.label_h + layout.tile_h + GAP)
        image_top = top + layout.label_h
        box = [x, image_top, x + layout.tile_w - 1, image_top + layout.tile_h - 1]
        if cam.name in cameras:
            image, t = cameras[cam.name]
            label = f"{cam.name}  t = {t}"
            tile = image.resize((layout.tile_w, layout.tile_h), image_mod.Resampling.LANCZOS)
            fig.paste(tile, (x, image_top))
        else:
            label = cam.name
            draw.rectangle(box, fill=_OUTSIDE)
            draw.text(
                ((box[0] + box[2]) / 2, (box[1] + box[3]) / 2),
                "no images (geometry-only episode)",
                fill=_MUTED,
                font=small,
                anchor="mm",
            )
        draw.rectangle([box[0] - 1, box[1] - 1, box[2] + 1, box[3] + 1], outline=(150, 150, 150))
        draw.text((x, top + layout.label_h - 4), label, fill=_TEXT, font=label_font, anchor="ld")
    return fig


def episode_figure(
    episode: Episode,
    prediction: FloatArray | None = None,
    *,
    prediction_label: str = "prediction",
    step: int | None = None,
) -> PILImage.Image:
    """The figure of ``episode`` as a Pillow RGB image.

    Args:
        episode: The episode.
        prediction: Predicted poses ``[T+1, 3]`` (or ``[T, 3]``, t = 1..T) to draw beside the
            expert's, with their exact certificate.
        prediction_label: The prediction's name in the legend.
        step: None draws the whole paths and the start pose with the views at t = 0; a step
            ``0..T`` draws the robots at that step and the latest camera images.

    Returns:
        A ``PIL.Image.Image`` in mode ``RGB``.
    """
    return _Figure(episode, prediction, prediction_label).draw(step)


class _Figure:
    """The parts of an episode's figure that stay the same from step to step."""

    def __init__(self, episode: Episode, prediction: FloatArray | None, label: str) -> None:
        self.episode = episode
        self.paths = [
            _Path("expert", PATH_RGB["expert"], np.asarray(episode.trajectory), episode.certificate)
        ]
        if prediction is not None:
            poses = _poses(prediction, episode, label)
            self.paths.append(_Path(label, PATH_RGB["prediction"], poses, episode.certify(poses)))
        self.legend = _legend(self.paths, "expert")
        title = f"{episode.episode_id}: {episode.formula}"
        self.layout = _layout(episode, title, len(self.legend))
        self.frame = _MapFrame(episode, MAP_SIZE)
        self.base = _map_base(episode, self.frame)
        self._decoded: dict[tuple[str, int], PILImage.Image] = {}
        self.details = (
            f"split {episode.split}, subset {episode.subset}, template {episode.template_id}; "
            f"layout {episode.layout_id} (family {episode.layout_family}); "
            f"T = {episode.horizon} steps of {episode.dt:g} s"
        )

    def draw(self, step: int | None) -> PILImage.Image:
        if step is not None and not 0 <= step <= self.episode.horizon:
            raise FigureError(f"step must be in 0..{self.episode.horizon}, got {step}")
        map_img = _draw_paths(self.base, self.episode, self.frame, self.paths, step)
        cameras = {}
        for name, (data, t) in _latest_images(self.episode, step or 0).items():
            if (name, t) not in self._decoded:
                self._decoded[name, t] = _decode(data)
            cameras[name] = (self._decoded[name, t], t)
        details = self.details if step is None else f"t = {step}; {self.details}"
        return _compose(self.episode, self.layout, map_img, cameras, self.legend, details)


def animation_frames(
    episode: Episode,
    prediction: FloatArray | None = None,
    *,
    prediction_label: str = "prediction",
) -> Iterator[PILImage.Image]:
    """One figure per step ``t = 0..T``, made as they are asked for (see
    :func:`episode_figure`)."""
    figure = _Figure(episode, prediction, prediction_label)
    for t in range(episode.horizon + 1):
        yield figure.draw(t)


def _gif_bytes(frames: Iterable[PILImage.Image]) -> bytes:
    """The frames as a looping GIF, all on the first frame's palette (so that what does not
    move stays the same pixels and compresses away); each frame is reduced to its palette as
    it comes, so that only the small indexed frames are held."""
    image_mod, _, _ = _pil()
    it = iter(frames)
    first = next(it)
    palette = first.quantize(colors=255, method=image_mod.Quantize.MEDIANCUT)
    indexed = [first.quantize(palette=palette, dither=image_mod.Dither.NONE)]
    indexed += [f.quantize(palette=palette, dither=image_mod.Dither.NONE) for f in it]
    buf = io.BytesIO()
    indexed[0].save(
        buf, format="GIF", save_all=True, append_images=indexed[1:], duration=FRAME_MS, loop=0
    )
    return buf.getvalue()


def render_episode(
    path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    predictions: str | os.PathLike[str] | None = None,
) -> Path:
    """Draw the episode file at ``path`` into ``out`` (``.png``, or ``.gif`` for every step).

    Args:
        path: The episode file.
        out: Where to write the picture (atomically).
        predictions: A predictions file (``smsp predict``) whose entry for the episode is drawn
            beside the expert.

    Returns:
        ``out``.

    Raises:
        FigureError: a bad ``out`` name, a missing episode file or bad predictions.
        CorruptEpisodeError: ``path`` is not a readable episode.
    """
    target = check_out(out)
    _pil()
    episode = _read(path)
    prediction, label = None, "prediction"
    if predictions is not None:
        prediction = load_prediction(predictions, episode)
        label = f"prediction ({Path(predictions).name})"
    if target.suffix.lower() == ".gif":
        data = _gif_bytes(animation_frames(episode, prediction, prediction_label=label))
    else:
        buf = io.BytesIO()
        episode_figure(episode, prediction, prediction_label=label).save(buf, format="PNG")
        data = buf.getvalue()
    write_atomic(target, data)
    return target


# -- command line --------------------------------------------------------------------------------


def add_render_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``datagen render``."""
    p = sub.add_parser(
        "render", help="draw an episode into one picture: map, paths, camera views (no display)"
    )
    p.add_argument("episode", help="episode .mcap file")
    p.add_argument(
        "--out", required=True, help="picture to write: .png, or .gif for an animation of the steps"
    )
    p.add_argument(
        "--predictions",
        default=None,
        metavar="FILE",
        help="also draw this episode's predicted path from a predictions file of smsp predict "
        "(.npz or .parquet)",
    )
    p.set_defaults(run=run_render)
    return p


def run_render(args: argparse.Namespace) -> int:
    """Draw an episode into a picture."""
    out = render_episode(args.episode, args.out, predictions=args.predictions)
    print(f"wrote {out}")
    return 0
