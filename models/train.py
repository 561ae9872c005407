"""Training of S-MSP and the baseline on a WarehouseSTL corpus.

:func:`train` builds the datasets (``train``, and ``val`` when the corpus has it), the model
and AdamW with the paper's three parameter groups, and runs :class:`Trainer`. A run folder
holds ``checkpoints/last.pt`` and ``best.pt`` (plain tensors and a JSON-able config, loaded
with ``torch.load(weights_only=True)``, written atomically), ``metrics.csv`` (one row per
logged step and per validation), ``config.json`` and, when the optional ``tensorboard``
package is installed, TensorBoard event files.

Reproducibility: parameters are initialised from the seed; shuffling uses a
``DistributedSampler`` seeded per epoch; scheduled sampling draws from an explicit
``torch.Generator``; dropout draws from the torch RNG inside a ``fork_rng`` scope seeded for
the run. All three states are checkpointed, so ``resume`` continues exactly where the run
stopped. Under ``torchrun`` (``WORLD_SIZE > 1``) the model is wrapped in DDP.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import sys
import time
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler
from tqdm.auto import tqdm

from loaders.collate import collate_episodes
from loaders.dataset import EpisodeDataset
from loaders.item_cache import DEFAULT_MAX_BYTES, CachedItems
from models.checkpoint import CHECKPOINT_FORMAT, load_checkpoint, save_checkpoint
from models.config import RunConfig, get_config, reads_images
from models.losses import LOSS_TERMS, LossOutput, composite_loss, schedule
from models.occupancy import occupancy_error
from models.predictors import PredictorError, RetrievalPredictor
from models.residual import attach_retrieved
from models.scoring import batch_certificates
from models.smsp import MODEL_NAMES, SMSP, batch_to, build_model
from models.zones import zone_error_m
from schemas.errors import WarehouseSTLError
from schemas.locks import folder_lock
from schemas.manifest import write_atomic

METRIC_FIELDS = (
    "step",
    "epoch",
    "split",
    "loss",
    "rec",
    "end",
    "obs",
    "feas",
    "stl",
    "moe",
    "zone",
    "zone_err_m",
    "occ",
    "occ_err",
    "balance",
    "entropy",
    "rho",
    "tf_prob",
    "warm",
    "lr",
    "samples_per_s",
    "success",
    "stl_ok",
    "collision_free",
    "feasible",
    "best",
)
#: Exact free-running rates (percent) in validation rows of metrics.csv.
SCORE_FIELDS = ("success", "stl_ok", "collision_free", "feasible")


class TrainingError(WarehouseSTLError, RuntimeError):
    """A run that cannot start or continue (bad data folder, mismatching checkpoint, ...)."""


# -- optimiser -----------------------------------------------------------------------------------


def parameter_groups(model: nn.Module, cfg: RunConfig) -> list[dict[str, Any]]:
    """AdamW groups: decayed weights; norms/biases/embeddings without decay; router keys at
    ``router_lr_mult × lr`` with a small decay."""
    no_decay_ids = set()
    for module in model.modules():
        if isinstance(module, (nn.Embedding, nn.LayerNorm, nn.GroupNorm)):
            no_decay_ids.update(id(p) for p in module.parameters(recurse=False))
    decay, no_decay, router = [], [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        leaf = name.rsplit(".", 1)[-1]
        if leaf == "expert_keys":
            router.append(p)
        elif id(p) in no_decay_ids or p.ndim <= 1 or leaf in ("latents", "cls"):
            no_decay.append(p)
        else:
            decay.append(p)
    t = cfg.train
    groups = [
        {"params": decay, "weight_decay": t.weight_decay, "lr": t.lr, "name": "decay"},
        {"params": no_decay, "weight_decay": 0.0, "lr": t.lr, "name": "no_decay"},
        {
            "params": router,
            "weight_decay": t.router_weight_decay,
            "lr": t.lr * t.router_lr_mult,
            "name": "router",
        },
    ]
    return [g for g in groups if g["params"]]


def make_optimizer(model: nn.Module, cfg: RunConfig) -> torch.optim.AdamW:
    """AdamW over :func:`parameter_groups` with the configured betas.

    The update runs on torch's multi-tensor (``foreach``) path on every device: on CPU torch
    would otherwise loop over the parameters in Python (the ``tiny`` models have about a
    hundred tensors); the updated weights are bit-for-bit the same.
    """
    return torch.optim.AdamW(parameter_groups(model, cfg), betas=cfg.train.betas, foreach=True)


class WarmupCosine:
    """Learning-rate factor: linear warm-up, then cosine decay to 10 % at ``total`` steps."""

    def __init__(self, warmup: int, total: int) -> None:
        self.warmup = int(warmup)
        self.total = max(int(total), 1)

    def __call__(self, step: int) -> float:
        if step < self.warmup:
            return (step + 1) / self.warmup
        span = max(self.total - self.warmup, 1)
        frac = min(1.0, (step - self.warmup) / span)
        return 0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * frac))


# -- data ----------------------------------------------------------------------------------------


class _SkipSampler(Sampler[int]):
    """The indices of ``base`` after the first ``skip`` (to resume inside an epoch)."""

    def __init__(self, base: Sampler[int], skip: int) -> None:
        self.base, self.skip = base, skip

    def __iter__(self) -> Iterator[int]:
        it = iter(self.base)
        for _ in range(self.skip):
            next(it, None)
        yield from it

    def __len__(self) -> int:
        return max(0, len(self.base) - self.skip)  # type: ignore[arg-type]


def open_split(
    root: str | os.PathLike[str], split: str, cfg: RunConfig, *, on_error: str = "raise"
) -> EpisodeDataset | None:
    """``loaders.EpisodeDataset`` of ``split`` at the model's image size, None when absent;
    without camera views for a model that reads none (:func:`reads_images`).

    Raises:
        loaders.dataset.CorpusError: the split holds no episodes, or the manifest does
            not list it.
    """
    if not (Path(root) / split).is_dir():
        return None
    return EpisodeDataset(
        root,
        split,
        image_size=cfg.model.image_size,
        on_error=on_error,
        images=reads_images(cfg.model),
    )


def check_readable(data: EpisodeDataset, split: str, skip: bool) -> int:
    """Check every episode of ``data`` before training (:meth:`EpisodeDataset.drop_unreadable`):
    with ``skip`` the unreadable ones are left out (a warning names each) and counted, else
    the first one is a :class:`TrainingError`.
    """
    total = len(data)
    dropped = data.drop_unreadable()
    if not dropped:
        return 0
    first = f"{dropped[0][0]}: {dropped[0][1]}"
    if not skip:
        raise TrainingError(
            f"{len(dropped)} of {total} {split} episode(s) cannot be read, first {first}; "
            "--skip-unreadable trains without them"
        )
    for path, reason in dropped:
        warnings.warn(f"skipping unreadable {split} episode {path}: {reason}", stacklevel=2)
    if not len(data):
        raise TrainingError(f"none of the {total} {split} episodes can be read, first {first}")
    return len(dropped)


# -- training ------------------------------------------------------------------------------------


@dataclass
class TrainResult:
    """Where a run ended."""

    run_dir: Path  # the run folder
    step: int  # optimiser steps done
    last_loss: float  # training loss of the last step
    best_metric: float  # the selection metric of best.pt (success in %, or loss)
    best_step: int  # the step best.pt was saved at (0: none yet)
    selected_on: str  # what best.pt was selected on, e.g. "val success"
    history: list[dict[str, float]]  # the logged training rows
    skipped: int = 0  # unreadable episodes left out (found before training or in this process)


def train_step(
    model: nn.Module,
    batch: Mapping[str, Any],
    optimizer: torch.optim.Optimizer,
    cfg: RunConfig,
    tf_prob: float,
    warm: float,
    generator: torch.Generator,
) -> LossOutput:
    """One optimiser step on a collated batch (already on the model's device)."""
    model.train()
    out = model(
        batch,
        teacher_forcing=tf_prob,
        generator=generator,
        detach_feedback=not cfg.train.rollout_gradients,
        sampling=cfg.train.scheduled_sampling,
    )
    core: SMSP = model.module if hasattr(model, "module") else model  # type: ignore[assignment]
    loss = composite_loss(
        out.trajectory,
        batch,
        out.routing,
        cfg.loss,
        core.cfg.num_buckets,
        warm=warm,
        candidates=out.candidates,
        zones=out.zones,
        occupancy=out.occupancy,
    )
    if not torch.isfinite(loss.total):
        raise TrainingError(f"non-finite loss {loss.total.item()} (terms {_floats(loss.terms)})")
    optimizer.zero_grad(set_to_none=True)
    loss.total.backward()
    if cfg.train.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
    optimizer.step()
    return loss


def _floats(terms: Mapping[str, Tensor]) -> dict[str, float]:
    return {k: float(v.detach()) for k, v in terms.items()}


def _distributed() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0"))


def _tensorboard(run_dir: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter  # tensorboard is in no extra
    except ImportError:
        return None
    return SummaryWriter(str(run_dir / "tensorboard"))


class Trainer:
    """Runs optimisation, logging, validation and checkpointing of one model."""

    def __init__(
        self,
        model_name: str,
        config: RunConfig,
        run_dir: str | os.PathLike[str],
        device: str | torch.device = "cpu",
        resume: bool = False,
        progress: bool = True,
        overwrite: bool = False,
    ) -> None:
        if model_name not in MODEL_NAMES:
            raise TrainingError(f"unknown model {model_name!r}; choose one of {MODEL_NAMES}")
        self.run_dir = Path(run_dir)
        self.ckpt_dir = self.run_dir / "checkpoints"
        self.rank, self.world, local = _distributed()
        self.device = torch.device(device)
        if self.world > 1:
            if not torch.distributed.is_initialized():
                torch.distributed.init_process_group(
                    "nccl" if self.device.type == "cuda" else "gloo"
                )
            if self.device.type == "cuda":
                self.device = torch.device("cuda", local)
                torch.cuda.set_device(self.device)
        state = None
        if resume:
            state = load_checkpoint(self.ckpt_dir / "last.pt", "cpu")
            if state["model_name"] != model_name:
                raise TrainingError(
                    f"checkpoint holds model {state['model_name']!r}, not {model_name!r}"
                )
            saved = RunConfig.from_dict(state["config"])
            ours = config.to_dict()
            mine = saved.to_dict()
            # Worker count may change between sessions; the run length may not, since every
            # schedule spans it.
            for key in ("num_workers",):
                mine["train"][key] = ours["train"][key]
            if mine != ours:
                diff = [
                    f"{sec}.{k}"
                    for sec in ("model", "loss", "train")
                    for k in ours[sec]
                    if ours[sec][k] != mine[sec][k]
                ]
                raise TrainingError(f"--resume with a different configuration: {diff}")
        self.cfg = config
        self.model_name = model_name
        self.progress = progress and self.rank == 0
        self.model: nn.Module = build_model(model_name, config.model, seed=config.train.seed)
        self.model.to(self.device)
        self.optimizer = make_optimizer(self.model, config)
        self.generator = torch.Generator().manual_seed(config.train.seed * 1000 + self.rank)
        self.step = 0
        self.best: list[float] = [math.inf, math.inf]  # lexicographic key, lower is better
        self.best_step = 0
        self.retrieval: RetrievalPredictor | None = None
        self.rng_state: dict[str, Any] | None = None
        self._state = state
        self.resume, self.overwrite = resume, overwrite

    # -- checkpoint state ---------------------------------------------------------------------

    def _core(self) -> SMSP:
        return self.model.module if hasattr(self.model, "module") else self.model  # type: ignore

    def _save(self, name: str, scheduler: Any) -> None:
        if self.rank != 0:
            return
        rng = {"sampling": self.generator.get_state(), "torch": torch.get_rng_state()}
        if torch.cuda.is_available() and self.device.type == "cuda":
            rng["cuda"] = torch.cuda.get_rng_state(self.device)
        save_checkpoint(
            self.ckpt_dir / name,
            {
                "format": CHECKPOINT_FORMAT,
                "model_name": self.model_name,
                "config": self.cfg.to_dict(),
                "step": self.step,
                "best": list(self.best),
                "best_step": self.best_step,
                "model": self._core().state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "rng": rng,
            },
        )

    # -- loops --------------------------------------------------------------------------------

    def fit(
        self, train_data: Dataset, val_data: Dataset | None = None, stop_at: int | None = None
    ) -> TrainResult:
        """Train until ``max_steps`` (or ``epochs``) and return where the run ended.

        Args:
            train_data: the training episodes.
            val_data: held-out episodes for checkpoint selection; without them best.pt is
                selected on free-running rollouts of training episodes.
            stop_at: stop after this many steps with ``last.pt`` saved, as an interrupted run
                would (``resume`` continues it); the schedules still span the whole run.
        """
        if self.rank != 0:
            return self._fit(train_data, val_data, stop_at)
        with folder_lock(self.run_dir, "smsp train"):
            self._check_run_folder()
            return self._fit(train_data, val_data, stop_at)

    def _check_run_folder(self) -> None:
        """Refuse a folder that holds another run unless ``resume`` or ``overwrite``; with
        ``overwrite``, remove that run's checkpoints and metrics first."""
        files = [self.ckpt_dir / "last.pt", self.ckpt_dir / "best.pt", self.run_dir / "metrics.csv"]
        found = [p for p in files if p.is_file() and p.stat().st_size > 0]
        if not found or self.resume:
            return
        if not self.overwrite:
            raise TrainingError(
                f"{self.run_dir} holds a run ({', '.join(p.name for p in found)}); pass "
                "--resume to continue it or --overwrite to start it over, or choose another --out"
            )
        for path in files:
            path.unlink(missing_ok=True)

    def _fit(
        self, train_data: Dataset, val_data: Dataset | None, stop_at: int | None
    ) -> TrainResult:
        t = self.cfg.train
        n = len(train_data)  # type: ignore[arg-type]
        per_step = t.batch_size * self.world
        steps_per_epoch = n // per_step
        if steps_per_epoch < 1:
            raise TrainingError(
                f"{n} training episodes are fewer than one batch of {per_step} episodes"
            )
        # Every schedule spans the run's steps, so a small corpus does not compress them.
        total = t.max_steps or t.epochs * steps_per_epoch
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, WarmupCosine(round(t.lr_warmup * total), total)
        )
        if self._state is not None:
            self._core().load_state_dict(self._state["model"])
            self.optimizer.load_state_dict(self._state["optimizer"])
            scheduler.load_state_dict(self._state["scheduler"])
            self.step = int(self._state["step"])
            self.best = [float(v) for v in self._state["best"]]
            self.best_step = int(self._state["best_step"])
            self.generator.set_state(self._state["rng"]["sampling"])
            self.rng_state = self._state["rng"]
        if self.world > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.model = DistributedDataParallel(self.model, device_ids=ids)
        self.retrieval = _retrieval_index(train_data, self.cfg)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self.rank == 0:
            config = {"model_name": self.model_name, **self.cfg.to_dict()}
            write_atomic(self.run_dir / "config.json", json.dumps(config, indent=2).encode())
        cuda = [self.device.index or 0] if self.device.type == "cuda" else []
        with torch.random.fork_rng(devices=cuda):
            torch.manual_seed(t.seed * 1000 + self.rank)
            if self.rng_state is not None:
                torch.set_rng_state(self.rng_state["torch"])
                if "cuda" in self.rng_state and self.device.type == "cuda":
                    torch.cuda.set_rng_state(self.rng_state["cuda"], self.device)
            end = total if stop_at is None else min(total, int(stop_at))
            return self._loop(train_data, val_data, scheduler, steps_per_epoch, total, end)

    def _with_retrieved(self, batch: dict[str, Any], leave_out: bool) -> dict[str, Any]:
        """The batch with its retrieved paths, for a retrieval-residual model."""
        if self.retrieval is None:
            return batch
        return attach_retrieved(batch, self.retrieval, leave_out)

    def _loader(self, data: Dataset, epoch: int, skip: int, shuffle: bool) -> DataLoader:
        t = self.cfg.train
        sampler: Sampler[int] = DistributedSampler(
            data, self.world, self.rank, shuffle=shuffle, seed=t.seed, drop_last=shuffle
        )
        sampler.set_epoch(epoch)  # type: ignore[attr-defined]
        if skip:
            sampler = _SkipSampler(sampler, skip * t.batch_size)
        return DataLoader(
            data,
            batch_size=t.batch_size,
            sampler=sampler,
            drop_last=shuffle,
            collate_fn=collate_episodes,
            num_workers=t.num_workers,
            pin_memory=self.device.type == "cuda",
            persistent_workers=False,
        )

    def _loop(
        self,
        train_data: Dataset,
        val_data: Dataset | None,
        scheduler: Any,
        steps_per_epoch: int,
        total: int,
        end: int,
    ) -> TrainResult:
        t = self.cfg.train
        metrics = _MetricsFile(self.run_dir / "metrics.csv") if self.rank == 0 else None
        writer = _tensorboard(self.run_dir) if self.rank == 0 else None
        history: list[dict[str, float]] = []
        bar = _progress(total, self.step, self.progress)
        val_every = t.val_every or max(1, total // 20)
        held_out = _has_episodes(val_data)
        # Parallel decoding feeds nothing back: every step is the rollout's own (ρ logged as 0).
        feeds_back = float(self.cfg.model.decoding != "parallel")
        last_loss = math.nan
        tic, seen = time.perf_counter(), 0
        try:
            while self.step < end:
                epoch = self.step // steps_per_epoch
                skip = self.step - epoch * steps_per_epoch
                for raw in self._loader(train_data, epoch, skip, shuffle=True):
                    if self.step >= end:
                        break
                    batch = self._with_retrieved(batch_to(raw, self.device), leave_out=True)
                    tf_prob, warm = schedule(self.step / total, t)
                    tf_prob *= feeds_back
                    loss = train_step(
                        self.model, batch, self.optimizer, self.cfg, tf_prob, warm, self.generator
                    )
                    scheduler.step()
                    self.step += 1
                    seen += batch["trajectory"].shape[0] * self.world
                    last_loss = float(loss.total.detach())
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(loss=f"{last_loss:.3f}")
                    if self.step % t.log_every == 0 or self.step == end:
                        rate = seen / max(time.perf_counter() - tic, 1e-9)
                        row = self._row("train", loss, tf_prob, warm, rate, steps_per_epoch)
                        history.append(row)
                        if metrics is not None:
                            metrics.write(row)
                        if writer is not None:
                            for key, value in row.items():
                                if key not in ("step", "split", "epoch"):
                                    writer.add_scalar(f"train/{key}", value, self.step)
                        tic, seen = time.perf_counter(), 0
                    if self.step % val_every == 0 or self.step == end:
                        scores, row = self._validate(
                            val_data if held_out else train_data,
                            "val" if held_out else "train_free",
                            writer,
                            steps_per_epoch,
                        )
                        key = self._selection_key(scores)
                        improved = key < self.best
                        row["best"] = int(improved)
                        if improved:
                            self.best, self.best_step = key, self.step
                            self._save("best.pt", scheduler)
                        if metrics is not None:
                            metrics.write(row)
                        self._save("last.pt", scheduler)
        finally:
            if bar is not None:
                bar.close()
            if writer is not None:
                writer.close()
        return TrainResult(
            self.run_dir,
            self.step,
            last_loss,
            self._best_value(),
            self.best_step,
            self._selected_on(val_data),
            history,
        )

    def _selection_key(self, scores: Mapping[str, float]) -> list[float]:
        if self.cfg.train.select_by == "success":
            return [-scores["success"], scores["loss"]]
        return [scores["loss"], -scores["success"]]

    def _best_value(self) -> float:
        first = self.best[0]
        return -first if self.cfg.train.select_by == "success" else first

    def _selected_on(self, val_data: Dataset | None) -> str:
        split = "val" if _has_episodes(val_data) else "train (free-running)"
        return f"{split} {self.cfg.train.select_by}"

    def _row(
        self,
        split: str,
        loss: LossOutput,
        tf_prob: float,
        warm: float,
        rate: float,
        steps_per_epoch: int,
    ) -> dict[str, Any]:
        terms = _floats(loss.terms)
        row: dict[str, Any] = {
            "step": self.step,
            "epoch": round(self.step / steps_per_epoch, 4),
            "split": split,
            "loss": float(loss.total.detach()),
            **{k: terms.get(k, 0.0) for k in LOSS_TERMS},
            "balance": terms.get("balance", 0.0),
            "entropy": terms.get("entropy", 0.0),
            "rho": float(loss.rho.detach().mean()),
            "tf_prob": tf_prob,
            "warm": warm,
            "lr": self.optimizer.param_groups[0]["lr"],
            "samples_per_s": rate,
        }
        return row

    def _validate(
        self, data: Dataset, split: str, writer: Any, steps_per_epoch: int
    ) -> tuple[dict[str, float], dict[str, Any]]:
        """Free-running scores (teacher forcing 0, full loss weights) on ``data``.

        Returns the mean loss terms and the exact success rates in percent (``success``,
        ``stl_ok``, ``collision_free``, ``feasible``), as ``smsp eval`` scores them, and the
        ``metrics.csv`` row of this validation.
        """
        core = self._core()
        core.eval()
        totals: dict[str, float] = {}
        count = 0
        tic = time.perf_counter()
        with torch.no_grad():
            for i, raw in enumerate(self._loader(data, 0, 0, shuffle=False)):
                if self.cfg.train.val_batches and i >= self.cfg.train.val_batches:
                    break
                batch = self._with_retrieved(batch_to(raw, self.device), split != "val")
                out = core.generate(batch)
                loss = composite_loss(
                    out.trajectory,
                    batch,
                    out.routing,
                    self.cfg.loss,
                    core.cfg.num_buckets,
                    zones=out.zones,
                    occupancy=out.occupancy,
                )
                b = batch["trajectory"].shape[0]
                extra = {}
                if out.zones is not None:
                    extra["zone_err_m"] = zone_error_m(out.zones, batch["regions"], batch["arena"])
                if out.occupancy is not None:
                    extra["occ_err"] = occupancy_error(out.occupancy, batch)
                for key, value in {
                    "loss": loss.total,
                    **loss.terms,
                    **extra,
                    "rho": loss.rho.mean(),
                }.items():
                    totals[key] = totals.get(key, 0.0) + float(value) * b
                for cert in batch_certificates(out.trajectory, batch):
                    for key in SCORE_FIELDS:
                        ok = cert.success if key == "success" else getattr(cert, key)
                        totals[key] = totals.get(key, 0.0) + 100.0 * float(ok)
                count += b
        core.train()
        if self.world > 1:  # every rank saw its own shard: sum over ranks so all agree on best
            keys = sorted(totals)
            packed = torch.tensor(
                [totals[k] for k in keys] + [float(count)],
                dtype=torch.float64,
                device=self.device if self.device.type == "cuda" else "cpu",
            )
            torch.distributed.all_reduce(packed)
            totals = dict(zip(keys, packed[:-1].tolist(), strict=True))
            count = int(packed[-1].item())
        if count == 0:
            raise TrainingError(f"validation on {split} saw no episode")
        mean = {k: v / count for k, v in totals.items()}
        row = {
            "step": self.step,
            "epoch": round(self.step / steps_per_epoch, 4),
            "split": split,
            **{k: mean.get(k, 0.0) for k in METRIC_FIELDS if k in mean},
            "tf_prob": 0.0,
            "warm": 1.0,
            "lr": self.optimizer.param_groups[0]["lr"],
            "samples_per_s": count / max(time.perf_counter() - tic, 1e-9),
        }
        if writer is not None:
            for key in ("loss", "stl", "obs", "rho", *SCORE_FIELDS):
                writer.add_scalar(f"{split}/{key}", mean.get(key, 0.0), self.step)
        return mean, row


def _retrieval_index(train_data: Dataset, cfg: RunConfig) -> RetrievalPredictor | None:
    """The retrieval index over the training split, for a retrieval-residual model."""
    if not cfg.model.retrieval_residual:
        return None
    base = getattr(train_data, "dataset", train_data)  # the EpisodeDataset under a cache
    root, split = getattr(base, "root", None), getattr(base, "split", None)
    if root is None or split is None:
        raise TrainingError("a retrieval-residual model trains on an EpisodeDataset split")
    try:
        return RetrievalPredictor(root, split)
    except PredictorError as exc:
        raise TrainingError(str(exc)) from None


def _has_episodes(data: Dataset | None) -> bool:
    return data is not None and len(data) > 0  # type: ignore[arg-type]


class _MetricsFile:
    """``metrics.csv`` appended row by row (flushed), header written once."""

    def __init__(self, path: Path) -> None:
        self.path = path
        new = not path.exists() or path.stat().st_size == 0
        self.fh = path.open("a", newline="")
        self.writer = csv.DictWriter(self.fh, fieldnames=METRIC_FIELDS, extrasaction="ignore")
        if new:
            self.writer.writeheader()
            self.fh.flush()

    def write(self, row: Mapping[str, Any]) -> None:
        self.writer.writerow({k: row.get(k, "") for k in METRIC_FIELDS})
        self.fh.flush()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.fh.close()


def _progress(total: int, initial: int, enabled: bool) -> Any:
    if not enabled:
        return None
    return tqdm(total=total, initial=initial, desc="train", unit="step", file=sys.stderr)


def train(
    data_dir: str | os.PathLike[str],
    model_name: str = "smsp",
    config: RunConfig | str = "tiny",
    run_dir: str | os.PathLike[str] | None = None,
    device: str = "cpu",
    resume: bool = False,
    progress: bool = True,
    skip_unreadable: bool = False,
    overwrite: bool = False,
    cache_items: bool = True,
    cache_bytes: int = DEFAULT_MAX_BYTES,
) -> TrainResult:
    """Train ``model_name`` on the corpus at ``data_dir`` (its ``train`` and ``val`` splits).

    Every episode's summary is checked first: an unreadable one (truncated, empty, foreign)
    is a :class:`TrainingError` before any step, or with ``skip_unreadable`` left out and
    counted in ``TrainResult.skipped``; so is damage found later, while training, in this
    process (``DataLoader`` workers warn about what they skip). The run folder is locked for
    the run; one that holds a run needs ``resume`` (continue it) or ``overwrite`` (start
    over).

    With ``cache_items`` each split's items stay in memory after their first read
    (:class:`loaders.item_cache.CachedItems`, at most ``cache_bytes`` per split and
    process), so later epochs and validations read no file; the items and so the run are the
    same as without. With ``DataLoader`` workers the main process reads the ``train`` cache
    full before the first step and each epoch's workers, forked from it, share it (``val``
    is then not cached: its workers last one validation).
    """
    cfg = get_config(config) if isinstance(config, str) else config
    root = Path(data_dir)
    if not root.is_dir():
        raise TrainingError(f"data folder {root} does not exist")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise TrainingError("--device cuda asked for, but torch sees no CUDA device")
    on_error = "skip" if skip_unreadable else "raise"
    train_data = open_split(root, "train", cfg, on_error=on_error)
    if train_data is None:
        raise TrainingError(f"{root} has no train split (expected {root / 'train'})")
    val_data = open_split(root, "val", cfg, on_error=on_error)
    skipped = check_readable(train_data, "train", skip_unreadable)
    if val_data is not None:
        skipped += check_readable(val_data, "val", skip_unreadable)
    out = Path(run_dir) if run_dir is not None else Path("runs") / f"{model_name}-{cfg.name}"
    trainer = Trainer(
        model_name, cfg, out, device=device, resume=resume, progress=progress, overwrite=overwrite
    )
    fit_train: Dataset = train_data
    fit_val: Dataset | None = val_data
    if cache_items:
        cached = CachedItems(train_data, cache_bytes)
        if cfg.train.num_workers > 0:  # the workers of each epoch start from this cache
            cached.fill()
        elif val_data is not None:  # validation reads the same first batches every time
            fit_val = CachedItems(val_data, cache_bytes)
        fit_train = cached
    result = trainer.fit(fit_train, fit_val)
    found = len(train_data.skipped) + (len(val_data.skipped) if val_data is not None else 0)
    result.skipped = skipped + found
    return result


__all__: Sequence[str] = (
    "TrainResult",
    "Trainer",
    "TrainingError",
    "WarmupCosine",
    "check_readable",
    "make_optimizer",
    "open_split",
    "parameter_groups",
    "reads_images",
    "train",
    "train_step",
)
