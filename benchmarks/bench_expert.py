"""Expert planner benchmark: acceptance, planning time, certified robustness and clearance.

For every layout family and every subset, sample tasks from the template pool the family's
splits use (``id`` with both pools), plan each with the expert planner of its layout (one
planner per layout, as in a build where episodes share a layout) and print a markdown
table: acceptance rate, median / p95 planning time, the minimum certified robustness and the
rejections by reason. Every task is planned, interleaved, with two configs: the default and
the same with ``preferred_clearance=0`` (legs keep only the clearance margin); a second table
compares them on the same tasks — yield, planning time, the distribution of each accepted
trajectory's minimum swept clearance (whole trajectory and transit only) and robustness —
with ratios. A last table times a sample with a fresh planner per task (cold: grid and zone
legs rebuilt) side by side with the shared one.

    python benchmarks/bench_expert.py            # ~300 tasks
    python benchmarks/bench_expert.py --quick    # ~100 tasks
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from figures_file import FiguresFile, settings_of

from datagen.expert import ExpertConfig, ExpertPlanner, plan_expert, planner_for
from datagen.layouts import FAMILIES, generate_layout
from datagen.templates import TaskSpec, sample_task
from schemas.certify import certify
from schemas.cli import HelpFormatter
from schemas.geometry import swept_check
from schemas.stl import SUBSETS

GROUPS: tuple[tuple[str, str], ...] = (("id", "train"),) + tuple((f, "heldout") for f in FAMILIES)
TRANSIT_GAP = 1.0  # transit segments have both ends this far from the start and every target (m)
NARROW = 0.25  # the clearance below which an episode counts as hugging the racks (m)


@dataclass(frozen=True)
class Run:
    """One task planned with one config."""

    time_s: float  # planning wall time
    accepted: bool
    category: str  # rejection category, "" when accepted
    rho: float  # re-certified robustness (nan when rejected)
    clearance: float  # min swept clearance beyond the radius over the trajectory (nan if rejected)
    transit: float  # the same over transit segments only (inf when there are none)
    retried: bool  # planned again with lower clearance levels or margin-only legs
    below: int  # legs planned below the preferred clearance


def plan_and_measure(planner: ExpertPlanner, layout: Any, task: TaskSpec, seed: int) -> Run:
    """Plan ``task``, re-certify an accepted trajectory from scratch and measure its clearance."""
    res = planner.plan(task, seed)
    retried = bool(res.counters["clearance_retries"])
    below = res.counters["legs_below_preferred"]
    if not res.accepted:
        nan = math.nan
        return Run(res.plan_time_s, False, res.category, nan, nan, nan, retried, below)
    assert res.trajectory is not None
    traj = res.trajectory
    again = certify(
        traj,
        task.canonical,
        layout.regions,
        layout.obstacles,
        layout.arena,
        d_max=task.d_max,
        dpsi_max=task.dpsi_max,
        robot_radius=task.robot_radius,
    )
    if not again.expert_ok():
        raise SystemExit(f"re-certification failed for {task.canonical}")
    swept = swept_check(traj, layout.obstacles, layout.arena, task.robot_radius)
    assert task.start_pose is not None
    ends = [task.start_pose[:2]] + [planner.target(v.requirement.zones).point for v in res.schedule]
    gap = np.min([np.hypot(*(traj[:, :2] - np.asarray(p)).T) for p in ends], axis=0)
    transit = swept.segment_clearance[np.minimum(gap[:-1], gap[1:]) > TRANSIT_GAP]
    return Run(
        res.plan_time_s,
        True,
        "",
        again.robustness,
        swept.min_clearance,
        float(transit.min()) if len(transit) else math.inf,
        retried,
        below,
    )


def print_comparison(
    before: Sequence[Run], after: Sequence[Run], target: float
) -> dict[str, dict[str, float]]:
    """Both configs on the same tasks: yield, time, clearance, robustness, with ratios.

    Returns:
        The rows of each config, ``{"margin only": {...}, "preferred": {...}}``.
    """

    def rows(runs: Sequence[Run]) -> dict[str, float]:
        ok = [r for r in runs if r.accepted]
        c = np.array([r.clearance for r in ok])
        tr = np.array([r.transit for r in ok if math.isfinite(r.transit)])
        t = np.array([r.time_s for r in runs])
        return {
            "accepted (share of tasks)": len(ok) / len(runs),
            "planning time, median (s)": float(np.median(t)),
            "planning time, p95 (s)": float(np.percentile(t, 95)),
            "planning time, mean (s)": float(t.mean()),
            "min swept clearance, median (m)": float(np.median(c)),
            "min swept clearance, p10 (m)": float(np.percentile(c, 10)),
            "min swept clearance, p90 (m)": float(np.percentile(c, 90)),
            f"episodes with min clearance < {NARROW:g} m": float(np.mean(c < NARROW)),
            f"episodes with min clearance < {target:g} m": float(np.mean(c < target)),
            "transit min clearance, median (m)": float(np.median(tr)),
            "transit min clearance, p10 (m)": float(np.percentile(tr, 10)),
            f"episodes with transit clearance < {target:g} m": float(np.mean(tr < target)),
            "certified ρ, median": float(np.median([r.rho for r in ok])),
            "certified ρ, min": float(min(r.rho for r in ok)),
            "tasks re-planned with lower clearances": float(np.mean([r.retried for r in runs])),
            "legs planned below the preferred clearance": float(sum(r.below for r in runs)),
        }

    a, b = rows(before), rows(after)
    n_tr = sum(r.accepted and math.isfinite(r.transit) for r in after)
    print(
        f"Clearance is the footprint disc's minimum distance to obstacles and walls beyond the "
        f"robot radius, swept along the segments; transit excludes segments with an end within "
        f"{TRANSIT_GAP:g} m of the start or a visited target ({n_tr} of "
        f"{sum(r.accepted for r in after)} accepted trajectories have transit segments).\n"
    )
    print("| over the same tasks | margin only | preferred | preferred / margin only |")
    print("| --- | ---: | ---: | ---: |")
    for key in a:
        ratio = b[key] / a[key] if a[key] else math.nan
        ratio_text = f"{ratio:.2f}x" if math.isfinite(ratio) else "—"
        share = "share" in key or key.startswith(("episodes", "tasks"))
        print(f"| {key} | {_fmt(a[key], share)} | {_fmt(b[key], share)} | {ratio_text} |")
    both = [(x, y) for x, y in zip(before, after, strict=True) if x.accepted and y.accepted]
    gain = [y.clearance / x.clearance for x, y in both if x.clearance > 0]
    lost = sum(x.accepted and not y.accepted for x, y in zip(before, after, strict=True))
    won = sum(y.accepted and not x.accepted for x, y in zip(before, after, strict=True))
    print(
        f"\nPaired over the {len(both)} tasks both accept: min swept clearance ratio median "
        f"{np.median(gain):.2f}x; accepted only with margin-only legs {lost}, only with the "
        f"preferred clearance {won}.\n"
    )
    return {"margin only": a, "preferred": b}


def _fmt(x: float, share: bool) -> str:
    if share:
        return f"{100 * x:.1f}%"
    return f"{x:.0f}" if float(x).is_integer() else f"{x:.3f}"


def main() -> None:
    record = FiguresFile("bench_expert")
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=HelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="4 tasks per row instead of 12")
    parser.add_argument("--tasks", type=int, default=None, help="tasks per (group, subset) row")
    parser.add_argument("--layouts", type=int, default=2, help="layouts per family")
    parser.add_argument("--seed", type=int, default=0, help="benchmark seed")
    record.add_argument(parser)
    args = parser.parse_args()
    per_row = args.tasks or (4 if args.quick else 12)
    if per_row < 1 or args.layouts < 1:
        parser.error("--tasks and --layouts must be at least 1")

    t0 = time.perf_counter()
    layouts = {
        f: [generate_layout(f, args.seed * 100 + k) for k in range(args.layouts)] for f in FAMILIES
    }
    gen_s = time.perf_counter() - t0
    prep = []
    for family in FAMILIES:
        for layout in layouts[family]:
            t = time.perf_counter()
            planner_for(layout)
            prep.append(time.perf_counter() - t)

    base_cfg = dataclasses.replace(ExpertConfig(), preferred_clearance=0.0)
    configs = {"margin only": base_cfg, "preferred": ExpertConfig()}
    target = ExpertConfig().preferred_clearance
    planners = {
        (name, id(layout)): ExpertPlanner(layout, config=cfg)
        for name, cfg in configs.items()
        for family in FAMILIES
        for layout in layouts[family]
    }
    print(f"# Expert planner: {per_row} tasks per row, {args.layouts} layouts per family\n")
    print(
        f"Each task is planned twice, interleaved: legs keeping only the clearance margin "
        f"(`preferred_clearance=0`, the planner before the preferred clearance) and the "
        f"default config (preferred clearance {target:g} m). The per-row table is the "
        f"default config's.\n"
    )
    print("| family | pool | subset | tasks | accepted | median s | p95 s | min ρ | rejections |")
    print("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | --- |")
    runs: dict[str, list[Run]] = {name: [] for name in configs}
    sampled = []
    for gi, (family, pool) in enumerate(GROUPS):
        for si, subset in enumerate(SUBSETS):
            rng = np.random.default_rng([args.seed, gi, si])
            row: dict[str, list[Run]] = {name: [] for name in configs}
            for k in range(per_row):
                layout = layouts[family][k % args.layouts]
                task = sample_task(pool, subset, rng, layout)
                seed = 1000 * gi + 100 * si + k
                sampled.append((layout, task, seed))
                for name in configs:
                    run = plan_and_measure(planners[name, id(layout)], layout, task, seed)
                    row[name].append(run)
            for name in configs:
                runs[name] += row[name]
            mine = row["preferred"]
            times = [r.time_s for r in mine]
            rhos = [r.rho for r in mine if r.accepted]
            rej = Counter(r.category for r in mine if not r.accepted)
            rej_text = ", ".join(f"{k} {v}" for k, v in sorted(rej.items())) or "—"
            min_rho = f"{min(rhos):.2f}" if rhos else "—"
            print(
                f"| {family} | {pool} | {subset} | {per_row} | {100 * len(rhos) / per_row:.0f}% "
                f"| {np.median(times):.3f} | {np.percentile(times, 95):.3f} | {min_rho} | "
                f"{rej_text} |"
            )
    mine = runs["preferred"]
    total_rej = Counter(r.category for r in mine if not r.accepted)
    rej_text = ", ".join(f"{k} {v}" for k, v in sorted(total_rej.items())) or "—"
    all_times = [r.time_s for r in mine]
    acc = sum(r.accepted for r in mine)
    print(
        f"| **all** | | | {len(mine)} | **{100 * acc / len(mine):.1f}%** | "
        f"**{np.median(all_times):.3f}** | {np.percentile(all_times, 95):.3f} | | {rej_text} |"
    )

    print(
        f"\nLayout generation {gen_s:.1f} s for {sum(map(len, layouts.values()))} layouts; "
        f"planner preparation (clearance grid) median {np.median(prep):.3f} s per layout.\n"
    )
    compared = print_comparison(runs["margin only"], runs["preferred"], target)

    # Side by side: shared per-layout planner (grid + zone legs cached) vs a fresh one per task.
    subset_cold = sampled[:: max(1, len(sampled) // 20)]
    warm, cold = [], []
    for layout, task, seed in subset_cold:
        t = time.perf_counter()
        a = plan_expert(layout, task, seed)
        warm.append(time.perf_counter() - t)
        t = time.perf_counter()
        b = ExpertPlanner(layout, task.robot_radius).plan(task, seed)
        cold.append(time.perf_counter() - t)
        same = (a.trajectory is None and b.trajectory is None) or (
            a.trajectory is not None
            and b.trajectory is not None
            and np.array_equal(a.trajectory, b.trajectory)
        )
        if not same:
            raise SystemExit(f"shared and fresh planners disagree on {task.canonical}")
    print("| planner | tasks | median s | mean s |")
    print("| --- | ---: | ---: | ---: |")
    print(f"| shared per layout | {len(warm)} | {np.median(warm):.3f} | {np.mean(warm):.3f} |")
    print(f"| fresh per task | {len(cold)} | {np.median(cold):.3f} | {np.mean(cold):.3f} |")
    print(
        f"\nfresh / shared mean time ratio: {np.mean(cold) / np.mean(warm):.1f}x "
        f"(identical trajectories: yes)"
    )
    figures = {
        "tasks": len(mine),
        "preferred_clearance_m": target,
        # The per-row table and its "all" row are the default config's: clearance 0.4 m on.
        "default_config": {
            "preferred_clearance_m": target,
            "accepted_share": acc / len(mine),
            "planning_s_median": float(np.median(all_times)),
            "planning_s_p95": float(np.percentile(all_times, 95)),
            "min_certified_rho": float(min(r.rho for r in mine if r.accepted)),
            "rejections": dict(sorted(total_rej.items())),
        },
        "layout_generation_s": gen_s,
        "planner_preparation_s_median": float(np.median(prep)),
        # The same tasks, interleaved, without the preference and with it.
        "clearance_off": {"preferred_clearance_m": 0.0, **compared["margin only"]},
        "clearance_on": {"preferred_clearance_m": target, **compared["preferred"]},
        "shared_vs_fresh": {
            "tasks": len(warm),
            "shared_s_median": float(np.median(warm)),
            "fresh_s_median": float(np.median(cold)),
            "fresh_over_shared_mean": float(np.mean(cold) / np.mean(warm)),
        },
    }
    record.write(args.json, figures, settings_of(args))


if __name__ == "__main__":
    main()
