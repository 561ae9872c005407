"""The figures quoted in README.md, DATASET_CARD.md and docs/*.md are those of the benchmarks'
own output files (``results/benchmarks/*.json``, written by ``benchmarks/*.py --json``, and the
release's ``results/v1/release_figures.json``), rounded as printed.

Each :class:`Quote` is a piece of a document with ``{}`` where figures stand, and the values
that fill them, read from one file and formatted to the printed digits: the quote must appear
in the document as formatted. Editing a number in the text, or re-running a benchmark without
updating the text, makes the quote disappear and the test fail.

Every row of the README's Figures table either is backed, all its numbers quoted from files
(or named in the row's ``settings``: counts and targets the benchmark is run with, not
measured), and says the version it measured and whether the machine was under load; or is
listed in :data:`NOT_YET_BACKED`, with the numbers that have no file yet. The list is short:
the long benchmarks are run for a release, not for a docs change.

Reads files only.
"""

from __future__ import annotations

import ast
import json
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results" / "benchmarks"
RELEASE = ROOT / "results" / "v1" / "release_figures.json"


@cache
def load(name: str) -> dict[str, Any]:
    """A figures file: ``results/benchmarks/<name>.json``, or ``release`` for the v1 release."""
    path = RELEASE if name == "release" else RESULTS / f"{name}.json"
    return json.loads(path.read_text(encoding="utf-8"))


def figures(name: str) -> dict[str, Any]:
    """The measured values of a figures file (the release file holds only those)."""
    doc = load(name)
    return doc if name == "release" else doc["figures"]


@cache
def text_of(doc: str) -> str:
    """A document with its whitespace runs (line breaks included) made single spaces."""
    return re.sub(r"\s+", " ", (ROOT / doc).read_text(encoding="utf-8"))


@dataclass(frozen=True)
class V:
    """One value: ``get(figures)`` formatted with ``fmt`` (a format spec, as in f-strings)."""

    get: Callable[[dict[str, Any]], float]
    fmt: str
    run: bool = False  # read the file's ``run`` block instead of its figures

    def render(self, name: str) -> str:
        return format(self.get(load(name)["run"] if self.run else figures(name)), self.fmt)


@dataclass(frozen=True)
class Quote:
    """``text`` (``{}`` where each value stands) in ``doc``, its values from file ``name``;
    ``row`` names the README Figures row it belongs to, if any."""

    doc: str
    text: str
    name: str
    values: tuple[V, ...]
    row: str = ""

    def rendered(self) -> str:
        return self.text.format(*(v.render(self.name) for v in self.values))


def load_quote(doc: str, name: str, row: str = "") -> Quote:
    """The load a benchmark ran under, as its section (or Figures row) says it."""
    return Quote(
        doc,
        "load average {} at the start and {} at the end, {} CPU s in {} s of wall time",
        name,
        (
            V(lambda r: r["load_average"]["start"][0], ".0f", run=True),
            V(lambda r: r["load_average"]["end"][0], ".0f", run=True),
            V(lambda r: r["cpu_s"], ".1f", run=True),
            V(lambda r: r["wall_s"], ".0f", run=True),
        ),
        row=row,
    )


def load_word(run: dict[str, Any]) -> str:
    """How a figures row names the load its file was measured under."""
    return "under load" if run.get("under_load") else "idle"


def pct(get: Callable[[dict[str, Any]], float]) -> Callable[[dict[str, Any]], float]:
    """A share (0–1) as a percentage."""
    return lambda f: 100 * get(f)


def stage(name: str) -> dict[str, Any]:
    return figures("release")["stages"][name]


GIB, MIB = 2**30, 2**20
README, CARD, BENCH = "README.md", "DATASET_CARD.md", "docs/benchmarks.md"
TRAINING, CORPUS = "docs/training.md", "docs/corpus.md"

