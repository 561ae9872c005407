"""``datagen render``: a real episode drawn into one picture (PNG) or an animation (GIF)."""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import numpy as np
import pytest

from datagen.cli import main
from datagen.episode_figure import (
    GAP,
    MAP_SIZE,
    PATH_RGB,
    FigureError,
    episode_figure,
    load_prediction,
)
from schemas.episode import read_episode

Image = pytest.importorskip("PIL.Image")

EPISODE = "train/train_000001.mcap"


def _near(rgb: np.ndarray, color: tuple[int, int, int], tol: int = 40) -> np.ndarray:
    return np.abs(rgb.astype(int) - np.asarray(color)).max(axis=-1) <= tol


def _render(capsys, *args: str) -> tuple[int, str, str]:
    rc = main(["render", *args])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def test_render_draws_map_paths_and_camera_tiles(corpus: Path, tmp_path: Path, capsys) -> None:
    episode = read_episode(corpus / EPISODE)
    pred = np.asarray(episode.trajectory).copy()
    pred[1:, 0] += np.linspace(0.0, 2.0, episode.horizon)  # drift east, away from the expert
    predictions = tmp_path / "p.npz"
    np.savez(predictions, **{episode.episode_id: pred})
    out = tmp_path / "ep.png"
    rc, stdout, stderr = _render(
        capsys, str(corpus / EPISODE), "--out", str(out), "--predictions", str(predictions)
    )
    assert rc == 0, stderr
    assert stdout.strip() == f"wrote {out}"
    with Image.open(out) as im:
        assert im.format == "PNG"
        rgb = np.asarray(im.convert("RGB"))
    height, width, _ = rgb.shape
    assert width > MAP_SIZE + 2 * 300 and height > MAP_SIZE  # the map beside two tile columns
    assert rgb.std() > 20 and len(np.unique(rgb.reshape(-1, 3), axis=0)) > 1000  # not blank
    map_part = rgb[:, : MAP_SIZE + 20]
    assert _near(map_part, PATH_RGB["expert"], 30).sum() > 200  # the expert's path
    assert _near(map_part, PATH_RGB["prediction"], 30).sum() > 200  # the predicted path
    assert _near(map_part, (255, 235, 60), 20).sum() > 50  # the start pose
    # The tiles right of the map are the t = 0 views: what is not background has their colours.
    right = rgb[:, MAP_SIZE + 3 * GAP :].reshape(-1, 3)
    content = right[(right != 255).any(axis=-1)]
    views = np.concatenate(
        [
            np.asarray(Image.open(io.BytesIO(i.data)).convert("RGB")).reshape(-1, 3)
            for i in episode.images.values()
        ]
    )
    assert len(content) > 4 * 300 * 150
    assert np.abs(content.mean(axis=0) - views.mean(axis=0)).max() < 20


def test_render_gif_animates_every_step(corpus: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "ep.gif"
    rc, _, stderr = _render(capsys, str(corpus / EPISODE), "--out", str(out))
    assert rc == 0, stderr
    episode = read_episode(corpus / EPISODE, stream=False)
    with Image.open(out) as im:
        assert im.format == "GIF"
        assert im.n_frames == episode.horizon + 1
        im.seek(0)
        first = np.asarray(im.convert("RGB"))
        im.seek(episode.horizon)
        last = np.asarray(im.convert("RGB"))
    assert first.shape == last.shape
    assert (first != last).any(axis=-1).sum() > 100  # the robot moved, the views changed


def test_geometry_only_episode_gets_labelled_empty_tiles(corpus: Path) -> None:
    episode = read_episode(corpus / EPISODE, stream=False)
    bare = dataclasses.replace(episode, images={}, stream=[])
    figure = np.asarray(episode_figure(bare))
    assert figure.shape == np.asarray(episode_figure(episode)).shape
    assert _near(figure[:, MAP_SIZE + 40 :], (235, 235, 235), 3).sum() > 4 * 200 * 100


def test_prediction_files_are_checked(corpus: Path, tmp_path: Path) -> None:
    episode = read_episode(corpus / EPISODE, stream=False)
    other = tmp_path / "other.npz"
    np.savez(other, train_000099=np.zeros((81, 3)))
    with pytest.raises(FigureError, match="holds no prediction for train_000001"):
        load_prediction(other, episode)
    short = tmp_path / "short.npz"
    np.savez(short, **{episode.episode_id: np.zeros((10, 3))})
    with pytest.raises(FigureError, match=r"expected poses of shape \(81, 3\)"):
        load_prediction(short, episode)
    steps = tmp_path / "steps.npz"  # t = 1..T: the start pose is put in front
    np.savez(steps, **{episode.episode_id: np.asarray(episode.trajectory)[1:]})
    np.testing.assert_array_equal(load_prediction(steps, episode), episode.trajectory)


@pytest.mark.parametrize("case", ["missing", "not-an-episode", "bad-suffix", "bad-predictions"])
def test_bad_input_is_one_line(case: str, corpus: Path, tmp_path: Path, capsys) -> None:
    episode, out = str(corpus / EPISODE), tmp_path / "ep.png"
    extra: list[str] = []
    expected = {
        "missing": "no such episode file",
        "not-an-episode": "not-episode.mcap",
        "bad-suffix": "--out must end in .png or .gif",
        "bad-predictions": "not a readable .npz predictions file",
    }[case]
    if case == "missing":
        episode = str(tmp_path / "absent.mcap")
    elif case == "not-an-episode":
        bad = tmp_path / "not-episode.mcap"
        bad.write_text("hello\n")
        episode = str(bad)
    elif case == "bad-suffix":
        out = tmp_path / "ep.jpg"
    else:
        garbage = tmp_path / "p.npz"
        garbage.write_bytes(b"not a zip")
        extra = ["--predictions", str(garbage)]
    rc, stdout, stderr = _render(capsys, episode, "--out", str(out), *extra)
    assert rc == 2
    assert stdout == ""
    assert stderr.count("\n") == 1 and stderr.startswith("datagen render: error: "), stderr
    assert expected in stderr
    assert not out.exists()
