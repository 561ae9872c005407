"""Seeds derived from the build seed: one explicit stream per layout and per episode.

Every random choice of a build comes from a :class:`numpy.random.Generator` made here, keyed by
(build seed, split, purpose, index). An episode's bytes therefore depend only on its own key,
never on worker count, scheduling order or what else was built.
"""

from __future__ import annotations

import enum

import numpy as np

from schemas.splits import split_index


class Purpose(enum.IntEnum):
    """What a derived stream is used for (part of the key, so streams never collide)."""

    LAYOUT = 1
    EPISODE = 2


def seed_sequence(
    build_seed: int, split: str, purpose: Purpose, index: int
) -> np.random.SeedSequence:
    """The seed sequence of one layout or episode."""
    if build_seed < 0 or index < 0:
        raise ValueError("seeds and indices must be non-negative")
    return np.random.SeedSequence([int(build_seed), split_index(split), int(purpose), int(index)])


def derive_int(build_seed: int, split: str, purpose: Purpose, index: int) -> int:
    """A 31-bit integer seed (fits OMPL's and pybullet's seed types)."""
    state = seed_sequence(build_seed, split, purpose, index).generate_state(1, np.uint32)[0]
    return int(state) & 0x7FFFFFFF


def derive_rng(build_seed: int, split: str, purpose: Purpose, index: int) -> np.random.Generator:
    """An independent generator for one layout or episode."""
    return np.random.default_rng(seed_sequence(build_seed, split, purpose, index))
