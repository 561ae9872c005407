"""The viewers' point clouds: where their points lie, their colours, their fields, and that
episode readers never need them."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from test_episode import HORIZON, make_episode

from schemas import clouds
from schemas.episode import (
    VIEWER_TOPICS,
    CorruptEpisodeError,
    Episode,
    read_episode,
    write_episode,
)
from schemas.geometry import polygon_signed_distance

TOL = 1e-5  # float32 coordinates


@pytest.fixture(scope="module")
def episode() -> Episode:
    return make_episode()


def _rgba8(color) -> tuple[int, ...]:
    return tuple(round(255 * c) for c in color)


def _colors(points: np.ndarray) -> np.ndarray:
    return np.column_stack([points[c] for c in ("red", "green", "blue", "alpha")])


def _xy(points: np.ndarray) -> np.ndarray:
    return np.column_stack([points["x"], points["y"]]).astype(np.float64)


def _area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def test_every_cloud_packs_xyz_and_rgba_in_float32_and_uint8(episode: Episode) -> None:
    made = [
        clouds.obstacles_cloud(episode.arena, episode.obstacles),
        clouds.zones_cloud(episode.regions),
        clouds.path_cloud(episode.trajectory),
        clouds.footprint_cloud(episode.robot_radius, 7_000_000_000),
    ]
    for cloud in made:
        names = [(f.name, f.offset, f.type) for f in cloud.fields]
        assert names[:7] == [
            ("x", 0, 7),
            ("y", 4, 7),
            ("z", 8, 7),
            ("red", 12, 1),
            ("green", 13, 1),
            ("blue", 14, 1),
            ("alpha", 15, 1),
        ]
        assert len(cloud.data) % cloud.point_stride == 0 and len(cloud.data) > 0
        q = cloud.pose.orientation
        assert (q.x, q.y, q.z, q.w) == (0.0, 0.0, 0.0, 1.0)
    assert [c.frame_id for c in made] == ["world", "world", "world", "base_link"]
    assert made[2].fields[7].name == "t" and made[2].point_stride == 20
    assert made[3].timestamp.seconds == 7


def test_zones_are_filled_in_their_colours_bordered_and_named(episode: Episode) -> None:
    points = clouds.unpack(clouds.zones_cloud(episode.regions))
    xy, rgba, z = _xy(points), _colors(points), points["z"]
    fill = np.isclose(z, clouds.ZONE_Z)
    border = np.isclose(z, clouds.ZONE_EDGE_Z)
    text = np.isclose(z, clouds.LABEL_Z)
    assert (fill | border | text).all()
    dist = np.stack([r.signed_distance(xy) for r in episode.regions])  # [regions, points]
    for i, region in enumerate(episode.regions):
        mine = fill & (dist[i] > -TOL)
        assert (rgba[mine] == _rgba8(region.color)).all()
        area = _area(region.as_polygon())
        # a grid of FILL_SPACING covers the region: about area / spacing² points
        assert mine.sum() == pytest.approx(area / clouds.FILL_SPACING**2, rel=0.1)
    assert (dist[:, fill].max(axis=0) > -TOL).all()  # no fill outside every zone
    outline = np.stack([polygon_signed_distance(xy, r.as_polygon()) for r in episode.regions])
    assert (np.abs(outline[:, border]).min(axis=0) < TOL).all()  # borders on an outline
    assert (dist[:, text].max(axis=0) > 0).all()  # names inside their zone
    assert (rgba[border | text] == _rgba8(clouds.ZONE_EDGE_COLOR)).all()
    for region in episode.regions:  # each name written once, on its own zone
        inside = text & (region.signed_distance(xy) > 0)
        expected = clouds.label(region.name, (0.0, 0.0), 1.0)
        assert inside.sum() == len(expected) > 0


def test_obstacles_have_filled_tops_edges_and_the_arena_walls(episode: Episode) -> None:
    points = clouds.unpack(clouds.obstacles_cloud(episode.arena, episode.obstacles))
    xy, rgba, z = _xy(points), _colors(points), points["z"].astype(np.float64)
    a = episode.arena
    walls = np.minimum.reduce(
        [np.abs(xy[:, 0] - a.x_min), np.abs(xy[:, 0] - a.x_max)]
        + [np.abs(xy[:, 1] - a.y_min), np.abs(xy[:, 1] - a.y_max)]
    )
    arena = (rgba == _rgba8(clouds.ARENA_COLOR)).all(axis=1)
    assert (walls[arena] < TOL).all() and (z[arena] <= clouds.ARENA_WALL_HEIGHT + TOL).all()
    for ob in episode.obstacles:
        color = clouds.KIND_COLORS[ob.kind]
        dist = ob.signed_distance(xy)
        top = (rgba == _rgba8(color)).all(axis=1)
        assert (np.abs(z[top] - ob.height) < TOL).all() and (dist[top] > 0).all()
        assert top.sum() == pytest.approx(_area(ob.polygon) / clouds.TOP_SPACING**2, rel=0.15)
        edge = (rgba == _rgba8(clouds._shade(color, clouds._EDGE_SHADE))).all(axis=1)
        assert (np.abs(dist[edge]) < TOL).all()
        assert (z[edge] > -TOL).all() and (z[edge] < ob.height + TOL).all()
        for vx, vy in ob.vertices:  # a vertical edge at every corner
            at = edge & (np.hypot(xy[:, 0] - vx, xy[:, 1] - vy) < TOL)
            assert len(np.unique(z[at])) >= ob.height / clouds.EDGE_SPACING


def test_path_marks_every_pose_and_joins_them_coloured_by_time(episode: Episode) -> None:
    points = clouds.unpack(clouds.path_cloud(episode.trajectory))
    xy, rgba, t = _xy(points), _colors(points), points["t"].astype(np.float64)
    centres = points[::13][: HORIZON + 1]
    assert np.allclose(_xy(centres), episode.trajectory[:, :2], atol=TOL)
    assert list(centres["t"]) == list(range(HORIZON + 1))
    assert (t >= 0).all() and (t <= HORIZON).all()
    assert (np.abs(points["z"] - clouds.PATH_Z) < TOL).all()
    assert tuple(rgba[0]) == _rgba8(clouds.PATH_STOPS[0])
    assert tuple(rgba[13 * HORIZON]) == _rgba8(clouds.PATH_STOPS[-1])
    # colour follows time: the blue channel falls from the first stop to the last
    assert np.corrcoef(t, rgba[:, 2].astype(float))[0, 1] < -0.9
    between = t != np.round(t)
    assert between.sum() > 0
    k = np.floor(t[between]).astype(int)
    s = (t[between] - k)[:, None]
    on_line = episode.trajectory[k, :2] * (1 - s) + episode.trajectory[k + 1, :2] * s
    assert (np.hypot(*(xy[between] - on_line).T) < max(clouds.PATH_LANES) + TOL).all()


def test_footprint_is_the_robot_disc_with_a_heading_along_x(episode: Episode) -> None:
    r = episode.robot_radius
    points = clouds.unpack(clouds.footprint_cloud(r, 0))
    xy, rgba = _xy(points), _colors(points)
    dist = np.hypot(xy[:, 0], xy[:, 1])
    body = (rgba == _rgba8(clouds.ROBOT_COLOR)).all(axis=1)
    assert body.sum() > 0 and (dist[body] < r).all()
    dark = ~body
    rim = dark & (np.abs(dist - r) < TOL)
    heading = dark & ~rim
    assert math.isclose(rim.sum() * clouds.EDGE_SPACING / 2, 2 * math.pi * r, rel_tol=0.1)
    assert (np.abs(xy[heading, 1]) < TOL).all() and xy[heading, 0].max() > r


def test_labels_use_five_by_seven_glyphs() -> None:
    for char, glyph in clouds._GLYPHS.items():
        rows = glyph.split("/")
        assert len(rows) == 7 and all(len(row) == 5 for row in rows), char
        assert set(glyph) <= {".", "#", "/"}
    lit = clouds._GLYPHS["A"].count("#")
    a = clouds.label("A", (2.0, 3.0), 0.7)
    assert len(a) == lit * clouds._LABEL_SUBPIXELS**2
    assert np.allclose(a.mean(axis=0), (2.0, 3.0), atol=0.1)
    assert np.ptp(a[:, 1]) == pytest.approx(0.7 * (1 - 1 / 7 / clouds._LABEL_SUBPIXELS), rel=1e-6)
    assert len(clouds.label("a?", (0.0, 0.0), 1.0)) == len(a)  # lower case; "?" a gap
    assert len(clouds.label("?", (0.0, 0.0), 1.0)) == 0


def test_episode_files_carry_the_clouds_and_readers_skip_them(
    tmp_path: Path, episode: Episode
) -> None:
    path = tmp_path / "ep.mcap"
    write_episode(path, episode)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = {
            ch.topic: m for _, ch, m in reader.iter_messages(topics=list(VIEWER_TOPICS[:3]))
        }
    assert summary is not None
    assert messages["/map/zones"].data == clouds.zones_cloud(episode.regions).SerializeToString(
        deterministic=True
    )
    assert read_episode(path, stream=False) == dataclasses.replace(episode, stream=[])
    # The static clouds have a chunk of their own, and the data section's CRC covers it:
    # damaging it fails every read, with or without the stream.
    ids = {c.id for c in summary.channels.values() if c.topic in VIEWER_TOPICS}
    (chunk,) = [c for c in summary.chunk_indexes if set(c.message_index_offsets) <= ids]
    data = bytearray(path.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    for stream in (False, True):
        with pytest.raises(CorruptEpisodeError, match="CRC"):
            read_episode(path, stream=stream)
