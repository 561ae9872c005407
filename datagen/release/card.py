"""The dataset card: its statistics section and the YAML front matter the Hugging Face Hub reads.

``datagen card`` fills the statistics section of a card from a built corpus; with
``--set-size`` it also sets the front matter that describes that corpus (``size_categories``
and ``configs``). ``datagen publish --to hf://…`` builds the repository's ``README.md`` with
:func:`card_for_corpus`.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from datagen.release.info import CorpusInfo, corpus_info
from datagen.viewer_files import VIEWER_FILES
from schemas.errors import WarehouseSTLError
from schemas.manifest import Manifest, load_manifest, write_atomic
from schemas.splits import SPLIT_NAMES

START, END = "<!-- statistics:start -->", "<!-- statistics:end -->"
_SIZE_CATEGORIES = ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"))
#: Parquet shards of a split, as the Parquet export names them inside the corpus.
PARQUET_SHARD = re.compile(r"^data/(?P<split>[a-z0-9]+)-\d{5}-of-\d{5}\.parquet$")
#: The ``data_files`` pattern of a split in the ``default`` config.
PARQUET_PATTERN = "data/{split}-*.parquet"
_FRONT_MATTER = re.compile(r"\A---[ \t]*\r?\n(?P<yaml>.*?)^---[ \t]*(?:\r?\n|\Z)", re.S | re.M)
_TOP_LEVEL_KEY = re.compile(r"^(?P<key>[A-Za-z_][A-Za-z0-9_-]*)[ \t]*:")


class CardError(WarehouseSTLError, ValueError):
    """The card cannot be filled (markers missing, corpus unreadable)."""


def size_category(episodes: int) -> str:
    """The Hugging Face ``size_categories`` tag for a number of episodes."""
    for limit, tag in _SIZE_CATEGORIES:
        if episodes < limit:
            return tag
    return "100K<n<1M"


def episode_count(manifest: Manifest) -> int:
    """Episode files the manifest lists (the other files of a split are exports)."""
    return sum(1 for e in manifest.files if e.split and e.path.endswith(".mcap"))


def parquet_splits(manifest: Manifest) -> list[str]:
    """Splits with Parquet shards in the corpus, in the order of :data:`SPLIT_NAMES`."""
    found = set()
    for entry in manifest.files:
        match = PARQUET_SHARD.match(entry.path)
        if match and match.group("split") == entry.split:
            found.add(entry.split)
    return [name for name in SPLIT_NAMES if name in found]


def hub_configs(manifest: Manifest) -> list[dict[str, Any]]:
    """The ``configs`` of the card: one ``default`` config whose ``data_files`` name the Parquet
    shards of every split that has them; empty when the corpus has no Parquet export (the Hub
    has no builder for MCAP files)."""
    splits = parquet_splits(manifest)
    if not splits:
        return []
    files = [{"split": name, "path": PARQUET_PATTERN.format(split=name)} for name in splits]
    return [{"config_name": "default", "data_files": files}]


def _configs_yaml(configs: list[dict[str, Any]]) -> list[str]:
    lines = ["configs:"]
    for config in configs:
        lines.append(f"- config_name: {config['config_name']}")
        lines.append("  data_files:")
        for item in config["data_files"]:
            lines.append(f"  - split: {item['split']}")
            lines.append(f"    path: {item['path']}")
    return lines


def set_front_matter(text: str, blocks: dict[str, list[str] | None]) -> str:
    """``text`` with the top-level front-matter keys of ``blocks`` replaced (a list of YAML
    lines, the key's own line first) or removed (None); keys not yet there are appended.

    The front matter is the YAML between the first two ``---`` lines; a card without one gets
    one. Only block-style top-level keys are recognised, as the Hub's cards write them.
    """
    match = _FRONT_MATTER.match(text)
    lines = match.group("yaml").splitlines() if match else []
    body = text[match.end() :] if match else text
    kept: list[str] = []
    done: set[str] = set()
    skipping = False
    for line in lines:
        key = _TOP_LEVEL_KEY.match(line)
        if key:
            name = key.group("key")
            skipping = name in blocks
            if skipping and name not in done:
                kept.extend(blocks[name] or [])
                done.add(name)
        if not skipping:
            kept.append(line)
    for name, block in blocks.items():
        if name not in done and block:
            kept.extend(block)
    yaml_text = "\n".join(kept)
    return f"---\n{yaml_text}\n---\n{body}" if kept else body


def front_matter_for(manifest: Manifest, text: str) -> str:
    """``text`` with ``size_categories`` and ``configs`` describing the corpus of ``manifest``."""
    configs = hub_configs(manifest)
    blocks: dict[str, list[str] | None] = {
        "size_categories": ["size_categories:", f"- {size_category(episode_count(manifest))}"],
        "configs": _configs_yaml(configs) if configs else None,
    }
    return set_front_matter(text, blocks)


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


def fill_statistics(text: str, info: CorpusInfo, recipe: str | None = None) -> str:
    """``text`` with its statistics block rewritten from ``info``.

    Raises:
        CardError: the text has no statistics block.
    """
    if START not in text or END not in text:
        raise CardError(f"the card has no '{START}' … '{END}' block to fill")
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{START}\n{statistics_markdown(info, recipe)}\n{END}{tail}"


def card_for_corpus(text: str, root: str | Path, recipe: str | None = None) -> str:
    """The card ``text`` made to describe the corpus at ``root``: its statistics block filled
    (when it has one) and its ``size_categories`` and ``configs`` set from the corpus."""
    if START in text and END in text:
        text = fill_statistics(text, corpus_info(root), recipe)
    return front_matter_for(load_manifest(root), text)


def fill_card(
    root: str | Path, card: str | Path, recipe: str | None = None, *, set_size: bool = False
) -> Path:
    """Rewrite the statistics block of ``card`` from corpus ``root``.

    With ``set_size`` the YAML ``size_categories`` and ``configs`` are set from the corpus too
    (for a card published with exactly this corpus; the repository card describes the ``v1``
    recipe).
    """
    card = Path(card)
    if not card.is_file():
        raise CardError(f"no dataset card at {card}")
    text = card.read_text(encoding="utf-8")
    if START not in text or END not in text:
        raise CardError(f"{card} has no '{START}' … '{END}' block to fill")
    text = fill_statistics(text, corpus_info(root), recipe)
    if set_size:
        text = front_matter_for(load_manifest(root), text)
    write_atomic(card, text.encode("utf-8"))
    return card