# The v1 release: results/v1/release_figures.json.
RELEASE_QUOTES = [
    Quote(
        README,
        "built in {} min on a shared machine ({} episodes/s, peak {} GiB), {} GiB; verified in "
        "{} min, exported in {} min, published to S3 in {} min, the `test` split downloaded in "
        "{} s",
        "release",
        (
            V(lambda f: f["stages"]["build"]["wall_s"] / 60, ".0f"),
            V(lambda f: f["stages"]["build"]["items"] / f["stages"]["build"]["wall_s"], ".2f"),
            V(lambda f: f["stages"]["build"]["peak_rss_bytes"] / GIB, ".2f"),
            V(lambda f: f["stages"]["build"]["bytes"] / GIB, ".1f"),
            V(lambda f: f["stages"]["verify"]["wall_s"] / 60, ".1f"),
            V(lambda f: f["stages"]["export"]["wall_s"] / 60, ".1f"),
            V(lambda f: f["stages"]["publish-s3"]["wall_s"] / 60, ".0f"),
            V(lambda f: f["stages"]["download"]["wall_s"], ".0f"),
        ),
        row="The `v1` release",
    ),
    Quote(
        README,
        "{} episodes",
        "release",
        (V(lambda f: f["stages"]["build"]["items"], ","),),
        row="The `v1` release",
    ),
    Quote(
        CARD,
        "`datagen build` {} min ({} episodes/s, peak {} GiB",
        "release",
        (
            V(lambda f: f["stages"]["build"]["wall_s"] / 60, ".0f"),
            V(lambda f: f["stages"]["build"]["items"] / f["stages"]["build"]["wall_s"], ".2f"),
            V(lambda f: f["stages"]["build"]["peak_rss_bytes"] / GIB, ".2f"),
        ),
    ),
    Quote(
        CARD,
        "`datagen verify` {} min ({} GiB), `datagen export` {} min ({} GiB), `datagen publish` "
        "to a folder {} min and to S3 (a local test server) {} min, `datagen download --split "
        "test` from that S3 {} s ({} "
        "GiB, every SHA-256 checked)",
        "release",
        (
            V(lambda f: f["stages"]["verify"]["wall_s"] / 60, ".1f"),
            V(lambda f: f["stages"]["verify"]["peak_rss_bytes"] / GIB, ".2f"),
            V(lambda f: f["stages"]["export"]["wall_s"] / 60, ".1f"),
            V(lambda f: f["stages"]["export"]["peak_rss_bytes"] / GIB, ".2f"),
            V(lambda f: f["stages"]["publish-folder"]["wall_s"] / 60, ".1f"),
            V(lambda f: f["stages"]["publish-s3"]["wall_s"] / 60, ".1f"),
            V(lambda f: f["stages"]["download"]["wall_s"], ".0f"),
            V(lambda f: f["stages"]["download"]["bytes"] / GIB, ".2f"),
        ),
    ),
    Quote(
        CARD,
        "Bytes per split: train {} GiB, val {}, test {}, ood0 {}, ood1 {}, ood2 {}, ood3 {}.",
        "release",
        tuple(
            V(lambda f, s=s: f["splits"][s]["bytes"] / GIB, ".2f")
            for s in ("train", "val", "test", "ood0", "ood1", "ood2", "ood3")
        ),
    ),
    Quote(
        BENCH,
        "| `datagen build --preset v1` (2 workers) | {} min | {} episodes | {} | {} GiB | {} | "
        "{} GiB |",
        "release",
        (
            V(lambda f: f["stages"]["build"]["wall_s"] / 60, ".1f"),
            V(lambda f: f["stages"]["build"]["items"], ","),
            V(lambda f: f["stages"]["build"]["items"] / f["stages"]["build"]["wall_s"], ".2f"),
            V(lambda f: f["stages"]["build"]["bytes"] / GIB, ".2f"),
            V(lambda f: stage("build")["bytes"] / MIB / stage("build")["wall_s"], ".1f"),
            V(lambda f: f["stages"]["build"]["peak_rss_bytes"] / GIB, ".2f"),
        ),
    ),
    *(
        Quote(
            BENCH,
            "| {} | {} | {} GiB | {} |",
            "release",
            (
                V(lambda f, s=s: s, ""),
                V(lambda f, s=s: f["splits"][s]["episodes"], ","),
                V(lambda f, s=s: f["splits"][s]["bytes"] / GIB, ".2f"),
                V(lambda f, s=s: f["splits"][s]["bytes"] / MIB / f["splits"][s]["episodes"], ".2f"),
            ),
        )
        for s in ("train", "val", "test", "ood0", "ood1", "ood2", "ood3")
    ),
]

# Training rate of the 0.4.0 defaults against 7c935b2 (bench_models --corpus --baseline).
TRAINING_QUOTES = [
    Quote(
        README,
        "geometry {} vs {} ({}×), S-MSP {} vs {} ({}×), baseline {} vs {} ({}×)",
        "bench_models_training",
        tuple(
            V(lambda f, m=m, k=k: f["models"][m]["later_samples_per_s"][k], fmt)
            for m in ("smsp, geometry encoder", "smsp", "baseline")
            for k, fmt in (("new", ".1f"), ("baseline", ".1f"), ("best_ratio", ".2f"))
        ),
        row="Training rate",
    ),
    *(
        Quote(
            BENCH,
            f"| {label} | " + " | ".join(["{}", "{}", "{}× ({}×)"] * 2 + ["{}", "{}"]) + " |",
            "bench_models_training",
            tuple(
                V(lambda f, m=m, p=p, k=k: f["models"][m][p][k], fmt)
                for p in ("epoch1_samples_per_s", "later_samples_per_s")
                for k, fmt in (
                    ("new", ".1f"),
                    ("baseline", ".1f"),
                    ("best_ratio", ".2f"),
                    ("paired_ratio", ".2f"),
                )
            )
            + tuple(
                V(lambda f, m=m, k=k: f["models"][m]["cpu_ms_per_sample"][k], ".1f")
                for k in ("new", "baseline")
            ),
        )
        for label, m in (
            ("baseline", "baseline"),
            ("S-MSP", "smsp"),
            ("S-MSP, geometry encoder", "smsp, geometry encoder"),
        )
    ),
]

