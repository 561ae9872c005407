"""STL task templates: the two template pools and the task sampler.

A :class:`Template` is a formula skeleton with placeholders, e.g.
``F[{a0},{b0}](agent in {R1}) and G[{a1},{b1}](agent in {R2})``, plus the rules for drawing
its slots: zone symbols (``R1``, ``R2``, ...) stand for distinct zones, each window ``i``
draws its start ``a_i`` and length ``b_i − a_i`` from integer ranges, optionally counted from
an earlier window's start or end so that visits in different zones leave the robot time to
drive between them (≈ 1 m per step, 20 m arena).

Two pools feed the splits of :mod:`schemas.splits`: :data:`TRAIN_POOL` (``train``, ``val``,
which split its formulas by :func:`schemas.splits.in_val_share`) and :data:`HELDOUT_POOL`
(``test``, ``ood0``–``ood3``). They never share a formula, and their window lengths are
interleaved over one range rather than disjoint ranges, so that a held-out formula is novel
without asking a model for window lengths outside those it was trained on:

- every training window has a length of one parity: ``F`` windows odd, ``G`` windows even;
- a held-out template whose skeleton a training template shares (``single-F``, ``single-G``,
  ``F and G``, ``F or F``) draws the other parity (``F`` even, ``G`` odd), so no formula is
  drawn by both pools; the other held-out templates have skeletons no training template has
  and draw lengths of either parity;
- every length a held-out window may draw lies between the shortest and the longest length
  the training windows of the same subset and operator may draw (:func:`window_lengths`,
  checked at import and by ``datagen verify``).

The held-out pool holds the formulas of the paper's Fig. 3. The builder may also pass
canonical formulas to exclude, or a test they must pass, to :func:`sample_task`.
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from schemas import stl
from schemas.errors import WarehouseSTLError
from schemas.geometry import ObstacleField, wrap_angle
from schemas.stl import SUBSETS, Formula

#: Zones a template may use.
ZONES: tuple[str, ...] = stl.DEFAULT_REGIONS
#: Default task limits.
DEFAULT_D_MAX = 1.5
DEFAULT_DPSI_MAX = 0.6
DEFAULT_ROBOT_RADIUS = 0.3
DEFAULT_HORIZON = stl.DEFAULT_HORIZON

_WINDOW_SLOT = re.compile(r"\{([ab])(\d+)\}")
_WINDOW_OPERATOR = re.compile(r"([FG])\[\{a(\d+)\}")
#: Window-length parities (:attr:`Window.parity`).
EVEN, ODD = 0, 1
_ZONE_SLOT = re.compile(r"\{(R\d+)\}")

Pose = tuple[float, float, float]
Binding = dict[Any, Any]


class TemplateError(WarehouseSTLError, ValueError):
    """A template, pool or sampling request that cannot produce a task."""


@dataclass(frozen=True)
class Window:
    """How one temporal window ``[a, b]`` of a template is drawn."""

    start: tuple[int, int]  # inclusive range of a (absolute, or an offset from the anchor)
    length: tuple[int, int]  # inclusive range of b − a
    anchor: int | None = None  # index of an earlier window that ``start`` counts from
    anchor_end: bool = True  # count from the anchor's end b (True) or its start a (False)
    parity: int | None = None  # EVEN or ODD: only lengths of that parity; None: every length

    def __post_init__(self) -> None:
        if self.start[0] > self.start[1] or self.length[0] > self.length[1]:
            raise TemplateError(f"window ranges must be (lo, hi) with lo <= hi, got {self}")
        if self.length[0] < 0 or (self.anchor is None and self.start[0] < 0):
            raise TemplateError(f"window bounds must be non-negative, got {self}")
        if self.anchor is not None and self.anchor < 0:
            raise TemplateError(f"window anchor must be a window index, got {self.anchor}")
        if self.parity not in (None, EVEN, ODD):
            raise TemplateError(f"window parity must be EVEN, ODD or None, got {self.parity!r}")
        if not self.lengths:
            raise TemplateError(f"window length range holds no length of its parity: {self}")

    @property
    def lengths(self) -> tuple[int, ...]:
        """The lengths ``b − a`` this window may draw, in increasing order."""
        lo, hi = self.length
        return tuple(n for n in range(lo, hi + 1) if self.parity is None or n % 2 == self.parity)

    def admits_length(self, n: int) -> bool:
        """Whether ``n`` is one of :attr:`lengths`."""
        lo, hi = self.length
        return lo <= n <= hi and (self.parity is None or n % 2 == self.parity)

    def draw_length(self, rng: np.random.Generator) -> int:
        """One of :attr:`lengths`, uniformly."""
        if self.parity is None:
            return int(rng.integers(self.length[0], self.length[1] + 1))
        lengths = self.lengths
        return lengths[int(rng.integers(len(lengths)))]


@dataclass(frozen=True)
class Template:
    """A formula skeleton of one subset with the rules for drawing its slots."""

    template_id: str  # "<pool>/<subset>/<nn>", e.g. "train/and-or/03"
    subset: str  # paper subset of every formula drawn (checked when drawing)
    skeleton: str  # formula text with {aI}/{bI} window and {Rk} zone placeholders
    windows: tuple[Window, ...]  # one rule per window index I, in order
    zones: tuple[str, ...] = field(init=False)  # zone symbols, in order of first use

    def __post_init__(self) -> None:
        if self.subset not in SUBSETS:
            raise TemplateError(f"{self.template_id}: unknown subset {self.subset!r}")
        parts = self.template_id.split("/")
        if len(parts) != 3 or parts[1] != self.subset:
            raise TemplateError(
                f"template id {self.template_id!r} must be <pool>/{self.subset}/<nn>"
            )
        indices = {int(i) for _, i in _WINDOW_SLOT.findall(self.skeleton)}
        if indices != set(range(len(self.windows))):
            raise TemplateError(
                f"{self.template_id}: skeleton windows {sorted(indices)} do not match "
                f"{len(self.windows)} window rules"
            )
        if {int(i) for _, i in _WINDOW_OPERATOR.findall(self.skeleton)} != indices:
            raise TemplateError(f"{self.template_id}: every window must follow an F or a G")
        for i, w in enumerate(self.windows):
            if w.anchor is not None and w.anchor >= i:
                raise TemplateError(f"{self.template_id}: window {i} anchors to a later window")
        zones = tuple(dict.fromkeys(_ZONE_SLOT.findall(self.skeleton)))
        if not 1 <= len(zones) <= len(ZONES):
            raise TemplateError(f"{self.template_id}: needs 1..{len(ZONES)} zone symbols")
        object.__setattr__(self, "zones", zones)

    @property
    def pool(self) -> str:
        return self.template_id.split("/")[0]

    @property
    def operators(self) -> tuple[str, ...]:
        """The temporal operator (``"F"`` or ``"G"``) of each window, in window order."""
        ops = {int(i): op for op, i in _WINDOW_OPERATOR.findall(self.skeleton)}
        return tuple(ops[i] for i in range(len(self.windows)))

    def render(self, bounds: Sequence[tuple[int, int]], zones: Mapping[str, str]) -> str:
        """The skeleton's text with windows ``bounds[i] = (a, b)`` and zone names filled in."""

        def fill(match: re.Match[str]) -> str:
            ab, i = match.group(1), int(match.group(2))
            return str(bounds[i][0] if ab == "a" else bounds[i][1])

        text = _WINDOW_SLOT.sub(fill, self.skeleton)
        return _ZONE_SLOT.sub(lambda m: zones[m.group(1)], text)

    def window_ranges_admit(self, bounds: Sequence[tuple[int, int]], horizon: int) -> bool:
        """Whether windows ``bounds`` satisfy every window rule."""
        for w, (a, b) in zip(self.windows, bounds, strict=True):
            base = 0
            if w.anchor is not None:
                base = bounds[w.anchor][1] if w.anchor_end else bounds[w.anchor][0]
            if not (0 <= a <= b <= horizon):
                return False
            if not w.start[0] <= a - base <= w.start[1]:
                return False
            if not w.admits_length(b - a):
                return False
        return True

    def draw(
        self, rng: np.random.Generator, horizon: int = DEFAULT_HORIZON, max_tries: int = 200
    ) -> Formula:
        """Draw a formula: distinct zones per symbol, windows per the rules."""
        for _ in range(max_tries):
            names = rng.permutation(len(ZONES))[: len(self.zones)]
            zones = {sym: ZONES[int(k)] for sym, k in zip(self.zones, names, strict=True)}
            bounds: list[tuple[int, int]] = []
            for w in self.windows:
                base = 0
                if w.anchor is not None:
                    base = bounds[w.anchor][1] if w.anchor_end else bounds[w.anchor][0]
                length = w.draw_length(rng)
                a = base + int(rng.integers(w.start[0], w.start[1] + 1))
                a = max(a, 0)
                b = min(a + length, horizon)
                bounds.append((a, b))
            if not self.window_ranges_admit(bounds, horizon):
                continue
            formula = stl.parse(self.render(bounds, zones), horizon=horizon)
            # Coinciding terms would collapse in the canonical form and change the skeleton.
            canon = stl.canonical(formula)
            n_terms = sum(isinstance(n, stl.Temporal) for n in canon.walk())
            if n_terms == len(self.windows) and stl.classify_subset(canon) == self.subset:
                return formula
        raise TemplateError(f"{self.template_id}: no valid draw in {max_tries} tries")

    def admits(self, formula: Formula, horizon: int = DEFAULT_HORIZON) -> bool:
        """Whether ``formula`` could have been drawn from this template (up to and/or order)."""
        markers = [(10_000 + 2 * i, 10_001 + 2 * i) for i in range(len(self.windows))]
        pattern = stl.canonical(
            stl.parse(self.render(markers, {z: z for z in self.zones}), horizon=10**6, regions=None)
        )
        binding: Binding = {}
        for b in _unify(pattern, stl.canonical(formula), binding):
            zones = [b.get(z) for z in self.zones]
            if len(set(zones)) != len(zones):
                continue
            bounds = [(b[m[0]], b[m[1]]) for m in markers]
            if self.window_ranges_admit(bounds, horizon):
                return True
        return False


