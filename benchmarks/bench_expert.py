"""Expert planner benchmark: acceptance, planning time and certified robustness.

For every layout family and every subset, sample tasks from the template pool the family's
splits use (``id`` with both pools), plan each with :func:`datagen.expert.plan_expert` and
print a markdown table: acceptance rate, median / p95 planning time (the layout's clearance
grid and zone legs already prepared, as in a build where episodes share a layout), the
minimum certified robustness and the rejections by reason. A second table times the same
tasks with a fresh planner per task (cold: grid and zone legs rebuilt) side by side with the
shared one.

    python benchmarks/bench_expert.py            # ~300 tasks
    python benchmarks/bench_expert.py --quick    # ~100 tasks
"""

from __future__ import annotations

import argparse
import time
from collections import Counter

import numpy as np

from datagen.expert import ExpertPlanner, plan_expert, planner_for
from datagen.layouts import FAMILIES, generate_layout
from datagen.templates import sample_task
from schemas.certify import certify
from schemas.stl import SUBSETS

GROUPS: tuple[tuple[str, str], ...] = (("id", "train"),) + tuple((f, "heldout") for f in FAMILIES)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="4 tasks per row instead of 12")
    parser.add_argument("--tasks", type=int, default=None, help="tasks per (group, subset) row")
    parser.add_argument("--layouts", type=int, default=2, help="layouts per family")
    parser.add_argument("--seed", type=int, default=0, help="benchmark seed")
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

    print(f"# Expert planner: {per_row} tasks per row, {args.layouts} layouts per family\n")
    print("| family | pool | subset | tasks | accepted | median s | p95 s | min ρ | rejections |")
    print("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | --- |")
    all_times: list[float] = []
    all_acc = 0
    all_n = 0
    total_rej: Counter[str] = Counter()
    sampled = []
    for gi, (family, pool) in enumerate(GROUPS):
        for si, subset in enumerate(SUBSETS):
            rng = np.random.default_rng([args.seed, gi, si])
            times, rhos = [], []
            rej: Counter[str] = Counter()
            for k in range(per_row):
                layout = layouts[family][k % args.layouts]
                task = sample_task(pool, subset, rng, layout)
                seed = 1000 * gi + 100 * si + k
                res = plan_expert(layout, task, seed)
                times.append(res.plan_time_s)
                sampled.append((layout, task, seed))
                if res.accepted:
                    assert res.trajectory is not None
                    # Re-verify from scratch: a fresh certificate of the returned trajectory.
                    again = certify(
                        res.trajectory,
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
                    rhos.append(again.robustness)
                else:
                    rej[res.category] += 1
            acc = len(rhos)
            all_times += times
            all_acc += acc
            all_n += per_row
            total_rej += rej
            rej_text = ", ".join(f"{k} {v}" for k, v in sorted(rej.items())) or "—"
            min_rho = f"{min(rhos):.2f}" if rhos else "—"
            print(
                f"| {family} | {pool} | {subset} | {per_row} | {100 * acc / per_row:.0f}% | "
                f"{np.median(times):.3f} | {np.percentile(times, 95):.3f} | {min_rho} | "
                f"{rej_text} |"
            )
    rej_text = ", ".join(f"{k} {v}" for k, v in sorted(total_rej.items())) or "—"
    print(
        f"| **all** | | | {all_n} | **{100 * all_acc / all_n:.1f}%** | "
        f"**{np.median(all_times):.3f}** | {np.percentile(all_times, 95):.3f} | | {rej_text} |"
    )

    print(
        f"\nLayout generation {gen_s:.1f} s for {sum(map(len, layouts.values()))} layouts; "
        f"planner preparation (clearance grid) median {np.median(prep):.3f} s per layout.\n"
    )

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


if __name__ == "__main__":
    main()
