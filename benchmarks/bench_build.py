"""Corpus build throughput: episodes per second with 1 and 2 workers, time per stage, bytes
per episode file.

Run: ``python benchmarks/bench_build.py [--episodes N] [--split S] [--workers 1,2]``. Builds
the same episodes (default settings: 4 views of 480×720, a stream frame every 10 steps, 8
episodes per layout) once per worker count, each in a fresh temporary folder, checks that
every run wrote identical bytes, and prints markdown tables. For format-3 episodes it also
prints what the viewers' point clouds cost per file: their bytes and the time to build them.
Run the same script with ``PYTHONPATH`` on an older checkout to measure that version.

``--geometry-only`` instead builds the same episodes twice with one worker, rendered and
geometry-only (``datagen build --no-render``), with a preset's content settings
(``--preset cpu``), checks that the geometry-only episodes are the rendered ones without their
images, and prints both side by side.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

from figures_file import FiguresFile, settings_of

from datagen.build import BuildConfig, BuildReport, build
from schemas import __version__
from schemas.cli import HelpFormatter
from schemas.manifest import load_manifest

STAGES = ("layout", "render", "plan", "stream", "encode", "write")
#: Seconds to record one episode in a simulator running in real time (T = 80 steps of 1 s).
REAL_TIME_EPISODE_S = 80.0
TARGET_EPISODES_PER_S = 2.0


def _run(
    out: Path,
    split: str,
    episodes: int,
    workers: int,
    seed: int,
    *,
    preset: str = "v1",
    render: bool = True,
) -> BuildReport:
    config = BuildConfig(
        out=out,
        splits=(split,),
        preset=preset,
        episodes=episodes,
        seed=seed,
        workers=workers,
        render=render,
        progress=False,
    )
    return build(config)


def _report(r: BuildReport, sizes: list[int]) -> dict:
    return {
        "wall_s": r.seconds,
        "episodes": r.built,
        "episodes_per_s": r.episodes_per_second,
        "ms_per_episode_by_stage": {s: 1000 * r.stage_seconds[s] / r.built for s in STAGES},
        "mib_per_episode_mean": statistics.mean(sizes) / (1 << 20),
    }


def compare_geometry_only(split: str, episodes: int, seed: int, preset: str) -> dict:
    """Rendered vs geometry-only build of the same episodes (one worker each), side by side.

    Returns:
        The figures of both builds, for the figures file.
    """
    from dataclasses import replace

    from schemas.episode import read_episode

    reports: dict[str, BuildReport] = {}
    sizes: dict[str, list[int]] = {}
    with tempfile.TemporaryDirectory(prefix="bench_build_") as tmp:
        for name, render in (("rendered", True), ("geometry-only", False)):
            out = Path(tmp) / name
            reports[name] = _run(out, split, episodes, 1, seed, preset=preset, render=render)
            files = [out / e.path for e in load_manifest(out).files if e.split]
            sizes[name] = [p.stat().st_size for p in files]
            if reports[name].failed or reports[name].built != episodes:
                raise SystemExit(f"{name}: built {reports[name].built}, {reports[name].failed}")
        same = True
        for path in sorted((Path(tmp) / "geometry-only" / split).glob("*.mcap")):
            geometry = read_episode(path)
            rendered = read_episode(Path(tmp) / "rendered" / split / path.name)
            same &= geometry == replace(
                rendered, images={}, stream=[], config_hash=geometry.config_hash
            )
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(
        f"{episodes} `{split}` episodes of `--preset {preset}` (seed {seed}), one worker; "
        f"{os.cpu_count()} CPU cores, load average {load} after the runs; geometry-only "
        f"episodes equal the rendered ones without images: {'yes' if same else 'NO'}\n"
    )
    print("| build | wall s | episodes/s | MiB per episode | " + " | ".join(STAGES) + " |")
    print("| --- | ---: | ---: | ---: | " + " | ".join("---:" for _ in STAGES) + " |")
    for name, r in reports.items():
        cells = " | ".join(f"{1000 * r.stage_seconds[s] / r.built:.0f}" for s in STAGES)
        mib = statistics.mean(sizes[name]) / (1 << 20)
        print(f"| {name} | {r.seconds:.1f} | {r.episodes_per_second:.2f} | {mib:.3f} | {cells} |")
    ratio = reports["geometry-only"].episodes_per_second / reports["rendered"].episodes_per_second
    print(f"\nStages in ms per episode. Geometry-only / rendered: {ratio:.1f}× episodes/s.")
    return {
        "mode": "geometry-only",
        "preset": preset,
        "split": split,
        "equal_without_images": same,
        "builds": {name: _report(r, sizes[name]) for name, r in reports.items()},
        "geometry_over_rendered_episodes_per_s": ratio,
    }


def main() -> None:
    record = FiguresFile("bench_build")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    ap.add_argument("--episodes", type=int, default=32, help="episodes per run")
    ap.add_argument("--split", default="train", help="split to build")
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    ap.add_argument("--seed", type=int, default=0, help="build seed")
    ap.add_argument(
        "--geometry-only",
        action="store_true",
        help="compare a rendered and a geometry-only build of the same episodes instead",
    )
    ap.add_argument(
        "--preset", default="cpu", help="content settings of --geometry-only (train layouts)"
    )
    record.add_argument(ap)
    args = ap.parse_args()
    if args.geometry_only:
        figures = compare_geometry_only(args.split, args.episodes, args.seed, args.preset)
        record.write(record.variant(args.json, "bench_build_geometry"), figures, settings_of(args))
        return
    counts = [int(w) for w in args.workers.split(",")]

    reports: dict[int, BuildReport] = {}
    digests: dict[int, list[str]] = {}
    with tempfile.TemporaryDirectory(prefix="bench_build_") as tmp:
        for workers in counts:
            out = Path(tmp) / f"w{workers}"
            reports[workers] = _run(out, args.split, args.episodes, workers, args.seed)
            digests[workers] = [e.sha256 for e in load_manifest(out).files if e.split]
        files = [out / e.path for e in load_manifest(out).files if e.split]
        sizes = [p.stat().st_size for p in files]
        clouds = _cloud_costs(files)
    identical = all(d == digests[counts[0]] for d in digests.values())
    for workers, report in reports.items():
        if report.failed or report.built != args.episodes:
            raise SystemExit(f"{workers} worker(s): built {report.built}, failed {report.failed}")

    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(
        f"{args.episodes} `{args.split}` episodes per run, default settings (4 views of "
        f"480×720, stream every 10 steps, 8 episodes per layout); {os.cpu_count()} CPU cores, "
        f"load average {load} after the runs; identical bytes across runs: "
        f"{'yes' if identical else 'NO'}\n"
    )
    print("| workers | wall s | episodes/s | wall s/episode | vs. 1 worker | vs. real time |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: |")
    base = reports[counts[0]].episodes_per_second
    for workers, r in reports.items():
        per_episode = r.seconds / r.built
        print(
            f"| {workers} | {r.seconds:.1f} | {r.episodes_per_second:.2f} | {per_episode:.3f} | "
            f"{r.episodes_per_second / base:.2f}× | {REAL_TIME_EPISODE_S / per_episode:.0f}× |"
        )

    print("\nWorker time per stage, milliseconds per episode (summed over workers):\n")
    print("| workers | " + " | ".join(STAGES) + " | total |")
    print("| ---: | " + " | ".join("---:" for _ in STAGES) + " | ---: |")
    for workers, r in reports.items():
        cells = [1000 * r.stage_seconds[s] / r.built for s in STAGES]
        print(f"| {workers} | " + " | ".join(f"{c:.0f}" for c in cells) + f" | {sum(cells):.0f} |")

    if len(counts) > 1:
        best = reports[max(counts)]
        ratio = best.episodes_per_second / base
        print(
            f"\n{max(counts)} workers / {counts[0]} worker: {ratio:.2f}× episodes/s; "
            f"target ≥ {TARGET_EPISODES_PER_S:.0f} episodes/s with 2 workers: "
            f"{'met' if best.episodes_per_second >= TARGET_EPISODES_PER_S else 'NOT met'} "
            f"({best.episodes_per_second:.2f})"
        )
    best = max(reports.values(), key=lambda r: r.episodes_per_second)
    print(
        f"Real-time recording takes ≥ {REAL_TIME_EPISODE_S:.0f} s per episode (T = 80 at "
        f"dt = 1 s); the fastest run takes {best.seconds / best.built:.3f} s: "
        f"{REAL_TIME_EPISODE_S * best.episodes_per_second:.0f}× faster."
    )

    mib = 1 << 20
    print(
        f"\nPer episode file (generator {__version__}): {statistics.mean(sizes) / mib:.3f} MiB "
        f"mean ({min(sizes) / mib:.3f}–{max(sizes) / mib:.3f}), write stage "
        f"{1000 * reports[counts[0]].stage_seconds['write'] / reports[counts[0]].built:.0f} ms "
        f"with {counts[0]} worker(s)."
    )
    if clouds is None:
        print("No point clouds for viewers in these files (format 2).")
    else:
        kib, ms = clouds
        print(
            f"Point clouds for viewers: their chunk {kib:.1f} KiB per file "
            f"({100 * kib * 1024 / statistics.mean(sizes):.1f} % of it; the footprint at every "
            f"step rides in the /tf chunks, so compare with an older build of the same seed for "
            f"the whole cost); the four clouds are built in {ms:.1f} ms per episode."
        )
    figures = {
        "mode": "workers",
        "split": args.split,
        "identical_bytes": identical,
        "runs": {str(w): _report(r, sizes) for w, r in reports.items()},
        "speedup_over_first": {str(w): r.episodes_per_second / base for w, r in reports.items()},
        "faster_than_real_time": REAL_TIME_EPISODE_S * best.episodes_per_second,
        "bytes_per_episode": {"mean": statistics.mean(sizes), "min": min(sizes), "max": max(sizes)},
        "cloud_chunk_kib": None if clouds is None else clouds[0],
        "cloud_build_ms": None if clouds is None else clouds[1],
    }
    record.write(args.json, figures, settings_of(args))


def _cloud_costs(files: list[Path]) -> tuple[float, float] | None:
    """KiB per file of the chunk that holds the static clouds, and ms to build all four
    clouds of an episode; None for files without them (format 2)."""
    try:
        from schemas import clouds
        from schemas.episode import ROBOT_FRAME, VIEWER_TOPICS, read_episode
    except ImportError:
        return None
    from mcap.reader import make_reader

    chunk_kib, seconds = [], []
    for path in files:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
        assert summary is not None
        ours = {c.id for c in summary.channels.values() if c.topic in VIEWER_TOPICS}
        own = [c for c in summary.chunk_indexes if set(c.message_index_offsets) <= ours]
        chunk_kib.append(sum(c.compressed_size for c in own) / 1024)
        ep = read_episode(path, stream=False)
        t0 = time.perf_counter()
        clouds.obstacles_cloud(ep.arena, ep.obstacles).SerializeToString()
        clouds.zones_cloud(ep.regions).SerializeToString()
        clouds.path_cloud(ep.trajectory).SerializeToString()
        clouds.footprint_cloud(ep.robot_radius, 0, ROBOT_FRAME).SerializeToString()
        seconds.append(time.perf_counter() - t0)
    return statistics.mean(chunk_kib), 1000 * statistics.mean(seconds)


if __name__ == "__main__":
    main()
