"""Training: overfitting a handful of episodes, checkpoints, exact resume, CLI errors."""

from __future__ import annotations

import csv
import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import torch
from test_model import make_batch, make_items, small_config

from models.checkpoint import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    load_checkpoint,
    load_model,
    save_checkpoint,
)
from models.cli import main
from models.config import RunConfig, TrainConfig
from models.curves import plot_learning_curves, validation_curve
from models.losses import composite_loss
from models.smsp import build_model
from models.train import Trainer, TrainingError, make_optimizer, train_step
from schemas.locks import FolderInUseError
from tests.helpers import small_disk
from tests.helpers.lock_holder import held

torch.set_num_threads(1)


def _rollout_loss(model, batch, cfg):
    model.eval()
    out = model.generate(batch)
    loss = composite_loss(out.trajectory, batch, out.routing, cfg.loss, 7)
    return loss.total.item(), loss.rho.mean().item()


@pytest.mark.parametrize("name", ["smsp", "baseline"])
def test_overfitting_four_episodes_lowers_loss_and_raises_robustness(name):
    # Free-running training (teacher forcing 0, where the schedule ends): 30 steps, ~8 s.
    cfg = RunConfig(model=small_config(), train=TrainConfig(lr=5e-3, grad_clip=1.0))
    model = build_model(name, cfg.model, seed=0)
    batch = make_batch(4, seed=7)
    opt = make_optimizer(model, cfg)
    gen = torch.Generator().manual_seed(0)
    loss0, rho0 = _rollout_loss(model, batch, cfg)
    for _ in range(30):
        train_step(model, batch, opt, cfg, tf_prob=0.0, warm=1.0, generator=gen)
    loss1, rho1 = _rollout_loss(model, batch, cfg)
    assert loss1 < 0.3 * loss0, (loss0, loss1)
    assert rho1 > rho0 + 1.0, (rho0, rho1)


def _config(**train) -> RunConfig:
    base = dict(
        batch_size=2,
        lr=1e-3,
        epochs=3,
        lr_warmup=0.2,
        tf_free_from=0.5,  # two-pass sampling after the first step, step by step from half-way
        loss_warmup=0.5,
        log_every=1,
        seed=3,
    )
    base.update(train)
    return RunConfig(name="test", model=small_config(), train=TrainConfig(**base))


def _params(model) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in model.state_dict().items()}