# Rendered and geometry-only builds (bench_build --geometry-only).
GEOMETRY_QUOTES = [
    Quote(
        BENCH,
        f"| {name} | {{}} | {{}} | {{}} | " + " | ".join(["{}"] * 6) + " |",
        "bench_build_geometry",
        (
            V(lambda f, n=name: f["builds"][n]["wall_s"], ".1f"),
            V(lambda f, n=name: f["builds"][n]["episodes_per_s"], ".2f"),
            V(lambda f, n=name: f["builds"][n]["mib_per_episode_mean"], ".3f"),
        )
        + tuple(
            V(lambda f, n=name, s=s: f["builds"][n]["ms_per_episode_by_stage"][s], ".0f")
            for s in ("layout", "render", "plan", "stream", "encode", "write")
        ),
    )
    for name in ("rendered", "geometry-only")
]

# The models' fit of 8 episodes (bench_overfit), the tiny default.
OVERFIT_QUOTES = [
    Quote(
        README,
        "the parallel, six-path `tiny` default of 0.4.0 {} % (seeds {}–{})",
        "bench_overfit",
        (
            V(lambda f: _mean(f, "smsp", "success"), ".1f"),
            V(lambda f: min(r["seed"] for r in f["rows"] if r["model"] == "smsp"), "d"),
            V(lambda f: max(r["seed"] for r in f["rows"] if r["model"] == "smsp"), "d"),
        ),
        row="Do the models learn?",
    ),
    Quote(
        TRAINING,
        "the default, parallel with K = 6 and the summed barrier, {} / {} / {} % at {} m (seeds "
        "{}–{})",
        "bench_overfit",
        (
            V(lambda f: _mean(f, "smsp", "success"), ".1f"),
            V(lambda f: _mean(f, "smsp", "stl_ok"), ".0f"),
            V(lambda f: _mean(f, "smsp", "collision_free"), ".0f"),
            V(lambda f: _mean(f, "smsp", "error_m"), ".2f"),
            V(lambda f: min(r["seed"] for r in f["rows"] if r["model"] == "smsp"), "d"),
            V(lambda f: max(r["seed"] for r in f["rows"] if r["model"] == "smsp"), "d"),
        ),
    ),
]


def _mean(f: dict[str, Any], model: str, key: str) -> float:
    """The mean over seeds of ``best.pt``'s ``key`` for ``model``."""
    rows = [r["best"][key] for r in f["rows"] if r["model"] == model]
    return sum(rows) / len(rows)


def formula(i: int, key: str) -> Callable[[dict[str, Any]], float]:
    return lambda f: f["formulas"][i][key]


# STL robustness (bench_stl).
STL_QUOTES = [
    load_quote(BENCH, "bench_stl"),
    Quote(
        README,
        "exact {}–{} µs per trace, smooth forward + backward {}–{} µs",
        "bench_stl",
        (
            V(lambda f: f["exact_us_per_trace"]["min"], ".3f"),
            V(lambda f: f["exact_us_per_trace"]["max"], ".3f"),
            V(lambda f: f["smooth_fwd_bwd_us_per_trace"]["min"], ".2f"),
            V(lambda f: f["smooth_fwd_bwd_us_per_trace"]["max"], ".2f"),
        ),
        row="STL robustness",
    ),
    *(
        Quote(
            BENCH,
            f"| {label} | {{}} | {{}} | {{}} |",
            "bench_stl",
            (
                V(formula(i, "exact_us_per_trace"), ".3f"),
                V(formula(i, "reference_us_per_trace"), ".1f"),
                V(formula(i, "smooth_fwd_bwd_us_per_trace"), ".2f"),
            ),
        )
        for i, label in enumerate(
            (
                "`F[11,15](agent in C)`",
                "`G[19,22](agent in B)`",
                "`(F[18,28](C) or G[19,22](B)) and F[14,28](B)`",
                "`… and F[32,77](A)`",
            )
        )
    ),
]

# Rendering (bench_render).
RENDER_QUOTES = [
    load_quote(BENCH, "bench_render"),
    Quote(
        README,
        "static views {} s per layout; a stream frame with the composited robot {} s ({}× faster "
        "than re-rendering)",
        "bench_render",
        (
            V(lambda f: f["static_views_s_per_layout"], ".3f"),
            V(lambda f: f["stream_frame_composited_s"], ".4f"),
            V(lambda f: f["composited_speedup"], ".0f"),
        ),
        row="Rendering",
    ),
    Quote(
        BENCH,
        "| static views per layout | {} | | stream frame, full re-render | {} | | stream frame, "
        "composited robot ({} pixels differ of {} M) | {} ({}× faster) |",
        "bench_render",
        (
            V(lambda f: f["static_views_s_per_layout"], ".3f"),
            V(lambda f: f["stream_frame_full_s"], ".3f"),
            V(lambda f: f["pixels_differing"], "d"),
            V(lambda f: f["pixels_compared"] / 1e6, ".1f"),
            V(lambda f: f["stream_frame_composited_s"], ".4f"),
            V(lambda f: f["composited_speedup"], ".0f"),
        ),
    ),
]


def on(key: str) -> Callable[[dict[str, Any]], float]:
    return lambda f: f["clearance_on"][key]


def off(key: str) -> Callable[[dict[str, Any]], float]:
    return lambda f: f["clearance_off"][key]


