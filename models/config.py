"""Typed configurations of S-MSP, its loss and its training: ``tiny`` (CPU) and ``paper``.

A :class:`RunConfig` bundles a :class:`ModelConfig`, a :class:`LossConfig` and a
:class:`TrainConfig`; :func:`get_config` returns a named preset, and ``to_dict``/``from_dict``
give the JSON-able form stored in checkpoints.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from schemas.errors import ConfigError

BACKBONES = ("cnn", "swin")
ENCODERS = ("images", "geometry")
TEXT_ENCODERS = ("char", "hf")
ALPHA_MODES = ("scalar", "channel")
HEADS = ("bounded", "free", "waypoints")
DECODINGS = ("autoregressive", "parallel")
OBS_REDUCTIONS = ("mean", "sum", "max")
POSITION_LOSSES = ("mse", "huber")
CANDIDATE_TERMS = ("all", "best")


def _positive(obj: object, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, bool) or not value > 0:
            raise ConfigError(f"{type(obj).__name__}.{name} must be positive, got {value!r}")


def _non_negative(obj: object, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, bool) or not value >= 0:
            raise ConfigError(f"{type(obj).__name__}.{name} must be >= 0, got {value!r}")


def _choice(obj: object, name: str, options: tuple[str, ...]) -> None:
    value = getattr(obj, name)
    if value not in options:
        raise ConfigError(f"{type(obj).__name__}.{name} must be one of {options}, got {value!r}")


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of S-MSP (paper §V) and of the dense baseline."""

    horizon: int = 80  # T, number of predicted poses
    image_size: tuple[int, int] = (96, 144)  # (H, W) every view is resized to
    max_views: int = 8  # size of the per-view embedding table
    d_model: int = 64  # d, width of every token
    num_heads: int = 4  # attention heads everywhere
    dropout: float = 0.0  # dropout in attention and FFNs
    encoder: str = "images"  # "images", or "geometry": obstacles and zones as tokens (diagnostic)
    backbone: str = "cnn"  # "cnn" (small CNN from scratch) or "swin" (timm Swin-B, local weights)
    backbone_weights: str = ""  # path of a local Swin-B state dict (backbone "swin" only)
    cnn_widths: tuple[int, int, int, int] = (16, 32, 48, 64)  # channels of the 4 CNN stages
    num_latents: int = 32  # N, learned latent queries of the image aggregation
    latent_layers: int = 2  # cross-attention aggregation layers
    text_encoder: str = "char"  # "char" (byte-level transformer from scratch) or "hf"
    text_model: str = ""  # local path / name of a Hugging Face encoder (text_encoder "hf")
    text_layers: int = 1  # transformer layers of the char-level text encoder
    max_text_len: int = 192  # formula text is cut to this many bytes
    text_tokens: int = 1  # m_text, text tokens appended to the memory
    struct_layers: int = 1  # transformer layers of the structural STL encoder
    max_depth: int = 8  # size of the AST-depth embedding table
    max_arity: int = 16  # size of the arity embedding table
    struct_in_memory: bool = True  # also append [CLS; S] to the decoder memory
    # add to step t's query the structural tokens of the temporal operators whose interval
    # holds t (what the formula asks at that time)
    step_conditioning: bool = False
    decoder_layers: int = 4  # causal decoder blocks
    ffn_dim: int = 128  # hidden width of dense and expert FFNs
    moe_layers: int = 2  # L_moe, last decoder layers whose FFN is the HKV-MoE (0 = dense)
    num_bands: int = 3  # K, time bands per temporal operator; buckets = 2·K + 1 (free)
    experts_per_bucket: int = 2  # E'
    top_k: int = 2  # experts chosen inside the active bucket
    router_dim: int = 32  # d_k of the hierarchical key-value router
    router_temperature: float = 1.0  # τ dividing the router logits
    alpha_mode: str = "scalar"  # MoE blend gate α: "scalar" or "channel"
    alpha_init: float = -4.0  # initial gate logit, sigmoid(-4) ≈ 0.018 (towards the dense path)
    # "bounded": |Δ| ≤ limits by tanh; "free": unbounded linear deltas; "waypoints" (parallel
    # decoding only): each step's pose relative to p0, steps and turns clipped to the limits
    head: str = "bounded"
    # "autoregressive": step t is fed pose t−1 (the paper's); "parallel": every step is fed p0
    # and its time, attends to all steps, and the poses are the running sum of the deltas
    decoding: str = "autoregressive"
    # each structural token also carries its preorder index (Eq. 7 alone makes the formula a
    # set: swapping the zones of two windows leaves its encoding unchanged)
    tree_positions: bool = False
    # window bounds also encoded by the sinusoid of the decoder's step index
    window_steps: bool = False
    # each atom and temporal-operator token carries the geometry of its zones: the given map
    # (encoder "geometry") or the zones a head predicts from the views (encoder "images")
    bind_zones: bool = False
    # K candidate paths trained winner-takes-all; inference keeps the one the exact monitors
    # rank best against the map (given or predicted); parallel decoding only when K > 1
    candidates: int = 1
    # read the retrieved expert path (models.residual) and output a zero-initialised
    # correction of it: the planner starts at the retrieval floor (parallel waypoints only)
    retrieval_residual: bool = False
    # image models: cells per side of the occupancy grid a head predicts from the views (where
    # the robot's centre would touch a rack), read to choose among candidates; 0 = no head
    occupancy_grid: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        object.__setattr__(self, "cnn_widths", tuple(int(v) for v in self.cnn_widths))
        _positive(
            self,
            "horizon",
            "max_views",
            "d_model",
            "num_heads",
            "num_latents",
            "latent_layers",
            "max_text_len",
            "text_tokens",
            "max_depth",
            "max_arity",
            "decoder_layers",
            "ffn_dim",
            "num_bands",
            "experts_per_bucket",
            "top_k",
            "router_dim",
            "router_temperature",
            "candidates",
        )
        _non_negative(
            self, "text_layers", "struct_layers", "moe_layers", "dropout", "occupancy_grid"
        )
        if self.occupancy_grid % 2:
            raise ConfigError(f"occupancy_grid must be even, got {self.occupancy_grid}")
        if len(self.image_size) != 2 or min(self.image_size) < 32:
            raise ConfigError(f"image_size must be (H, W) with both >= 32, got {self.image_size}")
        if len(self.cnn_widths) != 4 or min(self.cnn_widths) < 1:
            raise ConfigError(f"cnn_widths must be 4 positive ints, got {self.cnn_widths}")
        if self.d_model % self.num_heads:
            raise ConfigError(f"d_model {self.d_model} not divisible by num_heads {self.num_heads}")
        if self.moe_layers > self.decoder_layers:
            raise ConfigError(
                f"moe_layers {self.moe_layers} exceeds decoder_layers {self.decoder_layers}"
            )
        if self.top_k > self.experts_per_bucket:
            raise ConfigError(f"top_k {self.top_k} exceeds experts_per_bucket")
        if not self.dropout < 1:
            raise ConfigError(f"dropout must be < 1, got {self.dropout}")
        if not math.isfinite(self.alpha_init):
            raise ConfigError("alpha_init must be finite")
        _choice(self, "encoder", ENCODERS)
        _choice(self, "backbone", BACKBONES)
        _choice(self, "text_encoder", TEXT_ENCODERS)
        _choice(self, "alpha_mode", ALPHA_MODES)
        _choice(self, "head", HEADS)
        _choice(self, "decoding", DECODINGS)
        if self.head == "waypoints" and self.decoding != "parallel":
            raise ConfigError("head 'waypoints' needs decoding 'parallel'")
        if self.retrieval_residual and self.head != "waypoints":
            raise ConfigError("retrieval_residual needs head 'waypoints' (decoding 'parallel')")
        if self.candidates > 1 and self.decoding != "parallel":
            raise ConfigError(f"candidates {self.candidates} > 1 needs decoding 'parallel'")

    @property
    def num_buckets(self) -> int:
        """Routing buckets: F and G × K bands, plus one for steps no temporal operator covers."""
        return 2 * self.num_bands + 1