def _unify(pattern: Formula, f: Formula, binding: Binding) -> Iterator[Binding]:
    """Yield every binding (marker/zone symbol → value) under which ``pattern`` matches ``f``."""
    if isinstance(pattern, stl.Atom):
        if isinstance(f, stl.Atom):
            yield from _bind(binding, {pattern.region: f.region})
        return
    if isinstance(pattern, stl.Temporal):
        if isinstance(f, stl.Temporal) and type(f) is type(pattern):
            for b in _bind(binding, {pattern.a: f.a, pattern.b: f.b}):
                yield from _unify(pattern.child, f.child, b)
        return
    if not isinstance(pattern, (stl.And, stl.Or)) or type(f) is not type(pattern):
        return
    assert isinstance(f, (stl.And, stl.Or))
    if len(f.children) != len(pattern.children):
        return
    for perm in itertools.permutations(f.children):
        yield from _unify_all(pattern.children, perm, binding)


def _unify_all(
    patterns: Sequence[Formula], fs: Sequence[Formula], binding: Binding
) -> Iterator[Binding]:
    if not patterns:
        yield binding
        return
    for b in _unify(patterns[0], fs[0], binding):
        yield from _unify_all(patterns[1:], fs[1:], b)


def _bind(binding: Binding, pairs: Mapping[Any, Any]) -> Iterator[Binding]:
    out = dict(binding)
    for k, v in pairs.items():
        if k in out and out[k] != v:
            return
        out[k] = v
    yield out