# The expert planner (bench_expert): both settings of the preferred clearance, interleaved.
EXPERT_QUOTES = [
    load_quote(BENCH, "bench_expert"),
    Quote(
        README,
        "{} tasks | 0.4.0, {}, the preferred {} m clearance on (the default): {} % "
        "accepted, planning median {} s; median minimum swept clearance {} m (clearance off: "
        "planning median {} s, clearance {} m)",
        "bench_expert",
        (
            V(lambda f: f["tasks"], "d"),
            V(load_word, "s", run=True),
            V(lambda f: f["preferred_clearance_m"], "g"),
            V(pct(lambda f: f["default_config"]["accepted_share"]), ".1f"),
            V(lambda f: f["default_config"]["planning_s_median"], ".3f"),
            V(on("min swept clearance, median (m)"), ".3f"),
            V(off("planning time, median (s)"), ".3f"),
            V(off("min swept clearance, median (m)"), ".3f"),
        ),
        row="Expert planner",
    ),
    Quote(
        BENCH,
        "accepted {} % (target ≥ 90 %; rejections are all `unreachable`), planning median {} s, "
        "p95 {} s (target median ≤ 0.2 s), minimum certified robustness {}",
        "bench_expert",
        (
            V(pct(lambda f: f["default_config"]["accepted_share"]), ".1f"),
            V(lambda f: f["default_config"]["planning_s_median"], ".3f"),
            V(lambda f: f["default_config"]["planning_s_p95"], ".3f"),
            V(lambda f: f["default_config"]["min_certified_rho"], ".2f"),
        ),
    ),
    Quote(
        BENCH,
        "| accepted | {} % | {} % |",
        "bench_expert",
        (
            V(pct(off("accepted (share of tasks)")), ".1f"),
            V(pct(on("accepted (share of tasks)")), ".1f"),
        ),
    ),
    Quote(
        BENCH,
        "| planning time, median / p95 (s) | {} / {} | {} / {} |",
        "bench_expert",
        (
            V(off("planning time, median (s)"), ".3f"),
            V(off("planning time, p95 (s)"), ".3f"),
            V(on("planning time, median (s)"), ".3f"),
            V(on("planning time, p95 (s)"), ".3f"),
        ),
    ),
    Quote(
        BENCH,
        "| min swept clearance, median / p10 / p90 (m) | {} / {} / {} | {} / {} / {} |",
        "bench_expert",
        tuple(
            V(side(f"min swept clearance, {q} (m)"), ".3f")
            for side in (off, on)
            for q in ("median", "p10", "p90")
        ),
    ),
    Quote(
        BENCH,
        "| episodes under 0.25 m | {} % | {} % |",
        "bench_expert",
        tuple(V(pct(side("episodes with min clearance < 0.25 m")), ".1f") for side in (off, on)),
    ),
    Quote(
        BENCH,
        "| episodes under 0.4 m in transit | {} % | {} % |",
        "bench_expert",
        tuple(V(pct(side("episodes with transit clearance < 0.4 m")), ".1f") for side in (off, on)),
    ),
    Quote(
        BENCH,
        "| certified ρ, median / min | {} / {} | {} / {} |",
        "bench_expert",
        tuple(V(side(f"certified ρ, {q}"), ".3f") for side in (off, on) for q in ("median", "min")),
    ),
]


def run_of(workers: str, key: str) -> Callable[[dict[str, Any]], float]:
    return lambda f: f["runs"][workers][key]


def stage_of(workers: str, s: str) -> Callable[[dict[str, Any]], float]:
    return lambda f: f["runs"][workers]["ms_per_episode_by_stage"][s]


STAGES = ("layout", "render", "plan", "stream", "encode", "write")

# The corpus build (bench_build, 1 and 2 workers).
BUILD_QUOTES = [
    load_quote(BENCH, "bench_build"),
    Quote(
        README,
        "{} episodes | generator 0.4.0, idle: {} episodes/s with 2 workers ({}× one worker",
        "bench_build",
        (
            V(lambda f: f["runs"]["2"]["episodes"], "d"),
            V(run_of("2", "episodes_per_s"), ".2f"),
            V(lambda f: f["speedup_over_first"]["2"], ".2f"),
        ),
        row="Corpus build",
    ),
    *(
        Quote(
            BENCH,
            f"| {w} | {{}} | " + " / ".join(["{}"] * 6) + " |",
            "bench_build",
            (V(run_of(w, "episodes_per_s"), ".2f"),)
            + tuple(V(stage_of(w, s), ".0f") for s in STAGES),
        )
        for w in ("1",)
    ),
    Quote(
        BENCH,
        "| 2 | {} ({}× one worker) | " + " / ".join(["{}"] * 6) + " |",
        "bench_build",
        (
            V(run_of("2", "episodes_per_s"), ".2f"),
            V(lambda f: f["speedup_over_first"]["2"], ".2f"),
        )
        + tuple(V(stage_of("2", s), ".0f") for s in STAGES),
    ),
    Quote(
        BENCH,
        "{}× faster than recording 80 s episodes in real time",
        "bench_build",
        (V(lambda f: f["faster_than_real_time"], ".0f"),),
    ),
]


def model(name: str, key: str) -> Callable[[dict[str, Any]], float]:
    return lambda f: f["models"][name][key]


def ratio(key: str) -> Callable[[dict[str, Any]], float]:
    return lambda f: f["smsp_over_baseline"][key]


