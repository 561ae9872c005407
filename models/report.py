"""Reporting: the tables, the chart and the results files of an evaluation.

:func:`models.evaluate.evaluate` scores a predictor into a :class:`models.evaluate.EvalResult`;
this module formats one (or the content of its ``results.json``): :func:`results_markdown`
(Table I, a row per method and criterion, then the separate checks per split),
:func:`results_csv` (a row per method × split × subset), :func:`write_results` writes
``results.md``, ``results.csv`` and ``results.json`` and :func:`load_results` reads the last
back; :func:`markdown_table` puts runs in one Table I and :func:`plot_comparison` draws them
side by side, one panel per criterion.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from models.evaluate import (
    ALL,
    CRITERIA,
    RATES,
    RESULTS_FORMAT,
    TSP_STATS,
    EvalError,
    EvalResult,
)
from schemas import stl
from schemas.certify import AUTHORS_ARENA_INSET, AUTHORS_MAX_STEP, AUTHORS_MAX_TURN
from schemas.json_limits import JsonDepthError, loads_bounded
from schemas.manifest import write_atomic
from schemas.splits import EVAL_SPLITS

#: Table I columns: the five subsets and the whole of ``test``, then every other split of
#: :data:`schemas.splits.EVAL_SPLITS` (All), in that order.
TABLE_ID_SPLIT = "test"
#: Column labels of splits whose label is not ``OOD-<n> (All)``.
SPLIT_LABELS: dict[str, str] = {"test": "ID (seen layouts, novel Φ)", "ood0": "new ID layouts"}
#: Row labels of the criteria in the tables and the chart.
CRITERION_LABELS: dict[str, str] = {"success": "strict", "success_authors": "authors'"}
#: The names of the files :func:`write_results` writes, by kind.
RESULT_FILES: dict[str, str] = {"md": "results.md", "csv": "results.csv", "json": "results.json"}


def _data(result: EvalResult | Mapping[str, Any]) -> Mapping[str, Any]:
    """The ``results.json`` content of ``result``."""
    return result.to_dict() if isinstance(result, EvalResult) else result


# -- one evaluation ----------------------------------------------------------------------------


def results_markdown(result: EvalResult | Mapping[str, Any]) -> str:
    """Table I (success in percent, a row per criterion) and the separate checks per split.

    Args:
        result: an evaluation, or the content of its ``results.json``.
    """
    data = _data(result)
    with_tsp = data["tsp"] is not None
    lines = [_table_header(), _table_rule()]
    lines.extend(_table_rows(data))
    lines += ["", _details_header(with_tsp)]
    lines.extend(_details_rows(data))
    if with_tsp:
        lines += ["", TSP_LEGEND]
    return "\n".join(lines) + "\n"


def results_csv(result: EvalResult | Mapping[str, Any]) -> str:
    """One row per method × split × subset with every rate.

    Args:
        result: an evaluation, or the content of its ``results.json``.
    """
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    header = ["method", "split", "subset", "n", *RATES, "mean_robustness", *TSP_STATS]
    writer.writerow(header)
    data = _data(result)
    runs = [(data["predictor"], data, None)]
    if data["tsp"] is not None:
        runs.append((f"{data['predictor']} + TSP", data["tsp"], data["tsp"]))
    for method, source, tsp in runs:
        for split in data["splits"]:
            for subset in (*stl.SUBSETS, ALL):
                row = [method, split, subset, data["n"][split][subset]]
                row += [_fmt_csv(source[c][split][subset]) for c in RATES]
                row.append(_fmt_csv(source["mean_robustness"][split][subset]))
                row += ["" if tsp is None else _fmt_csv(tsp[s][split][subset]) for s in TSP_STATS]
                writer.writerow(row)
    return buf.getvalue()


def write_results(result: EvalResult, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """Write ``results.md``, ``results.csv`` and ``results.json`` into ``out_dir``.

    Returns:
        The path written for each of ``md``, ``csv`` and ``json``.
    """
    folder = Path(out_dir)
    folder.mkdir(parents=True, exist_ok=True)
    data = result.to_dict()
    texts = {
        "md": results_markdown(data),
        "csv": results_csv(data),
        "json": json.dumps(data, indent=2) + "\n",
    }
    paths = {key: folder / name for key, name in RESULT_FILES.items()}
    for key, text in texts.items():
        write_atomic(paths[key], text.encode("utf-8"))
    return paths


def check_out_folder(out: str | os.PathLike[str]) -> Path:
    """``out`` if :func:`write_results` can write into it: a folder, or a path whose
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
    for name in RESULT_FILES.values():
        if (folder / name).is_dir():
            raise EvalError(f"--out {folder}: {folder / name} is a folder")
    return folder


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
        lines.extend(_table_rows(_data(r)))
    return "\n".join(lines) + "\n"


# -- files ------------------------------------------------------------------------------------


def load_results(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A ``results.json`` written by :func:`write_results` (or its folder)."""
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
    # start-up time of the CLI: smsp imports this module, and matplotlib takes ~0.2 s to import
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
