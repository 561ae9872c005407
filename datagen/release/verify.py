"""``datagen verify``: check a corpus folder from scratch.

Every file against the manifest (size, SHA-256, nothing missing or extra; the viewer files of
:mod:`datagen.viewer_files` included), every episode decoded and its indexes (chunk index, message
indexes, statistics) checked against its chunks and messages, every certificate recomputed with
the exact STL monitor and the swept collision check, every layout recognised by its family
predicate, the split rules held and every split complete (contiguous indices, balanced
subsets). The split rules (see :mod:`schemas.splits`):

- every ``val`` and ``test`` layout is a ``train`` layout;
- no layout of ``ood0``–``ood3`` appears in ``train``;
- no canonical formula of ``val``, ``test`` or ``ood0``–``ood3`` appears in ``train``, and the
  ``train``/``val`` formulas lie in their shares of the training pool;
- every template comes from the split's pool and every layout is of the split's family;
- every formula is one its template draws and no template of the other pool draws, and every
  window of a held-out formula lies inside the training pool's range of lengths for its
  subset and operator (:func:`datagen.templates.drawn_problems`);
- episodes that name the same layout id have the same layout geometry.

A corpus without ``train`` (a partial download) cannot be compared with it: the report says so
in a note instead of a problem.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from collections import Counter, defaultdict
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from datagen.layout_types import Layout
from datagen.release.croissant import CROISSANT_NAME
from datagen.release.export import episodes_digest, is_episode, read_source
from datagen.release.parquet_columns import parse_shard_name, shard_entries
from datagen.templates import drawn_problems
from schemas import stl
from schemas.episode import CorruptEpisodeError, check_index, read_episode
from schemas.episode_names import EpisodeNameError, parse_episode_path
from schemas.json_limits import JsonDepthError, loads_bounded
from schemas.locks import LOCK_NAMES, folder_lock
from schemas.manifest import (
    MANIFEST_NAME,
    FileEntry,
    Manifest,
    ManifestError,
    entry_problem,
    load_manifest,
    sha256_file,
)
from schemas.splits import SPLIT_NAMES, SPLITS, split_spec

#: Stored and recomputed robustness may differ by float rounding only.
ROBUSTNESS_TOLERANCE = 1e-9


@dataclass
class EpisodeSummary:
    """What the cross-episode checks need from one file, plus its own problems."""

    path: str
    split: str = ""
    subset: str = ""
    layout_id: str = ""
    layout_digest: str = ""  # SHA-256 of the layout's geometry (arena, obstacles, zones)
    formula: str = ""
    template_id: str = ""
    robustness: float = math.nan
    path_length: float = math.nan
    row: dict[str, str] = field(default_factory=dict)  # field -> digest, as a shard row's
    problems: list[str] = field(default_factory=list)


@dataclass
class VerifyReport:
    """All problems found, and what was checked."""

    root: Path
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # what could not be checked, and why
    files_checked: int = 0
    episodes_decoded: int = 0
    removed: list[str] = field(default_factory=list)  # unlisted files deleted by ``fix``
    counts: dict[str, Counter[str]] = field(default_factory=dict)  # split -> subset -> n

    @property
    def ok(self) -> bool:
        return not self.problems

    def format(self) -> str:
        """A readable report: a summary line, then one line per problem."""
        head = (
            f"{self.root}: {self.files_checked} files, {self.episodes_decoded} episodes decoded, "
            f"{len(self.problems)} problem(s)"
        )
        lines = [head, *(f"  removed (not in the manifest): {r}" for r in self.removed)]
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join([*lines, *(f"  - {p}" for p in self.problems)])


#: The columns of a shard row that verify compares with the row's episode file.
ROW_FIELDS = ("episode_id", "split", "formula", "start_pose", "trajectory")
#: Rows of a shard read at a time: the pass over the shards streams, whatever their size.
_ROW_BATCH = 32


def row_digests(
    episode_id: str, split: str, formula: str, start_pose: object, trajectory: object
) -> dict[str, str]:
    """A digest per :data:`ROW_FIELDS` value, the numbers as float64: the same for an
    episode file and for its row of a shard."""

    def numbers(value: object) -> bytes:
        return np.ascontiguousarray(np.asarray(value, dtype=np.float64)).tobytes()

    values = {
        "episode_id": str(episode_id).encode(),
        "split": str(split).encode(),
        "formula": str(formula).encode(),
        "start_pose": numbers(start_pose),
        "trajectory": numbers(trajectory),
    }
    return {k: hashlib.sha256(v).hexdigest() for k, v in values.items()}


def _shard_row_problems(
    root: Path, shards: list[FileEntry], rows: dict[str, dict[str, str]]
) -> list[str]:
    """Every row of every listed shard against the episode file it names (``rows``: digests
    by episode path), read a few rows at a time with Parquet page checksums verified."""
    import pyarrow.parquet as pq  # pyarrow is the [export] extra

    problems: list[str] = []
    for entry in shards:
        path = root / entry.path
        try:
            reader = pq.ParquetFile(path, page_checksum_verification=True)
            index = 0
            for batch in reader.iter_batches(batch_size=_ROW_BATCH, columns=list(ROW_FIELDS)):
                for row in batch.to_pylist():
                    problem = _row_problem(entry, index, row, rows)
                    if problem:
                        problems.append(problem)
                    index += 1
        except (OSError, ValueError, KeyError, TypeError) as exc:
            problems.append(f"{entry.path}: its rows cannot be read ({exc})")
    return problems


def _row_problem(
    entry: FileEntry, index: int, row: dict[str, object], rows: dict[str, dict[str, str]]
) -> str:
    rel = f"{row.get('split')}/{row.get('episode_id')}.mcap"
    want = rows.get(rel)
    if want is None or row.get("split") != entry.split:
        return f"{entry.path}: row {index} ({rel}) is no decoded episode of split {entry.split}"
    got = row_digests(*(row.get(k) for k in ROW_FIELDS))  # type: ignore[arg-type]
    differ = [k for k in ROW_FIELDS if got[k] != want[k]]
    if differ:
        return (
            f"{entry.path}: row {index} ({rel}) differs from its episode file in "
            f"{', '.join(differ)}; re-run datagen export"
        )
    return ""


#: First generator version of today's templates (interleaved window lengths): the checks of
#: what a template draws apply from it on; older files were drawn by the templates of their
#: own version.
WINDOWED_GENERATOR = (0, 4, 0)


def _version(text: str) -> tuple[int, ...]:
    """``"0.4.0"`` → ``(0, 4, 0)``; anything unparsable counts as the newest."""
    try:
        return tuple(int(part) for part in text.split("."))
    except ValueError:
        return (10**9,)


def _check_episode(root: str, rel_path: str) -> EpisodeSummary:
    """Decode one episode and recompute everything that can be checked locally."""
    # cv2 (the [gen] extra): ``datagen publish`` imports this module before it checks for it
    from datagen.layout_checks import layout_family_of

    summary = EpisodeSummary(path=rel_path)
    problems = summary.problems
    path = Path(root) / rel_path
    try:
        ep = read_episode(path)
        check_index(path)  # what the loader follows: chunk and message indexes, statistics
    except CorruptEpisodeError as exc:
        problems.append(str(exc))
        return summary
    except OSError as exc:
        problems.append(f"{rel_path}: cannot read: {exc}")
        return summary
    folder, name = rel_path.split("/", 1)
    # The cross-split checks go by where the file lives: that is the split consumers load.
    summary.split, summary.subset = folder, ep.subset
    summary.layout_id, summary.template_id = ep.layout_id, ep.template_id
    if ep.split != folder:
        problems.append(f"{rel_path}: episode of split {ep.split!r} stored under {folder!r}")
    if f"{ep.episode_id}.mcap" != name:
        problems.append(f"{rel_path}: episode_id {ep.episode_id!r} does not match the file name")
    try:
        formula = stl.parse(ep.formula, horizon=ep.horizon, regions=None)
    except stl.StlSyntaxError as exc:
        problems.append(f"{rel_path}: formula does not parse: {exc}")
        return summary
    summary.formula = str(stl.canonical(formula))
    if summary.formula != ep.formula:
        problems.append(f"{rel_path}: formula is not in canonical form: {ep.formula!r}")
    if stl.classify_subset(formula) != ep.subset:
        problems.append(
            f"{rel_path}: subset {ep.subset!r} but the formula is {stl.classify_subset(formula)!r}"
        )
    spec = split_spec(ep.split)
    pool = ep.template_id.split("/", 1)[0]
    if pool != spec.template_pool:
        problems.append(
            f"{rel_path}: template {ep.template_id!r} is not from the {spec.template_pool!r} pool"
        )
    if _version(ep.generator_version) >= WINDOWED_GENERATOR:  # older ones: older templates
        drawn = drawn_problems(ep.template_id, formula, ep.horizon)
        problems.extend(f"{rel_path}: {p}" for p in drawn)
    if not spec.admits_formula(summary.formula):
        share = "outside" if spec.formulas == "val" else "inside"
        problems.append(
            f"{rel_path}: formula lies {share} the validation share of the training pool, "
            f"which split {ep.split!r} does not draw from"
        )
    layout = Layout(
        ep.layout_id, ep.layout_family, ep.arena, tuple(ep.obstacles), tuple(ep.regions)
    )
    geometry = repr((ep.arena, tuple(ep.obstacles), tuple(ep.regions))).encode()
    summary.layout_digest = hashlib.sha256(geometry).hexdigest()
    try:
        family = layout_family_of(layout)
    except ValueError as exc:
        family = f"none ({exc})"
    if family != spec.family or ep.layout_family != spec.family:
        problems.append(
            f"{rel_path}: split {ep.split!r} needs family {spec.family!r}; recorded "
            f"{ep.layout_family!r}, geometry says {family!r}"
        )
    traj = ep.trajectory
    summary.row = row_digests(ep.episode_id, ep.split, ep.formula, ep.start_pose, traj)
    cert = ep.certify(traj, formula)
    stored = ep.certificate
    summary.robustness = cert.robustness
    if not cert.expert_ok():
        problems.append(
            f"{rel_path}: expert fails its certificate (robustness {cert.robustness:.4f}, "
            f"collision_free {cert.collision_free}, feasible {cert.feasible})"
        )
    if abs(stored.robustness - cert.robustness) > ROBUSTNESS_TOLERANCE or (
        stored.stl_ok,
        stored.collision_free,
        stored.feasible,
    ) != (cert.stl_ok, cert.collision_free, cert.feasible):
        problems.append(
            f"{rel_path}: stored certificate differs from the recomputed one "
            f"(robustness {stored.robustness:.6f} vs {cert.robustness:.6f})"
        )
    if abs(traj[0, 0] - ep.start_pose[0]) + abs(traj[0, 1] - ep.start_pose[1]) > 1e-9:
        problems.append(f"{rel_path}: expert does not start at the start pose")
    diffs = traj[1:, :2] - traj[:-1, :2]
    summary.path_length = float(sum(math.hypot(dx, dy) for dx, dy in diffs))
    return summary


#: Files a corpus folder holds beside those its manifest lists: the manifest, the lock of
#: :mod:`schemas.locks`, and the dataset card ``datagen publish`` sends along.
UNLISTED_ALLOWED = frozenset({MANIFEST_NAME, "DATASET_CARD.md", *LOCK_NAMES})
_TEMP = re.compile(r"^(?:.*/)?\.[^/]+\.tmp$")


def _is_shard_path(path: str) -> bool:
    return parse_shard_name(path.rsplit("/", 1)[-1]) is not None


def unlisted_files(root: Path, listed: set[str]) -> Iterator[str]:
    """Every file (or link) under ``root`` that ``listed`` does not name, as a relative
    POSIX path, in sorted order within each folder: temporary files, stale shards, copies
    and odd names alike. Links to folders are reported, never followed."""
    for dirpath, dirnames, filenames in os.walk(root):
        folder = Path(dirpath)
        dirnames.sort()
        linked = [d for d in dirnames if (folder / d).is_symlink()]
        for name in sorted([*filenames, *linked]):
            rel = (folder / name).relative_to(root).as_posix()
            if rel not in listed and rel not in UNLISTED_ALLOWED:
                yield rel


def remove_unlisted(root: str | Path) -> list[str]:
    """Delete what :func:`unlisted_files` finds in the corpus at ``root`` (under its lock),
    links as links; returns the relative paths removed."""
    base = Path(root)
    with folder_lock(base, "datagen verify --fix"):
        listed = {e.path for e in load_manifest(base).files}
        removed = list(unlisted_files(base, listed))
        for rel in removed:
            (base / rel).unlink()
    return removed


def _files_problems(root: Path, workers: int, notes: list[str]) -> tuple[list[str], list[str], int]:
    """Manifest-level problems, the episode paths to decode, and the files checked; what
    could not be checked goes to ``notes``."""
    problems: list[str] = []
    try:
        manifest = load_manifest(root)
    except ManifestError as exc:
        return [str(exc)], [], 0
    listed = set()
    present: list[str] = []
    for entry in manifest.files:
        listed.add(entry.path)
        if entry.path.endswith(".mcap") or (entry.split and not _is_shard_path(entry.path)):
            try:
                split, _ = parse_episode_path(entry.path)
            except EpisodeNameError as exc:
                problems.append(f"{entry.path}: listed as an episode, but {exc}")
                continue
            if entry.split != split:
                problems.append(f"{entry.path}: listed as a file of split {entry.split!r}")
                continue
        _, problem = entry_problem(root, entry)
        if problem:
            problems.append(problem)
        else:
            present.append(entry.path)
    digests = _map(sha256_file, [root / p for p in present], workers)
    by_path = dict(zip(present, digests, strict=True))
    for entry in manifest.files:
        digest = by_path.get(entry.path)
        if digest is not None and digest != entry.sha256:
            problems.append(f"{entry.path}: sha256 differs from the manifest (file changed)")
    unlisted = 0
    for rel in unlisted_files(root, listed):
        why = " (a temporary file of an interrupted write)" if _TEMP.match(rel) else ""
        problems.append(f"{rel}: on disk but not in the manifest{why}")
        unlisted += 1
    if unlisted:
        notes.append(f"datagen verify --fix deletes the {unlisted} file(s) the manifest omits")
    problems += _export_problems(root, manifest, set(present), notes)
    episodes = [p for p in present if p.endswith(".mcap")]
    return problems, episodes, len(manifest.files)


def _export_problems(
    root: Path, manifest: Manifest, present: set[str], notes: list[str]
) -> list[str]:
    """Whether the listed Parquet shards (:mod:`datagen.release.export`) are complete and were made
    from the episodes the manifest lists, and ``croissant.json`` describes exactly them."""
    shards = shard_entries(manifest)
    problems: list[str] = []
    sets: dict[tuple[str, str], set[tuple[int, int]]] = defaultdict(set)
    for entry in shards:
        folder = entry.path.rsplit("/", 1)[0] if "/" in entry.path else ""
        parsed = parse_shard_name(entry.path.rsplit("/", 1)[-1])
        assert parsed is not None  # shard_entries lists shards only
        split, index, count = parsed
        if split != entry.split:
            problems.append(f"{entry.path}: a shard of {split} listed as a file of {entry.split}")
        sets[(folder, split)].add((index, count))
    for (folder, split), found in sorted(sets.items()):
        counts = {count for _, count in found}
        want = {(i, c) for c in counts for i in range(c)}
        if len(counts) > 1 or found != want:
            where = f"{folder}/" if folder else ""
            problems.append(
                f"{where}{split}-*.parquet: the listed shards are not one complete set "
                f"(shards {', '.join(f'{i:05d}-of-{c:05d}' for i, c in sorted(found))}); "
                "re-run datagen export"
            )
    try:  # pyarrow is the [export] extra
        import pyarrow  # noqa: F401
    except ImportError:
        if shards:
            notes.append("pyarrow is not installed: Parquet shards not compared with the episodes")
        return problems + _croissant_problems(root, manifest, shards)
    digests = {
        split: episodes_digest(e for e in manifest.files if is_episode(e) and e.split == split)
        for split in {e.split for e in shards}
    }
    for entry in shards:
        if entry.path not in present:
            continue  # reported as missing or changed
        try:
            source = read_source(root / entry.path)
        except ValueError as exc:
            problems.append(str(exc))
            continue
        if source.get("episodes_sha256") != digests[entry.split]:
            problems.append(
                f"{entry.path}: exported from other episodes of {entry.split} than the manifest "
                "lists; re-run datagen export"
            )
    return problems + _croissant_problems(root, manifest, shards)


def _croissant_problems(root: Path, manifest: Manifest, shards: list[FileEntry]) -> list[str]:
    listed = {e.path for e in manifest.files}
    path = root / CROISSANT_NAME
    if CROISSANT_NAME not in listed or not path.is_file():
        return []
    try:
        data = loads_bounded(path.read_text(encoding="utf-8"))
        described = {
            d["contentUrl"]: d["sha256"]
            for d in data.get("distribution", [])
            if d.get("@type") == "cr:FileObject"
        }
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError, KeyError, TypeError):
        return [f"{CROISSANT_NAME}: not a Croissant description written by datagen export"]
    except JsonDepthError as exc:
        return [
            f"{CROISSANT_NAME}: its JSON nests too deeply to be a Croissant description ({exc})"
        ]
    here = {e.split for e in manifest.files if e.split}
    # A download of some splits lists only their shards: the others are described, not here.
    unlisted = {
        url
        for url in set(described) - {e.path for e in shards}
        if (parsed := parse_shard_name(str(url).rsplit("/", 1)[-1])) is None or parsed[0] in here
    }
    if unlisted or any(described.get(e.path) != e.sha256 for e in shards):
        return [
            f"{CROISSANT_NAME}: describes other Parquet shards than the manifest lists; "
            "re-run datagen export --format croissant"
        ]
    return []


def _map(fn, items: list, workers: int) -> Iterator:  # type: ignore[no-untyped-def]
    """``map`` over a process pool, yielding results in order as they arrive."""
    if workers <= 1 or len(items) < 2:
        yield from map(fn, items)
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        yield from pool.map(fn, items, chunksize=4)


def _cross_checks(summaries: Iterable[EpisodeSummary], report: VerifyReport) -> None:
    layouts: dict[str, set[str]] = defaultdict(set)
    formulas: dict[str, set[str]] = defaultdict(set)
    indices: dict[str, list[int]] = defaultdict(list)
    by_layout: dict[str, list[EpisodeSummary]] = defaultdict(list)
    for s in summaries:
        if not s.split:
            continue
        by_layout[s.layout_id].append(s)
        layouts[s.split].add(s.layout_id)
        formulas[s.split].add(s.formula)
        indices[s.split].append(parse_episode_path(s.path)[1])
        report.counts.setdefault(s.split, Counter())[s.subset] += 1
    _same_geometry(by_layout, report)
    _split_rules(layouts, formulas, report)
    for split, idx in indices.items():
        # Counted from the sorted indices: a name's index sizes no allocation.
        have = sorted(set(idx))
        n_missing = have[-1] + 1 - len(have)
        if n_missing:
            first = next((i for i, v in enumerate(have) if v != i), len(have))
            report.problems.append(
                f"split {split} is incomplete: {n_missing} missing index(es), first "
                f"{split}_{first:06d}"
            )
        counts = report.counts[split]
        if len(idx) >= 5 and (max(counts.values()) - min(counts.values()) > 1 or len(counts) < 5):
            report.problems.append(f"split {split} subsets are unbalanced: {dict(counts)}")


def _same_geometry(by_layout: dict[str, list[EpisodeSummary]], report: VerifyReport) -> None:
    """Episodes naming one layout id must carry one geometry (train's, where train has it)."""
    for layout_id, episodes in by_layout.items():
        episodes = [e for e in episodes if e.layout_digest]  # the undecodable are reported
        if not episodes:
            continue
        ref = next((e for e in episodes if e.split == "train"), episodes[0])
        for e in episodes:
            if e.layout_digest != ref.layout_digest:
                report.problems.append(
                    f"{e.path}: layout {layout_id} differs from the layout of that id in {ref.path}"
                )


def _split_rules(
    layouts: dict[str, set[str]], formulas: dict[str, set[str]], report: VerifyReport
) -> None:
    """Compare every split's layouts and canonical formulas with those of ``train``."""
    others = [s for s in SPLIT_NAMES if s in layouts and s != "train"]
    if "train" not in layouts:
        if others:
            report.notes.append(
                "no train split here: layouts and formulas of the other splits were not "
                "compared with train"
            )
        return
    train_layouts, train_formulas = layouts["train"], formulas["train"]
    for split in others:
        if SPLITS[split].layouts == "train":
            outside = layouts[split] - train_layouts
            if outside:
                report.problems.append(
                    f"split {split} has {len(outside)} layout(s) that are not train layouts, "
                    f"e.g. {min(outside)}"
                )
        else:
            shared = layouts[split] & train_layouts
            if shared:
                report.problems.append(
                    f"split {split} shares {len(shared)} layout(s) with train, e.g. {min(shared)}"
                )
        seen = formulas[split] & train_formulas
        if seen:
            report.problems.append(
                f"split {split} has {len(seen)} canonical formula(s) seen in train, "
                f"e.g. {min(seen)}"
            )


def verify_corpus(
    root: str | Path,
    *,
    workers: int = 1,
    progress: bool = False,
    fix: bool = False,
    files_only: bool = False,
) -> VerifyReport:
    """Verify a corpus folder; the report lists every problem found.

    The folder is read under a reader's lock (:func:`schemas.locks.folder_lock`): while a
    build, export or publish writes into it, verify refuses instead of checking a folder in
    the middle of a change. With ``fix``, the files the manifest does not list (temporary
    files, stale shards, copies, odd names) are deleted first (:func:`remove_unlisted`) and
    listed in :attr:`VerifyReport.removed`. With ``files_only``, only the files are checked
    against the manifest (and the Parquet export against its listing): no episode is decoded,
    which needs none of the generator's dependencies.

    Raises ``FileNotFoundError`` when ``root`` is not a folder (there is no corpus to report on).
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"no corpus folder at {root}")
    removed = remove_unlisted(root) if fix and (root / MANIFEST_NAME).is_file() else []
    with folder_lock(root, "datagen verify", shared=True):
        report = _verify_locked(root, workers, progress, files_only)
    report.removed = removed
    return report


def _verify_locked(root: Path, workers: int, progress: bool, files_only: bool) -> VerifyReport:
    report = VerifyReport(root=root)
    file_problems, episodes, report.files_checked = _files_problems(root, workers, report.notes)
    report.problems.extend(file_problems)
    if files_only:
        report.notes.append(
            f"files only: {len(episodes)} episode(s) not decoded, certificates and split rules "
            "not checked (datagen verify without --files-only does)"
        )
        return report
    results = _map(_check_one, [(str(root), p) for p in episodes], workers)
    if progress:
        try:
            from tqdm import tqdm  # tqdm is not a core dependency

            results = tqdm(results, total=len(episodes), unit="ep", desc="verify")
        except ImportError:
            pass
    summaries = []
    for summary in results:
        summaries.append(summary)
        report.problems.extend(summary.problems)
        if summary.split:
            report.episodes_decoded += 1
    _cross_checks(summaries, report)
    report.problems.extend(_rows_against_episodes(root, summaries, report.notes))
    return report


def _rows_against_episodes(
    root: Path, summaries: list[EpisodeSummary], notes: list[str]
) -> list[str]:
    try:
        shards = shard_entries(load_manifest(root))
    except ManifestError:
        return []  # reported by the file checks
    present = [e for e in shards if (root / e.path).is_file()]
    if not present:
        return []
    try:  # pyarrow is the [export] extra
        import pyarrow  # noqa: F401
    except ImportError:
        return []  # noted by the export checks
    rows = {s.path: s.row for s in summaries if s.row}
    return _shard_row_problems(root, present, rows)


def _check_one(args: tuple[str, str]) -> EpisodeSummary:
    return _check_episode(*args)
