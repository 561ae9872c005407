"""``datagen card``: fill the statistics section of the dataset card from a built corpus."""

from __future__ import annotations

import re
from pathlib import Path

from datagen.info import CorpusInfo, corpus_info
from datagen.viewers import VIEWER_FILES
from schemas.manifest import write_atomic

START, END = "<!-- statistics:start -->", "<!-- statistics:end -->"
_SIZE_CATEGORIES = ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"))


class CardError(ValueError):
    """The card cannot be filled (markers missing, corpus unreadable)."""


def size_category(episodes: int) -> str:
    """The Hugging Face ``size_categories`` tag for a number of episodes."""
    for limit, tag in _SIZE_CATEGORIES:
        if episodes < limit:
            return tag
    return "100K<n<1M"


def statistics_markdown(info: CorpusInfo, recipe: str | None = None) -> str:
    """The statistics section: where the figures come from, then the tables of ``info``."""
    config = info.config
    per_episode = info.total_bytes / max(info.total_episodes, 1) / (1 << 20)
    viewers = [f"`{name}`" for name in VIEWER_FILES if (info.root / name).is_file()]
    lines = [
        f"Figures of a real build: `{recipe}`." if recipe else "Figures of a real build.",
        f"Seed {config.get('seed')}, {config.get('views')} views of "
        f"{config.get('height')}×{config.get('width')} ({config.get('image_format')}), "
        f"stream every {config.get('frame_stride')} steps, "
        f"blocks of {config.get('episodes_per_layout')} episodes per layout, "
        f"{config.get('train_layouts')} training layouts; {per_episode:.2f} MiB per episode "
        f"file; viewer files in the root: {', '.join(viewers) or 'none'}.",
        "",
        info.to_markdown(name=info.root.name),
    ]
    return "\n".join(lines)


def fill_card(
    root: str | Path, card: str | Path, recipe: str | None = None, *, set_size: bool = False
) -> Path:
    """Rewrite the statistics block of ``card`` from corpus ``root``.

    With ``set_size`` the YAML ``size_categories`` tag is set from the corpus too (for a card
    published with exactly this corpus; the repository card describes the ``v1`` recipe).
    """
    card = Path(card)
    if not card.is_file():
        raise CardError(f"no dataset card at {card}")
    text = card.read_text(encoding="utf-8")
    if START not in text or END not in text:
        raise CardError(f"{card} has no '{START}' … '{END}' block to fill")
    info = corpus_info(root)
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    text = f"{head}{START}\n{statistics_markdown(info, recipe)}\n{END}{tail}"
    if set_size:
        tag = size_category(info.total_episodes)
        text = re.sub(r"(size_categories:\n- )\S+", lambda m: m.group(1) + tag, text, count=1)
    write_atomic(card, text.encode("utf-8"))
    return card
