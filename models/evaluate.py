"""Evaluation: the paper's success metric per split × subset (Table I), optionally after TSP.

:func:`evaluate` runs a :class:`models.predictors.Predictor` over the episode files of the
evaluation splits and scores every predicted trajectory ``[T+1, 3]`` with two criteria:

- ``success`` (strict, :func:`schemas.certify.certify`): exact robustness ρ > 0, the footprint
  disc swept along the trajectory collision-free and inside the arena, every step and turn
  within the task's ``d_max`` and ``dpsi_max``;
- ``success_authors`` (:func:`schemas.certify.certify_authors`), the criteria of the S-MSP
  authors' released test script, so that figures can be read against the paper's: the same
  exact ρ > 0, the waypoints themselves (points, no radius) outside every obstacle polygon and
  at least 0.5 m inside the arena walls, steps ≤ 1.65 m and turns ≤ 0.75 rad.

With a :class:`models.tsp.TspConfig` the repaired trajectories are scored with both too.
:class:`EvalResult` holds the per-episode scores and writes ``results.md`` (Table I, a row per
method and criterion), ``results.csv`` and ``results.json``; :func:`plot_comparison` draws runs
side by side, one panel per criterion.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import re
import sys
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from models.predictors import PREDICTORS, Predictor, make_predictor, split_episode_files
from models.tsp import TspConfig, TspTask, repair
from schemas import stl
from schemas.certify import (
    AUTHORS_ARENA_INSET,
    AUTHORS_MAX_STEP,
    AUTHORS_MAX_TURN,
    AuthorsCertificate,
    Certificate,
    certify_authors,
)
from schemas.cli import add_corpus_argument, add_quiet_argument, add_split_argument
from schemas.episode import CorruptEpisodeError, Episode, read_episode
from schemas.errors import WarehouseSTLError
from schemas.json_limits import JsonDepthError, loads_bounded
from schemas.locks import folder_lock
from schemas.manifest import write_atomic
from schemas.splits import EVAL_SPLITS, split_index, split_spec

#: Version of the ``results.json`` layout (2: the authors' criteria beside the strict ones).
RESULTS_FORMAT = 2
#: Key of the whole split in every per-split table.
ALL = "all"
#: Table I columns: the five subsets and the whole of ``test``, then every other split of
#: :data:`schemas.splits.EVAL_SPLITS` (All), in that order.
TABLE_ID_SPLIT = "test"
#: Column labels of splits whose label is not ``OOD-<n> (All)``.
SPLIT_LABELS: dict[str, str] = {"test": "ID (seen layouts, novel Φ)", "ood0": "new ID layouts"}
#: The checks of each success criterion: (success, STL, collisions, kinematics). STL (exact
#: ρ > 0) is the same check in both.
CRITERIA: dict[str, tuple[str, str, str, str]] = {
    "success": ("success", "stl_ok", "collision_free", "feasible"),
    "success_authors": (
        "success_authors",
        "stl_ok",
        "collision_free_authors",
        "feasible_authors",
    ),
}
#: Row labels of the criteria in the tables and the chart.
CRITERION_LABELS: dict[str, str] = {"success": "strict", "success_authors": "authors'"}
#: Rates reported per cell (percent of episodes for which the check holds).
RATES: tuple[str, ...] = tuple(dict.fromkeys(c for checks in CRITERIA.values() for c in checks))
#: What each criterion means, recorded in ``results.json``.
CRITERIA_DEFINITIONS: dict[str, dict[str, Any]] = {
    "success": {
        "stl": "exact robustness > 0",
        "collisions": "robot footprint disc swept along every segment, inside the arena",
        "max_step": "task d_max",
        "max_turn": "task dpsi_max",
    },
    "success_authors": {
        "stl": "exact robustness > 0",
        "collisions": "waypoints as points outside every obstacle polygon, inside the arena "
        "inset by arena_inset",
        "arena_inset": AUTHORS_ARENA_INSET,
        "max_step": AUTHORS_MAX_STEP,
        "max_turn": AUTHORS_MAX_TURN,
    },
}
#: TSP statistics reported per cell.
TSP_STATS: tuple[str, ...] = ("triggered", "repaired", "mean_displacement", "max_displacement")


class EvalError(WarehouseSTLError, ValueError):
    """Evaluation input that cannot be used (missing folder, unknown split, bad prediction)."""


@dataclass(frozen=True)
class Score:
    """The verdicts of one trajectory under both criteria."""

    success: bool  # strict success: stl_ok, collision_free and feasible
    stl_ok: bool  # exact robustness > 0 (shared by both criteria)
    collision_free: bool  # swept footprint clear of obstacles, inside the arena
    feasible: bool  # every step within d_max and every turn within dpsi_max
    success_authors: bool  # the authors' success: stl_ok and the two checks below
    collision_free_authors: bool  # waypoints outside obstacles, 0.5 m inside the walls
    feasible_authors: bool  # steps <= 1.65 m, turns <= 0.75 rad
    robustness: float  # exact robustness (NaN for a non-finite prediction)

    @classmethod
    def of(cls, cert: Certificate, authors: AuthorsCertificate) -> Score:
        """The score of a strict certificate and the authors' one of the same trajectory."""
        return cls(
            success=cert.success,
            stl_ok=cert.stl_ok,
            collision_free=cert.collision_free,
            feasible=cert.feasible,
            success_authors=authors.success,
            collision_free_authors=authors.collision_free,
            feasible_authors=authors.feasible,
            robustness=cert.robustness,
        )


