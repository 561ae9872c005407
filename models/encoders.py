"""The four conditioning encoders of S-MSP (paper §V-A).

- :class:`ImageEncoder`: a multi-scale backbone per view (a small CNN trained from scratch, or
  timm's Swin-B from local weights), features of stages 2–4 fused at the stage-3 resolution,
  2-D sinusoidal positions + a per-view embedding, then ``N`` learned latents aggregated by
  cross-attention layers → ``V [B, N, d]``.
- :class:`TextEncoder`: the canonical formula text → ``L [B, m_text, d]`` (a byte-level
  transformer from scratch, or a local Hugging Face encoder).
- :class:`PoseRegionEncoder`: start pose and arena → context tokens ``c1, c2``.
- :class:`GeometryEncoder`: a privileged diagnostic replacing the images: obstacle footprints
  and zones as tokens ``[B, O + Z, d]``, the upper bound of what the planning head can do.
- :class:`StructuralEncoder`: Eq. (7), token + interval + depth (+ arity) embeddings of the
  preorder AST, a CLS token and a small transformer → (``[B, d]``, ``[B, L, d]``).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.config import ModelConfig
from models.zones import ZONE_FEATURES, ZONE_NAMES, zone_index
from schemas.errors import WarehouseSTLError
from schemas.stl import TOKEN_VOCAB

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


def pre_norm_encoder(d: int, heads: int, dropout: float, layers: int) -> nn.TransformerEncoder:
    """A stack of pre-norm GELU transformer encoder layers (FFN width 2·d, batch first)."""
    layer = nn.TransformerEncoderLayer(
        d, heads, 2 * d, dropout, activation="gelu", batch_first=True, norm_first=True
    )
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


class BackboneUnavailableError(WarehouseSTLError, RuntimeError):
    """An optional pretrained backbone was asked for but cannot be built here."""


def sinusoidal_1d(positions: Tensor, dim: int) -> Tensor:
    """Transformer sinusoidal encoding of ``positions [...]`` → ``[..., dim]``."""
    half = dim // 2
    freq = torch.exp(
        -math.log(10000.0) * torch.arange(half, device=positions.device, dtype=torch.float32) / half
    )
    angle = positions.to(torch.float32)[..., None] * freq
    enc = torch.cat([angle.sin(), angle.cos()], dim=-1)
    return F.pad(enc, (0, dim - 2 * half))


def sinusoidal_2d(height: int, width: int, dim: int, device: torch.device) -> Tensor:
    """2-D sinusoidal encoding ``[H·W, dim]``: half the channels for rows, half for columns."""
    ys, xs = torch.meshgrid(
        torch.arange(height, device=device), torch.arange(width, device=device), indexing="ij"
    )
    half = dim // 2
    return torch.cat(
        [sinusoidal_1d(ys.flatten(), half), sinusoidal_1d(xs.flatten(), dim - half)], dim=-1
    )


class _ConvStage(nn.Module):
    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv2d(c_in, c_out, 3, stride=2, padding=1, bias=False),
            nn.GroupNorm(min(8, c_out), c_out),
            nn.GELU(),
            nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
            nn.GroupNorm(min(8, c_out), c_out),
            nn.GELU(),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.block(x)


class SmallCNN(nn.Module):
    """Four stride-2 conv stages; returns the stage 2–4 maps (strides 8, 16, 32)."""

    def __init__(self, widths: tuple[int, int, int, int]) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, widths[0], 3, stride=2, padding=1, bias=False),
            nn.GroupNorm(min(8, widths[0]), widths[0]),
            nn.GELU(),
        )
        self.stages = nn.ModuleList(
            _ConvStage(widths[i], widths[i + 1] if i < 3 else widths[3]) for i in range(4)
        )
        self.out_channels = (widths[2], widths[3], widths[3])

    def forward(self, x: Tensor) -> list[Tensor]:
        x = self.stem(x)
        feats = []
        for i, stage in enumerate(self.stages):
            x = stage(x)
            if i >= 1:
                feats.append(x)
        return feats


class SwinBackbone(nn.Module):
    """timm's Swin-B (IN22K-ft-1K) features of stages 2–4, from a local state-dict file."""

    def __init__(self, weights: str, image_size: tuple[int, int]) -> None:
        super().__init__()
        try:
            import timm  # timm is in no extra: only the swin backbone needs it
        except ImportError as exc:
            raise BackboneUnavailableError(
                "backbone 'swin' needs the optional package timm (pip install timm)"
            ) from exc
        if not weights:
            raise BackboneUnavailableError(
                "backbone 'swin' needs backbone_weights, a local Swin-B state-dict file"
            )
        self.model = timm.create_model(
            "swin_base_patch4_window7_224.ms_in22k_ft_in1k",
            pretrained=False,
            features_only=True,
            out_indices=(1, 2, 3),
            img_size=image_size,
        )
        state = torch.load(weights, map_location="cpu", weights_only=True)
        missing, _ = self.model.load_state_dict(state, strict=False)
        if missing:
            raise BackboneUnavailableError(
                f"Swin-B weights {weights} lack {len(missing)} tensors, e.g. {missing[0]}"
            )
        self.out_channels = tuple(self.model.feature_info.channels())

    def forward(self, x: Tensor) -> list[Tensor]:
        # timm's Swin returns NHWC maps.
        return [f.permute(0, 3, 1, 2).contiguous() for f in self.model(x)]


