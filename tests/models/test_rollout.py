"""``smsp rollout`` on a real generated corpus: the .rrd it writes, read back and checked."""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from datagen.build import tiny_build_args
from loaders.collate import collate_episodes
from models.checkpoint import CHECKPOINT_FORMAT, load_model, save_checkpoint
from models.cli import main
from models.config import get_config
from models.moe import RoutingInfo, compute_buckets
from models.rollout import (
    RolloutError,
    StepRouting,
    bucket_label,
    load_item,
    log_rollout,
    rollout,
    step_routing,
)
from models.smsp import build_model
from schemas import stl
from schemas.episode import read_episode

rr = pytest.importorskip("rerun")
rerun_chunk = pytest.importorskip("rerun.chunk")

torch.set_num_threads(1)
RERUN = Path(sys.executable).with_name("rerun")


def _rerun_cli() -> str:
    if RERUN.is_file():
        return str(RERUN)
    found = shutil.which("rerun")
    if found is None:
        pytest.skip("the rerun command line is not installed")
    return found


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Five real val episodes: pybullet renders, OMPL plans, certified experts."""
    from datagen.cli import main as datagen

    root = tmp_path_factory.mktemp("corpus")
    args = ["build", "--episodes", "5", *tiny_build_args(episodes_per_layout=8)]
    rc = datagen([*args, "--split", "val", "--out", str(root), "--workers", "1", "--quiet"])
    assert rc == 0
    return root


@pytest.fixture(scope="module")
def episode_path(corpus: Path) -> Path:
    return sorted((corpus / "val").glob("*.mcap"))[0]


def _checkpoint(path: Path, name: str, still: bool = False) -> Path:
    cfg = get_config("tiny")
    model = build_model(name, cfg.model, seed=0)
    if still:  # zero output head: every predicted step is Δ = 0, the robot stays at the start
        torch.nn.init.zeros_(model.head.weight)
        torch.nn.init.zeros_(model.head.bias)
    state = {
        "format": CHECKPOINT_FORMAT,
        "model_name": name,
        "config": cfg.to_dict(),
        "model": model.state_dict(),
    }
    save_checkpoint(path, state)
    return path


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("ckpt")
    return {
        "smsp": _checkpoint(folder / "smsp.pt", "smsp"),
        "baseline": _checkpoint(folder / "baseline.pt", "baseline"),
        "still": _checkpoint(folder / "still.pt", "smsp", still=True),
    }


def _read_rrd(path: Path) -> dict[str, dict[str, Any]]:
    """Per entity: its static columns, and its temporal columns sorted by ``t``."""
    static: dict[str, dict[str, Any]] = defaultdict(dict)
    rows: dict[str, list[tuple[int, dict[str, Any]]]] = defaultdict(list)
    for chunk in rerun_chunk.RrdReader(path).stream():
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if n not in ("rerun.controls.RowId", "log_time")]
        cols = {n: batch.column(n).to_pylist() for n in names}
        entity = chunk.entity_path.lstrip("/")
        if chunk.is_static or "t" not in cols:
            static[entity].update({k: v[-1] for k, v in cols.items()})
            continue
        for i, t in enumerate(cols["t"]):
            rows[entity].append((t, {k: v[i] for k, v in cols.items() if k != "t"}))
    out: dict[str, dict[str, Any]] = {e: {"static": s} for e, s in static.items()}
    for entity, items in rows.items():
        items.sort(key=lambda r: r[0])
        entry = out.setdefault(entity, {"static": {}})
        entry["t"] = [t for t, _ in items]
        for key in items[0][1]:
            entry[key] = [r[key] for _, r in items]
    return out


def _scalars(data: dict[str, dict[str, Any]], entity: str) -> tuple[list[int], np.ndarray]:
    entry = data[entity]
    return entry["t"], np.array([v[0] for v in entry["Scalars:scalars"]])


def _temporal_parts(f: stl.Formula) -> list[stl.Formula]:
    if isinstance(f, stl.Temporal):
        return [f]
    if isinstance(f, stl.And | stl.Or):
        return [t for c in f.children for t in _temporal_parts(c)]
    return []


def _model_rollout(checkpoint: Path, path: Path) -> tuple[np.ndarray, Any, dict[str, Any]]:
    model = load_model(checkpoint)
    batch = collate_episodes([load_item(path, model.cfg.image_size)])
    out = model.generate(batch)
    return out.trajectory[0].double().numpy(), out, batch


# -- end to end ------------------------------------------------------------------------------


def test_rollout_with_tsp_writes_a_recording_that_rerun_verifies(
    checkpoints, episode_path, tmp_path
):
    result = rollout(checkpoints["still"], episode_path, save=tmp_path / "rollout.rrd", tsp=True)
    out = result.path
    assert out == tmp_path / "rollout.rrd"
    assert not result.certificates["prediction"].success  # standing still fails the task
    assert out.stat().st_size > 10_000
    assert not list(tmp_path.glob(".*tmp*")), "the temporary file must be replaced"

    cli = _rerun_cli()
    verify = subprocess.run([cli, "rrd", "verify", str(out)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    printed = subprocess.run([cli, "rrd", "print", str(out)], capture_output=True, text=True)
    assert printed.returncode == 0, printed.stderr
    listed = printed.stdout + printed.stderr
    for entity in (
        "/world/expert/path",
        "/world/prediction/path",
        "/world/prediction/robot",
        "/world/repaired/path",
        "/world/repaired/robot",
        "/world/cameras/cam0/image",
        "/world/zones/A",
        "/moe/bucket",
        "/moe/layer2/expert0",
        "/moe/layer3/expert13",
        "/robustness/expert/",
        "/robustness/prediction/",
        "/robustness/repaired/",
        "/predicates/repaired/A",
        "/rollout",
        "/task",
    ):
        assert entity in listed, entity

    data = _read_rrd(out)
    episode = read_episode(episode_path)
    start = np.asarray(episode.start_pose)
    # The zero-head model stands still; TSP moves it, and both are logged as the robot's poses.
    predicted = np.array([p[0] for p in data["world/prediction/robot"]["Transform3D:translation"]])
    np.testing.assert_allclose(predicted[:, :2], np.tile(start[:2], (81, 1)), atol=1e-5)
    repaired = np.array([p[0] for p in data["world/repaired/robot"]["Transform3D:translation"]])
    assert data["world/repaired/robot"]["t"] == list(range(81))
    assert np.abs(repaired[:, :2] - start[:2]).max() > 0.5
    text = data["rollout"]["static"]["TextDocument:text"][0]
    assert "| | expert | prediction | repaired |" in text
    assert "TSP: triggered" in text
    success_row = next(line for line in text.splitlines() if line.startswith("| **success**"))
    assert success_row.split("|")[2].strip() == "yes"  # the stored expert is certified
    assert success_row.split("|")[3].strip() == "**no**"  # standing still fails the task


def test_recorded_trajectory_routing_and_robustness_are_the_models(
    checkpoints, episode_path, tmp_path
):
    out = rollout(checkpoints["smsp"], episode_path, save=tmp_path / "smsp.rrd").path
    data = _read_rrd(out)
    assert not any(e.startswith("world/repaired") for e in data)
    episode = read_episode(episode_path)
    horizon = episode.horizon

    expected, model_out, batch = _model_rollout(checkpoints["smsp"], episode_path)
    robot = data["world/prediction/robot"]
    assert robot["t"] == list(range(horizon + 1))
    xy = np.array([p[0][:2] for p in robot["Transform3D:translation"]])
    np.testing.assert_allclose(xy[1:], expected[:, :2], atol=1e-5)
    yaw = np.array([a[0]["angle"] for a in robot["Transform3D:rotation_axis_angle"]])
    np.testing.assert_allclose(yaw[1:], expected[:, 2], atol=1e-5)

    t, buckets = _scalars(data, "moe/bucket")
    assert t == list(range(1, horizon + 1))
    cfg = get_config("tiny").model
    want = compute_buckets(batch["stl_tokens"][0], horizon, cfg.num_bands).numpy()
    np.testing.assert_array_equal(buckets, want)

    e = cfg.experts_per_bucket
    n = (2 * cfg.num_bands + 1) * e
    for layer, info in zip((2, 3), model_out.routing, strict=True):
        gates = np.stack([_scalars(data, f"moe/layer{layer}/expert{k}")[1] for k in range(n)], 1)
        assert gates.shape == (horizon, n)
        for step, bucket in enumerate(want):
            active = slice(bucket * e, (bucket + 1) * e)
            np.testing.assert_allclose(gates[step, active], info.probs[step].numpy(), atol=1e-6)
            assert np.count_nonzero(np.delete(gates[step], np.r_[active])) == 0
        np.testing.assert_allclose(gates.sum(1), 1.0, atol=1e-5)  # top_k = E': all of the bucket

    formula = stl.parse(episode.formula, horizon=horizon, regions=None)
    traj = np.vstack([np.asarray(episode.start_pose), expected])
    signals = stl.predicate_signals(traj, episode.regions)
    series = {
        data[e]["static"]["SeriesLines:names"][0]: _scalars(data, e)[1]
        for e in data
        if e.startswith("robustness/prediction/")
    }
    temporal = _temporal_parts(formula) or [formula]
    assert set(series) == {str(sub) for sub in temporal}
    for sub in temporal:
        exact = [stl.robustness(sub.child, signals, t=k) for k in range(horizon + 1)]
        np.testing.assert_allclose(series[str(sub)], exact, atol=1e-4)
    _, zone_a = _scalars(data, "predicates/prediction/A")
    np.testing.assert_allclose(zone_a, signals["A"], atol=1e-4)


def test_baseline_rollout_logs_buckets_but_no_gates(checkpoints, episode_path, tmp_path):
    out = rollout(checkpoints["baseline"], episode_path, save=tmp_path / "baseline.rrd").path
    data = _read_rrd(out)
    assert "moe/bucket" in data
    assert len(_scalars(data, "moe/bucket")[1]) == 80
    assert not any(e.startswith("moe/layer") for e in data)


# -- library pieces ----------------------------------------------------------------------------


def test_step_routing_puts_the_selected_gates_in_the_active_buckets_columns():
    probs = torch.tensor([[0.5, 0.3, 0.2], [0.15, 0.05, 0.8], [0.3, 0.6, 0.1]])
    buckets = torch.tensor([0, 2, 1])
    selected = probs.topk(2, dim=-1).indices
    routing = step_routing([RoutingInfo(probs, buckets, selected)], buckets, 1, layers=[5])
    assert routing.num_buckets == 3 and routing.experts_per_bucket == 3
    assert list(routing.gates) == [5]
    g = routing.gates[5]
    np.testing.assert_allclose(g[0], [0.5, 0.3, 0, 0, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(g[1], [0, 0, 0, 0, 0, 0, 0.15, 0, 0.8], atol=1e-7)
    np.testing.assert_allclose(g[2], [0, 0, 0, 0.3, 0.6, 0, 0, 0, 0], atol=1e-7)
    np.testing.assert_array_equal(routing.buckets, [0, 2, 1])
    empty = step_routing([], buckets[None], 1)
    assert empty.gates == {} and empty.buckets.tolist() == [0, 2, 1]


def test_bucket_labels_name_the_operator_band():
    assert [bucket_label(b, 3) for b in (0, 1, 3, 4, 6)] == [
        "free",
        "F band 0",
        "F band 2",
        "G band 0",
        "G band 2",
    ]
    assert bucket_label(5, 3, short=True) == "G1"


def test_step_routing_rejects_gates_of_the_wrong_shape():
    with pytest.raises(ValueError, match="gates of layer 2"):
        StepRouting(np.zeros(4, dtype=np.int64), {2: np.zeros((4, 5))}, 1, 2)
    with pytest.raises(ValueError, match="2 layer numbers"):
        step_routing([], torch.zeros(4, dtype=torch.long), 1, layers=[1, 2])


def test_log_rollout_rejects_trajectories_and_routing_that_do_not_fit(episode_path):
    episode = read_episode(episode_path, stream=False)
    routing = StepRouting(np.zeros(80, dtype=np.int64), {}, 3, 2)
    rec = rr.RecordingStream("warehouse_stl_test")
    good = np.tile(np.asarray(episode.start_pose), (81, 1))
    with pytest.raises(RolloutError, match=r"prediction must have shape \[81, 3\]"):
        log_rollout(episode, good[:50], routing, rec)
    with pytest.raises(RolloutError, match="non-finite"):
        log_rollout(episode, np.full((81, 3), np.nan), routing, rec)
    with pytest.raises(RolloutError, match="repaired trajectory must have shape"):
        log_rollout(episode, good, routing, rec, repaired=good[:, :2])
    short = StepRouting(np.zeros(40, dtype=np.int64), {}, 3, 2)
    with pytest.raises(RolloutError, match="routing covers 40 steps"):
        log_rollout(episode, good, short, rec)


def test_log_rollout_returns_exact_certificates(episode_path):
    episode = read_episode(episode_path, stream=False)
    routing = StepRouting(np.zeros(80, dtype=np.int64), {}, 3, 2)
    rec = rr.RecordingStream("warehouse_stl_test")
    rec.memory_recording()
    still = np.tile(np.asarray(episode.start_pose), (80, 1))  # [T, 3]: t = 1..T
    certs = log_rollout(episode, still, routing, rec, repaired=np.asarray(episode.trajectory))
    assert certs["expert"] == episode.certificate
    assert certs["prediction"].max_step == 0.0 and not certs["prediction"].success
    assert certs["repaired"].success
    assert certs["repaired"].robustness == pytest.approx(episode.certificate.robustness, abs=1e-9)


# -- command line ------------------------------------------------------------------------------


def _run(argv: list[str]) -> int:
    return main(["rollout", *argv])


def test_cli_saves_and_reports(checkpoints, episode_path, tmp_path, capsys):
    out = tmp_path / "cli.rrd"
    rc = _run(
        ["--checkpoint", str(checkpoints["still"]), "--episode", str(episode_path)]
        + ["--save", str(out), "--tsp"]
    )
    assert rc == 0
    assert out.stat().st_size > 0
    summary, saved = capsys.readouterr().out.strip().splitlines()
    assert saved == f"saved {out}"
    # Standing still at the start fails the task without touching anything; TSP repairs it.
    episode = read_episode(episode_path, stream=False)
    still = episode.certify(np.tile(np.asarray(episode.start_pose), (81, 1)))
    assert summary.startswith(
        f"{episode.episode_id}: rho={still.robustness:+.3f} success=no collision-free=yes "
        "(strict); with TSP: rho="
    ), summary
    assert f"expert rho={episode.certificate.robustness:+.3f}" in summary


def _without_display(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(name, raising=False)


def test_cli_without_a_display_fails_in_one_line_naming_save(
    checkpoints, episode_path, monkeypatch, capsys
):
    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is made on Linux")
    _without_display(monkeypatch)
    rc = _run(["--checkpoint", str(checkpoints["smsp"]), "--episode", str(episode_path)])
    assert rc == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.count("\n") == 1, captured.err
    assert captured.err.startswith("smsp rollout: error: cannot open the Rerun viewer: ")
    assert "--save FILE.rrd" in captured.err and "datagen render" in captured.err


def test_cli_connect_to_nothing_fails_in_one_line(checkpoints, episode_path, capsys):
    import socket

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rc = _run(
        ["--checkpoint", str(checkpoints["smsp"]), "--episode", str(episode_path)]
        + ["--connect", str(port)]
    )
    assert rc == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert f"no Rerun viewer or relay listens at rerun+http://127.0.0.1:{port}/relay" in err


@pytest.mark.parametrize("case", ["no-checkpoint", "bad-checkpoint", "no-episode", "bad-episode"])
def test_cli_bad_input_exits_2_with_one_line(case, checkpoints, episode_path, tmp_path, capsys):
    ckpt, ep = checkpoints["smsp"], episode_path
    if case == "no-checkpoint":
        ckpt = tmp_path / "missing.pt"
    elif case == "bad-checkpoint":
        ckpt = tmp_path / "garbage.pt"
        ckpt.write_bytes(b"not a checkpoint")
    elif case == "no-episode":
        ep = tmp_path / "missing.mcap"
    else:
        ep = tmp_path / "val" / "val_000000.mcap"
        ep.parent.mkdir()
        ep.write_bytes(b"\x89MCAP0\r\n truncated")
    out = tmp_path / "never.rrd"
    rc = _run(["--checkpoint", str(ckpt), "--episode", str(ep), "--save", str(out)])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("smsp rollout: error: ")
    assert err.count("\n") == 1, err
    assert not out.exists()


def test_rollout_rejects_an_unknown_device(checkpoints, episode_path, tmp_path):
    with pytest.raises(RolloutError, match="unknown device"):
        rollout(checkpoints["smsp"], episode_path, save=tmp_path / "x.rrd", device="warp-drive")
