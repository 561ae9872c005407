"""The evaluator on real episode files written from hand-made layouts."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from models.cli import build_parser
from models.evaluate import (
    ALL,
    CRITERIA,
    RATES,
    RESULTS_FORMAT,
    EvalError,
    EvalResult,
    evaluate,
)
from models.predictors import (
    RELOCATE_STEP,
    RELOCATE_TURN,
    ExpertPredictor,
    ModelPredictor,
    PredictorError,
    RetrievalPredictor,
    RetrievalWeights,
    StandStillPredictor,
    formula_skeleton,
    make_predictor,
    relocate,
    split_episode_files,
)
from models.report import (
    TSP_LEGEND,
    load_results,
    markdown_table,
    plot_comparison,
    results_csv,
    results_markdown,
    split_label,
    write_results,
)
from models.stl_torch import smooth_max
from models.tsp import TspConfig
from schemas import stl
from schemas.certify import certify
from schemas.episode import Camera, EncodedImage, Episode, read_episode, write_episode
from schemas.geometry import Arena, Obstacle, ObstacleField, Region, wrap_angle
from schemas.locks import FolderInUseError
from schemas.manifest import MANIFEST_NAME, FileEntry, Manifest, save_manifest, sha256_file
from schemas.splits import EVAL_SPLITS
from tests.helpers.lock_holder import held

ARENA = Arena()
RACK = Obstacle.box("rack", (0.0, 0.0), (2.0, 1.0), 2.0)  # x in [-1, 1], y in [-0.5, 0.5]
REGIONS = [
    Region.circle("A", (-5.0, -5.0), 1.0),
    Region.rect("B", (5.0, 0.0), (2.0, 2.0)),  # x in [4, 6], y in [-1, 1]
    Region.circle("C", (-8.0, 8.0), 0.8, (0.0, 1.0, 0.0, 1.0)),
    Region.rect("D", (8.0, -8.0), (1.5, 1.0), (0.0, 1.0, 0.0, 1.0)),
]
FORMULAS = (
    "F[20,40](agent in B)",
    "G[30,60](agent in B)",
    "F[20,40](agent in B) and G[50,70](agent in B)",
    "F[20,40](agent in A) or G[30,60](agent in B)",
    "(F[20,40](agent in A) or G[30,60](agent in B)) and F[50,80](agent in B)",
)


def polyline(points: list[tuple[float, float]], steps: list[int], horizon: int = 80) -> np.ndarray:
    """Poses along straight legs (``steps[i]`` equal steps on leg ``i``), then a dwell; yaw 0."""
    xy = [points[0]]
    for (ax, ay), (bx, by), n in zip(points[:-1], points[1:], steps, strict=True):
        xy += [(ax + (bx - ax) * i / n, ay + (by - ay) * i / n) for i in range(1, n + 1)]
    xy += [xy[-1]] * (horizon + 1 - len(xy))
    arr = np.array(xy[: horizon + 1], dtype=np.float64)
    return np.concatenate([arr, np.zeros((len(arr), 1))], axis=1)


def _camera() -> Camera:
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
    pose[:3, 3] = (0.0, 0.0, 12.0)
    K = np.array([[20.0, 0.0, 16.0], [0.0, 20.0, 12.0], [0.0, 0.0, 1.0]])
    return Camera("cam0", 32, 24, K, pose)


def _png() -> EncodedImage:
    ok, buf = cv2.imencode(".png", np.full((24, 32, 3), 120, dtype=np.uint8))
    assert ok
    return EncodedImage(buf.tobytes(), "png")


def make_episode(split: str, index: int, formula: str, expert: np.ndarray) -> Episode:
    phi = stl.parse(formula)
    cert = certify(expert, phi, REGIONS, [RACK], ARENA, d_max=1.5, dpsi_max=0.6, robot_radius=0.3)
    assert cert.expert_ok(), (formula, cert)
    return Episode(
        episode_id=f"{split}_{index:06d}", split=split, subset=stl.classify_subset(phi),
        layout_family="id", layout_id=f"hand-{index}", template_id="t0", formula=str(phi),
        seed=index, generator_version="test", config_hash="0", horizon=80, dt=1.0,
        start_pose=tuple(expert[0]), d_max=1.5, dpsi_max=0.6, robot_radius=0.3, arena=ARENA,
        obstacles=[RACK], regions=REGIONS, cameras=[_camera()], images={"cam0": _png()},
        trajectory=expert, v=np.zeros(81), w=np.zeros(81), certificate=cert,
    )  # fmt: skip


def expert_to_b(start_x: float) -> np.ndarray:
    """From (start_x, 3) east along y = 3, then south into B, dwelling at its centre."""
    return polyline([(start_x, 3.0), (5.0, 3.0), (5.0, 0.0)], [math.ceil((5 - start_x) / 0.9), 4])


@pytest.fixture()
def corpus(tmp_path: Path) -> Path:
    """``test``: one episode per subset plus one that starts in B; ``ood1``: one per subset."""
    rng = np.random.default_rng(0)
    for split in ("test", "ood1"):
        (tmp_path / split).mkdir()
        for i, formula in enumerate(FORMULAS):
            ep = make_episode(split, i, formula, expert_to_b(float(rng.uniform(-8, -3))))
            write_episode(tmp_path / split / f"{ep.episode_id}.mcap", ep)
    still = np.tile([5.0, 0.0, 0.0], (81, 1))
    ep = make_episode("test", 5, "G[0,80](agent in B)", still)
    write_episode(tmp_path / "test" / f"{ep.episode_id}.mcap", ep)
    return tmp_path


class FixedPredictor:
    """Predicts the same hand-made trajectory for every episode."""

    checkpoint = ""

    def __init__(self, name: str, trajectory: np.ndarray) -> None:
        self.name = name
        self.trajectory = trajectory

    def predict(self, episodes, paths):
        return np.stack([self.trajectory] * len(episodes))


@pytest.fixture()
def one_episode(tmp_path: Path) -> Path:
    (tmp_path / "test").mkdir()
    expert = polyline([(-4.0, 3.0), (5.0, 3.0), (5.0, 0.0)], [10, 4])
    ep = make_episode("test", 0, "F[10,40](agent in B)", expert)
    write_episode(tmp_path / "test" / "test_000000.mcap", ep)
    return tmp_path


def _single(root: Path, traj: np.ndarray):
    result = evaluate(FixedPredictor("hand", traj), root, splits=["test"], progress=False)
    (score,) = result.scores
    return score.predicted


def test_passing_trajectory_succeeds(one_episode):
    s = _single(one_episode, polyline([(-4.0, 3.0), (5.0, 3.0), (5.0, 0.0)], [10, 4]))
    assert s.success and s.stl_ok and s.collision_free and s.feasible
    assert s.success_authors and s.collision_free_authors and s.feasible_authors
    assert s.robustness == pytest.approx(1.0)


def test_segment_clipping_a_rack_corner_fails_although_waypoints_are_clear(one_episode):
    # (0.55, 1.1) and (1.6, 0.3) are 0.6 m from the rack, the segment between them 0.20 m
    # from its corner (1, 0.5): less than the robot radius.
    traj = polyline([(-4.0, 3.0), (0.55, 1.1), (1.6, 0.3), (5.0, 0.3)], [4, 1, 3])
    assert ObstacleField([RACK]).clearance(traj[:, :2]).min() > 0.3
    s = _single(one_episode, traj)
    assert s.stl_ok and s.feasible
    assert not s.collision_free and not s.success
    # The authors' criteria test the waypoints only: a success for them.
    assert s.collision_free_authors and s.feasible_authors and s.success_authors


def test_cutting_through_a_rack_between_waypoints_is_a_success_only_for_the_authors(one_episode):
    # (1.35, 0.1) and (0.6, 0.85) are 0.35 m from the rack, more than the robot radius; the
    # 1.06 m step between them cuts through the rack's corner (1, 0.5).
    legs = [(-4.0, 3.0), (1.6, 3.0), (1.35, 0.1), (0.6, 0.85), (0.6, 1.5), (5.0, 1.5), (5.0, 0.0)]
    traj = polyline(legs, [6, 3, 1, 1, 5, 2])
    assert ObstacleField([RACK]).clearance(traj[:, :2]).min() > 0.3
    s = _single(one_episode, traj)
    assert s.stl_ok and s.feasible and not s.collision_free and not s.success
    assert s.collision_free_authors and s.success_authors


def test_five_cm_outside_the_zone_for_the_whole_window_fails(one_episode):
    # B spans x in [4, 6]; the robot sits at x = 6.05 for all of F[10,40].
    traj = polyline([(-4.0, 3.0), (6.05, 3.0), (6.05, 0.0)], [8, 3])
    s = _single(one_episode, traj)
    assert s.robustness == pytest.approx(-0.05, abs=1e-9)
    assert s.collision_free and s.feasible and not s.stl_ok and not s.success
    # The authors' surrogate (per-axis min, smooth max with k = 10) calls this a success.
    x, y = traj[10:41, 0], traj[10:41, 1]
    per_axis = np.minimum.reduce([x - 4.0, 6.0 - x, y + 1.0, 1.0 - y])
    theirs = float(smooth_max(torch.from_numpy(per_axis), k=10.0))
    assert theirs == pytest.approx(0.29, abs=0.01)


def test_step_beyond_d_max_fails(one_episode):
    traj = polyline([(-4.0, 3.0), (5.0, 3.0), (5.0, 0.0)], [5, 4])  # 1.8 m steps
    s = _single(one_episode, traj)
    assert s.stl_ok and s.collision_free and not s.feasible and not s.success
    assert s.collision_free_authors and not s.feasible_authors and not s.success_authors
    # 1.6 m steps: beyond d_max = 1.5 m, within the authors' 1.65 m.
    s = _single(one_episode, polyline([(-4.0, 3.0), (5.6, 3.0), (5.0, 0.0)], [6, 4]))
    assert not s.feasible and not s.success
    assert s.feasible_authors and s.success_authors


def test_the_authors_arena_is_half_a_metre_inside_the_walls(one_episode):
    # Up to y = 9.6: 0.4 m from the north wall clears the disc, not the ±9.5 m arena.
    traj = polyline([(-4.0, 3.0), (-4.0, 9.6), (5.0, 9.6), (5.0, 0.0)], [5, 7, 7])
    s = _single(one_episode, traj)
    assert s.success and not s.collision_free_authors and not s.success_authors


def test_expert_scores_100_and_stand_still_only_where_the_start_satisfies(corpus):
    expert = evaluate(ExpertPredictor(), corpus, splits=["test", "ood1"], progress=False)
    for split in ("test", "ood1"):
        for subset, value in expert.success[split].items():
            assert value == 100.0, (split, subset)
    still = evaluate(StandStillPredictor(), corpus, splits=["test", "ood1"], progress=False)
    winners = [s.episode_id for s in still.scores if s.predicted.success]
    assert winners == ["test_000005"]  # the episode that starts (and stays) in B
    assert still.success["ood1"][ALL] == 0.0
    assert still.success["test"][ALL] == pytest.approx(100.0 / 6)
    assert all(s.predicted.collision_free and s.predicted.feasible for s in still.scores)


def test_results_files_structure_and_plot(corpus, tmp_path):
    result = evaluate(
        StandStillPredictor(), corpus, splits=["test", "ood1"], tsp=TspConfig(M=16),
        progress=False, limit=3,
    )  # fmt: skip
    paths = write_results(result, tmp_path / "out")
    data = json.loads(paths["json"].read_text())
    assert data == load_results(tmp_path / "out")
    assert data["predictor"] == "Stand-still" and data["checkpoint"] == ""
    assert data["splits"] == ["test", "ood1"]
    for split in ("test", "ood1"):
        assert set(data["success"][split]) == {*stl.SUBSETS, ALL}
        assert data["n"][split][ALL] == 3
        assert sum(data["n"][split][s] for s in stl.SUBSETS) == 3
        for subset in stl.SUBSETS:
            n, v = data["n"][split][subset], data["success"][split][subset]
            assert (v is None) == (n == 0)
    assert data["format"] == RESULTS_FORMAT == 2
    rates = ("stl_ok", "collision_free", "feasible")
    authors = ("success_authors", "collision_free_authors", "feasible_authors")
    assert set(RATES) == {"success", *rates, *authors}
    for key in (*rates, *authors, "mean_robustness"):
        assert set(data[key]) == {"test", "ood1"}
    for key in ("success", *RATES):  # the same shape for every rate
        for split in ("test", "ood1"):
            assert set(data[key][split]) == {*stl.SUBSETS, ALL}
            assert (data[key][split][ALL] is None) == (data["n"][split][ALL] == 0)
    assert data["criteria"]["success_authors"]["max_step"] == 1.65
    assert data["criteria"]["success_authors"]["max_turn"] == 0.75
    assert data["criteria"]["success_authors"]["arena_inset"] == 0.5
    tsp = data["tsp"]
    assert tsp["config"]["M"] == 16
    for key in (*RATES, "triggered", "repaired", "mean_displacement", "max_displacement"):
        assert set(tsp[key]["test"]) == {*stl.SUBSETS, ALL}
    assert tsp["triggered"]["test"][ALL] == 100.0  # standing still violates every formula
    assert len(data["episodes"]) == 6
    for ep in data["episodes"]:
        for which in ("predicted", "repaired"):
            assert set(ep[which]) == {*RATES, "robustness"}
    md = paths["md"].read_text()
    assert md.splitlines()[0].startswith("| Method | Criterion | single-F | single-G | only-AND")
    for row in ("| Stand-still | strict |", "| Stand-still | authors' |"):
        assert row in md
    for row in ("| Stand-still + TSP | strict |", "| Stand-still + TSP | authors' |"):
        assert row in md
    assert "OOD-1 (All)" in md and "Success (authors')" in md
    assert results_markdown(data) == md  # a results.json reads back as the same tables
    assert results_csv(data) == paths["csv"].read_text()
    rows = paths["csv"].read_text().splitlines()
    assert rows[0].startswith("method,split,subset,n,success,stl_ok,collision_free,feasible,")
    assert "success_authors,collision_free_authors,feasible_authors" in rows[0]
    assert len(rows) == 1 + 2 * 2 * 6
    png = plot_comparison([result, paths["json"]], tmp_path / "cmp.png")
    assert png.read_bytes().startswith(b"\x89PNG")
    assert cv2.imread(str(png)).shape[0] > 100
    assert markdown_table([result, data]).count("Stand-still + TSP") == 2 * len(CRITERIA)


def test_table_columns_follow_the_eval_splits(corpus):
    result = evaluate(ExpertPredictor(), corpus, splits=["test", "ood1"], progress=False)
    header = results_markdown(result).splitlines()[0]
    cells = [c.strip() for c in header.strip("|").split("|")]
    assert cells[:2] == ["Method", "Criterion"]
    assert cells[2:7] == list(stl.SUBSETS)
    assert cells[7:] == [split_label(s) for s in ("test", *(s for s in EVAL_SPLITS if s != "test"))]
    assert split_label("test") == "ID (seen layouts, novel Φ)"
    assert split_label("ood0") == "new ID layouts"
    assert split_label("ood2") == "OOD-2 (All)"


def test_old_results_files_are_refused_with_a_clear_error(tmp_path):
    old = tmp_path / "results.json"
    old.write_text(json.dumps({"format": 1, "predictor": "x", "success": {}}))
    with pytest.raises(EvalError, match="format-1 results.json.*re-run smsp eval"):
        load_results(tmp_path)
    old.write_text(json.dumps([1, 2]))
    with pytest.raises(EvalError, match="not a results.json"):
        load_results(old)


def test_tsp_never_lowers_success(corpus):
    result = evaluate(
        ExpertPredictor(), corpus, splits=["test"], tsp=TspConfig(M=16), progress=False
    )
    assert all(s.repaired.success and s.tsp_triggered == 0 for s in result.scores)
    assert all(s.repaired.success_authors for s in result.scores)
    md = results_markdown(result)  # what the TSP columns count is said under the table
    assert "| TSP triggered | TSP changed path |" in md and "TSP repaired" not in md
    assert md.rstrip().endswith(TSP_LEGEND) and "not a success" in TSP_LEGEND
    assert result.rate("success", repaired=True)["test"][ALL] == 100.0
    assert result.rate("success_authors", repaired=True)["test"][ALL] == 100.0


def test_bad_input_is_a_clear_error(corpus, tmp_path):
    with pytest.raises(EvalError, match="does not exist"):
        evaluate(ExpertPredictor(), tmp_path / "missing", progress=False)
    with pytest.raises(EvalError, match="no episode files"):
        evaluate(ExpertPredictor(), corpus, splits=["ood2"], progress=False)
    with pytest.raises(EvalError, match="unknown split"):
        evaluate(ExpertPredictor(), corpus, splits=["nope"], progress=False)
    with pytest.raises(EvalError, match="limit"):
        evaluate(ExpertPredictor(), corpus, splits=["test"], limit=0, progress=False)
    shifted = FixedPredictor("shifted", np.zeros((81, 3)))
    with pytest.raises(EvalError, match="not the start pose"):
        evaluate(shifted, corpus, splits=["test"], progress=False)
    short = FixedPredictor("short", np.zeros((40, 3)))
    with pytest.raises(EvalError, match="shape"):
        evaluate(short, corpus, splits=["test"], progress=False)
    with pytest.raises(PredictorError, match="no checkpoint"):
        ModelPredictor(tmp_path / "none.pt")
    with pytest.raises(PredictorError, match="needs --checkpoint"):
        make_predictor("model")
    with pytest.raises(EvalError, match="results file"):
        load_results(tmp_path / "none.json")


def test_cli_prints_table_and_writes_results(corpus, tmp_path, capsys):
    parser = build_parser()
    out = tmp_path / "cli"
    args = parser.parse_args(
        ["eval", str(corpus), "--predictor", "expert", "--split", "test,ood1",
         "--out", str(out), "--quiet"]
    )  # fmt: skip
    assert args.run(args) == 0
    printed = capsys.readouterr().out
    others = [s for s in EVAL_SPLITS if s != "test"]
    cells = ["100.00"] * 6 + ["100.00" if s == "ood1" else "—" for s in others]
    for criterion in ("strict", "authors'"):
        assert f"| Expert | {criterion} | " + " | ".join(cells) + " |" in printed
    assert (out / "results.json").is_file()
    bad = parser.parse_args(["eval", str(corpus), "--predictor", "expert", "--limit", "0"])
    with pytest.raises(EvalError, match="--limit"):
        bad.run(bad)


@pytest.mark.parametrize("kind", ["file", "file_parent", "results_folder"])
def test_cli_out_is_checked_before_the_evaluation(corpus, tmp_path, capsys, monkeypatch, kind):
    """``--out`` naming a file once ran the whole evaluation and then lost it on a
    FileExistsError traceback."""
    from models import cli

    out = tmp_path / "out"
    if kind == "file":
        out.write_text("not a folder")
    elif kind == "file_parent":
        (tmp_path / "f").write_text("")
        out = tmp_path / "f" / "out"
    else:
        (out / "results.json").mkdir(parents=True)
    ran = []
    monkeypatch.setattr("models.cli.evaluate", lambda *a, **k: ran.append(1))
    argv = ["eval", str(corpus), "--predictor", "expert", "--out", str(out)]
    assert cli.main([*argv, "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("smsp eval: error: --out") and "\n" not in err, err
    assert not ran, "nothing is evaluated before --out is known to be usable"


def test_eval_result_rejects_tsp_queries_without_tsp(corpus):
    result = evaluate(ExpertPredictor(), corpus, splits=["ood1"], progress=False)
    assert isinstance(result, EvalResult) and result.to_dict()["tsp"] is None
    with pytest.raises(EvalError, match="without TSP"):
        result.tsp_stats()


@pytest.mark.filterwarnings("ignore:.*no manifest.json")
def test_model_predictor_runs_a_real_checkpoint(one_episode, tmp_path):
    from models.checkpoint import CHECKPOINT_FORMAT, save_checkpoint
    from models.config import get_config
    from models.smsp import build_model

    cfg = get_config("tiny")
    state = {
        "format": CHECKPOINT_FORMAT,
        "model_name": "baseline",
        "config": cfg.to_dict(),
        "model": build_model("baseline", cfg.model).state_dict(),
    }
    save_checkpoint(tmp_path / "ck.pt", state)
    predictor = make_predictor("model", tmp_path / "ck.pt")
    assert predictor.name == "Baseline" and predictor.checkpoint == str(tmp_path / "ck.pt")
    result = evaluate(predictor, one_episode, splits=["test"], progress=False)
    (score,) = result.scores
    assert math.isfinite(score.predicted.robustness)
    assert result.to_dict()["checkpoint"] == str(tmp_path / "ck.pt")


# -- retrieval ---------------------------------------------------------------------------------

TRAIN_FORMULAS = (
    "F[10,50](agent in B)",  # same skeleton as FORMULAS[0] with regions
    "G[20,25](agent in B)",  # G(B): as FORMULAS[1]
    "F[2,30](agent in A) and G[40,60](agent in C)",  # F and G of two regions
    "G[0,80](agent in B)",
)


@pytest.fixture()
def with_train(corpus: Path) -> Path:
    """The ``corpus`` fixture plus a ``train`` split: experts to B from various starts."""
    (corpus / "train").mkdir()
    starts = (-6.0, -3.5, -7.5)
    for i, (formula, sx) in enumerate(zip(TRAIN_FORMULAS[:3], starts, strict=False)):
        expert = expert_to_b(sx)
        if i == 2:  # F(A) then G(C) would need another expert: a hand-made one to A and C
            expert = polyline([(-4.0, -2.0), (-5.0, -5.0), (-8.0, 8.0)], [4, 14])
        ep = make_episode("train", i, formula, expert)
        write_episode(corpus / "train" / f"{ep.episode_id}.mcap", ep)
    still = np.tile([5.0, 0.0, 0.0], (81, 1))
    ep = make_episode("train", 3, TRAIN_FORMULAS[3], still)
    write_episode(corpus / "train" / f"{ep.episode_id}.mcap", ep)
    return corpus


def test_formula_skeleton_drops_bounds_and_optionally_region_names():
    assert formula_skeleton("G[50,70](agent in C) and F[20,40](agent in B)") == (
        "F(agent in B) and G(agent in C)"
    )
    a = "(F[18,28](agent in C) or G[19,22](agent in B)) and F[14,28](agent in B)"
    b = "F[1,2](agent in D) and (G[3,4](agent in D) or F[5,6](agent in A))"  # a, renamed
    c = "(F[18,28](agent in C) or G[19,22](agent in B)) and F[14,28](agent in C)"
    assert formula_skeleton(a) == "(F(agent in C) or G(agent in B)) and F(agent in B)"
    assert formula_skeleton(a) != formula_skeleton(b)
    assert (
        formula_skeleton(a, regions=False)
        == formula_skeleton(b, regions=False)
        == ("(F(agent in R1) or G(agent in R2)) and F(agent in R2)")
    )
    assert formula_skeleton(a, regions=False) != formula_skeleton(c, regions=False)


def test_relocate_fades_the_start_offset_out_in_the_world_frame():
    traj = polyline([(-4.0, 3.0), (5.0, 3.0), (5.0, 0.0)], [10, 4])
    traj[:, 2] = np.linspace(-3.0, 3.0, 81)
    moved = relocate(traj, (-4.0, 1.0, -2.5))  # 2 m south: 8 steps of 0.25 m fade it out
    assert moved[0].tolist() == [-4.0, 1.0, -2.5]
    assert np.array_equal(moved[8:], traj[8:])
    added = np.diff(moved[:, :2] - traj[:, :2], axis=0)
    assert np.hypot(*added.T).max() == pytest.approx(RELOCATE_STEP)
    turned = relocate(traj, (-4.0, 3.0, -1.0))  # 2 rad left of −3: 20 steps of 0.1 rad
    assert np.array_equal(turned[20:], traj[20:]) and not np.array_equal(turned[19], traj[19])
    assert np.array_equal(turned[:, :2], traj[:, :2])
    added = np.diff(wrap_angle(turned[:, 2] - traj[:, 2]))
    assert np.abs(added).max() == pytest.approx(RELOCATE_TURN)
    assert np.array_equal(relocate(traj, tuple(traj[0])), traj)
    with pytest.raises(ValueError, match="shape"):
        relocate(np.zeros((81, 2)), (0.0, 0.0, 0.0))


def test_retrieval_of_a_train_episode_from_itself_returns_its_own_expert(with_train):
    predictor = make_predictor("retrieval", data_root=with_train)
    assert isinstance(predictor, RetrievalPredictor) and len(predictor) == 4
    assert predictor.checkpoint == str(with_train / "train")
    paths = sorted((with_train / "train").glob("*.mcap"))
    episodes = [read_episode(p, stream=False) for p in paths]
    preds = predictor.predict(episodes, paths)
    for ep, pred in zip(episodes, preds, strict=True):
        assert np.array_equal(pred, ep.trajectory), ep.episode_id
        got = predictor.retrieve(ep)
        assert (got.episode_id, got.skeleton, got.distance) == (ep.episode_id, "regions", 0.0)


def _test_episodes(root: Path) -> dict[str, Episode]:
    return {
        ep.formula: ep for ep in (read_episode(p) for p in sorted((root / "test").glob("*.mcap")))
    }


def _expected(query: Episode, train: list[Episode], penalty: float = 16.0) -> tuple[str, str]:
    """The documented retrieval cost, computed here independently (all zones coincide)."""
    best = None
    for ep in train:
        dx, dy = np.subtract(ep.start_pose[:2], query.start_pose[:2])
        dpsi = math.remainder(ep.start_pose[2] - query.start_pose[2], 2 * math.pi)
        level = 0
        if formula_skeleton(ep.formula) != formula_skeleton(query.formula):
            level = (
                1
                if formula_skeleton(ep.formula, False) == formula_skeleton(query.formula, False)
                else 2
            )
        cost = dx * dx + dy * dy + dpsi * dpsi + penalty * level
        if best is None or cost < best[0]:
            best = (cost, ep.episode_id, ("regions", "structure", "none")[level])
    assert best is not None
    return best[1], best[2]


def _started_at(ep: Episode, start: tuple[float, float, float]) -> Episode:
    """``ep`` asked from another start pose (its expert moved along, for consistency)."""
    return dataclasses.replace(ep, start_pose=start, trajectory=relocate(ep.trajectory, start))


def test_retrieval_prefers_the_same_skeleton_unless_another_is_much_nearer(with_train):
    predictor = RetrievalPredictor(with_train)
    train = [read_episode(p) for p in sorted((with_train / "train").glob("*.mcap"))]
    test = _test_episodes(with_train)
    renamed = dataclasses.replace(  # F(A) and G(C) of train_000002, regions renamed
        test[FORMULAS[2]], formula="F[20,40](agent in D) and G[50,70](agent in B)"
    )
    for query in [*test.values(), renamed]:
        got = predictor.retrieve(query)
        assert (got.episode_id, got.skeleton) == _expected(query, train), query.formula
    got = predictor.retrieve(test[FORMULAS[0]])  # F(B): only train_000000 has it
    assert (got.episode_id, got.skeleton) == ("train_000000", "regions")
    # F(B) from (-3.5, 3): train_000000 (F(B), 2.5 m away) beats train_000001 (G(B), 0 m
    # away, 2 × 16 m² of penalty); from B's centre, train_000003 (G(B), 0 m) beats it.
    f_b = test[FORMULAS[0]]
    near_1 = _started_at(f_b, (-3.5, 3.0, 0.0))
    assert predictor.retrieve(near_1).episode_id == "train_000000"
    in_b = _started_at(f_b, (5.0, 0.0, 0.0))
    got = predictor.retrieve(in_b)
    assert (got.episode_id, got.skeleton, got.distance) == ("train_000003", "none", 0.0)
    # With an infinite penalty the skeleton decides first.
    strict = RetrievalPredictor(with_train, weights=RetrievalWeights(skeleton=math.inf))
    assert strict.retrieve(in_b).episode_id == "train_000000"
    assert strict.retrieve(renamed).skeleton == "structure"
    for formula in FORMULAS[2:4]:  # no skeleton matches: the nearest of all
        assert strict.retrieve(test[formula]).episode_id == _expected(test[formula], train, 0.0)[0]


def test_retrieval_ranks_by_start_pose_and_zone_positions(with_train):
    predictor = RetrievalPredictor(with_train)
    query = _test_episodes(with_train)[FORMULAS[3]]
    # Move every zone of the query 3 m east: all train episodes are 3 m per zone away, the
    # zones named by the formula (A, B) at full weight, the other two at a quarter.
    moved = [
        dataclasses.replace(r, center=(r.center[0] + 3.0, r.center[1]))
        if r.shape.name != "POLYGON"
        else r
        for r in query.regions
    ]
    far = dataclasses.replace(query, regions=moved)
    near, shifted = predictor.retrieve(query), predictor.retrieve(far)
    assert shifted.episode_id == near.episode_id
    assert shifted.distance**2 == pytest.approx(near.distance**2 + 9.0 * (2 * 1.0 + 2 * 0.25))
    heavy = RetrievalPredictor(with_train, weights=RetrievalWeights(start_xy=0.0, start_yaw=0.0))
    assert heavy.retrieve(far).distance == pytest.approx(3.0 * math.sqrt(2.5))
    for bad in ({"start_yaw": -1.0}, {"formula_zone": math.inf}, {"skeleton": "big"}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            RetrievalWeights(**bad)


def test_evaluator_runs_the_retrieval_predictor_end_to_end(with_train, tmp_path, capsys):
    result = evaluate(
        make_predictor("retrieval", data_root=with_train), with_train, splits=["test", "train"],
        tsp=TspConfig(M=8), progress=False,
    )  # fmt: skip
    assert result.predictor == "Retrieval"
    train = [s for s in result.scores if s.split == "train"]
    assert all(s.predicted.success and s.predicted.success_authors for s in train)
    # test_000005 stays in B for G[0,80]: it retrieves train_000003, which stays too.
    (still,) = [s for s in result.scores if s.episode_id == "test_000005"]
    assert still.predicted.success
    args = build_parser().parse_args(
        ["eval", str(with_train), "--predictor", "retrieval", "--split", "test",
         "--out", str(tmp_path / "ret"), "--quiet"]
    )  # fmt: skip
    assert args.run(args) == 0
    assert "| Retrieval | strict |" in capsys.readouterr().out
    assert load_results(tmp_path / "ret")["checkpoint"] == str(with_train / "train")


def test_retrieval_needs_a_train_split(corpus):
    with pytest.raises(PredictorError, match="needs episode files"):
        make_predictor("retrieval", data_root=corpus)
    with pytest.raises(PredictorError, match="needs the corpus folder"):
        make_predictor("retrieval")


def test_eval_scores_the_manifests_episodes_not_a_glob(corpus, tmp_path_factory):
    """smsp eval scored every *.mcap of a split folder, unlisted copies and a linked folder
    included (n = 13 for 10 listed)."""
    listed = sorted((corpus / "test").glob("*.mcap"))[:4]
    entries = [
        FileEntry(f"test/{p.name}", p.stat().st_size, sha256_file(p), "test", "single-F")
        for p in listed
    ]
    save_manifest(corpus, Manifest(generator_version="x", config={}, files=entries))
    shutil.copy(listed[0], corpus / "test" / "test_000099.mcap")
    shutil.copy(listed[0], corpus / "test" / "test_000000 (copy).mcap")
    result = evaluate(ExpertPredictor(), corpus, splits=["test"], progress=False)
    assert sorted(s.episode_id for s in result.scores) == sorted(p.stem for p in listed)
    # Without a manifest: only episode names, and never through a linked split folder.
    (corpus / MANIFEST_NAME).unlink()
    elsewhere = tmp_path_factory.mktemp("elsewhere")
    shutil.move(corpus / "ood1", elsewhere / "ood1")
    (corpus / "ood1").symlink_to(elsewhere / "ood1")
    assert len(split_episode_files(corpus, "test")) == 7  # six, and test_000099
    assert split_episode_files(corpus, "ood1") == []


@pytest.mark.parametrize("depth", [100, 200_000])
def test_a_results_json_nested_deep_is_an_eval_error(tmp_path, depth):
    (tmp_path / "results.json").write_text('{"format": ' + "[" * depth + "]" * depth + "}")
    with pytest.raises(EvalError, match=f"nests too deeply .*nested {depth + 1} deep"):
        load_results(tmp_path)


def test_an_evaluation_is_refused_while_a_writer_holds_the_corpus(corpus):
    with held(corpus, "datagen export") as pid, pytest.raises(FolderInUseError, match=str(pid)):
        evaluate(ExpertPredictor(), corpus, splits=["test"], progress=False)
    with held(corpus, "datagen verify", shared=True):  # another reader: both read
        assert evaluate(ExpertPredictor(), corpus, splits=["test"], progress=False).scores
