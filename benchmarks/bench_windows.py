"""Window lengths per template pool, split and subset: are `test`'s inside the training range?

Run: ``python benchmarks/bench_windows.py [--preset cpu] [--seed 0] [--corpus DIR]``. Prints,
per subset and temporal operator, the lengths the training and held-out pools may draw
(:func:`datagen.templates.window_lengths`), then the lengths drawn for every episode of the
preset's splits: from the episodes of a built corpus with ``--corpus`` (a geometry-only build,
``datagen build --no-render``, is enough), otherwise from the first task draw of each episode as
the builder makes it (same per-episode generator; no layout, no plan: a draw the expert
rejects is redrawn in a real build). Marks every held-out length outside the training range.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

from figures_file import FiguresFile, settings_of

from datagen.build import PRESETS
from datagen.group_build import subset_of
from datagen.seeding import Purpose, derive_rng
from datagen.templates import sample_task, training_length_range, window_lengths
from schemas import stl
from schemas.cli import HelpFormatter
from schemas.splits import SPLIT_NAMES, split_spec
from schemas.stl import SUBSETS

Lengths = dict[tuple[str, str, str], list[int]]  # (split, subset, operator) -> lengths


def _spans(values: set[int] | frozenset[int] | list[int]) -> str:
    """``3,5,...,45`` style text: the sorted set, runs of one step shown as ranges."""
    xs = sorted(set(values))
    if not xs:
        return "—"
    out, start, prev, step = [], xs[0], xs[0], None
    for x in [*xs[1:], None]:
        if x is not None and (step is None or x - prev == step) and x - prev in (1, 2):
            step = x - prev
            prev = x
            continue
        if prev == start:
            out.append(f"{start}")
        else:
            out.append(
                f"{start}..{prev}"
                + (" odd" if step == 2 and start % 2 else "")
                + (" even" if step == 2 and not start % 2 else "")
            )
        if x is not None:
            start = prev = x
            step = None
    return ", ".join(out)


def _windows(formula: stl.Formula) -> list[tuple[str, int]]:
    return [
        ("G" if isinstance(n, stl.Always) else "F", n.b - n.a)
        for n in formula.walk()
        if isinstance(n, stl.Temporal)
    ]


def drawn_lengths(preset: str, seed: int) -> Lengths:
    """The window lengths of the first task draw of every episode of ``preset``."""
    out: Lengths = defaultdict(list)
    for split in SPLIT_NAMES:
        spec = split_spec(split)
        for index in range(PRESETS[preset][split]):
            rng = derive_rng(seed, split, Purpose.EPISODE, index)
            subset = subset_of(index)
            task = sample_task(spec.template_pool, subset, rng, admit=spec.admits_formula)
            for op, n in _windows(task.formula):
                out[(split, subset, op)].append(n)
    return out


def corpus_lengths(root: Path) -> Lengths:
    """The window lengths of every episode of a built corpus."""
    from schemas.episode import read_metadata

    out: Lengths = defaultdict(list)
    for split in SPLIT_NAMES:
        for path in sorted((root / split).glob("*.mcap")) if (root / split).is_dir() else []:
            meta = read_metadata(path)
            formula = stl.parse(meta["formula"], regions=None)
            for op, n in _windows(formula):
                out[(split, meta["subset"], op)].append(n)
    return out


def main() -> None:
    record = FiguresFile("bench_windows")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    ap.add_argument("--preset", default="cpu", choices=sorted(PRESETS), help="episode counts")
    ap.add_argument("--seed", type=int, default=0, help="build seed")
    ap.add_argument("--corpus", type=Path, default=None, help="read a built corpus instead")
    record.add_argument(ap)
    args = ap.parse_args()

    train, held = window_lengths("train"), window_lengths("heldout")
    print("Lengths the pools may draw (b − a, steps):\n")
    print("| subset | op | training pool | held-out pool | held-out inside training range |")
    print("| --- | --- | --- | --- | --- |")
    for subset in SUBSETS:
        for op in ("F", "G"):
            if (subset, op) not in train and (subset, op) not in held:
                continue
            t, h = train.get((subset, op), frozenset()), held.get((subset, op), frozenset())
            inside = bool(t) and min(t) <= min(h, default=min(t)) and max(h, default=0) <= max(t)
            print(f"| {subset} | {op} | {_spans(t)} | {_spans(h)} | {'yes' if inside else 'NO'} |")

    if args.corpus is not None:
        lengths, source = corpus_lengths(args.corpus), f"the episodes of {args.corpus}"
    else:
        lengths = drawn_lengths(args.preset, args.seed)
        source = f"the first task draw of each `{args.preset}` episode (seed {args.seed})"
    print(f"\nLengths drawn, from {source}:\n")
    print("| split | subset | op | windows | lengths | outside the training range |")
    print("| --- | --- | --- | ---: | --- | ---: |")
    outside_total = 0
    drawn = []
    for split in SPLIT_NAMES:
        for subset in SUBSETS:
            for op in ("F", "G"):
                xs = lengths.get((split, subset, op))
                if not xs:
                    continue
                span = training_length_range(subset, op)
                outside = sum(not (span and span[0] <= n <= span[1]) for n in xs)
                if split_spec(split).template_pool == "heldout":
                    outside_total += outside
                drawn.append(
                    {"split": split, "subset": subset, "op": op, "windows": len(xs),
                     "lengths": sorted(set(xs)), "outside_training_range": outside}
                )  # fmt: skip
                print(
                    f"| {split} | {subset} | {op} | {len(xs)} | {_spans(xs)} | "
                    f"{outside if split_spec(split).template_pool == 'heldout' else '—'} |"
                )
    print(
        f"\nHeld-out windows outside the training range of their subset and operator: "
        f"{outside_total}"
    )
    figures = {"source": source, "drawn": drawn, "heldout_outside_training_range": outside_total}
    record.write(args.json, figures, settings_of(args))


if __name__ == "__main__":
    main()
