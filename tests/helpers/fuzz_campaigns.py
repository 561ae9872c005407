"""Fuzz campaigns over the toolchain's untrusted inputs, shared by ``tests/fuzz`` and
``benchmarks/bench_fuzz.py``.

Each campaign draws ``n`` hostile inputs from a :class:`numpy.random.Generator`, feeds each to
the readers that take such input, and tallies how each ended, per reader:

- ``error <Type>``: one of the project's own errors (:data:`PROJECT_ERRORS`), naming the input;
- ``ok``: a correct result: the same as the intact input gives, or, for an input forged into
  another valid file (every CRC recomputed), a result the reader accepts as that file;
- ``ok: unchecked``: :func:`schemas.episode.read_metadata` returned a changed metadata record
  (the record has no CRC of its own; :func:`read_episode` and the loader check its values);
- ``OTHER ...``: anything else (another exception type, a wrong result, a hang).

Campaigns: byte mutations of real episodes, integer fields forged with valid CRCs, chunk
contents and metadata values forged with valid CRCs, hostile manifests (parsed, and
downloaded from a folder), misbehaving loopback HTTP servers, and mutated STL formulas.
"""

from __future__ import annotations

import dataclasses
import hashlib
import shutil
import socket
import struct
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np

from schemas import stl
from schemas.episode import CorruptEpisodeError, check_index, read_episode, read_metadata
from schemas.manifest import (
    MANIFEST_NAME,
    ManifestError,
    load_manifest,
    loads_manifest,
    save_manifest,
)
from schemas.transfer import DownloadError, download
from tests.helpers import fuzz_kit as fk

#: What a hostile input may end in besides a correct result.
PROJECT_ERRORS: tuple[type[BaseException], ...] = (
    CorruptEpisodeError,
    ManifestError,
    DownloadError,
    stl.StlSyntaxError,
)


