"""``smsp rollout``: a trained model's rollout on one episode, in Rerun.

One recording shows the episode (scene, cameras and their images, task) as ``datagen view``
does, and on top of it, on the ``t`` time line:

- the expert (``world/expert``), the model's free-running prediction (``world/prediction``)
  and, with TSP, the repaired trajectory (``world/repaired``), each a coloured path with a
  moving robot;
- the exact robustness of each temporal subformula for each of them (``robustness/expert``,
  ``robustness/prediction``, ``robustness/repaired``) and their zone distances
  (``predicates/<trajectory>/<zone>``);
- the exact certificate and success of each trajectory as text (``rollout``);
- the MoE routing of every decoding step: the bucket ``moe/bucket`` and, for S-MSP, the gate
  weight of every expert of every MoE block, ``moe/layer<k>/expert<e>`` (``k`` the decoder
  layer, ``e`` the global expert index ``bucket·E' + slot``; 0 while it is not selected).

All Rerun logging of the episode itself goes through :mod:`schemas.rerun_logging`.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from loaders.collate import collate_episodes
from loaders.dataset import EpisodeDataset
from models.checkpoint import CheckpointError, load_model
from models.config import reads_images
from models.moe import FREE_BUCKET, RoutingInfo, batch_buckets
from models.predictors import PredictorError, RetrievalPredictor
from models.residual import attach_retrieved
from models.smsp import batch_to
from models.tsp import TspTask, repair
from schemas import stl
from schemas.certify import Certificate
from schemas.cli import add_connect_argument
from schemas.episode import CorruptEpisodeError, Episode, read_episode, read_metadata
from schemas.errors import WarehouseSTLError
from schemas.rerun_logging import (
    TIMELINE,
    camera_grid,
    check_viewer,
    log_cameras,
    log_robustness,
    log_scene,
    log_trajectory,
    open_viewer,
    rerun_module,
    scene_view,
    task_markdown,
)

FloatArray = NDArray[np.float64]

#: Path colours (RGB) of the three trajectories.
COLORS: dict[str, tuple[int, int, int]] = {
    "expert": (30, 90, 230),
    "prediction": (230, 60, 40),
    "repaired": (40, 180, 70),
}


#: What ``smsp rollout`` suggests when no viewer can open.
HEADLESS_HINT = (
    "; write a recording with --save FILE.rrd (then `rerun --serve-web FILE.rrd` shows it in "
    "a browser), or draw the episode with `datagen render EPISODE --out ep.png` (with "
    "--predictions FILE from `smsp predict`)"
)


class RolloutError(WarehouseSTLError, ValueError):
    """A rollout that cannot run: missing or unreadable checkpoint or episode, bad input."""


@dataclass(frozen=True)
class RolloutResult:
    """What :func:`rollout` made: the saved recording and the exact certificates."""

    path: Path | None  # the .rrd written, None when the recording went to a viewer
    episode_id: str
    certificates: dict[str, Certificate]  # by trajectory: expert, prediction (, repaired)

    def summary(self) -> str:
        """The prediction's (and the repair's) robustness, success and collisions in one line,
        e.g. ``val_000003: rho=+0.120 success=yes collision-free=yes (strict); with TSP: ...``.
        """

        def line(c: Certificate) -> str:
            yes = {True: "yes", False: "no"}
            return (
                f"rho={c.robustness:+.3f} success={yes[c.success]} "
                f"collision-free={yes[c.collision_free]}"
            )

        text = f"{self.episode_id}: {line(self.certificates['prediction'])} (strict)"
        if "repaired" in self.certificates:
            text += f"; with TSP: {line(self.certificates['repaired'])}"
        return text + f"; expert rho={self.certificates['expert'].robustness:+.3f}"


def _one_line(exc: BaseException) -> str:
    """The first line of an exception's message (some torch errors run over many lines)."""
    lines = [line for line in str(exc).splitlines() if line.strip()]
    return lines[0] if lines else type(exc).__name__


