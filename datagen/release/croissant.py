"""``croissant.json``: the corpus's Parquet export described in MLCommons Croissant 1.1.

The description holds the dataset's metadata (licence, citation, version, creator), the
Responsible-AI fields that apply to a synthetic corpus (``rai:``), one ``FileObject`` per
Parquet shard with its size and SHA-256, one ``FileSet`` per split gathering its shards, and
one ``RecordSet`` per split whose fields are the Parquet columns
(:data:`datagen.release.export.COLUMNS` and one image field per camera). Paths are relative to
the folder of ``croissant.json``: the corpus root, where ``datagen export`` writes it beside
``manifest.json`` (which lists it as a file of no split, so every download brings it).

Read it with ``mlcroissant``::

    import mlcroissant as mlc
    ds = mlc.Dataset(jsonld="corpus/croissant.json")
    for record in ds.records(record_set="test"):
        record["test/formula"], record["test/image_cam0"]  # bytes -> PIL image
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from datagen.release.parquet_columns import (
    Column,
    columns_for,
    parse_shard_name,
    shard_entries,
)
from schemas import __version__
from schemas.errors import WarehouseSTLError
from schemas.manifest import (
    FileEntry,
    Manifest,
    load_manifest,
    save_manifest,
    sha256_file,
    write_atomic,
)
from schemas.splits import SPLIT_NAMES, SPLITS

CROISSANT_NAME = "croissant.json"
CONFORMS_TO = "http://mlcommons.org/croissant/1.1"
#: Where the v1 corpus is to be published (the default source of ``datagen download``);
#: nothing is published there yet.
HUB_URL = "https://huggingface.co/datasets/warehouse-stl/warehouse-stl-v1"
LICENSE_URL = "https://creativecommons.org/licenses/by/4.0/"
#: The corpus built so far: v1, by generator 0.3.0 (corpus format 3), built and verified on
#: this date, published to a folder and to a test S3 bucket, not to the Hub.
V1_GENERATOR = "0.3.0"
V1_FORMAT = 3
V1_BUILT = "2026-12-17"
#: Where the corpus and the toolchain stand, as the citation says it.
RELEASE_STATUS = (
    f"Not yet published: the v1 corpus (generator {V1_GENERATOR}, corpus format {V1_FORMAT}) was "
    f"built and verified on {V1_BUILT}; the URL is where it will be published"
)
PARQUET = "application/x-parquet"
TITLE = (
    "WarehouseSTL: a procedurally generated corpus for end-to-end planning from multi-view "
    "images and Signal Temporal Logic"
)


class CroissantError(WarehouseSTLError, ValueError):
    """``croissant.json`` cannot be written: the manifest lists no Parquet shards."""


def bibtex(version: str = __version__) -> str:
    """The BibTeX entry of the corpus and toolchain at ``version``."""
    return (
        "@misc{warehousestl,\n"
        f"  title   = {{{TITLE}}},\n"
        "  author  = {{WarehouseSTL developers}},\n"
        f"  year    = {{{V1_BUILT[:4]}}},\n"
        f"  version = {{{version}}},\n"
        f"  url     = {{{HUB_URL}}},\n"
        f"  note    = {{Version {version}. {RELEASE_STATUS}}}\n"
        "}"
    )


_CONTEXT: dict[str, Any] = {
    "@language": "en",
    "@vocab": "https://schema.org/",
    "arrayShape": "cr:arrayShape",
    "citeAs": "cr:citeAs",
    "column": "cr:column",
    "conformsTo": "dct:conformsTo",
    "containedIn": "cr:containedIn",
    "cr": "http://mlcommons.org/croissant/",
    "rai": "http://mlcommons.org/croissant/RAI/",
    "data": {"@id": "cr:data", "@type": "@json"},
    "dataType": {"@id": "cr:dataType", "@type": "@vocab"},
    "dct": "http://purl.org/dc/terms/",
    "equivalentProperty": "cr:equivalentProperty",
    "examples": {"@id": "cr:examples", "@type": "@json"},
    "extract": "cr:extract",
    "field": "cr:field",
    "fileProperty": "cr:fileProperty",
    "fileObject": "cr:fileObject",
    "fileSet": "cr:fileSet",
    "format": "cr:format",
    "includes": "cr:includes",
    "isArray": "cr:isArray",
    "isLiveDataset": "cr:isLiveDataset",
    "jsonPath": "cr:jsonPath",
    "key": "cr:key",
    "md5": "cr:md5",
    "parentField": "cr:parentField",
    "path": "cr:path",
    "recordSet": "cr:recordSet",
    "references": "cr:references",
    "regex": "cr:regex",
    "repeated": "cr:repeated",
    "replace": "cr:replace",
    "samplingRate": "cr:samplingRate",
    "sc": "https://schema.org/",
    "separator": "cr:separator",
    "source": "cr:source",
    "subField": "cr:subField",
    "transform": "cr:transform",
}

_DATA_TYPES = {
    "text": "sc:Text",
    "int": "sc:Integer",
    "float": "sc:Float",
    "bool": "sc:Boolean",
    "image": "sc:ImageObject",
}

DESCRIPTION = (
    "A procedurally generated, reproducible benchmark corpus for end-to-end planning from "
    "multi-view ceiling-camera images and Signal Temporal Logic (STL) tasks. Each episode "
    "pairs the static views of a warehouse (four calibrated ceiling cameras), a start pose "
    "and an STL formula over four floor zones with a certified expert trajectory of 81 poses. "
    "Splits are defined by layout families and template pools: train, val (model selection), "
    "test (seen layouts, novel formulas), ood0 (new layouts of the training family) and "
    "ood1-ood3 (new zone placements, rack topology, appearance). This description covers the "
    "Parquet export (one row per episode); the MCAP episode files beside it hold the same "
    "episodes with the camera stream."
)

#: Responsible-AI fields (Croissant RAI vocabulary) that apply to a synthetic corpus.
RAI: dict[str, Any] = {
    "rai:dataCollection": (
        "Generated, not recorded: layouts are drawn from per-family generator ranges, pybullet "
        "renders the ceiling views on the CPU with randomised colours, textures and light, STL "
        "tasks are drawn from template pools, and an STL-aware scheduler on OMPL plans the "
        "expert. Every random choice comes from seeds derived from the build seed, so the same "
        "seed and generator version give byte-identical files."
    ),
    "rai:dataCollectionType": ["Simulation", "Software-generated (procedural)"],
    "rai:dataCollectionMissingData": (
        "None: rejected task draws are counted by the builder and never stored; every split's "
        "indices are contiguous and its subsets balanced (checked by datagen verify)."
    ),
    "rai:dataCollectionRawData": (
        "The MCAP episode files of the corpus (one per episode) are the raw data; the Parquet "
        "shards are derived from them without re-encoding the images."
    ),
    "rai:dataPreprocessingProtocol": [
        "An expert trajectory is stored only if it is certified: exact STL robustness at least "
        "0.1, the swept footprint disc clears every obstacle and stays in the arena, every step "
        "and turn within the limits. The certificate is stored with each episode and recomputed "
        "by datagen verify."
    ],
    "rai:dataAnnotationProtocol": (
        "No human annotation. The labels are the certified expert trajectories of the planner "
        "and the exact checks of its certificate."
    ),
    "rai:machineAnnotationTools": ["OMPL (expert planner)", "pybullet (renderer)"],
    "rai:dataUseCases": [
        "Training and evaluating end-to-end planners from images and STL tasks",
        "STL-conditioned trajectory generation and safety filters",
        "Model selection on val only; report test and ood0-ood3 with both success criteria",
    ],
    "rai:dataBiases": [
        "Synthetic and kinematic: one warehouse geometry class (a 20 m x 20 m walled arena), "
        "four zones of fixed semantics, a disc robot; layouts, textures, lighting and formulas "
        "follow the generator's ranges and template pools, so results say nothing about scenes "
        "or tasks outside them.",
        "The expert keeps a preferred clearance from racks where space allows, so imitation "
        "learns that style of path rather than the shortest one.",
    ],
    "rai:dataLimitations": [
        "Not for claims about real warehouses, real robot dynamics or natural-language "
        "instructions.",
        "STL fragment without negation, implication or Until; temporal depth at most 1.",
        "Images are rendered with pybullet's CPU renderer (no sensor noise or motion blur).",
    ],
    "rai:dataSocialImpact": (
        "Low direct risk: no people, places or personal data. Planners trained on it are not "
        "validated for deployment on real robots."
    ),
    "rai:personalSensitiveInformation": "None: nothing is recorded from people or the world.",
    "rai:dataReleaseMaintenancePlan": (
        "A corpus is identified by its generator version and config hash (in every episode and "
        "in manifest.json); a generator change that changes bytes bumps the version. Issues "
        "and fixes go through the project's repository."
    ),
}


def _field(split: str, col: Column, source: dict[str, Any], prefix: str) -> dict[str, Any]:
    field_id = f"{prefix}/{col.name}"
    out: dict[str, Any] = {
        "@type": "cr:Field",
        "@id": field_id,
        "name": col.name,
        "description": col.description,
    }
    if col.kind == "struct":
        out["subField"] = [
            _field(split, m, _member_source(source, m.name), field_id) for m in col.members
        ]
    else:
        out["dataType"] = _DATA_TYPES[col.kind]
        out["source"] = source
        if col.kind == "image":
            out["source"] = {**source, "transform": [*source.get("transform", []), _bytes()]}
    if col.shape:
        out["isArray"] = True
        out["arrayShape"] = ",".join(str(n) for n in col.shape)
    return out


def _bytes() -> dict[str, str]:
    return {"jsonPath": "bytes"}


def _member_source(source: dict[str, Any], member: str) -> dict[str, Any]:
    return {**source, "transform": [*source.get("transform", []), {"jsonPath": member}]}


def record_set(split: str, cameras: Sequence[str]) -> dict[str, Any]:
    """The ``RecordSet`` of ``split``'s shards: one field per Parquet column."""
    file_set = {"@id": f"parquet-{split}"}
    return {
        "@type": "cr:RecordSet",
        "@id": split,
        "name": split,
        "description": f"The episodes of split {split}: {SPLITS[split].description}",
        "key": {"@id": f"{split}/episode_id"},
        "field": [
            _field(split, col, {"fileSet": file_set, "extract": {"column": col.name}}, split)
            for col in columns_for(cameras)
        ],
    }