#: The score of a prediction with non-finite values: it fails every check.
_NON_FINITE = Score(False, False, False, False, False, False, False, math.nan)


@dataclass(frozen=True)
class EpisodeScore:
    """How one episode's prediction (and its TSP repair) scored."""

    episode_id: str  # e.g. "test_000012"
    split: str  # corpus split
    subset: str  # STL subset (table column)
    predicted: Score  # the raw prediction
    repaired: Score | None = None  # after TSP (None without TSP)
    tsp_triggered: int = 0  # times TSP's trigger fired
    tsp_segments: int = 0  # segments TSP replaced
    tsp_mean_displacement: float = 0.0  # mean over poses of the position change, metres
    tsp_max_displacement: float = 0.0  # largest position change, metres


def _pct(values: Sequence[bool]) -> float | None:
    return None if not values else 100.0 * float(np.mean(values))


def _mean(values: Sequence[float]) -> float | None:
    finite = [v for v in values if math.isfinite(v)]
    return None if not finite else float(np.mean(finite))


@dataclass
class EvalResult:
    """Per-episode scores of one predictor on some splits, and their tables."""

    predictor: str  # method name (table row)
    checkpoint: str  # checkpoint path ("" when none)
    data_root: str  # corpus folder
    splits: tuple[str, ...]  # evaluated splits, in order
    scores: list[EpisodeScore] = field(default_factory=list)  # one per evaluated episode
    tsp_config: dict[str, Any] | None = None  # TspConfig used (None without TSP)
    seed: int = 0  # seed of the TSP generators

    # -- aggregation ---------------------------------------------------------------------------

    def _cells(self) -> Iterator[tuple[str, str, list[EpisodeScore]]]:
        for split in self.splits:
            in_split = [s for s in self.scores if s.split == split]
            for subset in (*stl.SUBSETS, ALL):
                yield split, subset, [s for s in in_split if subset in (ALL, s.subset)]

    def _table(self, value: Any) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {split: {} for split in self.splits}
        for split, subset, cell in self._cells():
            out[split][subset] = value(cell)
        return out

    def counts(self) -> dict[str, dict[str, int]]:
        """Episodes per split × subset (and ``all``)."""
        return self._table(len)

    def rate(self, check: str, repaired: bool = False) -> dict[str, dict[str, float | None]]:
        """Percent of episodes passing ``check`` (one of :data:`RATES`) per split × subset."""
        if check not in RATES:
            raise EvalError(f"unknown check {check!r} (expected one of {RATES})")
        if repaired and self.tsp_config is None:
            raise EvalError("this evaluation ran without TSP")

        def value(cell: list[EpisodeScore]) -> float | None:
            picked = [s.repaired if repaired else s.predicted for s in cell]
            return _pct([getattr(p, check) for p in picked if p is not None])

        return self._table(value)

    @property
    def success(self) -> dict[str, dict[str, float | None]]:
        """Success rate in percent per split × subset (``None`` for an empty cell)."""
        return self.rate("success")

    def mean_robustness(self, repaired: bool = False) -> dict[str, dict[str, float | None]]:
        """Mean exact robustness per split × subset."""

        def value(cell: list[EpisodeScore]) -> float | None:
            picked = [s.repaired if repaired else s.predicted for s in cell]
            return _mean([p.robustness for p in picked if p is not None])

        return self._table(value)

    def tsp_stats(self) -> dict[str, dict[str, dict[str, float | None]]]:
        """TSP trigger/repair rates (percent of episodes) and displacements per cell."""
        if self.tsp_config is None:
            raise EvalError("this evaluation ran without TSP")
        stats: dict[str, Any] = {
            "triggered": lambda c: _pct([s.tsp_triggered > 0 for s in c]),
            "repaired": lambda c: _pct([s.tsp_segments > 0 for s in c]),
            "mean_displacement": lambda c: _mean([s.tsp_mean_displacement for s in c]),
            "max_displacement": lambda c: (
                None if not c else float(max(s.tsp_max_displacement for s in c))
            ),
        }
        return {name: self._table(fn) for name, fn in stats.items()}

    # -- output --------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """The content of ``results.json``."""
        out: dict[str, Any] = {
            "format": RESULTS_FORMAT,
            "predictor": self.predictor,
            "checkpoint": self.checkpoint,
            "data_root": self.data_root,
            "splits": list(self.splits),
            "subsets": list(stl.SUBSETS),
            "seed": self.seed,
            "criteria": CRITERIA_DEFINITIONS,
            "n": self.counts(),
        }
        for check in RATES:
            out[check] = self.rate(check)
        out["mean_robustness"] = self.mean_robustness()
        if self.tsp_config is None:
            out["tsp"] = None
        else:
            tsp: dict[str, Any] = {"config": dict(self.tsp_config)}
            for check in RATES:
                tsp[check] = self.rate(check, repaired=True)
            tsp["mean_robustness"] = self.mean_robustness(repaired=True)
            tsp.update(self.tsp_stats())
            out["tsp"] = tsp
        out["episodes"] = [
            {
                k: v
                for k, v in asdict(s).items()
                if s.repaired is not None or not k.startswith("tsp")
            }
            for s in self.scores
        ]
        return out

    def to_markdown(self) -> str:
        """Table I (success in percent, a row per criterion) and the separate checks per split."""
        lines = [_table_header(), _table_rule()]
        lines.extend(_table_rows(self.to_dict()))
        lines += ["", _details_header(self.tsp_config is not None)]
        lines.extend(_details_rows(self.to_dict()))
        if self.tsp_config is not None:
            lines += ["", TSP_LEGEND]
        return "\n".join(lines) + "\n"

    def to_csv(self) -> str:
        """One row per method × split × subset with every rate."""
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        header = ["method", "split", "subset", "n", *RATES, "mean_robustness", *TSP_STATS]
        writer.writerow(header)
        data = self.to_dict()
        runs = [(data["predictor"], data, None)]
        if data["tsp"] is not None:
            runs.append((f"{data['predictor']} + TSP", data["tsp"], data["tsp"]))
        for method, source, tsp in runs:
            for split in self.splits:
                for subset in (*stl.SUBSETS, ALL):
                    row = [method, split, subset, data["n"][split][subset]]
                    row += [_fmt_csv(source[c][split][subset]) for c in RATES]
                    row.append(_fmt_csv(source["mean_robustness"][split][subset]))
                    row += [
                        "" if tsp is None else _fmt_csv(tsp[s][split][subset]) for s in TSP_STATS
                    ]
                    writer.writerow(row)
        return buf.getvalue()

    def write(self, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
        """Write ``results.md``, ``results.csv`` and ``results.json`` into ``out_dir``."""
        folder = Path(out_dir)
        folder.mkdir(parents=True, exist_ok=True)
        files = {
            "md": (folder / "results.md", self.to_markdown()),
            "csv": (folder / "results.csv", self.to_csv()),
            "json": (folder / "results.json", json.dumps(self.to_dict(), indent=2) + "\n"),
        }
        for path, text in files.values():
            write_atomic(path, text.encode("utf-8"))
        return {key: path for key, (path, _) in files.items()}


# -- tables ------------------------------------------------------------------------------------


def split_label(split: str) -> str:
    """The Table I column label of the whole of ``split``."""
    if split in SPLIT_LABELS:
        return SPLIT_LABELS[split]
    m = re.fullmatch(r"ood(\d+)", split)
    return f"OOD-{m.group(1)} (All)" if m else split


def _table_splits() -> tuple[str, ...]:
    """Splits of Table I's whole-split columns: ``test`` first, then the other eval splits."""
    return (TABLE_ID_SPLIT, *(s for s in EVAL_SPLITS if s != TABLE_ID_SPLIT))


def _columns() -> list[str]:
    return [*stl.SUBSETS, *(split_label(s) for s in _table_splits())]


def _table_header() -> str:
    return "| Method | Criterion | " + " | ".join(_columns()) + " |"


def _table_rule() -> str:
    return "|---|---|" + "---:|" * len(_columns())


def _fmt(value: float | None) -> str:
    return "—" if value is None else f"{value:.2f}"


def _fmt_csv(value: float | None) -> str:
    return "" if value is None else f"{value:.6g}"


def _row_values(success: Mapping[str, Mapping[str, float | None]]) -> list[float | None]:
    test = success.get(TABLE_ID_SPLIT, {})
    values = [test.get(s) for s in (*stl.SUBSETS, ALL)]
    values += [success.get(split, {}).get(ALL) for split in _table_splits()[1:]]
    return values


def _runs(data: Mapping[str, Any]) -> list[tuple[str, Mapping[str, Any]]]:
    """``(method, rates)`` of a run: the raw predictions, then the TSP repairs if any."""
    runs = [(str(data["predictor"]), data)]
    if data.get("tsp"):
        runs.append((f"{data['predictor']} + TSP", data["tsp"]))
    return runs


def _table_rows(data: Mapping[str, Any]) -> list[str]:
    return [
        f"| {name} | {CRITERION_LABELS[criterion]} | "
        + " | ".join(_fmt(v) for v in _row_values(source[criterion]))
        + " |"
        for name, source in _runs(data)
        for criterion in CRITERIA
    ]


_DETAIL_LABELS: dict[str, str] = {
    "success": "Success",
    "stl_ok": "STL",
    "collision_free": "Collision-free",
    "feasible": "Feasible",
    "success_authors": "Success (authors')",
    "collision_free_authors": "Collision-free (authors')",
    "feasible_authors": "Feasible (authors')",
}


#: What the TSP columns of the details table count (printed under it).
TSP_LEGEND = (
    "TSP triggered: % of episodes in which TSP's trigger fired; TSP changed path: % of "
    "episodes in which TSP replaced at least one segment of the predicted path (a change, "
    "not a success: the `+ TSP` rows give the success after TSP); displacements: how far "
    "TSP moved the path's poses (mean, max), in metres."
)


def _details_header(with_tsp: bool) -> str:
    cols = ["Method", "Split", "n", *(_DETAIL_LABELS[c] for c in RATES), "Mean ρ"]
    if with_tsp:
        cols += ["TSP triggered", "TSP changed path", "Mean disp. (m)", "Max disp. (m)"]
    return "| " + " | ".join(cols) + " |\n|---|---|" + "---:|" * (len(cols) - 2)


def _details_rows(data: Mapping[str, Any]) -> list[str]:
    runs = [(data["predictor"], data, False)]
    if data.get("tsp"):
        runs.append((f"{data['predictor']} + TSP", data["tsp"], True))
    lines = []
    for name, source, is_tsp in runs:
        for split in data["splits"]:
            cells = [name, split, str(data["n"][split][ALL])]
            cells += [_fmt(source[c][split][ALL]) for c in RATES]
            rho = source["mean_robustness"][split][ALL]
            cells.append("—" if rho is None else f"{rho:.3f}")
            if data.get("tsp"):
                if is_tsp:
                    tsp = data["tsp"]
                    cells += [_fmt(tsp["triggered"][split][ALL]), _fmt(tsp["repaired"][split][ALL])]
                    cells += [
                        "—" if tsp[k][split][ALL] is None else f"{tsp[k][split][ALL]:.3f}"
                        for k in ("mean_displacement", "max_displacement")
                    ]
                else:
                    cells += [""] * 4
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def markdown_table(results: Iterable[EvalResult | Mapping[str, Any]]) -> str:
    """Table I with a row per criterion for each run (and for each run + TSP)."""
    lines = [_table_header(), _table_rule()]
    for r in results:
        lines.extend(_table_rows(r.to_dict() if isinstance(r, EvalResult) else r))
    return "\n".join(lines) + "\n"


# -- files -------------------------------------------------------------------------------------


def load_results(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A ``results.json`` written by :meth:`EvalResult.write` (or its folder)."""
    p = Path(path)
    if p.is_dir():
        p = p / "results.json"
    try:
        data = loads_bounded(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise EvalError(f"no results file at {p}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise EvalError(f"{p} is not valid JSON: {exc}") from None
    except JsonDepthError as exc:
        raise EvalError(f"{p}: its JSON nests too deeply to be a results.json ({exc})") from None
    if not isinstance(data, dict) or "format" not in data:
        raise EvalError(f"{p} is not a results.json of smsp eval")
    if data["format"] != RESULTS_FORMAT:
        raise EvalError(
            f"{p} is a format-{data['format']} results.json, this version reads format "
            f"{RESULTS_FORMAT} (strict and authors' criteria): re-run smsp eval"
        )
    if not all(c in data for c in CRITERIA):
        raise EvalError(f"{p} lacks {' or '.join(CRITERIA)}: not a complete results.json")
    return data


def plot_comparison(
    results: Sequence[EvalResult | str | os.PathLike[str]], out_png: str | os.PathLike[str]
) -> Path:
    """Grouped bar charts of Table I's columns, one bar per run (and per run + TSP): the strict
    success on top, the authors' criteria below, on the same axes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not results:
        raise EvalError("plot_comparison needs at least one result")
    runs: list[tuple[str, Mapping[str, Any]]] = []
    for r in results:
        runs.extend(_runs(r.to_dict() if isinstance(r, EvalResult) else load_results(r)))
    columns = _columns()
    x = np.arange(len(columns))
    width = 0.8 / len(runs)
    fig = Figure(figsize=(max(8.0, 1.1 * len(columns)), 8.0), dpi=120)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(CRITERIA), 1, sharex=True)
    for ax, criterion in zip(axes, CRITERIA, strict=True):
        for i, (name, source) in enumerate(runs):
            values = _row_values(source[criterion])
            heights = [np.nan if v is None else v for v in values]
            ax.bar(x - 0.4 + width * (i + 0.5), heights, width, label=name, color=f"C{i % 10}")
        ax.set_title(_CHART_TITLES[criterion], fontsize="medium")
        ax.set_ylabel("success rate (%)")
        ax.set_ylim(0, 100)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize="small")
    axes[-1].set_xticks(x, columns, rotation=20, ha="right")
    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    write_atomic(out, buf.getvalue())
    return out