def reads_images(cfg: ModelConfig) -> bool:
    """Whether a model of ``cfg`` reads camera views (the ``geometry`` encoder reads only the
    map's obstacles and zones): the datasets of a model that reads none decode none."""
    return cfg.encoder != "geometry"


@dataclass(frozen=True)
class LossConfig:
    """Weights and constants of the composite loss, Eq. (11)."""

    w_rec: float = 1.0  # reconstruction (mean over t of squared pose error, yaw wrapped)
    w_end: float = 1.0  # end-point squared xy error
    w_obs: float = 1.0  # obstacle barrier
    w_feas: float = 1.0  # step-length / heading-change hinges
    w_stl: float = 1.0  # STL hinge [γ − ρ̃]_+
    w_moe: float = 0.01  # MoE regularisers
    w_zone: float = 1.0  # zone head of the image models (corner MSE + circle cross-entropy)
    w_occ: float = 1.0  # occupancy head of the image models (cell cross-entropy)
    lambda_psi: float = 1.0  # weight of the heading hinge inside the feasibility term
    lambda_bal: float = 1.0  # load-balancing weight inside R_MoE
    lambda_ent: float = 0.1  # gate-entropy weight inside R_MoE
    gamma: float = 0.2  # robustness margin γ of the STL hinge
    stl_k: float = 300.0  # smoothing temperature k of the smooth robustness
    obs_margin: float = 0.05  # metres of clearance beyond the robot radius still penalised
    obs_sharpness: float = 10.0  # β of softplus(β·(margin − sd))/β, in 1/m
    obs_reduce: str = "mean"  # barrier over time: "mean", "sum" or "max"
    position_loss: str = "mse"  # rec/end position error: "mse" (m²) or "huber" (on the distance)
    huber_delta: float = 1.0  # metres where the Huber error turns from quadratic to linear
    # points per segment where the barrier measures the swept footprint's clearance (1: the
    # poses only; 8 spaces them ≤ 0.19 m apart at the default 1.5 m step)
    obs_samples: int = 8
    # with K candidates, the STL, barrier and feasibility terms act on "all" of them, or only
    # on each item's "best" (the one nearest to meeting the formula clear of the racks)
    candidate_terms: str = "all"

    def __post_init__(self) -> None:
        _non_negative(
            self,
            "w_rec",
            "w_end",
            "w_obs",
            "w_feas",
            "w_stl",
            "w_moe",
            "w_zone",
            "w_occ",
            "lambda_psi",
            "lambda_bal",
            "lambda_ent",
            "gamma",
            "obs_margin",
        )
        _positive(self, "stl_k", "obs_sharpness", "huber_delta", "obs_samples")
        _choice(self, "obs_reduce", OBS_REDUCTIONS)
        _choice(self, "position_loss", POSITION_LOSSES)
        _choice(self, "candidate_terms", CANDIDATE_TERMS)