@dataclass(frozen=True)
class StepRouting:
    """The MoE routing of one decoded trajectory, per step ``t = 1..T``."""

    buckets: NDArray[np.int64]  # [T] routing bucket o_t of each step (0 = free)
    gates: dict[int, FloatArray]  # decoder layer → [T, B·E'] applied gate weight per expert
    num_bands: int  # K: buckets 1..K are the bands of F, K+1..2K those of G
    experts_per_bucket: int  # E'

    def __post_init__(self) -> None:
        buckets = np.asarray(self.buckets)
        if buckets.ndim != 1 or len(buckets) < 1 or not np.issubdtype(buckets.dtype, np.integer):
            raise ValueError(f"buckets must be a non-empty integer vector, got {buckets.shape}")
        if self.num_bands < 1 or self.experts_per_bucket < 1:
            raise ValueError("num_bands and experts_per_bucket must be >= 1")
        n = (2 * self.num_bands + 1) * self.experts_per_bucket
        for layer, g in self.gates.items():
            if np.shape(g) != (len(buckets), n):
                raise ValueError(
                    f"gates of layer {layer} must have shape {(len(buckets), n)}, got {np.shape(g)}"
                )

    @property
    def num_buckets(self) -> int:
        """``2K + 1``, the free bucket included."""
        return 2 * self.num_bands + 1


def bucket_label(bucket: int, num_bands: int, short: bool = False) -> str:
    """What a bucket stands for: ``free``, ``F band k`` or ``G band k`` (``Fk``/``Gk`` short)."""
    if bucket == FREE_BUCKET:
        return "free"
    op, band = divmod(bucket - 1, num_bands)
    return f"{'FG'[op]}{'' if short else ' band '}{band}"


def step_routing(
    routing: Sequence[RoutingInfo],
    buckets: torch.Tensor | ArrayLike,
    num_bands: int,
    layers: Sequence[int] | None = None,
) -> StepRouting:
    """:class:`StepRouting` of sample 0 from a model output's routing records.

    ``routing`` holds one :class:`~models.moe.RoutingInfo` per MoE block (empty for the
    baseline), tokens flattened over ``(B, T)``; ``buckets`` ``[T]`` or ``[B, T]`` are the
    steps' buckets (the baseline has no routing records, but its steps still have buckets);
    ``layers`` names the decoder layer of each block (default ``0, 1, ...``).
    """
    b = torch.as_tensor(buckets).detach().cpu()
    b = b[0] if b.ndim == 2 else b
    horizon = int(b.shape[0])
    layers = list(range(len(routing))) if layers is None else list(layers)
    if len(layers) != len(routing):
        raise ValueError(f"{len(routing)} routing records but {len(layers)} layer numbers")
    experts = int(routing[0].probs.shape[-1]) if routing else 1
    gates: dict[int, FloatArray] = {}
    for layer, info in zip(layers, routing, strict=True):
        probs = info.probs.detach().cpu().to(torch.float64)[:horizon]
        selected = info.selected.detach().cpu()[:horizon]
        rows = info.buckets.detach().cpu()[:horizon]
        if probs.shape[0] != horizon:
            raise ValueError(f"layer {layer} routes {probs.shape[0]} steps, expected {horizon}")
        keep = torch.zeros_like(probs).scatter_(-1, selected, 1.0)
        dense = torch.zeros(horizon, (2 * num_bands + 1) * experts, dtype=torch.float64)
        cols = rows[:, None] * experts + torch.arange(experts)
        gates[layer] = dense.scatter_(-1, cols, probs * keep).numpy()
    return StepRouting(b.numpy().astype(np.int64), gates, num_bands, experts)


# -- logging -------------------------------------------------------------------------------------


def _poses(trajectory: ArrayLike, episode: Episode, what: str) -> FloatArray:
    """``[T+1, 3]`` poses from ``[T+1, 3]`` (pose 0 = start) or ``[T, 3]`` (t = 1..T)."""
    traj = np.asarray(trajectory, dtype=np.float64)
    horizon = episode.horizon
    if traj.shape == (horizon, 3):
        traj = np.vstack([np.asarray(episode.start_pose, dtype=np.float64), traj])
    if traj.shape != (horizon + 1, 3):
        raise RolloutError(
            f"{what} must have shape [{horizon + 1}, 3] or [{horizon}, 3], got {traj.shape}"
        )
    if not np.all(np.isfinite(traj)):
        raise RolloutError(f"{what} contains non-finite poses")
    return traj


def _certificate(traj: FloatArray, episode: Episode, formula: stl.Formula) -> Certificate:
    return episode.certify(traj, formula)


def _yes(flag: bool) -> str:
    return "yes" if flag else "**no**"


