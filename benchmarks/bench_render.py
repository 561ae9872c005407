"""Rendering cost: static views per layout and stream frames with/without compositing.

Run: ``python benchmarks/bench_render.py [--frames N] [--layouts N]``. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from figures_file import FiguresFile, settings_of

from datagen.layouts import generate_layout
from datagen.render import SceneRenderer
from schemas.cli import HelpFormatter


def main() -> None:
    record = FiguresFile("bench_render")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    ap.add_argument("--layouts", type=int, default=2, help="layouts to render")
    ap.add_argument("--frames", type=int, default=6, help="robot poses per layout")
    record.add_argument(ap)
    args = ap.parse_args()
    t_build, t_static, t_comp, t_full, mismatch, pixels = [], [], [], [], 0, 0
    for seed in range(args.layouts):
        layout = generate_layout("id", seed)
        t0 = time.perf_counter()
        renderer = SceneRenderer(layout)
        t_build.append(time.perf_counter() - t0)
        with renderer:
            t0 = time.perf_counter()
            views = renderer.render_static()
            t_static.append(time.perf_counter() - t0)
            rng = np.random.default_rng(seed)
            for _ in range(args.frames):
                r = layout.regions[int(rng.integers(0, 4))]
                pose = (r.center[0], r.center[1], float(rng.uniform(-np.pi, np.pi)))
                t0 = time.perf_counter()
                comp = renderer.render_robot_frame(views, pose, composite=True)
                t_comp.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                full = renderer.render_robot_frame(views, pose, composite=False)
                t_full.append(time.perf_counter() - t0)
                for a, b in zip(comp, full, strict=True):
                    mismatch += int(np.any(a.rgb != b.rgb, axis=-1).sum())
                    pixels += a.rgb.shape[0] * a.rgb.shape[1]
    cam = layout.cameras[0]
    n_views = len(layout.cameras)
    print(f"{n_views} views of {cam.height}×{cam.width}, tiny renderer (CPU), no shadows\n")
    print("| step | seconds | vs. full re-render |")
    print("| --- | ---: | ---: |")
    print(f"| scene build (meshes → pybullet) per layout | {np.mean(t_build):.3f} | |")
    print(f"| static views per layout | {np.mean(t_static):.3f} | |")
    full_s, comp_s = float(np.mean(t_full)), float(np.mean(t_comp))
    print(f"| stream frame, full re-render | {full_s:.4f} | 1.0× |")
    print(f"| stream frame, composited | {comp_s:.4f} | {full_s / comp_s:.0f}× faster |")
    print(f"\npixels differing composited vs. full: {mismatch} of {pixels}")
    figures = {
        "views": n_views,
        "height": cam.height,
        "width": cam.width,
        "scene_build_s_per_layout": float(np.mean(t_build)),
        "static_views_s_per_layout": float(np.mean(t_static)),
        "stream_frame_full_s": full_s,
        "stream_frame_composited_s": comp_s,
        "composited_speedup": full_s / comp_s,
        "pixels_differing": mismatch,
        "pixels_compared": pixels,
    }
    record.write(args.json, figures, settings_of(args))


if __name__ == "__main__":
    main()