W = Window


def _odd(start: tuple[int, int], length: tuple[int, int], **kw: Any) -> Window:
    """A window drawing odd lengths only."""
    return Window(start, length, parity=ODD, **kw)


def _even(start: tuple[int, int], length: tuple[int, int], **kw: Any) -> Window:
    """A window drawing even lengths only."""
    return Window(start, length, parity=EVEN, **kw)


def _pool(name: str, specs: Sequence[tuple[str, str, tuple[Window, ...]]]) -> tuple[Template, ...]:
    counters: dict[str, int] = {}
    out = []
    for subset, skeleton, windows in specs:
        n = counters.get(subset, 0)
        counters[subset] = n + 1
        out.append(Template(f"{name}/{subset}/{n:02d}", subset, skeleton, windows))
    return tuple(out)


def _f(i: int, zone: str) -> str:
    return f"F[{{a{i}}},{{b{i}}}](agent in {{{zone}}})"


def _g(i: int, zone: str) -> str:
    return f"G[{{a{i}}},{{b{i}}}](agent in {{{zone}}})"


# Travel budget used by the rules: up to ~25 steps between two zones, ~25 from the start.
# Training windows: F lengths odd, G lengths even (G[a,a] is a visit at exactly step a).
G_TRAIN = (0, 8)  # training G windows: 0, 2, 4, 6 or 8 steps
# Held-out windows of a skeleton training shares draw the other parity over the same range.
G_HELD_SHARED = (1, 7)  # held-out G windows of shared skeletons: 1, 3, 5 or 7 steps
G_HELD = (1, 4)  # held-out G windows of novel skeletons: 1–4 steps (the paper's Fig. 3)