def certificate_markdown(
    certificates: dict[str, Certificate],
    repair: Any | None = None,
    routing: StepRouting | None = None,
) -> str:
    """The exact certificate and success of each trajectory as a markdown table."""
    names = list(certificates)
    cs = [certificates[n] for n in names]
    rows = [
        ("**success**", [_yes(c.success) for c in cs]),
        ("ρ exact", [f"{c.robustness:+.3f}" for c in cs]),
        ("STL ρ > 0", [_yes(c.stl_ok) for c in cs]),
        ("collision-free", [_yes(c.collision_free) for c in cs]),
        ("feasible", [_yes(c.feasible) for c in cs]),
        ("clearance m", [f"{c.min_clearance:+.3f}" for c in cs]),
        ("max step m", [f"{c.max_step:.3f}" for c in cs]),
        ("max turn rad", [f"{c.max_turn:.3f}" for c in cs]),
    ]
    lines = [
        "| | " + " | ".join(names) + " |",
        "| --- |" + " :-: |" * len(names),
    ]
    lines += [f"| {label} | " + " | ".join(values) + " |" for label, values in rows]
    if repair is not None:
        lines += [
            "",
            f"TSP: triggered {repair.triggered}×, {len(repair.repaired)} segment(s) replaced, "
            f"displacement mean {repair.mean_displacement:.3f} m, "
            f"max {repair.max_displacement:.3f} m",
        ]
    if routing is not None:
        labels = ", ".join(
            f"{b} {bucket_label(b, routing.num_bands)}" for b in range(routing.num_buckets)
        )
        lines += ["", f"MoE buckets: {labels}; {routing.experts_per_bucket} expert(s) each"]
    return "\n".join(lines)


def _log_routing(rr: Any, rec: Any, routing: StepRouting) -> None:
    rr.log("moe/bucket", rr.SeriesLines(names=["bucket"]), static=True, recording=rec)
    for t, bucket in enumerate(routing.buckets, start=1):
        rr.set_time(TIMELINE, sequence=t, recording=rec)
        rr.log("moe/bucket", rr.Scalars([float(bucket)]), recording=rec)
    e = routing.experts_per_bucket
    for layer, gates in routing.gates.items():
        for expert in range(gates.shape[1]):
            bucket, slot = divmod(expert, e)
            entity = f"moe/layer{layer}/expert{expert}"
            label = f"e{expert} {bucket_label(bucket, routing.num_bands, short=True)}.{slot}"
            rr.log(entity, rr.SeriesLines(names=[label]), static=True, recording=rec)
            for t, weight in enumerate(gates[:, expert], start=1):
                rr.set_time(TIMELINE, sequence=t, recording=rec)
                rr.log(entity, rr.Scalars([float(weight)]), recording=rec)