def test_trainer_checkpoints_and_resumes_exactly(tmp_path):
    items = make_items(6, seed=5)
    val = make_items(2, seed=6)
    straight = Trainer("smsp", _config(max_steps=5), tmp_path / "a", progress=False)
    res_a = straight.fit(items, val)
    assert res_a.step == 5

    first = Trainer("smsp", _config(max_steps=5), tmp_path / "b", progress=False)
    assert first.fit(items, val, stop_at=2).step == 2
    resumed = Trainer("smsp", _config(max_steps=5), tmp_path / "b", resume=True, progress=False)
    res_b = resumed.fit(items, val)
    assert res_b.step == 5
    a, b = _params(straight.model), _params(resumed.model)
    assert all(torch.equal(a[k], b[k]) for k in a)

    ckpt = load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")
    assert ckpt["step"] == 5 and ckpt["model_name"] == "smsp"
    assert RunConfig.from_dict(ckpt["config"]) == _config(max_steps=5)
    assert (tmp_path / "b" / "checkpoints" / "best.pt").is_file()
    model = load_model(tmp_path / "b" / "checkpoints" / "last.pt")
    assert all(torch.equal(model.state_dict()[k], a[k]) for k in a)

    with (tmp_path / "b" / "metrics.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    train_rows = [r for r in rows if r["split"] == "train"]
    assert [int(r["step"]) for r in train_rows] == [1, 2, 3, 4, 5]
    assert any(r["split"] == "val" for r in rows)
    assert float(train_rows[0]["tf_prob"]) == 1.0 and float(train_rows[-1]["tf_prob"]) < 1.0
    for key in ("loss", "rec", "stl", "obs", "feas", "moe", "lr", "samples_per_s", "rho"):
        assert all(r[key] != "" for r in train_rows), key


def _rows(path):
    with path.open() as fh:
        return list(csv.DictReader(fh))


def test_schedules_span_the_run_whatever_the_corpus_size(tmp_path):
    # 4 and 12 episodes give 2 and 6 steps an epoch: the schedules over 12 steps are the same.
    cfg = _config(max_steps=12, batch_size=2, epochs=1)
    logged = []
    for n in (4, 12):
        Trainer("baseline", cfg, tmp_path / str(n), progress=False).fit(make_items(n, seed=n))
        rows = [r for r in _rows(tmp_path / str(n) / "metrics.csv") if r["split"] == "train"]
        logged.append([(r["step"], r["tf_prob"], r["warm"], r["lr"]) for r in rows])
    assert logged[0] == logged[1]
    tf = [float(row[1]) for row in logged[0]]
    assert tf[0] == 1.0 and tf[5] > 0 and tf[6:] == [0.0] * 6  # free from 50 % of the run
    lr = [float(row[3]) for row in logged[0]]
    # Logged after the step: warm-up peaks at step 1 of 2, then the cosine falls to 10 %.
    assert lr[0] == max(lr) and lr == sorted(lr, reverse=True)
    assert lr[-1] == pytest.approx(0.1 * max(lr))


@pytest.mark.parametrize("with_val", [True, False])
def test_best_checkpoint_is_the_best_free_running_validation(tmp_path, with_val):
    cfg = _config(max_steps=6, val_every=2, val_batches=0)
    trainer = Trainer("smsp", cfg, tmp_path, progress=False)
    result = trainer.fit(make_items(4, seed=1), make_items(2, seed=2) if with_val else None)
    split = "val" if with_val else "train_free"
    rows = [r for r in _rows(tmp_path / "metrics.csv") if r["split"] == split]
    assert [int(r["step"]) for r in rows] == [2, 4, 6]
    for key in ("success", "stl_ok", "collision_free", "feasible"):
        assert all(0.0 <= float(r[key]) <= 100.0 for r in rows), key
    # Highest success first, then lowest free-running loss; the first such row wins ties.
    best = min(rows, key=lambda r: (-float(r["success"]), float(r["loss"]), int(r["step"])))
    ckpt = load_checkpoint(tmp_path / "checkpoints" / "best.pt")
    assert ckpt["step"] == result.best_step == int(best["step"])
    # metrics.csv marks every validation that replaced best.pt; the last mark is best.pt.
    marked = [int(r["step"]) for r in rows if r["best"] == "1"]
    assert marked[0] == 2 and marked[-1] == result.best_step
    assert all(r["best"] in ("0", "1") for r in rows)
    assert result.best_metric == pytest.approx(float(best["success"]))
    assert result.selected_on == ("val success" if with_val else "train (free-running) success")
    assert load_checkpoint(tmp_path / "checkpoints" / "last.pt")["step"] == 6
    curve = validation_curve(tmp_path)
    assert curve["success"] == [(int(r["step"]), float(r["success"])) for r in rows]
    png = plot_learning_curves({"run": tmp_path, "missing": tmp_path / "nope"}, tmp_path / "c.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_free_running_scores_are_the_exact_checks():
    from models.scoring import batch_certificates

    batch = make_batch(2, seed=3)
    expert = batch_certificates(batch["trajectory"], batch)
    assert all(c.stl_ok and c.robustness > 0 for c in expert)
    through = batch["trajectory"].clone()
    through[:, 40, :2] = torch.tensor([-4.0, 0.0])  # the centre of the second obstacle
    assert not any(c.collision_free or c.success for c in batch_certificates(through, batch))
    far = batch["trajectory"].clone()
    far[:, :, :2] += 100.0  # outside the arena and every region, with a 100 m first step
    assert not any(c.stl_ok or c.feasible for c in batch_certificates(far, batch))
    nan = torch.full_like(far, float("nan"))
    assert not any(c.success for c in batch_certificates(nan, batch))


def test_resume_refuses_a_different_configuration(tmp_path):
    items = make_items(4)
    Trainer("smsp", _config(max_steps=1), tmp_path, progress=False).fit(items)
    with pytest.raises(TrainingError, match="train.lr"):
        Trainer("smsp", _config(max_steps=2, lr=5e-4), tmp_path, resume=True)
    with pytest.raises(TrainingError, match="baseline"):
        Trainer("baseline", _config(max_steps=1), tmp_path, resume=True)
    with pytest.raises(TrainingError, match="train.max_steps"):  # the schedules span the run
        Trainer("smsp", _config(max_steps=2), tmp_path, resume=True)


def test_checkpoints_cannot_run_code(tmp_path):
    class Payload:
        def __reduce__(self):
            return (print, ("side effect",))

    path = tmp_path / "evil.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "payload": Payload()}, path)
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        load_checkpoint(path)
    save_checkpoint(tmp_path / "ok.pt", {"format": CHECKPOINT_FORMAT, "w": torch.ones(2)})
    assert list(tmp_path.glob(".*tmp*")) == []
    assert torch.equal(load_checkpoint(tmp_path / "ok.pt")["w"], torch.ones(2))


def _record_syncs(monkeypatch) -> list[tuple[str, str]]:
    """Record every fsync (of which file or folder) and rename, in order."""
    import os

    events: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):  # type: ignore[no-untyped-def]
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(src, dst):  # type: ignore[no-untyped-def]
        events.append(("replace", str(src)))
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    return events


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc to name the fds")
def test_checkpoints_and_manifests_are_synced_before_the_rename(tmp_path, monkeypatch):
    """Checkpoints were renamed into place without an fsync: a crash could leave a
    checkpoint of the right name and no content."""
    from schemas.manifest import Manifest, save_manifest

    events = _record_syncs(monkeypatch)
    save_checkpoint(tmp_path / "last.pt", {"format": CHECKPOINT_FORMAT, "w": torch.ones(2)})
    save_manifest(tmp_path, Manifest(generator_version="x", config={}))
    renames = [i for i, (kind, _) in enumerate(events) if kind == "replace"]
    assert len(renames) == 2
    for i in renames:
        src = events[i][1]
        assert ("fsync", src) in events[:i], f"{src} renamed before it was synced: {events}"
        assert ("fsync", str(tmp_path)) in events[i + 1 :], "the folder is synced after"


def test_cli_reports_bad_input_in_one_line(tmp_path, capsys):
    assert main(["train", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "does not exist" in err
    (tmp_path / "corpus").mkdir()
    assert main(["train", str(tmp_path / "corpus")]) == 2
    assert "no train split" in capsys.readouterr().err


@pytest.fixture(scope="module")
def real_corpus(tmp_path_factory) -> Path:
    """Four real train episodes (tiny rendering), built once for this module."""
    from datagen.build import TINY_CONTENT, BuildConfig, build

    root = tmp_path_factory.mktemp("real") / "corpus"
    tiny = TINY_CONTENT
    build(BuildConfig(out=root, splits=("train",), episodes=4, seed=3, progress=False, **tiny))
    return root


def test_a_truncated_training_episode_is_one_line_or_skipped(real_corpus, tmp_path, capsys):
    """One truncated training episode once stopped ``smsp train`` with a traceback, and
    there was no way to train without it."""
    root = tmp_path / "corpus"
    shutil.copytree(real_corpus, root)
    victim = root / "train" / "train_000002.mcap"
    victim.write_bytes(victim.read_bytes()[:20_000])
    argv = ["train", str(root), "--out", str(tmp_path / "run"), "--max-steps", "1"]
    argv += ["--batch-size", "1", "--quiet"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "train_000002.mcap" in err and "--skip-unreadable" in err
    assert not (tmp_path / "run" / "checkpoints").exists()
    with pytest.warns(UserWarning, match="train_000002.mcap"):
        assert main([*argv, "--skip-unreadable"]) == 0
    out = capsys.readouterr().out
    assert "skipped 1 unreadable episode(s)" in out
    assert load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")["step"] == 1


def test_too_few_episodes_for_a_batch(tmp_path):
    cfg = dataclasses.replace(_config(), train=TrainConfig(batch_size=8))
    with pytest.raises(TrainingError, match="fewer than one batch"):
        Trainer("baseline", cfg, tmp_path, progress=False).fit(make_items(3))


def test_torchrun_ddp_on_two_cpu_processes_agrees_on_validation(tmp_path):
    """Two gloo processes train one model: the same checkpoint, the same best validation."""
    import os
    import re
    import subprocess
    import sys

    from datagen.build import tiny_build_args

    corpus = tmp_path / "corpus"
    build = [
        sys.executable,
        "-m",
        "datagen.cli",
        "build",
        "--out",
        str(corpus),
        "--quiet",
        "--episodes",
        "4",
        *tiny_build_args(),
        "--workers",
        "1",
    ]
    for split in ("train", "val"):
        subprocess.run([*build, "--split", split], check=True, capture_output=True, timeout=300)
    run_dir = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node=2",
            "-m",
            "models.cli",
            "train",
            "--model",
            "smsp",
            str(corpus),
            "--out",
            str(run_dir),
            "--max-steps",
            "2",
            "--batch-size",
            "1",
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    best = re.findall(r"best\.pt from step (\d+) \(val success ([0-9.]+) %\)", proc.stdout)
    assert len(best) == 2 and best[0] == best[1], proc.stdout
    with (run_dir / "metrics.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["step"]) for r in rows if r["split"] == "train"][-1] == 2
    assert any(r["split"] == "val" for r in rows)
    assert load_checkpoint(run_dir / "checkpoints" / "last.pt")["step"] == 2


def test_a_folder_holding_a_run_needs_resume_or_overwrite(real_corpus, tmp_path, capsys):
    """Training without --resume into a finished run overwrote its checkpoints and appended
    to its metrics.csv (steps 40 → 1)."""
    run = tmp_path / "run"

    def argv(steps: int, *more: str) -> list[str]:
        base = ["train", str(real_corpus), "--out", str(run), "--max-steps"]
        return [*base, str(steps), "--batch-size", "1", "--quiet", *more]

    assert main(argv(2)) == 0
    capsys.readouterr()
    metrics = (run / "metrics.csv").read_bytes()
    best = (run / "checkpoints" / "best.pt").read_bytes()
    assert main(argv(1)) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "holds a run" in err and "--overwrite" in err, err
    assert (run / "metrics.csv").read_bytes() == metrics
    assert (run / "checkpoints" / "best.pt").read_bytes() == best
    assert main(argv(1, "--overwrite")) == 0
    steps = [int(r["step"]) for r in _rows(run / "metrics.csv") if r["split"] == "train"]
    assert steps == [1]
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 1


def test_a_second_trainer_into_one_folder_is_refused(tmp_path):
    items = make_items(4, seed=5)
    with held(tmp_path / "run", "smsp train") as pid:
        trainer = Trainer("smsp", _config(max_steps=1), tmp_path / "run", progress=False)
        with pytest.raises(FolderInUseError, match=rf"in use by PID {pid} \(smsp train\)"):
            trainer.fit(items)
    assert not (tmp_path / "run" / "metrics.csv").exists()


def test_a_bit_flipped_checkpoint_is_refused(tmp_path):
    """A flipped bit in best.pt loaded and evaluated silently."""
    path = tmp_path / "best.pt"
    save_checkpoint(path, {"format": CHECKPOINT_FORMAT, "w": torch.arange(64.0)})
    assert torch.equal(load_checkpoint(path)["w"], torch.arange(64.0))
    raw = bytearray(path.read_bytes())
    at = raw.find(torch.arange(64.0).numpy().tobytes()[8:16])  # inside the tensor's bytes
    assert at > 0
    raw[at] ^= 0x10
    path.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="damaged"):
        load_checkpoint(path)


_FULL_DISK_RUN = """
import json, sys, torch
sys.path.insert(0, {models!r})
from pathlib import Path
from test_model import make_items
from test_train import _config
from models.checkpoint import load_checkpoint
from models.train import Trainer
from schemas.cli import run_command
run = Path({mount!r}) / "run"
items = make_items(4, seed=5)
Trainer("smsp", _config(max_steps=4), run, progress=False).fit(items, stop_at=1)
with open(Path({mount!r}) / "filler", "wb") as fh:
    try:
        while True:
            fh.write(b"\\0" * (1 << 16)); fh.flush()
    except OSError:
        pass
resumed = Trainer("smsp", _config(max_steps=4), run, resume=True, progress=False)
code = run_command("smsp train", lambda _: resumed.fit(items), None)
print(json.dumps({{"code": code, "step": load_checkpoint(run / "checkpoints" / "last.pt")["step"],
                  "tmp": sorted(p.name for p in run.rglob("*.tmp"))}}))
"""


def test_a_full_disk_is_one_line_and_keeps_the_last_good_checkpoint(tmp_path):
    """On a full disk, torch's 'unexpected pos' traceback ended the run with no last.pt."""
    small_disk.require()
    here = Path(__file__).resolve().parent
    script = _FULL_DISK_RUN.format(models=str(here), mount=str(tmp_path / "disk"))
    result = small_disk.run(tmp_path / "disk", "24m", script)
    assert result.returncode == 0, result.stderr[-2000:]
    outcome = json.loads(result.stdout.strip().splitlines()[-1])
    assert outcome == {"code": 2, "step": 1, "tmp": []}, result.stderr[-2000:]
    err = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and "no space left" in err[0] and "Traceback" not in result.stderr
