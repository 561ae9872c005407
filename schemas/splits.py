"""The corpus splits, declared in code (DESIGN §2).

A split is defined by generator-parameter families, never by seeds alone: which layout family
its layouts come from and which STL template pool its tasks are drawn from. The declarations
are checked at import: every family and pool is used, and the held-out pool never feeds
``train``.
"""

from __future__ import annotations

from dataclasses import dataclass

#: Layout families (DESIGN §2 table).
FAMILIES: tuple[str, ...] = ("id", "ood1", "ood2", "ood3")
#: STL template pools: the training pool and the held-out pool of novel templates.
TEMPLATE_POOLS: tuple[str, ...] = ("train", "heldout")


@dataclass(frozen=True)
class SplitSpec:
    """What a split is made of."""

    name: str  # split name, used in episode ids and folder names
    family: str  # layout family its layouts are drawn from
    template_pool: str  # STL template pool its tasks are drawn from
    description: str  # one line for reports and the dataset card

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"split {self.name}: unknown family {self.family!r}")
        if self.template_pool not in TEMPLATE_POOLS:
            raise ValueError(f"split {self.name}: unknown template pool {self.template_pool!r}")


SPLITS: dict[str, SplitSpec] = {
    s.name: s
    for s in (
        SplitSpec("train", "id", "train", "training layouts and templates"),
        SplitSpec("val", "id", "train", "new layouts of the training distribution"),
        SplitSpec("test", "id", "heldout", "new id layouts, novel templates and formulas"),
        SplitSpec("ood1", "ood1", "heldout", "id racks, zones in slots id never uses"),
        SplitSpec("ood2", "ood2", "heldout", "different rack topology"),
        SplitSpec("ood3", "ood3", "heldout", "new rack style, textures, lighting, arrangement"),
    )
}
SPLIT_NAMES: tuple[str, ...] = tuple(SPLITS)
#: Splits evaluated for generalisation (the columns of the paper's Table I).
EVAL_SPLITS: tuple[str, ...] = ("test", "ood1", "ood2", "ood3")


def split_spec(name: str) -> SplitSpec:
    """The spec of split ``name``; a clear error for an unknown name."""
    try:
        return SPLITS[name]
    except KeyError:
        raise ValueError(
            f"unknown split {name!r} (expected one of {', '.join(SPLIT_NAMES)})"
        ) from None


def split_index(name: str) -> int:
    """A stable small integer per split, used to derive per-split seeds."""
    return SPLIT_NAMES.index(split_spec(name).name)


def _check_declarations() -> None:
    assert len(set(SPLIT_NAMES)) == len(SPLIT_NAMES)
    assert {s.family for s in SPLITS.values()} == set(FAMILIES), "every family feeds a split"
    assert {s.template_pool for s in SPLITS.values()} == set(TEMPLATE_POOLS)
    assert SPLITS["train"].template_pool == "train"
    # Test splits never share the training template pool: novel formulas by construction.
    assert all(SPLITS[s].template_pool == "heldout" for s in EVAL_SPLITS)
    assert set(EVAL_SPLITS) <= set(SPLIT_NAMES)


_check_declarations()