# Inference latency of the tiny models (bench_models without --corpus).
MODELS_QUOTES = [
    load_quote(BENCH, "bench_models"),
    Quote(
        BENCH,
        'Against the paper\'s "no added latency" (ratio ≤ 1.15): {} at batch 1, {} at batch 16.',
        "bench_models",
        (V(ratio("ms/traj b=1"), ".3f"), V(ratio("ms/traj b=16"), ".2f")),
    ),
    Quote(
        README,
        "S-MSP {}, baseline {} (ratio {}; {} at batch 16",
        "bench_models",
        (
            V(model("smsp", "ms/traj b=1"), ".1f"),
            V(model("baseline", "ms/traj b=1"), ".1f"),
            V(ratio("ms/traj b=1"), ".3f"),
            V(ratio("ms/traj b=16"), ".2f"),
        ),
        row="Models",
    ),
    *(
        Quote(
            BENCH,
            f"| {label} | {{}} | {{}} | {{}} |",
            "bench_models",
            (V(model("smsp", key), ".2f"), V(model("baseline", key), ".2f"), V(ratio(key), ".3f")),
        )
        for label, key in (
            ("ms per trajectory, batch 1", "ms/traj b=1"),
            ("ms per trajectory, batch 16", "ms/traj b=16"),
            ("training samples/s, teacher forcing 1", "train samples/s tf=1"),
            ("training samples/s, teacher forcing 0", "train samples/s tf=0"),
            ("parameters (M)", "parameters (M)"),
        )
    ),
]


def tsp(label: str, key: str) -> Callable[[dict[str, Any]], float]:
    return lambda f: next(c for c in f["configs"] if c["config"] == label)[key]


# The TSP safety filter (bench_tsp).
TSP_QUOTES = [
    load_quote(BENCH, "bench_tsp"),
    Quote(
        README,
        "{} perturbed experts | 0.4.0, {}: repairs {} % at {} ms per episode (M = {}; {} CPU ms)",
        "bench_tsp",
        (
            V(lambda f: f["cases"], "d"),
            V(load_word, "s", run=True),
            V(pct(tsp("default", "repaired_share")), ".0f"),
            V(tsp("default", "ms_per_episode"), ".0f"),
            V(tsp("default", "M"), "d"),
            V(tsp("default", "cpu_ms_per_episode"), ".0f"),
        ),
        row="TSP safety filter",
    ),
    Quote(
        BENCH,
        "repairs {} % at {} ms per episode ({} CPU ms; M = 64); {} % at {} ms ({} CPU ms) with "
        "M = 16",
        "bench_tsp",
        (
            V(pct(tsp("default", "repaired_share")), ".0f"),
            V(tsp("default", "ms_per_episode"), ".0f"),
            V(tsp("default", "cpu_ms_per_episode"), ".0f"),
            V(pct(tsp("M=16", "repaired_share")), ".0f"),
            V(tsp("M=16", "ms_per_episode"), ".0f"),
            V(tsp("M=16", "cpu_ms_per_episode"), ".0f"),
        ),
    ),
]

# The Parquet export (bench_export).
EXPORT_QUOTES = [
    load_quote(BENCH, "bench_export"),
    Quote(
        README,
        "{} CPU ms per episode; a row takes {} KiB against {} KiB for the episode file",
        "bench_export",
        (
            V(lambda f: f["cpu_ms_per_episode_later_rounds"], ".1f"),
            V(lambda f: f["parquet_kib_per_row"], ".1f"),
            V(lambda f: f["mcap_kib_per_episode"], ",.0f"),
        ),
        row="Parquet export",
    ),
    Quote(
        BENCH,
        "| `export_parquet` (read, row, write, hash) | {} | {} |",
        "bench_export",
        (
            V(lambda f: f["cpu_ms_per_episode_later_rounds"], ".1f"),
            V(lambda f: f["cpu_ms_per_episode_first_round"], ".1f"),
        ),
    ),
    Quote(
        BENCH,
        "({} ms per episode, not waiting for a core). A row takes {} KiB against {} KiB",
        "bench_export",
        (
            V(lambda f: f["wall_ms_per_episode_later_rounds"], ",.0f"),
            V(lambda f: f["parquet_kib_per_row"], ".1f"),
            V(lambda f: f["mcap_kib_per_episode"], ",.0f"),
        ),
    ),
]


def loader_row(row: str, side: str, key: str) -> Callable[[dict[str, Any]], float]:
    def get(f: dict[str, Any]) -> float:
        return next(r[key] for r in f["rows"] if r["row"] == row and r["side"] == side)

    return get


LOADER_DEFAULT = "make_loader, default (0 workers)"
LOADER_LIMIT = "decode limit, 2 thread(s)"


def of_limit(f: dict[str, Any]) -> float:
    limit = loader_row(LOADER_LIMIT, "", "samples_per_s")(f)
    return 100 * loader_row(LOADER_DEFAULT, "new", "samples_per_s")(f) / limit


def over_trainer(f: dict[str, Any]) -> float:
    trainer = max(f["trainer_samples_per_s"].values())
    return loader_row(LOADER_DEFAULT, "new", "samples_per_s")(f) / trainer


def clearance(config: str, key: str) -> Callable[[dict[str, Any]], float]:
    return lambda f: f[config][key]