_CHART_TITLES: dict[str, str] = {
    "success": "strict: exact ρ > 0, swept footprint collision-free, task limits",
    "success_authors": (
        f"authors' criteria: exact ρ > 0, waypoints clear, {AUTHORS_ARENA_INSET:g} m inside "
        f"the walls, steps ≤ {AUTHORS_MAX_STEP:g} m, turns ≤ {AUTHORS_MAX_TURN:g} rad"
    ),
}


# -- evaluation --------------------------------------------------------------------------------


def _episode_files(root: Path, split: str) -> list[Path]:
    files = split_episode_files(root, split)
    if not files:
        raise EvalError(f"no episode files (*.mcap) in {root / split}")
    return files


def _batches(paths: Sequence[Path], size: int) -> Iterator[tuple[int, list[Path]]]:
    for start in range(0, len(paths), size):
        yield start, list(paths[start : start + size])


def _score(traj: np.ndarray, ep: Episode, formula: stl.Formula) -> Score:
    if not np.all(np.isfinite(traj)):
        return _NON_FINITE
    cert = ep.certify(traj, formula)
    authors = certify_authors(traj, formula, ep.regions, ep.obstacles, ep.arena, strict=cert)
    return Score.of(cert, authors)


def evaluate(
    predictor: Predictor,
    data_root: str | os.PathLike[str],
    splits: Sequence[str] = EVAL_SPLITS,
    tsp: TspConfig | None = None,
    limit: int | None = None,
    progress: bool = True,
    *,
    batch_size: int = 8,
    seed: int = 0,
) -> EvalResult:
    """Score ``predictor`` on the episodes of ``splits`` under ``data_root``.

    ``limit`` keeps the first ``limit`` episode files (sorted by name) of each split. With
    ``tsp`` every prediction is also repaired, episode ``i`` of a split with a generator
    seeded by ``(seed, split, i)``, so results do not depend on batching. The corpus is read
    under a reader's lock (:func:`schemas.locks.folder_lock`): while a writer (a build, an
    export) holds it, the evaluation is refused with the writer's PID.
    """
    with folder_lock(data_root, "smsp eval", shared=True):
        return _evaluate(predictor, data_root, splits, tsp, limit, progress, batch_size, seed)