#: Templates of the training pool (``train`` and ``val`` splits).
TRAIN_POOL: tuple[Template, ...] = _pool(
    "train",
    [
        ("single-F", _f(0, "R1"), (_odd((0, 40), (25, 45)),)),
        ("single-F", _f(0, "R1"), (_odd((25, 60), (3, 23)),)),
        ("single-G", _g(0, "R1"), (_even((30, 72), G_TRAIN),)),
        (
            "only-AND",
            f"{_f(0, 'R1')} and {_f(1, 'R2')}",
            (_odd((0, 20), (21, 35)), _odd((-10, 10), (25, 39), anchor=0)),
        ),
        (
            "only-AND",
            f"{_f(0, 'R1')} and {_g(1, 'R2')}",
            (_odd((0, 20), (25, 45)), _even((35, 70), G_TRAIN)),
        ),
        (
            "only-AND",
            f"{_g(0, 'R1')} and {_g(1, 'R2')}",
            (_even((28, 34), G_TRAIN), _even((28, 32), G_TRAIN, anchor=0)),
        ),
        (
            "only-AND",
            f"{_f(0, 'R1')} and {_f(1, 'R2')} and {_f(2, 'R3')}",
            (
                _odd((0, 10), (31, 39)),
                _odd((-10, 0), (25, 35), anchor=0),
                _odd((-10, 0), (21, 35), anchor=1),
            ),
        ),
        (
            "only-AND",
            f"{_f(0, 'R1')} and {_g(1, 'R2')}",
            (_odd((10, 30), (3, 13)), _even((28, 55), G_TRAIN, anchor=0)),
        ),
        (
            "only-OR",
            f"{_f(0, 'R1')} or {_f(1, 'R2')}",
            (_odd((0, 30), (15, 39)), _odd((0, 30), (15, 39))),
        ),
        (
            "only-OR",
            f"{_f(0, 'R1')} or {_g(1, 'R2')}",
            (_odd((0, 40), (15, 29)), _even((25, 70), G_TRAIN)),
        ),
        (
            "only-OR",
            f"{_g(0, 'R1')} or {_g(1, 'R2')}",
            (_even((25, 70), G_TRAIN), _even((25, 70), G_TRAIN)),
        ),
        (
            "only-OR",
            f"{_f(0, 'R1')} or {_f(1, 'R2')}",
            (_odd((10, 45), (3, 15)), _odd((10, 45), (3, 15))),
        ),
        (
            "and-or",
            f"{_f(0, 'R1')} and {_f(1, 'R2')} or {_f(2, 'R3')}",
            (_odd((0, 20), (21, 39)), _odd((0, 20), (21, 39)), _odd((0, 30), (15, 29))),
        ),
        (
            "and-or",
            f"{_g(0, 'R1')} and {_f(1, 'R2')} or {_f(2, 'R3')}",
            (
                _even((25, 50), G_TRAIN),
                _odd((-20, 10), (21, 35), anchor=0),
                _odd((10, 40), (5, 25)),
            ),
        ),
        (
            "and-or",
            f"{_f(0, 'R1')} and ({_f(1, 'R2')} or {_f(2, 'R3')})",
            (_odd((0, 20), (21, 49)), _odd((20, 45), (15, 29)), _odd((20, 45), (15, 29))),
        ),
        (
            "and-or",
            f"{_g(0, 'R1')} and ({_f(1, 'R2')} or {_f(2, 'R3')})",
            (_even((35, 65), G_TRAIN), _odd((0, 20), (21, 39)), _odd((0, 20), (21, 39))),
        ),
    ],
)