def croissant(manifest: Manifest, cameras: Sequence[str]) -> dict[str, Any]:
    """The Croissant description of the Parquet shards listed in ``manifest``.

    Args:
        manifest: a manifest whose shard entries (see :func:`datagen.release.export.shard_entries`)
            are the files to describe, their paths relative to the folder of the description.
        cameras: the camera names of the corpus (one image column each).
    """
    shards = shard_entries(manifest)
    splits = [s for s in SPLIT_NAMES if any(e.split == s for e in shards)]
    distribution: list[dict[str, Any]] = [_file_object(e) for e in shards]
    for split in splits:
        folder = {e.path.rsplit("/", 1)[0] if "/" in e.path else "" for e in shards}
        pattern = [f"{f}/{split}-*.parquet" if f else f"{split}-*.parquet" for f in sorted(folder)]
        distribution.append(
            {
                "@type": "cr:FileSet",
                "@id": f"parquet-{split}",
                "name": f"parquet-{split}",
                "description": f"The Parquet shards of split {split}.",
                "encodingFormat": PARQUET,
                "includes": pattern,
            }
        )
    version = manifest.generator_version or __version__
    return {
        "@context": _CONTEXT,
        "@type": "sc:Dataset",
        "name": "WarehouseSTL",
        "description": DESCRIPTION,
        "conformsTo": CONFORMS_TO,
        "citeAs": bibtex(version),
        "creator": {"@type": "sc:Organization", "name": "WarehouseSTL developers"},
        # Croissant recommends a publication date; until the corpus is published, the date
        # the v1 corpus was built and verified (citeAs says it is not published yet).
        "datePublished": V1_BUILT,
        "keywords": [
            "signal temporal logic",
            "motion planning",
            "multi-view images",
            "end-to-end planning",
            "robotics",
            "synthetic data",
        ],
        "license": LICENSE_URL,
        "url": HUB_URL,
        "version": version,
        "identifier": f"config_hash {manifest.config.get('config_hash', '')}".strip(),
        **RAI,
        "distribution": distribution,
        "recordSet": [record_set(s, cameras) for s in splits],
    }


