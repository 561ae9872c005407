"""The corpus splits, declared in code.

A split is defined by generator-parameter families, never by seeds alone: which layout family
its layouts come from, whether it has layouts of its own or reuses the training layouts, which
STL template pool its tasks are drawn from and which share of that pool's formulas it may use.
The declarations are checked at import: every family and pool is used, the held-out pool never
feeds ``train``, and every evaluation split is on novel formulas.

The splits, in the order of every table and listing:

- ``train``: ``--train-layouts`` distinct ``id`` layouts, training templates; formulas in the
  validation share (:func:`in_val_share`) are never drawn.
- ``val``: the training layouts, training templates, formulas only from the validation share,
  so none is in ``train`` and no held-out template is seen during model selection.
- ``test``: the paper's ID-layout / novel Φ: the training layouts, held-out templates.
- ``ood0``: new ``id`` layout instances (never in ``train``), held-out templates.
- ``ood1``–``ood3``: the out-of-distribution layout families, held-out templates.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

#: Layout families.
FAMILIES: tuple[str, ...] = ("id", "ood1", "ood2", "ood3")
#: STL template pools: the training pool and the held-out pool of novel templates.
TEMPLATE_POOLS: tuple[str, ...] = ("train", "heldout")
#: Where a split's layouts come from: "own", a new layout instance per block of episodes
#: (never shared with another split); "train", the ``--train-layouts`` training layouts.
LAYOUT_SOURCES: tuple[str, ...] = ("own", "train")
#: Which formulas of its pool a split may use: all of them, all but the validation share
#: (``train``), or only the validation share (``val``).
FORMULA_SHARES: tuple[str, ...] = ("all", "train", "val")
#: One canonical formula in this many belongs to the validation share of the training pool.
VAL_SHARE_MODULUS = 8


@dataclass(frozen=True)
class SplitSpec:
    """What a split is made of."""

    name: str  # split name, used in episode ids and folder names
    family: str  # layout family its layouts are drawn from
    template_pool: str  # STL template pool its tasks are drawn from
    layouts: str  # "own": new layout instances of its own; "train": the training layouts
    formulas: str  # share of the pool's formulas it may use (FORMULA_SHARES)
    seed_index: int  # fixed number keying its seeds; never reused, never renumbered
    description: str  # one line for reports and the dataset card

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"split {self.name}: unknown family {self.family!r}")
        if self.template_pool not in TEMPLATE_POOLS:
            raise ValueError(f"split {self.name}: unknown template pool {self.template_pool!r}")
        if self.layouts not in LAYOUT_SOURCES:
            raise ValueError(f"split {self.name}: unknown layout source {self.layouts!r}")
        if self.formulas not in FORMULA_SHARES:
            raise ValueError(f"split {self.name}: unknown formula share {self.formulas!r}")

    def admits_formula(self, canonical: str) -> bool:
        """Whether canonical formula text ``canonical`` lies in this split's formula share."""
        if self.formulas == "all":
            return True
        return in_val_share(canonical) == (self.formulas == "val")


# Seed indices are append-only: ``ood0`` came after ``ood3`` and takes the next number, so the
# seeds (and hence layouts and tasks) of the older splits stay what they were.
SPLITS: dict[str, SplitSpec] = {
    s.name: s
    for s in (
        SplitSpec("train", "id", "train", "train", "train", 0, "training layouts and templates"),
        SplitSpec(
            "val", "id", "train", "train", "val", 1, "training layouts, unseen training formulas"
        ),
        SplitSpec(
            "test",
            "id",
            "heldout",
            "train",
            "all",
            2,
            "training layouts, novel templates and formulas",
        ),
        SplitSpec(
            "ood0", "id", "heldout", "own", "all", 6, "new id layouts, novel templates and formulas"
        ),
        SplitSpec(
            "ood1", "ood1", "heldout", "own", "all", 3, "id racks, zones in slots id never uses"
        ),
        SplitSpec("ood2", "ood2", "heldout", "own", "all", 4, "different rack topology"),
        SplitSpec(
            "ood3",
            "ood3",
            "heldout",
            "own",
            "all",
            5,
            "new rack style, textures, lighting, arrangement",
        ),
    )
}
SPLIT_NAMES: tuple[str, ...] = tuple(SPLITS)
#: Splits evaluated for generalisation (the columns of the paper's Table I, with ``ood0``).
EVAL_SPLITS: tuple[str, ...] = ("test", "ood0", "ood1", "ood2", "ood3")


def split_spec(name: str) -> SplitSpec:
    """The spec of split ``name``; a clear error for an unknown name."""
    try:
        return SPLITS[name]
    except KeyError:
        raise ValueError(
            f"unknown split {name!r} (expected one of {', '.join(SPLIT_NAMES)})"
        ) from None


def split_index(name: str) -> int:
    """A stable small integer per split, used to derive per-split seeds.

    It is the split's fixed ``seed_index``, not its position in :data:`SPLIT_NAMES`: adding a
    split never changes the seeds of the others.
    """
    return split_spec(name).seed_index


def in_val_share(canonical: str) -> bool:
    """Whether a canonical formula text belongs to the validation share of its pool.

    A fixed function of the text (its SHA-256), so that ``train`` and ``val`` are disjoint in
    formulas by construction, whatever was built and in which order.
    """
    digest = hashlib.sha256(canonical.encode("utf-8")).digest()
    return int.from_bytes(digest[:4], "big") % VAL_SHARE_MODULUS == 0


def _check_declarations() -> None:
    assert len(set(SPLIT_NAMES)) == len(SPLIT_NAMES)
    assert len({s.seed_index for s in SPLITS.values()}) == len(SPLITS), "seed indices unique"
    assert {s.family for s in SPLITS.values()} == set(FAMILIES), "every family feeds a split"
    assert {s.template_pool for s in SPLITS.values()} == set(TEMPLATE_POOLS)
    train = SPLITS["train"]
    assert (train.template_pool, train.layouts, train.formulas) == ("train", "train", "train")
    # The training layouts are of the train split's family.
    assert all(s.family == train.family for s in SPLITS.values() if s.layouts == "train")
    # Formula shares partition the training pool only.
    assert all(s.formulas == "all" for s in SPLITS.values() if s.template_pool != "train")
    # Test splits never share the training template pool: novel formulas by construction.
    assert all(SPLITS[s].template_pool == "heldout" for s in EVAL_SPLITS)
    assert set(EVAL_SPLITS) <= set(SPLIT_NAMES)


_check_declarations()