#: Templates of the held-out pool (``test`` and ``ood*`` splits); includes the paper's Fig. 3.
HELDOUT_POOL: tuple[Template, ...] = _pool(
    "heldout",
    [
        # F[11,15](C); a skeleton training shares: even lengths
        ("single-F", _f(0, "R1"), (_even((10, 50), (4, 20)),)),
        # G[19,22](B); shared: odd lengths
        ("single-G", _g(0, "R1"), (_odd((18, 70), G_HELD_SHARED),)),
        # F[13,19](B) and G[71,72](D); shared
        (
            "only-AND",
            f"{_f(0, 'R1')} and {_g(1, 'R2')}",
            (_even((10, 30), (4, 12)), _odd((28, 55), G_HELD_SHARED, anchor=0)),
        ),
        (
            "only-AND",
            f"{_f(0, 'R1')} and {_f(1, 'R2')} and {_g(2, 'R3')}",
            (W((0, 15), (15, 30)), W((-10, 5), (15, 30), anchor=0), W((5, 20), G_HELD, anchor=1)),
        ),
        (
            "only-OR",
            f"{_f(0, 'R1')} or {_f(1, 'R2')} or {_g(2, 'R3')}",
            (W((5, 40), (3, 9)), W((5, 40), (3, 9)), W((18, 70), G_HELD)),
        ),
        (
            "only-OR",
            f"{_g(0, 'R1')} or {_g(1, 'R1')}",
            (W((20, 70), G_HELD), W((-5, 5), G_HELD, anchor=0, anchor_end=False)),
        ),
        # shared
        (
            "only-OR",
            f"{_f(0, 'R1')} or {_f(1, 'R2')}",
            (_even((10, 45), (4, 14)), _even((10, 45), (4, 14))),
        ),
        # (F[18,28](C) or G[19,22](B)) and F[14,28](B)
        (
            "and-or",
            f"({_f(0, 'R1')} or {_g(1, 'R2')}) and {_f(2, 'R2')}",
            (W((12, 30), (6, 14)), W((15, 35), G_HELD), W((10, 30), (10, 20))),
        ),
        # ... and F[32,77](A)
        (
            "and-or",
            f"({_f(0, 'R1')} or {_g(1, 'R2')}) and {_f(2, 'R2')} and {_f(3, 'R3')}",
            (
                W((12, 30), (6, 14)),
                W((15, 35), G_HELD),
                W((10, 30), (10, 20)),
                W((25, 45), (30, 47)),
            ),
        ),
        # (F[2,19](C) or G[15,18](B)) and (G[53,54](D) or G[50,53](D))
        (
            "and-or",
            f"({_f(0, 'R1')} or {_g(1, 'R2')}) and ({_g(2, 'R3')} or {_g(3, 'R3')})",
            (
                W((0, 15), (10, 20)),
                W((15, 30), G_HELD),
                W((40, 70), G_HELD),
                W((-4, 4), G_HELD, anchor=2, anchor_end=False),
            ),
        ),
        # (F[18,26](D) or G[25,26](C)) and (F[34,76](B) or G[67,71](D)) and F[14,27](C)
        (
            "and-or",
            f"({_f(0, 'R1')} or {_g(1, 'R2')}) and ({_f(2, 'R3')} or {_g(3, 'R1')})"
            f" and {_f(4, 'R2')}",
            (
                W((12, 25), (6, 12)),
                W((18, 30), G_HELD),
                W((30, 45), (30, 45)),
                W((55, 72), G_HELD),
                W((10, 20), (10, 16)),
            ),
        ),
    ],
)