# The expert's clearance as the card and the corpus docs give it (bench_expert, 300 tasks).
CLEARANCE_QUOTES = [
    Quote(
        CARD,
        "over {} benchmark tasks the median minimum swept clearance is {} m (p10 {} m, p90 {} m), "
        "{} % of episodes come within 0.25 m (only at zones or start poses next to racks) and "
        "{} % keep less than 0.4 m in transit (without the preference: {} m median, {} % under "
        "0.25 m",
        "bench_expert",
        (
            V(lambda f: f["tasks"], "d"),
            V(clearance("clearance_on", "min swept clearance, median (m)"), ".2f"),
            V(clearance("clearance_on", "min swept clearance, p10 (m)"), ".2f"),
            V(clearance("clearance_on", "min swept clearance, p90 (m)"), ".2f"),
            V(pct(clearance("clearance_on", "episodes with min clearance < 0.25 m")), ".0f"),
            V(pct(clearance("clearance_on", "episodes with transit clearance < 0.4 m")), ".1f"),
            V(clearance("clearance_off", "min swept clearance, median (m)"), ".2f"),
            V(pct(clearance("clearance_off", "episodes with min clearance < 0.25 m")), ".0f"),
        ),
    ),
    Quote(
        CORPUS,
        "the median minimum swept clearance is {} m",
        "bench_expert",
        (V(clearance("clearance_on", "min swept clearance, median (m)"), ".2f"),),
    ),
]

# The loader against another checkout's (bench_loader --baseline).
LOADER_QUOTES = [
    load_quote(BENCH, "bench_loader"),
    Quote(
        README,
        "the default `make_loader` at {} samples/s, {}× ({}× paired) the loaders of commit "
        "09bc40e, {} % of the 2-thread decode limit and {}× what the `tiny` trainer consumes",
        "bench_loader",
        (
            V(loader_row(LOADER_DEFAULT, "new", "samples_per_s"), ".0f"),
            V(loader_row(LOADER_DEFAULT, "new", "new_over_baseline_best"), ".2f"),
            V(loader_row(LOADER_DEFAULT, "new", "new_over_baseline_paired"), ".2f"),
            V(of_limit, ".0f"),
            V(over_trainer, ".1f"),
        ),
        row="Loading",
    ),
    *(
        Quote(
            BENCH,
            f"| {label} | {{}}, {{}} | {{}}, {{}} | {{}}× ({{}}×) |",
            "bench_loader",
            (
                V(loader_row(row, "new", "samples_per_s"), ".0f"),
                V(loader_row(row, "new", "cpu_ms_per_sample"), ".2f"),
                V(loader_row(row, "baseline", "samples_per_s"), ".0f"),
                V(loader_row(row, "baseline", "cpu_ms_per_sample"), ".2f"),
                V(loader_row(row, "new", "new_over_baseline_best"), ".2f"),
                V(loader_row(row, "new", "new_over_baseline_paired"), ".2f"),
            ),
        )
        for label, row in (
            ("`make_loader`, default (0 workers, one reading thread per CPU)", LOADER_DEFAULT),
            ("`make_loader`, `decode_threads=1`", "make_loader, decode_threads=1"),
            ("`make_loader`, 2 workers", "make_loader, 2 workers"),
        )
    ),
    Quote(
        BENCH,
        "reaches {} % of the 2-thread decode limit ({} samples/s) and {}× what the `tiny` "
        "trainer consumes ({} samples/s free-running, {} with teacher forcing)",
        "bench_loader",
        (
            V(of_limit, ".0f"),
            V(loader_row(LOADER_LIMIT, "", "samples_per_s"), ".0f"),
            V(over_trainer, ".1f"),
            V(lambda f: f["trainer_samples_per_s"]["teacher forcing 0"], ".1f"),
            V(lambda f: f["trainer_samples_per_s"]["teacher forcing 1"], ".1f"),
        ),
    ),
]


def campaign(name: str, kind: str) -> Callable[[dict[str, Any]], float]:
    """A fuzz campaign's reads that ended in ``kind``: "error", "ok" or "other"."""

    def get(f: dict[str, Any]) -> float:
        c = next(c for c in f["campaigns"] if c["name"] == name)
        counts = {"error": 0, "ok": 0, "other": 0}
        for reader in c["readers"].values():
            for outcome, n in reader["outcomes"].items():
                key = "error" if outcome.startswith("error") else "ok" if outcome == "ok" else ""
                counts[key or "other"] += n
        return counts[kind]

    return get


FUZZ_ROWS = (
    ("episode bytes flipped, cut, zeroed, spliced, inserted, deleted", "episode bytes"),
    ("index and record-header fields forged, CRCs recomputed", "forged index fields"),
    ("chunk contents forged, CRCs and offsets recomputed", "forged chunk contents"),
    ("metadata values forged, CRCs recomputed", "forged metadata values"),
    ("manifests mutated (parsed; 600 also listed and downloaded)", "hostile manifests"),
    ("HTTP servers: trickle, stall, reset, wrong length, redirects, …", "misbehaving servers"),
    ("formulas from a grammar-aware mutator", "STL formulas"),
)