def _file_object(entry: FileEntry) -> dict[str, Any]:
    name = entry.path.rsplit("/", 1)[-1]
    parsed = parse_shard_name(name)
    assert parsed is not None  # shard_entries lists shards only
    split, index, count = parsed
    return {
        "@type": "cr:FileObject",
        "@id": entry.path,
        "name": name,
        "description": f"Shard {index + 1} of {count} of split {split}.",
        "contentUrl": entry.path,
        "contentSize": f"{entry.bytes} B",
        "encodingFormat": PARQUET,
        "sha256": entry.sha256,
    }


def croissant_text(manifest: Manifest, cameras: Sequence[str]) -> str:
    """:func:`croissant` as the file's text (stable: the same manifest gives the same bytes)."""
    return json.dumps(croissant(manifest, cameras), indent=2, ensure_ascii=False) + "\n"


def shard_cameras(path: str | os.PathLike[str]) -> list[str]:
    """The camera names of a shard's image columns, in column order."""
    import pyarrow.parquet as pq  # pyarrow is the [export] extra

    names = pq.read_schema(path).names
    return [n.removeprefix("image_") for n in names if n.startswith("image_")]


def write_croissant(folder: str | os.PathLike[str], manifest: Manifest) -> Path:
    """Write ``<folder>/croissant.json`` describing the shards ``manifest`` lists (paths
    relative to ``folder``); the cameras are read from the first shard's columns."""
    base = Path(folder)
    shards = shard_entries(manifest)
    if not shards:
        raise CroissantError(f"no Parquet shards listed for {base}: run datagen export first")
    cameras = shard_cameras(base / shards[0].path)
    target = base / CROISSANT_NAME
    write_atomic(target, croissant_text(manifest, cameras).encode("utf-8"))
    return target


def update_croissant(root: str | os.PathLike[str]) -> Path:
    """Rewrite ``<root>/croissant.json`` for the shards listed in the corpus manifest and list
    it there (as ``datagen export`` does after writing them)."""

    base = Path(root)
    manifest = load_manifest(base)
    path = write_croissant(base, manifest)
    entry = FileEntry(CROISSANT_NAME, path.stat().st_size, sha256_file(path))
    files = [e for e in manifest.files if e.path != CROISSANT_NAME] + [entry]
    save_manifest(base, replace(manifest, files=files))
    return path