#: The pools by the names used in :data:`schemas.splits.TEMPLATE_POOLS`.
POOLS: Mapping[str, tuple[Template, ...]] = {"train": TRAIN_POOL, "heldout": HELDOUT_POOL}


def get_pool(name: str) -> tuple[Template, ...]:
    """The templates of pool ``name`` ("train" or "heldout")."""
    try:
        return POOLS[name]
    except KeyError:
        raise TemplateError(
            f"unknown template pool {name!r} (expected one of {', '.join(POOLS)})"
        ) from None


def find_template(template_id: str) -> Template:
    """The template with id ``template_id``."""
    for pool in POOLS.values():
        for t in pool:
            if t.template_id == template_id:
                return t
    raise TemplateError(f"unknown template id {template_id!r}")


WindowKey = tuple[str, str]  # (subset, temporal operator "F" or "G")


def window_lengths(pool: str | Sequence[Template]) -> dict[WindowKey, frozenset[int]]:
    """The window lengths ``b − a`` the templates of ``pool`` may draw, by subset and operator.

    Args:
        pool: A pool name ("train" or "heldout") or a sequence of templates.

    Returns:
        ``(subset, "F" | "G")`` → every length a window of that operator in a template of
        that subset may draw (its declared range and parity).
    """
    templates = get_pool(pool) if isinstance(pool, str) else tuple(pool)
    out: dict[WindowKey, set[int]] = {}
    for t in templates:
        for op, w in zip(t.operators, t.windows, strict=True):
            out.setdefault((t.subset, op), set()).update(w.lengths)
    return {k: frozenset(v) for k, v in sorted(out.items())}


def training_length_range(subset: str, operator: str) -> tuple[int, int] | None:
    """Shortest and longest length the training pool's ``operator`` windows of ``subset``
    may draw; None when the training pool has no such window."""
    lengths = window_lengths(TRAIN_POOL).get((subset, operator))
    return (min(lengths), max(lengths)) if lengths else None


def _temporal_nodes(formula: Formula) -> list[stl.Temporal]:
    return [n for n in formula.walk() if isinstance(n, stl.Temporal)]


def _operator(node: stl.Temporal) -> str:
    return "G" if isinstance(node, stl.Always) else "F"