SELECTION_METRICS = ("success", "loss")
SAMPLING_MODES = ("sequential", "two_pass")


@dataclass(frozen=True)
class TrainConfig:
    """Optimiser, schedules and bookkeeping of a training run.

    Every schedule is a fraction of the run's optimiser steps (``max_steps``, or ``epochs``
    times the steps of one epoch), so a run behaves the same whatever the corpus size.
    """

    batch_size: int = 4  # episodes per optimiser step (per process under DDP)
    lr: float = 1e-3  # base learning rate
    weight_decay: float = 1e-2  # decay of the weight group
    router_lr_mult: float = 2.0  # router keys train at this multiple of lr
    router_weight_decay: float = 1e-3  # small decay of the router keys
    betas: tuple[float, float] = (0.9, 0.95)  # AdamW betas
    epochs: int = 24  # training length when max_steps is 0
    max_steps: int = 0  # training length in optimiser steps (0 = epochs decide)
    lr_warmup: float = 0.05  # fraction of the run of linear lr warm-up, then cosine to 10 %
    tf_free_from: float = 1.0  # fraction of the run where teacher forcing has fallen to 0
    loss_warmup: float = 0.1  # fraction of the run over which secondary weights reach 1
    loss_warmup_min: float = 0.1  # r_min, secondary-weight factor at step 0
    rollout_gradients: bool = True  # backpropagate through fed-back poses (False: detach them)
    scheduled_sampling: str = "two_pass"  # 0 < ρ < 1: "two_pass" (parallel) or "sequential"
    grad_clip: float = 1.0  # max global gradient norm (0 disables)
    log_every: int = 10  # steps between metrics.csv rows
    val_every: int = 0  # steps between validations (0 = 20 validations over the run)
    val_batches: int = 8  # batches per validation (0 = all)
    select_by: str = "success"  # best.pt: highest free-running "success" (ties: loss) or "loss"
    seed: int = 0  # seed of parameter init, shuffling, scheduled sampling and dropout
    num_workers: int = 0  # DataLoader worker processes

    def __post_init__(self) -> None:
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))
        _positive(self, "batch_size", "lr", "router_lr_mult", "epochs", "log_every")
        _positive(self, "loss_warmup_min")
        _non_negative(
            self,
            "weight_decay",
            "router_weight_decay",
            "max_steps",
            "lr_warmup",
            "tf_free_from",
            "loss_warmup",
            "grad_clip",
            "val_every",
            "val_batches",
            "seed",
            "num_workers",
        )
        for name in ("lr_warmup", "tf_free_from", "loss_warmup"):
            if getattr(self, name) > 1:
                raise ConfigError(
                    f"TrainConfig.{name} is a fraction of the run, got {getattr(self, name)}"
                )
        if self.loss_warmup_min > 1:
            raise ConfigError(f"loss_warmup_min must be in (0, 1], got {self.loss_warmup_min}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ConfigError(f"betas must be two values in [0, 1), got {self.betas}")
        _choice(self, "select_by", SELECTION_METRICS)
        _choice(self, "scheduled_sampling", SAMPLING_MODES)


@dataclass(frozen=True)
class RunConfig:
    """Everything a training run needs besides the data and the model name."""

    name: str = "tiny"  # preset name, informative only
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict (tuples become lists)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`~schemas.errors.ConfigError`."""
        parts: dict[str, Any] = {"name": data.get("name", "custom")}
        for key, kind in (("model", ModelConfig), ("loss", LossConfig), ("train", TrainConfig)):
            values = dict(data.get(key, {}))
            known = {f.name for f in dataclasses.fields(kind)}
            unknown = sorted(set(values) - known)
            if unknown:
                raise ConfigError(f"unknown {key} config keys: {unknown}")
            parts[key] = kind(**values)
        extra = sorted(set(data) - {"name", "model", "loss", "train"})
        if extra:
            raise ConfigError(f"unknown config sections: {extra}")
        return cls(**parts)

    def replace(self, **sections: Any) -> RunConfig:
        """A copy with ``model=``/``loss=``/``train=`` fields overridden by dicts."""
        out: dict[str, Any] = {}
        for key, value in sections.items():
            if key == "name":
                out[key] = value
                continue
            if key not in ("model", "loss", "train"):
                raise ConfigError(f"unknown config section {key!r}")
            out[key] = dataclasses.replace(getattr(self, key), **value)
        return dataclasses.replace(self, **out)


def _parse_value(text: str, current: Any, where: str) -> Any:
    """``text`` as a value of the type of ``current`` (bools: true/false, tuples: a,b)."""
    try:
        if isinstance(current, bool):
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return text.lower() in ("true", "1")
        if isinstance(current, tuple):
            return tuple(type(current[0])(v) for v in text.split(","))
        return type(current)(text)
    except (ValueError, IndexError):
        kind = {"int": "an integer", "float": "a number", "tuple": "comma-separated values"}
        expected = kind.get(type(current).__name__, f"a {type(current).__name__}")
        raise ConfigError(f"{where}={text!r}: expected {expected} such as {current!r}") from None


def parse_settings(cfg: RunConfig, settings: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``SECTION.FIELD=VALUE`` settings (``model.candidates=6``) as typed values per section,
    ready for :meth:`RunConfig.replace`.

    Raises:
        ConfigError: a setting that is malformed, names no field, or has a bad value.
    """
    out: dict[str, dict[str, Any]] = {}
    for setting in settings:
        key, sep, text = setting.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or section not in ("model", "loss", "train"):
            raise ConfigError(
                f"expected SECTION.FIELD=VALUE with SECTION model, loss or train, got {setting!r}"
            )
        part = getattr(cfg, section)
        if name not in {f.name for f in dataclasses.fields(part)}:
            raise ConfigError(f"{section} config has no field {name!r}")
        out.setdefault(section, {})[name] = _parse_value(text.strip(), getattr(part, name), key)
    return out


def tiny() -> RunConfig:
    """A model that trains on a laptop CPU in minutes: d = 64, 96×144 views, the formula
    bound to the zones and ordered, K = 6 candidate paths decoded in parallel."""
    return RunConfig(
        name="tiny",
        model=ModelConfig(
            tree_positions=True,
            window_steps=True,
            bind_zones=True,
            step_conditioning=True,
            decoding="parallel",
            head="waypoints",
            candidates=6,
            occupancy_grid=32,
        ),
        # Summed over the steps, the swept barrier weighs a colliding step as much as the STL
        # hinge weighs its critical one; averaged (the paper's), it leaves paths in the racks.
        loss=LossConfig(w_obs=2.0, obs_reduce="sum"),
    )


def paper() -> RunConfig:
    """The published configuration (paper §VI-B)."""
    return RunConfig(
        name="paper",
        model=ModelConfig(
            image_size=(480, 720),
            d_model=512,
            num_heads=4,
            dropout=0.1,
            backbone="cnn",
            cnn_widths=(64, 128, 256, 512),
            num_latents=512,
            latent_layers=2,
            text_layers=2,
            struct_layers=2,
            decoder_layers=4,
            ffn_dim=128,
            moe_layers=2,
            num_bands=3,
            experts_per_bucket=2,
            top_k=2,
            router_dim=64,
            router_temperature=1.0,
            decoding="autoregressive",
            head="bounded",
        ),
        loss=LossConfig(gamma=0.2, stl_k=300.0, obs_samples=1),  # barrier on the poses
        train=TrainConfig(
            batch_size=12,
            lr=1e-5,
            weight_decay=1e-2,
            router_lr_mult=2.0,
            router_weight_decay=1e-3,
            betas=(0.9, 0.95),
            epochs=24,
            # The paper's schedules at its scale (24 epochs): 500 warm-up steps of ~16k,
            # teacher forcing decayed over 12 epochs, secondary weights over 4.
            lr_warmup=0.03,
            tf_free_from=0.5,
            loss_warmup=1 / 6,
            scheduled_sampling="sequential",  # the paper's: each step fed its own prediction
        ),
    )


PRESETS = {"tiny": tiny, "paper": paper}


def get_config(name: str) -> RunConfig:
    """The preset ``name`` (``tiny`` or ``paper``)."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ConfigError(f"unknown config {name!r}; choose one of {sorted(PRESETS)}") from None