def _evaluate(
    predictor: Predictor,
    data_root: str | os.PathLike[str],
    splits: Sequence[str],
    tsp: TspConfig | None,
    limit: int | None,
    progress: bool,
    batch_size: int,
    seed: int,
) -> EvalResult:
    root = Path(data_root)
    if not root.is_dir():
        raise EvalError(f"corpus folder does not exist: {root}")
    if isinstance(splits, str):
        splits = [s for s in splits.split(",") if s]
    if not splits:
        raise EvalError("no splits to evaluate")
    for s in splits:
        try:
            split_spec(s)
        except ValueError as exc:
            raise EvalError(str(exc)) from None
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise EvalError(f"limit must be a positive integer, got {limit!r}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise EvalError(f"batch_size must be a positive integer, got {batch_size!r}")
    if tsp is not None and not isinstance(tsp, TspConfig):
        raise EvalError(f"tsp must be a TspConfig or None, got {type(tsp).__name__}")
    in_splits = {s: _episode_files(root, s) for s in dict.fromkeys(splits)}
    files = {s: paths[:limit] for s, paths in in_splits.items()}
    check_coverage = getattr(predictor, "check_coverage", None)
    if callable(check_coverage):  # a predictions file: refuse a missing episode before scoring
        check_coverage(files, [p.stem for paths in in_splits.values() for p in paths])
    result = EvalResult(
        predictor=predictor.name,
        checkpoint=getattr(predictor, "checkpoint", "") or "",
        data_root=str(root),
        splits=tuple(files),
        tsp_config=None if tsp is None else tsp.to_dict(),
        seed=seed,
    )
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(map(len, files.values())), desc="eval", unit="ep", file=sys.stderr)
    try:
        for split, paths in files.items():
            for start, chunk in _batches(paths, batch_size):
                result.scores.extend(_evaluate_batch(predictor, split, start, chunk, tsp, seed))
                if bar is not None:
                    bar.update(len(chunk))
    finally:
        if bar is not None:
            bar.close()
    return result