def drawn_problems(template_id: str, formula: Formula, horizon: int = DEFAULT_HORIZON) -> list[str]:
    """Why ``formula`` is not a draw of template ``template_id`` that the pools allow (empty
    when it is): it must be admitted by its template, by no template of the other pool, and
    a held-out formula's windows must each lie inside the training range of its subset and
    operator (:func:`training_length_range`).

    Args:
        template_id: The template the formula is recorded as drawn from.
        formula: The formula (any and/or order).
        horizon: The task horizon the formula was drawn for.

    Returns:
        One line per problem found.
    """
    try:
        template = find_template(template_id)
    except TemplateError as exc:
        return [str(exc)]
    problems = []
    if not template.admits(formula, horizon):
        problems.append(f"formula is not one that template {template_id} draws")
    for name, pool in POOLS.items():
        if name == template.pool:
            continue
        other = [t for t in pool if t.subset == template.subset and t.admits(formula, horizon)]
        if other:
            problems.append(
                f"formula is also drawn by template {other[0].template_id} of the {name} pool"
            )
    if template.pool != "train":
        for node in _temporal_nodes(formula):
            op, n = _operator(node), node.b - node.a
            span = training_length_range(template.subset, op)
            if span is None or not span[0] <= n <= span[1]:
                where = "no training window" if span is None else f"{span[0]}..{span[1]}"
                problems.append(
                    f"window {op}[{node.a},{node.b}] of length {n} lies outside the training "
                    f"lengths of {template.subset} {op} windows ({where})"
                )
    return problems


def _check_pools() -> None:
    ids = [t.template_id for pool in POOLS.values() for t in pool]
    if len(ids) != len(set(ids)):
        raise TemplateError("template ids must be unique")
    for name, pool in POOLS.items():
        if any(t.pool != name for t in pool):
            raise TemplateError(f"pool {name}: template ids must start with {name}/")
        missing = set(SUBSETS) - {t.subset for t in pool}
        if missing:
            raise TemplateError(f"pool {name} has no template for {sorted(missing)}")
    train = window_lengths(TRAIN_POOL)
    for key, lengths in window_lengths(HELDOUT_POOL).items():
        if key not in train or not min(train[key]) <= min(lengths) <= max(lengths) <= max(
            train[key]
        ):
            raise TemplateError(
                f"held-out {key[0]} {key[1]} windows draw lengths outside the training range"
            )


_check_pools()


@dataclass(frozen=True)
class TaskSpec:
    """One task: an STL formula, where it came from, the start pose and the limits."""

    template_id: str  # template the formula was drawn from ("manual/..." for hand-made tasks)
    subset: str  # paper subset of the formula
    formula: Formula  # the formula as drawn
    canonical: str  # canonical text, the corpus's formula key
    start_pose: Pose | None = None  # (x, y, yaw) at t = 0; None until sampled for a layout
    d_max: float = DEFAULT_D_MAX  # maximum step length per time step (m)
    dpsi_max: float = DEFAULT_DPSI_MAX  # maximum heading change per time step (rad)
    robot_radius: float = DEFAULT_ROBOT_RADIUS  # footprint disc radius (m)
    horizon: int = DEFAULT_HORIZON  # T: the trajectory has T+1 poses

    def __post_init__(self) -> None:
        if self.subset not in SUBSETS:
            raise TemplateError(f"unknown subset {self.subset!r} (expected one of {SUBSETS})")
        if not isinstance(self.formula, Formula):
            raise TemplateError(f"formula must be a schemas.stl.Formula, got {self.formula!r}")
        if stl.classify_subset(self.formula) != self.subset:
            raise TemplateError(
                f"formula {self.formula} is in subset {stl.classify_subset(self.formula)}, "
                f"not {self.subset}"
            )
        if self.canonical != str(stl.canonical(self.formula)):
            raise TemplateError(f"canonical text {self.canonical!r} does not match the formula")
        if not (self.d_max > 0 and self.dpsi_max > 0 and self.robot_radius > 0):
            raise TemplateError("d_max, dpsi_max and robot_radius must be positive")
        if self.horizon < self.formula.horizon:
            raise TemplateError(
                f"horizon {self.horizon} is shorter than the formula's {self.formula.horizon}"
            )
        if self.start_pose is not None:
            pose = tuple(float(v) for v in self.start_pose)
            if len(pose) != 3 or not all(math.isfinite(v) for v in pose):
                raise TemplateError(f"start pose must be 3 finite numbers, got {self.start_pose}")
            object.__setattr__(self, "start_pose", (pose[0], pose[1], float(wrap_angle(pose[2]))))

    def with_start_pose(self, pose: Sequence[float]) -> TaskSpec:
        """The same task starting at ``pose`` (x, y, yaw)."""
        return replace(self, start_pose=tuple(float(v) for v in pose))  # type: ignore[arg-type]