# Hostile input given to every reader (bench_fuzz) and whole commands (bench_commands).
ROBUSTNESS_QUOTES = [
    load_quote(BENCH, "bench_fuzz"),
    Quote(
        README,
        "{} hostile inputs, {} reads: each ends in a project error naming the input or in a "
        "correct result, none in anything else",
        "bench_fuzz",
        (
            V(lambda f: sum(c["inputs"] for c in f["campaigns"]), ",d"),
            V(
                lambda f: sum(r["tried"] for c in f["campaigns"] for r in c["readers"].values()),
                ",d",
            ),
        ),
        row="Robustness to hostile input",
    ),
    *(
        Quote(
            BENCH,
            f"| {label} | {{}} | {{}} | {{}} | {{}} | {{}} |",
            "bench_fuzz",
            (
                V(
                    lambda f, n=name: next(c for c in f["campaigns"] if c["name"] == n)["inputs"],
                    ",d",
                ),
                V(
                    lambda f, n=name: len(
                        next(c for c in f["campaigns"] if c["name"] == n)["readers"]
                    ),
                    "d",
                ),
                V(campaign(name, "error"), ",d"),
                V(campaign(name, "ok"), ",d"),
                V(campaign(name, "other"), ",d"),
            ),
        )
        for label, name in FUZZ_ROWS
    ),
    load_quote(BENCH, "bench_commands"),
    Quote(
        README,
        "{} real CLI commands (concurrent pairs, kill -9 and rerun, odd names, padded frames, "
        "memory bombs, a small tmpfs): each ends in a checked correct result or a one-line "
        "error, none in anything else; peak RSS at most {} MiB",
        "bench_commands",
        (
            V(lambda f: f["all"]["cases"], "d"),
            V(lambda f: max(x["max_peak_rss_mib"] for x in f["families"]), ".0f"),
        ),
        row="Whole commands under hostile use",
    ),
    *(
        Quote(
            BENCH,
            f"| {family} | {{}} | {{}} | {{}} | {{}} | {{}} |",
            "bench_commands",
            tuple(
                V(
                    lambda f, fam=family, k=k: next(x for x in f["families"] if x["family"] == fam)[
                        k
                    ],
                    "d",
                )
                for k in ("cases", "correct", "error", "anything else")
            )
            + (
                V(
                    lambda f, fam=family: next(x for x in f["families"] if x["family"] == fam)[
                        "max_peak_rss_mib"
                    ],
                    ".0f",
                ),
            ),
        )
        for family in (
            "concurrent pairs",
            "kill -9, then rerun",
            "odd names",
            "padded frames",
            "memory bombs",
            "small tmpfs",
        )
    ),
    Quote(
        BENCH,
        "| all | {} | {} | {} | {} | |",
        "bench_commands",
        tuple(
            V(lambda f, k=k: f["all"][k], "d")
            for k in ("cases", "correct", "error", "anything else")
        ),
    ),
]

QUOTES: list[Quote] = [
    *RELEASE_QUOTES,
    *TRAINING_QUOTES,
    *GEOMETRY_QUOTES,
    *OVERFIT_QUOTES,
    *STL_QUOTES,
    *RENDER_QUOTES,
    *EXPERT_QUOTES,
    *BUILD_QUOTES,
    *MODELS_QUOTES,
    *TSP_QUOTES,
    *EXPORT_QUOTES,
    *LOADER_QUOTES,
    *CLEARANCE_QUOTES,
    *ROBUSTNESS_QUOTES,
]


@dataclass(frozen=True)
class Row:
    """A README Figures row backed by files: its numbers not quoted are ``settings``; it must
    say ``states`` (the version it measured, the load) — by default those of its files."""

    files: tuple[str, ...]
    settings: tuple[str, ...] = ()
    states: tuple[str, ...] | None = None
    unbacked: tuple[str, ...] = field(default=())


#: README Figures rows and what backs them, by the start of the row's first cell.
ROWS: dict[str, Row] = {
    "STL robustness": Row(("bench_stl",), settings=("10,000", "80", "20", "80")),
    "Rendering": Row(("bench_render",), settings=("4", "480", "720", "1")),
    "TSP safety filter": Row(("bench_tsp",)),
    "Expert planner": Row(("bench_expert",), settings=("1",)),
    "Corpus build": Row(("bench_build",), settings=("1",)),
    "Models": Row(("bench_models",), settings=("1", "1.15")),
    "Parquet export": Row(("bench_export",)),
    "Robustness to hostile input": Row(("bench_fuzz",), settings=("8",)),
    "Whole commands under hostile use": Row(("bench_commands",), settings=("9",)),
    "Loading": Row(("bench_loader",), settings=("96", "144", "8", "09bc40e", "2", "7")),
    "The `v1` release": Row(
        ("release",),
        settings=("13,200",),
        states=("generator 0.3.0", "shared machine"),
    ),
    "Training rate": Row(
        ("bench_models_training",),
        settings=("2", "7c935b2", "0.4.0"),
        # The loading work alone, measured under load on the models before 0.4.0: the printed
        # table of that run was not kept.
        unbacked=("1.36", "1.16", "1.15"),
    ),
    "Do the models learn?": Row(
        ("bench_overfit",),
        settings=("8", "400", "0.3.0", "3", "0", "1"),
        # The autoregressive decoder's seed-0 run and 0.3.0's three seeds: no file kept.
        unbacked=("87.5", "95.8"),
    ),
}