def _evaluate_batch(
    predictor: Predictor,
    split: str,
    start: int,
    paths: list[Path],
    tsp: TspConfig | None,
    seed: int,
) -> list[EpisodeScore]:
    episodes = []
    for p in paths:
        try:
            episodes.append(read_episode(p, stream=False))
        except CorruptEpisodeError as exc:
            raise EvalError(str(exc)) from None
    # Episodes of one batch must share a horizon; split the batch where it changes.
    out: list[EpisodeScore] = []
    i = 0
    while i < len(episodes):
        j = i + 1
        while j < len(episodes) and episodes[j].horizon == episodes[i].horizon:
            j += 1
        preds = np.asarray(predictor.predict(episodes[i:j], paths[i:j]), dtype=np.float64)
        want = (j - i, episodes[i].horizon + 1, 3)
        if preds.shape != want:
            raise EvalError(f"{predictor.name} returned shape {preds.shape}, expected {want}")
        for k, (ep, traj) in enumerate(zip(episodes[i:j], preds, strict=True)):
            out.append(_evaluate_one(ep, traj, split, start + i + k, tsp, seed))
        i = j
    return out


def _evaluate_one(
    ep: Episode, traj: np.ndarray, split: str, index: int, tsp: TspConfig | None, seed: int
) -> EpisodeScore:
    if np.all(np.isfinite(traj[0])) and not np.allclose(traj[0], ep.start_pose, atol=1e-6):
        raise EvalError(
            f"{ep.episode_id}: predicted pose 0 {traj[0].tolist()} is not the start pose "
            f"{list(ep.start_pose)}"
        )
    formula = stl.parse(ep.formula, horizon=ep.horizon, regions=None)
    predicted = _score(traj, ep, formula)
    if tsp is None:
        return EpisodeScore(ep.episode_id, split, ep.subset, predicted)
    if not np.all(np.isfinite(traj)):
        return EpisodeScore(ep.episode_id, split, ep.subset, predicted, _NON_FINITE)
    rng = np.random.default_rng([seed, split_index(split), index])
    fixed = repair(traj, TspTask.from_episode(ep), rng, tsp)
    return EpisodeScore(
        ep.episode_id,
        split,
        ep.subset,
        predicted,
        _score(fixed.trajectory, ep, formula),
        tsp_triggered=fixed.triggered,
        tsp_segments=len(fixed.repaired),
        tsp_mean_displacement=fixed.mean_displacement,
        tsp_max_displacement=fixed.max_displacement,
    )