class CrossAttentionBlock(nn.Module):
    """Pre-norm ``queries ← queries + Attn(queries, context)`` then a residual FFN."""

    def __init__(self, d_model: int, num_heads: int, ffn_dim: int, dropout: float) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(d_model)
        self.norm_kv = nn.LayerNorm(d_model)
        self.attn = nn.MultiheadAttention(d_model, num_heads, dropout=dropout, batch_first=True)
        self.norm_ff = nn.LayerNorm(d_model)
        self.ff = nn.Sequential(
            nn.Linear(d_model, ffn_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(ffn_dim, d_model)
        )

    def forward(self, queries: Tensor, context: Tensor) -> Tensor:
        kv = self.norm_kv(context)
        queries = queries + self.attn(self.norm_q(queries), kv, kv, need_weights=False)[0]
        return queries + self.ff(self.norm_ff(queries))


class ImageEncoder(nn.Module):
    """Multi-view images ``uint8 [B, V, 3, H, W]`` → latent image tokens ``[B, N, d]``."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.d_model
        if cfg.backbone == "swin":
            self.backbone: nn.Module = SwinBackbone(cfg.backbone_weights, cfg.image_size)
        else:
            self.backbone = SmallCNN(cfg.cnn_widths)
        self.lateral = nn.ModuleList(nn.Conv2d(c, d, 1) for c in self.backbone.out_channels)
        self.view_embed = nn.Embedding(cfg.max_views, d)
        self.latents = nn.Parameter(torch.randn(cfg.num_latents, d) * 0.02)
        self.layers = nn.ModuleList(
            CrossAttentionBlock(d, cfg.num_heads, 2 * d, cfg.dropout)
            for _ in range(cfg.latent_layers)
        )
        self.norm = nn.LayerNorm(d)
        self.image_size = cfg.image_size
        self.max_views = cfg.max_views
        self.register_buffer(
            "mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False
        )
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: Tensor) -> Tensor:
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be [B, V, 3, H, W], got {tuple(images.shape)}")
        b, v = images.shape[:2]
        if v > self.max_views:
            raise ValueError(f"{v} views exceed max_views={self.max_views}")
        x = images.flatten(0, 1).to(self.mean.dtype)
        if images.dtype == torch.uint8:
            x = x / 255.0
        if tuple(x.shape[-2:]) != self.image_size:
            x = F.interpolate(x, size=self.image_size, mode="bilinear", align_corners=False)
        x = (x - self.mean) / self.std
        feats = self.backbone(x)
        # Fuse the pyramid at the middle level's resolution (unify_level = 2 of the paper).
        size = feats[1].shape[-2:]
        fused = sum(
            F.interpolate(lat(f), size=size, mode="bilinear", align_corners=False)
            if f.shape[-2:] != size
            else lat(f)
            for lat, f in zip(self.lateral, feats, strict=True)
        )
        tokens = fused.flatten(2).transpose(1, 2)  # [B·V, h·w, d]
        pos = sinusoidal_2d(size[0], size[1], tokens.shape[-1], tokens.device)
        tokens = tokens + pos.to(tokens.dtype)
        tokens = tokens.view(b, v, -1, tokens.shape[-1])
        views = self.view_embed(torch.arange(v, device=tokens.device))
        tokens = (tokens + views[None, :, None, :]).flatten(1, 2)  # [B, V·h·w, d]
        latents = self.latents.expand(b, -1, -1)
        for layer in self.layers:
            latents = layer(latents, tokens)
        return self.norm(latents)


def encode_text_bytes(texts: list[str], max_len: int) -> tuple[Tensor, Tensor]:
    """UTF-8 bytes of each text (+1, 0 = padding), cut to ``max_len``: ids and padding mask."""
    ids = torch.zeros(len(texts), max_len, dtype=torch.long)
    for i, text in enumerate(texts):
        raw = list(text.encode("utf-8"))[:max_len]
        if raw:
            ids[i, : len(raw)] = torch.tensor(raw, dtype=torch.long) + 1
    return ids, ids == 0


class TextEncoder(nn.Module):
    """Canonical STL text → ``m_text`` memory tokens ``[B, m_text, d]`` (paper Eq. (5))."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.kind = cfg.text_encoder
        self.max_len = cfg.max_text_len
        if self.kind == "hf":
            try:
                from transformers import AutoModel, AutoTokenizer  # transformers is in no extra
            except ImportError as exc:
                raise BackboneUnavailableError(
                    "text_encoder 'hf' needs the optional package transformers"
                ) from exc
            if not cfg.text_model:
                raise BackboneUnavailableError("text_encoder 'hf' needs text_model (a local path)")
            self.tokenizer = AutoTokenizer.from_pretrained(cfg.text_model, local_files_only=True)
            self.hf = AutoModel.from_pretrained(cfg.text_model, local_files_only=True)
            width = int(self.hf.config.hidden_size)
        else:
            width = d
            self.embed = nn.Embedding(257, d, padding_idx=0)
            self.cls = nn.Parameter(torch.zeros(1, 1, d))
            self.encoder = pre_norm_encoder(d, cfg.num_heads, cfg.dropout, cfg.text_layers)
            self.norm = nn.LayerNorm(d)
            self.register_buffer("pos", sinusoidal_1d(torch.arange(self.max_len + 1), d), False)
        self.proj = nn.Linear(width, cfg.text_tokens * d)
        self.m_text = cfg.text_tokens

    def forward(self, texts: list[str]) -> Tensor:
        device = self.proj.weight.device
        if self.kind == "hf":
            enc = self.tokenizer(texts, padding=True, truncation=True, return_tensors="pt")
            out = self.hf(**{k: v.to(device) for k, v in enc.items()}).last_hidden_state
            pooled = out[:, 0]
        else:
            ids, pad = encode_text_bytes(texts, self.max_len)
            ids, pad = ids.to(device), pad.to(device)
            x = self.embed(ids)
            x = torch.cat([self.cls.expand(len(texts), -1, -1), x], dim=1) + self.pos
            pad = torch.cat([torch.zeros_like(pad[:, :1]), pad], dim=1)
            pooled = self.norm(self.encoder(x, src_key_padding_mask=pad)[:, 0])
        return self.proj(pooled).view(len(texts), self.m_text, -1)


class PoseRegionEncoder(nn.Module):
    """Start pose and arena rectangle → context tokens ``[B, 2, d]`` (c1 pose, c2 region)."""

    def __init__(self, d_model: int) -> None:
        super().__init__()
        self.pose = nn.Sequential(nn.Linear(4, d_model), nn.GELU(), nn.Linear(d_model, d_model))
        self.region = nn.Sequential(nn.Linear(7, d_model), nn.GELU(), nn.Linear(d_model, d_model))

    def forward(self, start_pose: Tensor, arena: Tensor, limits: Tensor) -> Tensor:
        xy = normalize_xy(start_pose[:, :2], arena)
        yaw = start_pose[:, 2:3]
        c1 = self.pose(torch.cat([xy, yaw.cos(), yaw.sin()], dim=-1))
        # Arena centre and half-size in units of 10 m (the default arena's half-size).
        center = (arena[:, :2] + arena[:, 2:]) / 20.0
        half = (arena[:, 2:] - arena[:, :2]) / 20.0
        c2 = self.region(torch.cat([center, half, limits], dim=-1))
        return torch.stack([c1, c2], dim=1)


class GeometryEncoder(nn.Module):
    """Obstacle polygons and zones → memory tokens ``[B, O + Z, d]`` with their mask.

    A diagnostic encoder for the learning ladder: it hands the planner the map the images
    show, so a model with it measures planning alone. Each obstacle is a DeepSets pooling of
    its vertices (centroid and offsets, in arena-normalised units); each zone is its name,
    shape and extent.
    """

    def __init__(self, d_model: int) -> None:
        super().__init__()
        self.vertex = nn.Sequential(nn.Linear(4, d_model), nn.GELU(), nn.Linear(d_model, d_model))
        self.obstacle = nn.Sequential(nn.GELU(), nn.Linear(d_model, d_model))
        self.zone = nn.Sequential(nn.Linear(5, d_model), nn.GELU(), nn.Linear(d_model, d_model))
        self.zone_name = nn.Embedding(len(ZONE_NAMES) + 1, d_model)

    def forward(
        self,
        polygons: Tensor,
        obstacle_mask: Tensor,
        vertex_mask: Tensor,
        regions: list[list],
        arena: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """Tokens and their mask (True where real) for one batch."""
        half = (arena[:, 2:] - arena[:, :2]) / 2  # [B, 2]
        vm = vertex_mask[..., None].to(polygons.dtype)
        centroid = (polygons * vm).sum(2) / vm.sum(2).clamp_min(1.0)  # [B, O, 2]
        offsets = (polygons - centroid[:, :, None]) / half[:, None, None]
        feats = torch.cat(
            [normalize_xy(centroid, arena)[:, :, None].expand_as(offsets), offsets], dim=-1
        )
        h = self.vertex(feats).masked_fill(~vertex_mask[..., None], -1e4).amax(2)
        obstacles = self.obstacle(h) * obstacle_mask[..., None]
        device = polygons.device
        z = max((len(r) for r in regions), default=0)
        # One row per zone slot: its bounds (x0, y0, x1, y1), a circle flag, a name index, and
        # whether the slot is real; padding rows stay zero with the shared "other" name.
        rows = [
            [[*r.bounds, float(r.radius > 0), zone_index(r.name), 1.0] for r in item]
            + [[0.0] * 5 + [len(ZONE_NAMES), 0.0]] * (z - len(item))
            for item in regions
        ]
        table = torch.tensor(rows, dtype=polygons.dtype, device=device).reshape(-1, z, 7)
        zone_mask = table[..., 6] > 0
        names = table[..., 5].long()
        corners = normalize_xy(table[..., :4].reshape(-1, z, 2, 2), arena).reshape(-1, z, 4)
        zone_feats = torch.cat([corners, table[..., 4:5]], dim=-1)
        zones = (self.zone(zone_feats) + self.zone_name(names)) * zone_mask[..., None]
        return torch.cat([obstacles, zones], dim=1), torch.cat([obstacle_mask, zone_mask], dim=1)


def normalize_xy(xy: Tensor, arena: Tensor) -> Tensor:
    """Positions ``[B, ..., 2]`` mapped to [-1, 1]² of each sample's arena ``[B, 4]``."""
    center = (arena[:, :2] + arena[:, 2:]) / 2
    half = (arena[:, 2:] - arena[:, :2]) / 2
    shape = (xy.shape[0],) + (1,) * (xy.ndim - 2) + (2,)
    return (xy - center.view(shape)) / half.view(shape)


class StructuralEncoder(nn.Module):
    """Preorder STL tokens → (CLS ``[B, d]``, per-token ``[B, L, d]``) — Eq. (7), trained.

    Eq. (7) read literally sums token, interval, depth and arity embeddings: the tokens form a
    set, so swapping the zones of ``F[10,20](A) ∧ F[50,60](B)`` gives the same encoding. With
    ``tree_positions`` each token also carries its preorder index (with the depths, that fixes
    the tree); with ``window_steps`` a window's bounds are also encoded on the decoder's time
    basis (the sinusoid of the step index the decoder reads); with zone features
    (``bind_zones``) each atom and temporal operator carries the geometry of its zones.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.tok = nn.Embedding(len(TOKEN_VOCAB), d, padding_idx=0)
        self.interval = nn.Sequential(nn.Linear(2, d), nn.GELU(), nn.Linear(d, d))
        self.depth = nn.Embedding(cfg.max_depth, d)
        self.arity = nn.Embedding(cfg.max_arity, d)
        self.cls = nn.Parameter(torch.zeros(1, 1, d))
        self.max_depth, self.max_arity = cfg.max_depth, cfg.max_arity
        self.horizon = cfg.horizon
        self.tree_positions = cfg.tree_positions
        self.window = nn.Linear(2 * d, d) if cfg.window_steps else None
        self.bind = (
            nn.Sequential(nn.Linear(ZONE_FEATURES + 1, d), nn.GELU(), nn.Linear(d, d))
            if cfg.bind_zones
            else None
        )
        self.encoder = pre_norm_encoder(d, cfg.num_heads, cfg.dropout, cfg.struct_layers)
        self.norm = nn.LayerNorm(d)

    def forward(
        self,
        ids: Tensor,
        intervals: Tensor,
        depth: Tensor,
        arity: Tensor,
        mask: Tensor,
        zones: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Encode a batch of preorder token sequences.

        Args:
            ids, intervals, depth, arity, mask: the ``stl_*`` fields of a collated batch.
            zones: ``[B, L, 6]`` zone features bound to each token and, last, 1 where a
                token refers to a zone (needs ``bind_zones``).

        Returns:
            The CLS output ``[B, d]`` and the per-token outputs ``[B, L, d]``.
        """
        if depth.numel() and (
            int(depth.max()) >= self.max_depth or int(arity.max()) >= self.max_arity
        ):
            raise ValueError(
                f"STL depth/arity exceed the embedding tables (max_depth={self.max_depth}, "
                f"max_arity={self.max_arity})"
            )
        d = self.tok.embedding_dim
        s = self.tok(ids) + self.interval(intervals) + self.depth(depth) + self.arity(arity)
        if self.tree_positions:
            index = torch.arange(ids.shape[1], device=ids.device)
            s = s + sinusoidal_1d(index, d).to(s.dtype)[None]
        if self.window is not None:
            # Step t of the decoder reads the sinusoid of index t − 1; a window [a, b] reads
            # the same sinusoids of a − 1 and b − 1 (non-temporal tokens have no window).
            steps = torch.round(intervals * self.horizon) - 1
            temporal = (intervals[..., 1:2] > 0).to(s.dtype)
            bounds = torch.cat(
                [sinusoidal_1d(steps[..., 0], d), sinusoidal_1d(steps[..., 1], d)], dim=-1
            )
            s = s + self.window(bounds.to(s.dtype)) * temporal
        if self.bind is not None:
            if zones is None:
                raise ValueError("bind_zones needs the zone features of each token")
            s = s + self.bind(zones.to(s.dtype)) * zones[..., -1:].to(s.dtype)
        s = s * mask[..., None].to(s.dtype)
        x = torch.cat([self.cls.expand(ids.shape[0], -1, -1), s], dim=1)
        pad = torch.cat([torch.zeros_like(mask[:, :1]), ~mask], dim=1)
        out = self.norm(self.encoder(x, src_key_padding_mask=pad))
        return out[:, 0], out[:, 1:]