def _outcome(call: Callable[[], Any], judge: Callable[[Any], str] | None = None) -> str:
    """How ``call()`` ended; ``judge`` names a result (``"ok"`` or ``"OTHER ..."``)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = call()
    except PROJECT_ERRORS as exc:
        return f"error {type(exc).__name__}"
    except Exception as exc:  # noqa: BLE001 - what the campaign is there to find
        return f"OTHER {type(exc).__name__}: {str(exc)[:120]}"
    return judge(result) if judge is not None else "ok"


@dataclass
class Report:
    """Tallies of one campaign, per reader."""

    name: str
    inputs: int = 0
    readers: dict[str, fk.Tally] = field(default_factory=dict)

    def add(self, reader: str, outcome: str, example: str) -> None:
        self.readers.setdefault(reader, fk.Tally()).add(outcome, example)

    @property
    def others(self) -> int:
        return sum(t.others for t in self.readers.values())

    def problems(self) -> list[str]:
        """One line per input that ended in anything else, with an example."""
        out = []
        for reader, tally in self.readers.items():
            for outcome, n in tally.outcomes.items():
                if outcome.startswith("OTHER"):
                    example = tally.examples[outcome]
                    out.append(f"{self.name}/{reader}: {n}x {outcome} (e.g. {example})")
        return out


# --------------------------------------------------------------------------- episodes


def _items_equal(a: dict[str, Any], b: dict[str, Any]) -> bool:
    import torch

    if a.keys() != b.keys():
        return False
    for key, value in a.items():
        other = b[key]
        if isinstance(value, torch.Tensor):
            if not (isinstance(other, torch.Tensor) and torch.equal(value, other)):
                return False
        elif value != other:
            return False
    return True


class EpisodeBench:
    """A scratch copy of a real corpus whose episodes are damaged one at a time, with the
    reference results of every reader on the intact files."""

    def __init__(
        self, corpus: Path, scratch: Path, split: str = "train", episodes: int | None = None
    ) -> None:
        self.root = scratch / "corpus"
        if self.root.exists():
            shutil.rmtree(self.root)
        self.split = split
        self.root.mkdir(parents=True)
        manifest = load_manifest(corpus)
        entries = [e for e in manifest.files if e.split == split][:episodes]
        for e in entries:
            (self.root / e.path).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(corpus / e.path, self.root / e.path)
        # The copy holds episodes only: the corpus's shipped checkpoints (if any) stay behind.
        save_manifest(self.root, dataclasses.replace(manifest, files=entries, models={}))
        self.paths = [self.root / e.path for e in entries]
        self.originals = {p: p.read_bytes() for p in self.paths}
        self._refs: dict[tuple[str, Path], Any] = {}

    def reference(self, reader: str, path: Path) -> Any:
        key = (reader, path)
        if key not in self._refs:
            self._refs[key] = self._readers()[reader](path)
        return self._refs[key]

    def _readers(self) -> dict[str, Callable[[Path], Any]]:
        from loaders import EpisodeDataset

        def item(frames: str) -> Callable[[Path], Any]:
            def load(path: Path) -> Any:
                ds = EpisodeDataset(self.root, self.split, frames=frames, decode_threads=1)
                return ds[self.paths.index(path)]

            return load

        return {
            "read_episode": lambda p: read_episode(p),
            "read_episode(stream=False)": lambda p: read_episode(p, stream=False),
            "read_metadata": read_metadata,
            "check_index": check_index,
            "EpisodeDataset static": item("static"),
            "EpisodeDataset stream": item("stream"),
        }

    def run(self, report: Report, path: Path, data: bytes, what: str, *, valid: bool) -> None:
        """Every reader on ``data`` written over ``path``. ``valid``: the input was forged
        with every CRC recomputed, so a reader may take it for another, valid file."""
        report.inputs += 1
        for reader in self._readers():  # references of the intact file come first
            self.reference(reader, path)
        path.write_bytes(data)
        try:
            for reader, call in self._readers().items():
                ref = self.reference(reader, path)

                def judge(result: Any, reader: str = reader, ref: Any = ref) -> str:
                    if reader == "check_index":
                        return "ok"  # an index check either finds a problem or does not
                    same = (
                        _items_equal(result, ref)
                        if reader.startswith("EpisodeDataset")
                        else result == ref
                    )
                    if same or valid:
                        return "ok"
                    if reader == "read_metadata":
                        return "ok: unchecked"
                    return "OTHER wrong result (differs from the intact file's)"

                report.add(reader, _outcome(lambda call=call: call(path), judge), what)
        finally:
            path.write_bytes(self.originals[path])

    def pick(self, rng: np.random.Generator) -> tuple[Path, bytes]:
        path = self.paths[int(rng.integers(len(self.paths)))]
        return path, self.originals[path]


def byte_mutations(bench: EpisodeBench, rng: np.random.Generator, n: int) -> Report:
    """Whole-file damage of real episodes: flips, truncations, zeroed runs, splices."""
    report = Report("episode bytes")
    for _ in range(n):
        path, data = bench.pick(rng)
        kind, damaged = fk.mutate_bytes(rng, data)
        bench.run(report, path, damaged, f"{path.name}: {kind}", valid=False)
    return report


def forged_fields(bench: EpisodeBench, rng: np.random.Generator, n: int) -> Report:
    """An integer field of the summary or of a record header (a size, offset, count, id or
    time) set to a hostile value, every CRC recomputed."""
    report = Report("forged index fields")
    for _ in range(n):
        path, data = bench.pick(rng)
        fields = fk.int_fields(data)
        f = fields[int(rng.integers(len(fields)))]
        values = [v for v in fk.hostile_values(f, len(data)) if v != f.get(data)]
        value = int(values[int(rng.integers(len(values)))])
        what = f"{path.name}: {f.name} = {value}"
        # Forged fields must never be taken for another valid file: only the same result is.
        bench.run(report, path, fk.forge(data, f, value), what, valid=False)
    return report


def forged_chunks(bench: EpisodeBench, rng: np.random.Generator, n: int) -> Report:
    """The uncompressed records of a chunk changed (a record's length, channel or time, or
    bytes of a message), then recompressed with the chunk CRC, sizes and offsets redone."""
    report = Report("forged chunk contents")
    for _ in range(n):
        path, data = bench.pick(rng)
        chunks = [r for r in fk.data_records(data) if r.op == fk.OP_CHUNK]
        k = int(rng.integers(len(chunks)))
        _, records = fk.chunk_records(data, chunks[k])
        fields = fk.message_fields(records)
        if rng.random() < 0.5:
            f = fields[int(rng.integers(len(fields)))]
            values = fk.hostile_values(f, len(records))
            value = int(values[int(rng.integers(len(values)))])
            what = f"{path.name}: chunk {k} {f.name} = {value}"

            def change(b: bytearray, f: fk.Field = f, value: int = value) -> bytearray:
                struct.pack_into("<" + f.fmt, b, f.at, value)
                return b
        else:
            spots = rng.integers(len(records), size=int(rng.integers(1, 8)))
            what = f"{path.name}: chunk {k} bytes {sorted(int(s) for s in spots)} flipped"

            def change(b: bytearray, spots: np.ndarray = spots) -> bytearray:
                for s in spots:
                    b[int(s)] ^= 0xA5
                return b

        bench.run(report, path, fk.rewrite_chunk(data, k, change), what, valid=True)
    return report


def _hostile_metadata(rng: np.random.Generator, meta: dict[str, str]) -> tuple[str, dict]:
    key = str(rng.choice(sorted(meta)))
    values = [
        "",
        "x",
        "-1",
        "0",
        "1e400",
        "nan",
        "inf",
        "9" * 30,
        "9" * 5000,
        "1000000000000",
        "(" * 400 + "agent in A" + ")" * 400,
        "F[0,\u0663](agent in A)",
        " and ".join(["agent in A"] * 2000),
        "\u202e\x00",
        "train",
        "2",
        "3",
    ]
    choice = int(rng.integers(len(values) + 2))
    if choice == len(values):
        out = dict(meta)
        del out[key]
        return f"{key} removed", out
    if choice == len(values) + 1:
        return "extra key", {**meta, "extra": "x" * int(rng.integers(1, 100_000))}
    value = values[choice]
    return f"{key} = {value[:20]!r}", {**meta, key: value}


def forged_metadata(bench: EpisodeBench, rng: np.random.Generator, n: int) -> Report:
    """A value of the ``episode`` metadata record changed, every CRC recomputed."""
    report = Report("forged metadata values")
    for _ in range(n):
        path, data = bench.pick(rng)
        what, new = _hostile_metadata(rng, fk.read_metadata_values(data))
        forged = fk.rewrite_metadata(data, lambda meta, new=new: new)
        bench.run(report, path, forged, f"{path.name}: {what}", valid=True)
    return report


# --------------------------------------------------------------------------- manifests


def manifests(
    rng: np.random.Generator, corpus: Path, scratch: Path, n: int, downloads: int
) -> Report:
    """Mutations of a real manifest: parsed; the first ``downloads`` also downloaded from a
    folder source holding the corpus (a download that ends must leave exactly the listed
    files, verified, and its manifest)."""
    report = Report("hostile manifests")
    text = (corpus / MANIFEST_NAME).read_text()
    source = scratch / "source"
    if source.exists():
        shutil.rmtree(source)
    shutil.copytree(corpus, source)
    for i, (kind, raw) in enumerate(fk.hostile_manifests(rng, text, n)):
        report.inputs += 1
        report.add("loads_manifest", _outcome(lambda raw=raw: loads_manifest(raw)), kind)
        if i >= downloads:
            continue
        (source / MANIFEST_NAME).write_bytes(raw)
        report.add("EpisodeDataset", _outcome(lambda: _first_items(source)), kind)
        (source / MANIFEST_NAME).write_bytes(raw)
        to = scratch / f"copy{i}"

        def fetch(to: Path = to) -> Any:
            return download(str(source), to, progress=False, retries=0, backoff_s=0.0)

        def judge(rep: Any, to: Path = to) -> str:
            return _download_judge(rep, to, source)

        report.add("download (folder source)", _outcome(fetch, judge), kind)
        shutil.rmtree(to, ignore_errors=True)
    (source / MANIFEST_NAME).write_text(text)
    return report


def _first_items(root: Path) -> None:
    """Open every split a manifest lists and read its first episode."""
    from loaders import EpisodeDataset

    for split in sorted(load_manifest(root).splits):
        EpisodeDataset(root, split, decode_threads=1)[0]


def _download_judge(rep: Any, to: Path, source: Path) -> str:
    """A finished download is correct when the local manifest lists exactly files that are
    there with the listed size and SHA-256, the same bytes as the source's."""
    if rep.failed or not rep.manifest_written:
        return "OTHER reported done with failures"
    try:
        local = load_manifest(to)
    except ManifestError as exc:
        return f"OTHER wrote an unreadable manifest ({exc})"
    for e in local.files:
        path = to / e.path
        if not path.is_file() or path.is_symlink():
            return f"OTHER listed file missing: {e.path}"
        data = path.read_bytes()
        if len(data) != e.bytes or hashlib.sha256(data).hexdigest() != e.sha256:
            return f"OTHER listed file differs from its entry: {e.path}"
        if data != (source / e.path).read_bytes():
            return f"OTHER file differs from the source's: {e.path}"
    return "ok"


