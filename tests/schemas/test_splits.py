"""The split declarations: order, fixed seed indices, layout sources and the validation share."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from schemas.episode import SPLITS as EPISODE_SPLITS
from schemas.splits import (
    EVAL_SPLITS,
    SPLIT_NAMES,
    VAL_SHARE_MODULUS,
    in_val_share,
    split_index,
    split_spec,
)
from schemas.stl import canonical, parse


def test_split_order_puts_ood0_between_test_and_ood1() -> None:
    assert SPLIT_NAMES == ("train", "val", "test", "ood0", "ood1", "ood2", "ood3")
    assert EVAL_SPLITS == ("test", "ood0", "ood1", "ood2", "ood3")
    assert EPISODE_SPLITS == SPLIT_NAMES


def test_seed_indices_are_fixed_and_ood0_takes_the_next_one() -> None:
    # The older splits keep the seeds they always had; a new split never renumbers them.
    expected = {"train": 0, "val": 1, "test": 2, "ood1": 3, "ood2": 4, "ood3": 5, "ood0": 6}
    assert {s: split_index(s) for s in SPLIT_NAMES} == expected
    with pytest.raises(ValueError, match="unknown split 'ood4'"):
        split_index("ood4")


def test_layout_sources_and_pools() -> None:
    on_train_layouts = {s for s in SPLIT_NAMES if split_spec(s).layouts == "train"}
    assert on_train_layouts == {"train", "val", "test"}
    assert split_spec("ood0").family == "id" and split_spec("ood0").layouts == "own"
    assert {s for s in SPLIT_NAMES if split_spec(s).template_pool == "train"} == {"train", "val"}


def test_the_validation_share_is_a_fixed_eighth_of_the_formulas() -> None:
    rng = np.random.default_rng(0)
    texts = [
        str(canonical(parse(f"F[{a},{a + int(rng.integers(1, 30))}](agent in {z})")))
        for a in range(0, 50)
        for z in "ABCD"
    ]
    share = [t for t in texts if in_val_share(t)]
    assert 0.05 < len(share) / len(texts) < 0.2
    for text in texts:
        word = int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "big")
        assert in_val_share(text) == (word % VAL_SHARE_MODULUS == 0)
    train, val, test = (split_spec(s) for s in ("train", "val", "test"))
    for text in texts:
        assert train.admits_formula(text) != val.admits_formula(text)
        assert test.admits_formula(text)
