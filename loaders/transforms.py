"""Item transforms for :class:`loaders.dataset.EpisodeDataset` (``transform=``).

Each transform takes an item dict and returns it (possibly modified). They are plain,
picklable objects, so they travel into ``DataLoader`` workers with the dataset.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from loaders.stats import Normalization
from schemas.errors import ConfigError

Item = dict[str, Any]
#: Standard deviations below this are treated as this, so constant components stay finite.
MIN_STD = 1e-6


class Compose:
    """Apply transforms in order."""

    def __init__(self, *transforms: Callable[[Item], Item]) -> None:
        for t in transforms:
            if not callable(t):
                raise ValueError(f"transform {t!r} is not callable")
        self.transforms = transforms

    def __call__(self, item: Item) -> Item:
        for t in self.transforms:
            item = t(item)
        return item

    def __repr__(self) -> str:
        return f"Compose({', '.join(repr(t) for t in self.transforms)})"


@dataclass
class ImagesToFloat:
    """uint8 images ``[..., 3, H, W]`` to float32 ``(x / 255 − mean) / std`` per channel."""

    mean: Sequence[float] = (0.0, 0.0, 0.0)  # per-channel mean (RGB) in 0..1
    std: Sequence[float] = (1.0, 1.0, 1.0)  # per-channel std (RGB), positive
    keys: tuple[str, ...] = ("images", "stream_images")  # item keys to convert when present

    def __post_init__(self) -> None:
        if len(self.mean) != 3 or len(self.std) != 3:
            raise ConfigError("mean and std need one value per RGB channel")
        if min(self.std) <= 0:
            raise ConfigError(f"std must be positive, got {tuple(self.std)}")

    def __call__(self, item: Item) -> Item:
        std = torch.tensor(self.std, dtype=torch.float32).view(3, 1, 1)
        scale = 1.0 / (255.0 * std)
        offset = torch.tensor(self.mean, dtype=torch.float32).view(3, 1, 1) / std
        for key in self.keys:
            if key in item:
                img = item[key]
                if img.dtype != torch.uint8:
                    raise ValueError(f"{key} must be uint8 to convert, got {img.dtype}")
                item[key] = img.to(torch.float32) * scale - offset
        return item


@dataclass
class NormalizePoses:
    """Standardise ``start_pose`` and ``trajectory`` with a split's :class:`Normalization`.

    The original poses are kept under ``start_pose_raw`` and ``trajectory_raw`` (exact STL
    robustness and collision checks need world coordinates); :meth:`inverse` undoes it.
    """

    normalization: Normalization  # statistics, usually of the training split
    keep_raw: bool = True  # keep the world-frame poses under "<key>_raw"
    _tensors: dict[str, tuple[torch.Tensor, torch.Tensor]] = field(
        init=False, repr=False, default_factory=dict
    )

    def __post_init__(self) -> None:
        if not isinstance(self.normalization, Normalization):
            raise ValueError("normalization must be a loaders.stats.Normalization")
        n = self.normalization
        self._tensors = {
            "start_pose": _mean_std(n.start_mean, n.start_std),
            "trajectory": _mean_std(n.trajectory_mean, n.trajectory_std),
        }

    def __call__(self, item: Item) -> Item:
        for key, (mean, std) in self._tensors.items():
            if self.keep_raw:
                item[f"{key}_raw"] = item[key]
            item[key] = (item[key] - mean) / std
        return item

    def inverse(self, poses: torch.Tensor, key: str = "trajectory") -> torch.Tensor:
        """World-frame poses from standardised ``poses [..., 3]`` of ``key``."""
        if key not in self._tensors:
            raise ValueError(f"key must be one of {sorted(self._tensors)}, got {key!r}")
        mean, std = self._tensors[key]
        return poses * std.to(poses) + mean.to(poses)


def _mean_std(mean: Sequence[float], std: Sequence[float]) -> tuple[torch.Tensor, torch.Tensor]:
    m = torch.tensor(mean, dtype=torch.float32)
    s = torch.tensor(std, dtype=torch.float32).clamp_min(MIN_STD)
    return m, s