def make_task(
    formula: Formula | str,
    start_pose: Sequence[float] | None = None,
    *,
    template_id: str = "manual",
    **limits: Any,
) -> TaskSpec:
    """A task from a formula (or its text); subset and canonical text are derived."""
    f = stl.parse(formula) if isinstance(formula, str) else formula
    pose = None if start_pose is None else tuple(float(v) for v in start_pose)
    subset, canon = stl.classify_subset(f), str(stl.canonical(f))
    return TaskSpec(template_id, subset, f, canon, pose, **limits)  # type: ignore[arg-type]


def sample_start_pose(
    layout: Any,
    rng: np.random.Generator,
    *,
    robot_radius: float = DEFAULT_ROBOT_RADIUS,
    margin: float = 0.2,
    max_tries: int = 10_000,
) -> Pose:
    """A random pose in free space: clearance ≥ radius + margin, outside every zone, any yaw.

    ``layout`` has ``arena``, ``obstacles`` and ``regions`` (a :class:`datagen.layouts.Layout`).
    """
    arena = layout.arena
    field_ = ObstacleField(layout.obstacles)
    need = robot_radius + margin
    batch = 256
    for _ in range(max(1, max_tries // batch)):
        xy = np.stack(
            [
                rng.uniform(arena.x_min, arena.x_max, batch),
                rng.uniform(arena.y_min, arena.y_max, batch),
            ],
            axis=-1,
        )
        yaw = rng.uniform(-math.pi, math.pi, batch)
        ok = (arena.signed_distance(xy) >= need) & (field_.clearance(xy) >= need)
        for region in layout.regions:
            ok &= region.signed_distance(xy) < -robot_radius
        hits = np.flatnonzero(ok)
        if len(hits):
            k = int(hits[0])
            return (float(xy[k, 0]), float(xy[k, 1]), float(wrap_angle(yaw[k])))
    raise TemplateError(f"no free start pose found in {max_tries} draws (layout too cluttered?)")


def sample_task(
    pool: str | Sequence[Template],
    subset: str,
    rng: np.random.Generator,
    layout: Any | None = None,
    *,
    exclude: Collection[str] = frozenset(),
    admit: Callable[[str], bool] | None = None,
    horizon: int = DEFAULT_HORIZON,
    max_tries: int = 1000,
) -> TaskSpec:
    """Draw a task of ``subset`` from ``pool`` (a pool name or a sequence of templates).

    A template of the subset is chosen uniformly, then its slots; formulas whose canonical
    text is in ``exclude``, or that ``admit`` (when given) refuses, are drawn again. With
    ``layout`` the start pose is drawn too (:func:`sample_start_pose`), otherwise it is left
    None.
    """
    templates = get_pool(pool) if isinstance(pool, str) else tuple(pool)
    if subset not in SUBSETS:
        raise TemplateError(f"unknown subset {subset!r} (expected one of {', '.join(SUBSETS)})")
    candidates = [t for t in templates if t.subset == subset]
    if not candidates:
        raise TemplateError(f"the pool has no template for subset {subset!r}")
    for _ in range(max_tries):
        template = candidates[int(rng.integers(len(candidates)))]
        formula = template.draw(rng, horizon)
        canon = str(stl.canonical(formula))
        if canon in exclude or (admit is not None and not admit(canon)):
            continue
        start = sample_start_pose(layout, rng) if layout is not None else None
        return TaskSpec(template.template_id, subset, formula, canon, start, horizon=horizon)
    raise TemplateError(
        f"every draw of subset {subset!r} in {max_tries} tries was an excluded formula"
    )