# --------------------------------------------------------------------------- servers

BEHAVIOURS = (
    "plain",
    "trickle",
    "stall",
    "reset",
    "short_length",
    "long_length",
    "no_length",
    "oversize",
    "corrupt",
    "ignore_range",
    "refuse_range",
    "error_500",
    "error_404",
    "redirect_loop",
    "redirect_file",
    "redirect_other",
    "half_then_close",
)


@dataclass
class _Site:
    root: Path
    behaviour: dict[str, str] = field(default_factory=dict)  # path -> one of BEHAVIOURS
    budget: dict[str, int] = field(default_factory=dict)  # path -> misbehaving answers left
    other: str = ""  # base URL of another server (redirect_other)
    stop: threading.Event = field(default_factory=threading.Event)
    lock: threading.Lock = field(default_factory=threading.Lock)
    url: str = ""


def _handler(site: _Site) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args: object) -> None:
            pass

        def do_GET(self) -> None:  # noqa: N802 - http.server's naming
            rel = self.path.lstrip("/")
            with site.lock:
                kind = site.behaviour.get(rel, "plain")
                if kind != "plain":
                    site.budget[rel] = site.budget.get(rel, 1) - 1
                    if site.budget[rel] < 0:
                        kind = "plain"
            path = site.root / rel
            if kind == "error_500":
                self.send_error(500)
                return
            if kind == "error_404" or not path.is_file():
                self.send_error(404)
                return
            if kind.startswith("redirect"):
                target = {
                    "redirect_loop": f"{site.url}/{rel}",
                    "redirect_file": f"file:///{rel}",
                    "redirect_other": f"{site.other}/{rel}",
                }[kind]
                self.send_response(302)
                self.send_header("Location", target)
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            data = path.read_bytes()
            if kind == "corrupt":
                data = bytes([data[0] ^ 0xFF]) + data[1:]
            if kind == "oversize":
                data += b"\0" * 70_000
            rng = self.headers.get("Range")
            start = 0
            if rng and kind == "refuse_range":
                self.send_error(416)
                return
            if rng and kind != "ignore_range":
                start = min(int(rng.removeprefix("bytes=").split("-")[0]), len(data))
                self.send_response(206)
                self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
            else:
                self.send_response(200)
            body = data[start:]
            length = {"short_length": len(body) - 500, "long_length": len(body) + 500}.get(
                kind, len(body)
            )
            if kind != "no_length":
                self.send_header("Content-Length", str(max(length, 0)))
            self.end_headers()
            try:
                if kind == "trickle":
                    for k in range(0, len(body), 64):
                        if site.stop.wait(0.02):
                            return
                        self.wfile.write(body[k : k + 64])
                        self.wfile.flush()
                elif kind == "stall":
                    self.wfile.write(body[: len(body) // 2])
                    self.wfile.flush()
                    site.stop.wait(5)
                elif kind == "reset":
                    self.wfile.write(body[: len(body) // 3])
                    self.wfile.flush()
                    self.connection.setsockopt(
                        socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0)
                    )
                    self.connection.close()
                    self.close_connection = True
                elif kind == "half_then_close":
                    self.wfile.write(body[: len(body) // 2])
                    self.close_connection = True
                else:
                    self.wfile.write(body)
            except (BrokenPipeError, ConnectionResetError):
                pass

    return Handler


@contextmanager
def serve(root: Path) -> Iterator[tuple[_Site, _Site]]:
    """Two loopback servers of ``root`` (the second is the first's ``redirect_other``)."""
    sites, servers = [], []
    for _ in range(2):
        site = _Site(root)
        httpd = ThreadingHTTPServer(("127.0.0.1", 0), _handler(site))
        httpd.daemon_threads = True
        threading.Thread(target=httpd.serve_forever, args=(0.02,), daemon=True).start()
        site.url = f"http://127.0.0.1:{httpd.server_address[1]}"
        sites.append(site)
        servers.append(httpd)
    sites[0].other = sites[1].url
    try:
        yield sites[0], sites[1]
    finally:
        for site, httpd in zip(sites, servers, strict=True):
            site.stop.set()
            httpd.shutdown()
            httpd.server_close()


def servers(rng: np.random.Generator, corpus: Path, scratch: Path, n: int) -> Report:
    """Downloads from a loopback server whose files misbehave (a random behaviour per file,
    for a random number of answers), with stall and rate limits of a fraction of a second."""
    report = Report("misbehaving servers")
    manifest = load_manifest(corpus)
    splits = sorted(manifest.splits)
    with serve(corpus) as (site, other):
        for i in range(n):
            report.inputs += 1
            site.behaviour.clear()
            site.budget.clear()
            split = str(rng.choice(splits))
            paths = [e.path for e in manifest.files if e.split == split]
            for p in [MANIFEST_NAME, *paths]:
                if rng.random() < 0.3:
                    site.behaviour[p] = str(rng.choice(BEHAVIOURS))
                    site.budget[p] = int(rng.integers(1, 4))
            what = ", ".join(f"{p.rsplit('/', 1)[-1]}: {b}" for p, b in site.behaviour.items())
            to = scratch / f"dl{i}"
            retries = int(rng.integers(0, 3))

            def fetch(to: Path = to, retries: int = retries, split: str = split) -> Any:
                return download(
                    site.url,
                    to,
                    splits=[split],
                    progress=False,
                    retries=retries,
                    backoff_s=0.0,
                    workers=2,
                    stall_timeout_s=0.3,
                    min_rate=20_000.0,
                    rate_window_s=0.25,
                )

            def judge(rep: Any, to: Path = to) -> str:
                return _download_judge(rep, to, corpus)

            started = time.monotonic()
            outcome = _outcome(fetch, judge)
            if time.monotonic() - started > 30:
                outcome = "OTHER took more than 30 s"
            if outcome.startswith("error") and (to / MANIFEST_NAME).exists():
                outcome = "OTHER failed but wrote a manifest"
            report.add("download (HTTP)", outcome, what or "all plain")
            shutil.rmtree(to, ignore_errors=True)
    return report


# --------------------------------------------------------------------------- formulas


def formulas(rng: np.random.Generator, n: int) -> Report:
    """Grammar-aware mutations of formulas drawn from the fragment's grammar, parsed with the
    corpus's regions and with ``regions=None``; an accepted formula must print back to text
    that parses to it, canonically idempotent."""
    report = Report("STL formulas")

    def judge(f: stl.Formula) -> str:
        again = stl.parse(str(f), regions=None)
        if again != f or stl.canonical(stl.canonical(f)) != stl.canonical(f):
            return "OTHER does not round-trip"
        return "ok"

    for _ in range(n):
        report.inputs += 1
        kind, text = fk.mutate_formula(rng, fk.random_formula(rng))
        for regions, name in ((stl.DEFAULT_REGIONS, "parse"), (None, "parse(regions=None)")):
            call = lambda text=text, regions=regions: stl.parse(text, regions=regions)  # noqa: E731
            report.add(name, _outcome(call, judge), f"{kind}: {text[:80]!r}")
    return report


def dump(report: Report) -> dict[str, Any]:
    """A JSON-able view of a report."""
    return {
        "name": report.name,
        "inputs": report.inputs,
        "readers": {
            r: {"tried": t.tried, "outcomes": dict(t.outcomes)} for r, t in report.readers.items()
        },
    }


__all__ = [
    "PROJECT_ERRORS",
    "EpisodeBench",
    "Report",
    "byte_mutations",
    "dump",
    "forged_chunks",
    "forged_fields",
    "forged_metadata",
    "formulas",
    "manifests",
    "servers",
]