#: README Figures rows no file backs yet: their figures stay as the docs give them until the
#: benchmark is run again with ``--json`` (each takes from minutes to hours).
NOT_YET_BACKED: tuple[str, ...] = (
    "[Reading the formula against the map]",  # scripts/reproduce.py --profile cpu
)

#: Other figures of the documents with no file yet, checked to be still there so this list
#: stays honest: the cpu protocol's wall time, and the clearance of the 300-task planner run
#: (``bench_expert.py`` without ``--quick``; the file holds a 100-task run).
NOT_YET_BACKED_TEXT: tuple[tuple[str, str], ...] = (
    (TRAINING, "83 min for the whole run"),
    (TRAINING, "it took 47.4 min (baseline 18 min, S-MSP 21 min"),
)

NUMBER = re.compile(r"(?<![\w.,])(?:\d{1,3}(?:,\d{3})+|\d+)(?:\.\d+)?(?![\w.])")
VERSION = re.compile(r"\b\d+\.\d+\.\d+\b")


def figures_rows() -> list[list[str]]:
    """The README Figures table's rows, as lists of cells."""
    text = (ROOT / README).read_text(encoding="utf-8")
    section = text.split("\n## Figures\n", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| ")]
    return [[c.strip() for c in line.strip("|").split(" | ")] for line in rows[2:]]


def row_key(cells: list[str]) -> str:
    return cells[0].split("]")[0].lstrip("[")


def run_states(name: str) -> tuple[str, ...]:
    """What a row backed by ``name`` must say: its version, and "under load" or "idle"."""
    run = load(name)["run"]
    load_word = {True: "under load", False: "idle", None: ""}[run.get("under_load")]
    return tuple(s for s in (run["package_version"], load_word) if s)


@pytest.mark.parametrize("quote", QUOTES, ids=lambda q: f"{q.doc}:{q.text[:40]}")
def test_quote_matches_its_file(quote: Quote) -> None:
    rendered = quote.rendered()
    if rendered not in text_of(quote.doc):
        pytest.fail(
            f"{quote.doc} should say {rendered!r} (from {quote.name}'s figures file); "
            "update the text or re-run the benchmark"
        )


def test_every_figures_row_is_backed_or_listed() -> None:
    rows = figures_rows()
    assert len(rows) >= 10
    keys = [row_key(c) for c in rows]
    for listed in NOT_YET_BACKED:
        assert any(c[0].startswith(listed) for c in rows), f"{listed} is no longer a row"
    for key in ROWS:
        assert key in keys, f"ROWS names {key!r}, which the Figures table lacks"
    for cells, key in zip(rows, keys, strict=True):
        if any(cells[0].startswith(listed) for listed in NOT_YET_BACKED):
            assert key not in ROWS
            continue
        assert key in ROWS, f"Figures row {key!r}: back it with a figures file or list it"


@pytest.mark.parametrize("key", list(ROWS))
def test_figures_row_numbers_come_from_files(key: str) -> None:
    row = ROWS[key]
    cells = next(c for c in figures_rows() if row_key(c) == key)
    text = " | ".join(cells[:2])
    for state in row.states if row.states is not None else run_states(row.files[0]):
        assert state in text, f"Figures row {key!r} should say {state!r}"
    for quote in QUOTES:
        if quote.doc == README and quote.row == key:
            rendered = quote.rendered()
            assert rendered in text, f"Figures row {key!r} should say {rendered!r}"
            text = text.replace(rendered, " ")
    text = VERSION.sub(" ", re.sub(r"\]\([^)]*\)", "]", text))  # links and versions
    left = [n for n in NUMBER.findall(text) if n not in row.settings + row.unbacked]
    assert not left, f"Figures row {key!r}: numbers {left} come from no file"


@pytest.mark.parametrize(("doc", "text"), NOT_YET_BACKED_TEXT)
def test_unbacked_figures_are_still_there(doc: str, text: str) -> None:
    assert text in text_of(doc), f"{text!r} left {doc}: drop it from NOT_YET_BACKED_TEXT"


def test_files_say_what_they_measured() -> None:
    files = sorted(RESULTS.glob("*.json"))
    assert files
    for path in files:
        doc = json.loads(path.read_text(encoding="utf-8"))
        assert doc["benchmark"] and doc["figures"], path
        run = doc["run"]
        for key in ("command", "package_version", "generator_version", "date", "machine"):
            assert run.get(key), f"{path.name}: run.{key} missing"
        assert "commit" in run and "load_average" in run, path.name
        assert run["commit"] or run.get("commit_note"), f"{path.name}: no commit, no note"


def test_episode_dataset_signature_is_documented() -> None:
    tree = ast.parse((ROOT / "loaders" / "dataset.py").read_text(encoding="utf-8"))
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "EpisodeDataset")
    init = next(n for n in cls.body if isinstance(n, ast.FunctionDef) and n.name == "__init__")
    args = init.args.args[1:]
    defaults = [None] * (len(args) - len(init.args.defaults)) + list(init.args.defaults)
    params = [
        a.arg if d is None else f"{a.arg}={ast.unparse(d).replace(chr(39), chr(34))}"
        for a, d in zip(args, defaults, strict=True)
    ]
    documented = f"`loaders.EpisodeDataset({', '.join(params)})`"
    assert documented in text_of("docs/loading.md")