def rollout_blueprint(episode: Episode, routing: StepRouting, repaired: bool) -> Any:
    """Viewer layout: scene and texts left; cameras, robustness and routing right."""
    import rerun.blueprint as rrb  # rerun-sdk is the [viz] extra

    names = ["expert", "prediction"] + (["repaired"] if repaired else [])
    robustness = [
        rrb.TimeSeriesView(origin=f"robustness/{n}", name=f"robustness: {n}") for n in names
    ]
    moe = [rrb.TimeSeriesView(origin="moe/bucket", name="MoE bucket")]
    moe += [
        rrb.TimeSeriesView(origin=f"moe/layer{k}", name=f"gates, layer {k}") for k in routing.gates
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                scene_view(),
                rrb.Horizontal(
                    rrb.TextDocumentView(origin="rollout", name="certificates"),
                    rrb.TextDocumentView(origin="task", name="task"),
                    column_shares=[3, 2],
                ),
                row_shares=[3, 2],
            ),
            rrb.Vertical(
                camera_grid(episode),
                rrb.Horizontal(*robustness, name="robustness of subformulas"),
                rrb.Tabs(
                    rrb.Horizontal(*moe, name="MoE routing"),
                    rrb.TimeSeriesView(origin="predicates", name="zone signed distance"),
                ),
                row_shares=[3, 2, 2],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def log_rollout(
    episode: Episode,
    prediction: ArrayLike,
    routing: StepRouting,
    rec: Any,
    repaired: Any | None = None,
) -> dict[str, Certificate]:
    """Log an episode with a predicted (and optionally repaired) trajectory into ``rec``.

    ``prediction`` and ``repaired`` are poses ``[T+1, 3]`` (pose 0 = start) or ``[T, 3]``;
    ``repaired`` may also be a :class:`models.tsp.TspResult`, whose statistics then go into
    the text. Returns the exact certificate of each trajectory by name.
    """
    if not isinstance(episode, Episode):
        raise RolloutError(f"episode must be a schemas.episode.Episode, got {type(episode)}")
    if not isinstance(routing, StepRouting):
        raise RolloutError(f"routing must be a StepRouting, got {type(routing).__name__}")
    if len(routing.buckets) != episode.horizon:
        raise RolloutError(
            f"routing covers {len(routing.buckets)} steps, the episode has {episode.horizon}"
        )
    repair_stats = repaired if hasattr(repaired, "trajectory") else None
    trajectories = {
        "expert": _poses(episode.trajectory, episode, "the expert trajectory"),
        "prediction": _poses(prediction, episode, "the prediction"),
    }
    if repaired is not None:
        raw = repair_stats.trajectory if repair_stats is not None else repaired
        trajectories["repaired"] = _poses(raw, episode, "the repaired trajectory")
    formula = stl.parse(episode.formula, horizon=episode.horizon, regions=None)
    certificates = {
        name: episode.certificate if name == "expert" else _certificate(traj, episode, formula)
        for name, traj in trajectories.items()
    }

    rr = rerun_module()
    rr.send_blueprint(
        rollout_blueprint(episode, routing, "repaired" in trajectories), recording=rec
    )
    log_scene(rr, rec, episode.arena, episode.obstacles, episode.regions)
    log_cameras(rr, rec, episode)
    rr.log(
        "task",
        rr.TextDocument(task_markdown(episode), media_type=rr.MediaType.MARKDOWN),
        static=True,
        recording=rec,
    )
    rr.log(
        "rollout",
        rr.TextDocument(
            certificate_markdown(certificates, repair_stats, routing),
            media_type=rr.MediaType.MARKDOWN,
        ),
        static=True,
        recording=rec,
    )
    for name, traj in trajectories.items():
        log_trajectory(rr, rec, traj, f"world/{name}", COLORS[name])
        log_robustness(
            rr,
            rec,
            formula,
            traj,
            episode.regions,
            prefix=f"robustness/{name}",
            predicates_prefix=f"predicates/{name}",
        )
    _log_routing(rr, rec, routing)
    return certificates


# -- running a checkpoint ------------------------------------------------------------------------


def load_item(
    path: str | os.PathLike[str], image_size: tuple[int, int], *, images: bool = True
) -> dict[str, Any]:
    """The :class:`loaders.EpisodeDataset` item of one episode file, at ``image_size``
    (without camera views when ``images`` is False).

    The file need not sit in a corpus: it is opened as the only episode of a one-file split.
    """
    src = Path(path).resolve()
    split = read_metadata(src)["split"]
    with tempfile.TemporaryDirectory(prefix="smsp-rollout-") as tmp:
        folder = Path(tmp) / split
        folder.mkdir()
        link = folder / src.name
        try:
            link.symlink_to(src)
        except OSError:  # file systems without symlinks
            shutil.copyfile(src, link)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*manifest.*")
            dataset = EpisodeDataset(tmp, split, image_size=image_size, images=images)
        return dataset.load(0)


def rollout(
    checkpoint: str | os.PathLike[str],
    episode_path: str | os.PathLike[str],
    save: str | os.PathLike[str] | None = None,
    tsp: bool = False,
    device: str = "cpu",
    *,
    seed: int = 0,
    spawn: bool = True,
    connect: str | None = None,
) -> RolloutResult:
    """Roll a checkpoint out on one episode and show it in Rerun, or save it as ``.rrd``.

    With ``tsp`` the prediction is also repaired by TSP with a generator seeded by ``seed``.
    Without ``save`` the recording goes to a viewer (``spawn``): the viewer or relay at
    ``connect`` (a port or ``rerun+http://HOST:PORT/relay``), else a spawned one; that a
    viewer can open is checked before the model runs.

    Raises:
        RolloutError: missing or unreadable inputs.
        ViewerUnavailableError: without ``save``, no viewer can open (no display and no
            ``connect``, nothing listening at ``connect``, or the viewer did not start).
    """
    ckpt, ep_path = Path(checkpoint), Path(episode_path)
    if not ckpt.is_file():
        raise RolloutError(f"no checkpoint at {ckpt}")
    if not ep_path.is_file():
        raise RolloutError(f"no episode file at {ep_path}")
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise RolloutError(f"unknown device {device!r}") from None
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise RolloutError(f"seed must be a non-negative integer, got {seed!r}")
    try:
        rr = rerun_module()
    except RuntimeError as exc:  # the viz extra is not installed
        raise RolloutError(str(exc)) from None
    if save is None and spawn:  # fail before the model runs when no viewer can open
        check_viewer(connect, HEADLESS_HINT)
    try:
        episode = read_episode(ep_path)
    except CorruptEpisodeError as exc:
        raise RolloutError(_one_line(exc)) from None
    try:
        model = load_model(ckpt, dev)
    except CheckpointError as exc:
        raise RolloutError(_one_line(exc)) from None
    except Exception as exc:  # a state dict that does not fit its config, an unusable device
        raise RolloutError(f"cannot load model from {ckpt}: {_one_line(exc)}") from None
    if episode.horizon != model.cfg.horizon:
        raise RolloutError(
            f"{ep_path} has horizon {episode.horizon}, the model predicts {model.cfg.horizon} steps"
        )
    try:
        item = load_item(ep_path, tuple(model.cfg.image_size), images=reads_images(model.cfg))
    except (CorruptEpisodeError, ValueError) as exc:
        raise RolloutError(_one_line(exc)) from None
    batch = batch_to(collate_episodes([item]), dev)
    if model.cfg.retrieval_residual:
        root, split = Path(ep_path).resolve().parent.parent, Path(ep_path).resolve().parent.name
        try:
            index = RetrievalPredictor(root, "train")
        except PredictorError as exc:
            raise RolloutError(_one_line(exc)) from None
        batch = attach_retrieved(batch, index, leave_out=split == "train")
    out = model.generate(batch)
    buckets = batch_buckets(batch["stl_tokens"], model.cfg.horizon, model.cfg.num_bands)
    layers = [i for i, block in enumerate(model.decoder.blocks) if block.is_moe]
    routing = step_routing(out.routing, buckets, model.cfg.num_bands, layers)
    prediction = out.trajectory[0].detach().to("cpu", torch.float64).numpy()

    repaired = None
    if tsp:
        start = np.asarray(episode.start_pose, dtype=np.float64)
        try:
            repaired = repair(
                np.vstack([start, prediction]),
                TspTask.from_episode(episode),
                np.random.default_rng(seed),
            )
        except ValueError as exc:
            raise RolloutError(f"TSP repair of the prediction failed: {_one_line(exc)}") from None

    rec = rr.RecordingStream("warehouse_stl", recording_id=f"{episode.episode_id}-rollout")
    if save is None:
        if spawn:
            open_viewer(rec, connect=connect, hint=HEADLESS_HINT)
        certificates = log_rollout(episode, prediction, routing, rec, repaired)
        return RolloutResult(None, episode.episode_id, certificates)
    out_path = Path(save)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(f".{out_path.name}.tmp{os.getpid()}")
    try:
        rec.save(str(tmp))
        certificates = log_rollout(episode, prediction, routing, rec, repaired)
        rec.flush()
        rec.disconnect()
        os.replace(tmp, out_path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return RolloutResult(out_path, episode.episode_id, certificates)


# -- command line --------------------------------------------------------------------------------


def add_rollout_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``smsp rollout``."""
    p = subparsers.add_parser(
        "rollout", help="one episode's expert, prediction and TSP repair in Rerun"
    )
    p.add_argument("--checkpoint", required=True, help="model checkpoint (.pt)")
    p.add_argument("--episode", required=True, help="episode file (.mcap)")
    p.add_argument("--save", default=None, help="write an .rrd recording instead of a viewer")
    p.add_argument("--tsp", action="store_true", help="also show the TSP-repaired trajectory")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--seed", type=int, default=0, help="seed of the TSP repair")
    add_connect_argument(p)
    p.set_defaults(run=run_rollout)
    return p


def run_rollout(args: argparse.Namespace) -> int:
    """Show a model's rollout on one episode in Rerun (or save it); print its certificates."""
    result = rollout(
        args.checkpoint,
        args.episode,
        save=args.save,
        tsp=args.tsp,
        device=args.device,
        seed=args.seed,
        connect=args.connect,
    )
    print(result.summary())
    if result.path is not None:
        print(f"saved {result.path}")
    return 0


__all__ = [
    "COLORS",
    "HEADLESS_HINT",
    "RolloutError",
    "RolloutResult",
    "StepRouting",
    "add_rollout_parser",
    "bucket_label",
    "certificate_markdown",
    "load_item",
    "log_rollout",
    "rollout",
    "rollout_blueprint",
    "run_rollout",
    "step_routing",
]