# -- command line ------------------------------------------------------------------------------


def add_eval_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``smsp eval``."""
    p = subparsers.add_parser(
        "eval", help="success rates per split and subset (the paper's Table I)"
    )
    p.add_argument("--checkpoint", default=None, help="checkpoint of the model predictor")
    add_corpus_argument(
        p, dest="data", aliases=("--data",), help="corpus folder (CORPUS/<split>/*.mcap)"
    )
    add_split_argument(
        p,
        default=",".join(EVAL_SPLITS),
        corpus="data",
        help="splits to evaluate: a comma list, repeatable, or all (the corpus's)",
    )
    p.add_argument("--tsp", action="store_true", help="also score TSP-repaired trajectories")
    p.add_argument(
        "--out", default=None, help="folder for results.md/.csv/.json (default: print only)"
    )
    p.add_argument(
        "--predictor",
        choices=PREDICTORS,
        default=None,
        help="what to score: a checkpoint (the default), the expert, standing still, or "
        "retrieval of the nearest training expert (CORPUS/train)",
    )
    p.add_argument(
        "--predictions",
        default=None,
        metavar="FILE",
        help="score the trajectories of a predictions file (.npz or .parquet, see "
        "models.prediction_files) instead of a predictor",
    )
    p.add_argument(
        "--name", default=None, help="method name in the tables (default: the predictor's)"
    )
    p.add_argument(
        "--limit", type=int, default=None, help="first N episodes of each split (default: all)"
    )
    p.add_argument("--device", default="cpu", help="model predictor device: cpu, cuda, cuda:N")
    p.add_argument("--batch-size", type=int, default=8, help="episodes per prediction batch")
    p.add_argument("--seed", type=int, default=0, help="seed of the TSP samplers")
    add_quiet_argument(p)
    p.set_defaults(run=run_eval)
    return p


def check_out_folder(out: str | os.PathLike[str]) -> Path:
    """``out`` if :meth:`EvalResult.write` can write into it: a folder, or a path whose
    nearest existing ancestor is a writable folder, holding no folder under a result name.
    Checked before an evaluation starts, so that its results are not lost at the end."""
    folder = Path(out)
    if folder.exists() and not folder.is_dir():
        raise EvalError(f"--out {folder} is a file, not a folder")
    probe = folder
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise EvalError(f"--out {folder}: {probe} is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise EvalError(f"--out {folder}: {probe} is not writable")
    for name in ("results.md", "results.csv", "results.json"):
        if (folder / name).is_dir():
            raise EvalError(f"--out {folder}: {folder / name} is a folder")
    return folder


def _predictor(args: argparse.Namespace) -> Predictor:
    """The predictor ``smsp eval`` scores: a predictions file, or one made by name."""
    predictions = getattr(args, "predictions", None)
    name = getattr(args, "name", None)
    if predictions is not None:
        if args.predictor is not None or args.checkpoint is not None:
            raise EvalError("--predictions scores a file: give no --predictor or --checkpoint")
        from models.prediction_files import PredictionsPredictor

        return PredictionsPredictor(predictions, name=name)
    predictor = make_predictor(
        args.predictor or "model", args.checkpoint, args.device, data_root=args.data
    )
    if name:
        predictor.name = name
    return predictor


def run_eval(args: argparse.Namespace) -> int:
    """Score a predictor on the evaluation splits (the paper's Table I)."""
    if args.limit is not None and args.limit < 1:
        raise EvalError(f"--limit must be a positive integer, got {args.limit}")
    if args.out is not None:
        check_out_folder(args.out)
    predictor = _predictor(args)
    splits = args.splits
    result = evaluate(
        predictor,
        args.data,
        splits=splits,
        tsp=TspConfig() if args.tsp else None,
        limit=args.limit,
        progress=not args.quiet,
        batch_size=args.batch_size,
        seed=args.seed,
    )
    print(result.to_markdown(), end="")
    if args.out is not None:
        written = result.write(args.out)
        print(f"wrote {', '.join(str(p) for p in written.values())}")
    return 0
