"""``datagen info``: what a corpus holds — counts, bytes, robustness and path statistics."""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from schemas.episode import read_episode
from schemas.errors import WarehouseSTLError
from schemas.manifest import entry_problem, load_manifest
from schemas.splits import SPLIT_NAMES
from schemas.stl import SUBSETS


class CorpusInfoError(WarehouseSTLError, ValueError):
    """A corpus whose statistics cannot be gathered: an episode is missing or is not the file
    the manifest lists."""


@dataclass
class SplitStats:
    """Statistics of one split."""

    episodes: int = 0
    bytes: int = 0
    subsets: dict[str, int] = field(default_factory=dict)
    layouts: set[str] = field(default_factory=set)
    formulas: set[str] = field(default_factory=set)
    templates: set[str] = field(default_factory=set)
    robustness: list[float] = field(default_factory=list)
    path_length: list[float] = field(default_factory=list)


@dataclass
class CorpusInfo:
    """Statistics of a corpus folder, per split."""

    root: Path
    generator_version: str
    config: dict[str, Any]
    splits: dict[str, SplitStats]

    @property
    def total_episodes(self) -> int:
        return sum(s.episodes for s in self.splits.values())

    @property
    def total_bytes(self) -> int:
        return sum(s.bytes for s in self.splits.values())

    def to_markdown(self, name: str | None = None) -> str:
        """Tables of counts per split × subset and of the per-split statistics.

        ``name`` replaces the corpus folder in the heading line.
        """
        lines = [
            f"Corpus `{name or self.root}`: {self.total_episodes} episodes, "
            f"{_human_bytes(self.total_bytes)}, generator {self.generator_version}, "
            f"config {self.config.get('config_hash', '?')}",
            "",
            "| split | " + " | ".join(SUBSETS) + " | all | layouts | formulas | size |",
            "| --- | " + " | ".join("---:" for _ in SUBSETS) + " | ---: | ---: | ---: | ---: |",
        ]
        for name, s in self.splits.items():
            cells = [str(s.subsets.get(sub, 0)) for sub in SUBSETS]
            lines.append(
                f"| {name} | " + " | ".join(cells) + f" | {s.episodes} | {len(s.layouts)} | "
                f"{len(s.formulas)} | {_human_bytes(s.bytes)} |"
            )
        lines += [
            "",
            "| split | robustness min | median | max | path length median (m) | p95 |",
            "| --- | ---: | ---: | ---: | ---: | ---: |",
        ]
        for name, s in self.splits.items():
            r, p = (np.asarray(v, dtype=float) for v in (s.robustness, s.path_length))
            lines.append(
                f"| {name} | {_q(r, 0)} | {_q(r, 50)} | {_q(r, 100)} | {_q(p, 50)} | {_q(p, 95)} |"
            )
        return "\n".join(lines)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "root": str(self.root),
            "generator_version": self.generator_version,
            "config": self.config,
            "episodes": self.total_episodes,
            "bytes": self.total_bytes,
            "splits": {},
        }
        for name, s in self.splits.items():
            out["splits"][name] = {
                "episodes": s.episodes,
                "bytes": s.bytes,
                "subsets": s.subsets,
                "layouts": len(s.layouts),
                "formulas": len(s.formulas),
                "templates": len(s.templates),
                "robustness": _summary(s.robustness),
                "path_length_m": _summary(s.path_length),
            }
        return out


def _q(values: np.ndarray, q: float, digits: int = 2) -> str:  # noqa: D103
    return "–" if values.size == 0 else f"{np.percentile(values, q):.{digits}f}"


def _summary(values: list[float]) -> dict[str, float]:
    if not values:
        return {}
    arr = np.asarray(values, dtype=float)
    return {
        "min": float(arr.min()),
        "median": float(np.median(arr)),
        "mean": float(arr.mean()),
        "p95": float(np.percentile(arr, 95)),
        "max": float(arr.max()),
    }


def _human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


def corpus_info(root: str | Path, *, progress: bool = False) -> CorpusInfo:
    """Read every episode's task, layout and certificate (images are not decoded).

    Raises:
        ManifestError: the corpus has no readable manifest.
        CorpusInfoError: an episode is missing, a link or of another size than listed.
        schemas.episode.CorruptEpisodeError: an episode is unreadable.
    """
    root = Path(root)
    manifest = load_manifest(root)
    splits: dict[str, SplitStats] = defaultdict(SplitStats)
    entries = [e for e in manifest.files if e.path.endswith(".mcap")]
    iterator: Any = entries
    if progress:
        try:
            from tqdm import tqdm  # tqdm is not a core dependency: info runs without extras

            iterator = tqdm(entries, unit="ep", desc="info")
        except ImportError:
            pass
    for entry in iterator:
        path, problem = entry_problem(root, entry)
        if problem or path is None:
            raise CorpusInfoError(f"{root}: {problem} (datagen verify lists every problem)")
        ep = read_episode(path, stream=False)
        s = splits[ep.split]
        s.episodes += 1
        s.bytes += entry.bytes
        s.subsets[ep.subset] = s.subsets.get(ep.subset, 0) + 1
        s.layouts.add(ep.layout_id)
        s.formulas.add(ep.formula)
        s.templates.add(ep.template_id)
        s.robustness.append(ep.certificate.robustness)
        steps = np.diff(np.asarray(ep.trajectory)[:, :2], axis=0)
        s.path_length.append(float(np.hypot(steps[:, 0], steps[:, 1]).sum()))
    ordered = {name: splits[name] for name in SPLIT_NAMES if name in splits}
    if any(math.isnan(r) for s in ordered.values() for r in s.robustness):
        raise CorpusInfoError("an episode has a NaN robustness")
    return CorpusInfo(root, manifest.generator_version, manifest.config, ordered)
