"""Whole commands under hostile use: how many were run, and how each ended.

The byte fuzzer (``benchmarks/bench_fuzz.py``) feeds hostile bytes to the readers; this
campaign runs the real CLIs, each in a child process with a timeout, as a hostile user would:

- ``pairs``: two ``datagen export`` on one corpus, two ``smsp train`` into one ``--out``, two
  ``datagen build`` into one ``--out``, started together (afterwards ``datagen verify`` must be
  clean and a run folder must hold one whole run);
- ``kill``: ``datagen build`` and ``datagen export`` killed with SIGKILL (the command and its
  workers) after a random delay, then run again; ``datagen verify`` must then be clean;
- ``names``: a copy of an episode under an odd name (``train_000000 (copy).mcap``,
  ``train/foo.mcap``, an 11-digit index, a hidden temporary file, one at the corpus root) added
  to a copy of the corpus: verify must name it, ``export`` must export only the listed
  episodes, ``verify --fix`` must remove it and end clean;
- ``padded``: stream JPEGs padded with zeros (a file that every checksum passes, whose frames
  declare tens of MiB): verify must name the file in one problem, with small peak memory;
- ``bombs``: ``.npz`` predictions whose members declare huge shapes, a bomb under an id outside
  the evaluated splits, JSON nested 200,000 deep in ``croissant.json`` and ``manifest.json``;
- ``disk``: build, export and train onto a small tmpfs (mounted in a private mount namespace
  with ``unshare``; the family is skipped, with a note, where that is not allowed).

Each command ends ``correct`` (exit 0 and its result checked), ``error`` (exit 2, no
traceback, at most a few lines of which the last and only ``error:`` line names the problem;
for ``datagen verify``, exit 1 with each problem on one line naming the file) or ``anything
else`` (a traceback, a hang, a wrong result, exit 0 on a broken input), which is a bug. Peak RSS
is that of the command and its children (``wait4``). Every random choice comes from
``numpy.random.default_rng(--seed)``; the script exits 1 if anything else was seen.

    python benchmarks/bench_commands.py [--seed 0] [--work DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from _repo import ROOT  # also puts the repository root on sys.path, for tests.helpers

from datagen.build import tiny_build_args
from schemas.cli import HelpFormatter
from tests.helpers import fuzz_kit

TINY = (*tiny_build_args(episodes_per_layout=2), "--quiet")
KINDS = ("correct", "error", "anything else")


@dataclass
class Run:
    """One finished command: argv, exit status (negative: killed by that signal), output,
    peak RSS in MiB of it and its children, and wall seconds."""

    argv: list[str]
    rc: int
    out: str
    err: str
    rss: float
    wall: float
    timed_out: bool = False

    def lines(self, text: str | None = None) -> list[str]:
        """Non-empty lines of stderr (or ``text``) without pybullet's start-up banner."""
        text = self.err if text is None else text
        return [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("pybullet ")]

    def show(self) -> str:
        tail = "\n".join((self.lines(self.out) + self.lines())[-12:])
        return f"$ {' '.join(self.argv)}\n(exit {self.rc}, {self.rss:.0f} MiB)\n{tail}"


@dataclass
class Family:
    name: str
    outcomes: list[tuple[str, float]] = field(default_factory=list)
    odd: list[str] = field(default_factory=list)  # what ended in anything else, shown
    note: str = ""

    def add(self, kind: str, run: Run, why: str = "") -> None:
        self.outcomes.append((kind, run.rss))
        if kind == "anything else":
            self.odd.append(f"[{self.name}] {why}\n{run.show()}")


def start(argv: list[str], cwd: Path) -> tuple[subprocess.Popen, float, Path]:
    """Start ``argv`` in its own session, output to files in ``cwd``."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    logs = Path(tempfile.mkdtemp(prefix="log", dir=cwd))
    proc = subprocess.Popen(
        argv,
        cwd=cwd,
        env=env,
        stdout=(logs / "out").open("w"),
        stderr=(logs / "err").open("w"),
        start_new_session=True,
    )
    return proc, time.perf_counter(), logs


def finish(
    proc: subprocess.Popen, t0: float, logs: Path, timeout: float, kill_after: float | None = None
) -> Run:
    """Wait for ``proc`` (SIGKILL to its whole group at ``kill_after`` seconds, or at the
    timeout), with its peak RSS from ``wait4``."""
    deadline = t0 + (kill_after if kill_after is not None else timeout)
    timed_out = False
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        if time.perf_counter() > deadline:
            timed_out = kill_after is None
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            _, status, usage = os.wait4(proc.pid, 0)
            break
        time.sleep(0.02)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    with contextlib.suppress(ProcessLookupError, PermissionError):  # workers left over
        os.killpg(proc.pid, signal.SIGKILL)
    for stream in (proc.stdout, proc.stderr):
        if stream:
            stream.close()
    out, err = (logs / "out").read_text(), (logs / "err").read_text()
    shutil.rmtree(logs)
    return Run(list(proc.args), proc.returncode, out, err, usage.ru_maxrss / 1024, wall, timed_out)


def run(argv: list[str], cwd: Path, timeout: float = 180) -> Run:
    return finish(*start(argv, cwd), timeout)


def datagen(*args: str) -> list[str]:
    return [sys.executable, "-m", "datagen.cli", *args]


def smsp(*args: str) -> list[str]:
    return [sys.executable, "-m", "models.cli", *args]


def is_error(r: Run, pattern: str) -> bool:
    """Exit 2, no traceback, a few lines ending in the only ``error:`` line, which matches
    ``pattern``."""
    lines = r.lines()
    errors = [ln for ln in lines if ": error:" in ln]
    return (
        r.rc == 2
        and "Traceback" not in r.out + r.err
        and 0 < len(lines) <= 4
        and len(errors) == 1
        and lines[-1] == errors[0]
        and re.search(pattern, errors[0]) is not None
    )


def problems(r: Run) -> list[str] | None:
    """The problems a ``datagen verify`` run lists (None if its report is not one)."""
    if "Traceback" in r.out + r.err:
        return None
    m = re.search(r"(\d+) problem\(s\)", r.out)
    if m is None:
        return None
    found = [ln[4:] for ln in r.out.splitlines() if ln.startswith("  - ")]
    return found if len(found) == int(m.group(1)) else None


def verify_clean(root: Path, cwd: Path) -> Run:
    return run(datagen("verify", str(root), "--quiet", "--workers", "1"), cwd)


def classify_verify_finds(fam: Family, r: Run, needle: str, memory_mib: float = 0) -> None:
    """A verify run that must name ``needle`` in one one-line problem (exit 1)."""
    found = problems(r)
    named = [p for p in found or [] if needle in p]
    if r.rc == 1 and found is not None and len(named) >= 1:
        if memory_mib and r.rss > memory_mib:
            fam.add("anything else", r, f"peak RSS {r.rss:.0f} MiB over {memory_mib:.0f}")
        else:
            fam.add("error", r)
    else:
        fam.add("anything else", r, f"verify did not name {needle!r}")


def check_clean(fam: Family, root: Path, cwd: Path, after: Run) -> bool:
    """Verify ``root``; a report with problems marks the command ``after`` anything else."""
    v = verify_clean(root, cwd)
    if v.rc == 0 and problems(v) == []:
        return True
    fam.add("anything else", after, f"afterwards verify was not clean:\n{v.show()}")
    return False


def build_args(out: Path, *extra: str) -> list[str]:
    return datagen("build", "--out", str(out), "--workers", "1", *TINY, *extra)


# ---------------------------------------------------------------------------------- families


def fam_pairs(base: Path, work: Path, rng: np.random.Generator) -> Family:
    fam = Family("concurrent pairs")

    def pair(a: list[str], b: list[str], lag: float) -> tuple[Run, Run]:
        pa = start(a, work)
        time.sleep(lag)
        pb = start(b, work)
        return finish(*pb, 300), finish(*pa, 300)

    def judge(runs: tuple[Run, ...], ok: Callable[[Run], bool]) -> list[str]:
        kinds = []
        for r in runs:
            if r.rc == 0 and ok(r):
                kinds.append("correct")
            elif is_error(r, r"is in use by PID \d+"):
                kinds.append("error")
            else:
                kinds.append("anything else")
        return kinds

    for i in range(2):  # two exports on one corpus
        c = work / f"pair-export{i}"
        shutil.copytree(base, c)
        runs = pair(*[datagen("export", str(c), "--quiet")] * 2, float(rng.uniform(0, 0.3)))
        kinds = judge(runs, lambda r: "exported 14 episode(s)" in r.out)
        clean = verify_clean(c, work)
        for kind, r in zip(kinds, runs, strict=True):
            if clean.rc != 0 and kind != "anything else":
                fam.add("anything else", r, f"verify afterwards:\n{clean.show()}")
            else:
                fam.add(kind, r, "unexpected end of one of two exports")
        if "correct" not in kinds:
            fam.add("anything else", runs[0], "neither export ended correct")

    for i in range(2):  # two trainings into one --out
        out = work / f"pair-run{i}"
        argv = smsp("train", str(base), "--out", str(out), "--max-steps", "2")
        argv += ["--batch-size", "2", "--quiet"]
        runs = pair(argv, argv, float(rng.uniform(0, 0.3)))

        def one_run(r: Run, out: Path = out) -> bool:
            if not (out / "metrics.csv").is_file():
                return False
            rows = (out / "metrics.csv").read_text().splitlines()
            steps = [tuple(ln.split(",")[0:3:2]) for ln in rows[1:]]  # (step, split)
            whole = (out / "checkpoints" / "best.pt").is_file()
            return whole and len(steps) == len(set(steps)) and "trained smsp" in r.out

        for kind, r in zip(judge(runs, one_run), runs, strict=True):
            fam.add(kind, r, "unexpected end of one of two trainings")

    for i in range(2):  # two builds into one --out
        out = work / f"pair-build{i}"
        argv = build_args(out, "--split", "train", "--episodes", "4")
        runs = pair(argv, argv, float(rng.uniform(0, 0.5)))
        kinds = judge(runs, lambda r: "built " in r.out)
        if check_clean(fam, out, work, runs[0]):
            for kind, r in zip(kinds, runs, strict=True):
                fam.add(kind, r, "unexpected end of one of two builds")
    return fam


def fam_kill(base: Path, work: Path, rng: np.random.Generator) -> Family:
    fam = Family("kill -9, then rerun")
    for i in range(3):  # build
        out = work / f"kill-build{i}"
        argv = build_args(out, "--split", "train", "--episodes", "6")
        finish(*start(argv, work), 300, kill_after=float(rng.uniform(1.0, 5.0)))
        r = run(argv, work)
        if r.rc == 0 and check_clean(fam, out, work, r):
            fam.add("correct", r)
        elif r.rc != 0:
            fam.add("anything else", r, "the rerun of a killed build failed")
    for i in range(3):  # export
        c = work / f"kill-export{i}"
        shutil.copytree(base, c)
        argv = datagen("export", str(c), "--quiet", "--shard-size", "1")
        finish(*start(argv, work), 300, kill_after=float(rng.uniform(0.5, 2.0)))
        r = run(argv, work)
        if r.rc == 0 and "exported 14 episode(s)" in r.out and check_clean(fam, c, work, r):
            fam.add("correct", r)
        elif r.rc != 0:
            fam.add("anything else", r, "the rerun of a killed export failed")
    return fam


def fam_names(base: Path, work: Path, rng: np.random.Generator) -> Family:
    fam = Family("odd names")
    names = [
        "train/train_000000 (copy).mcap",
        "train/foo.mcap",
        "train/train_99999999999.mcap",
        "train/train_abc.mcap",
        "train/.train_000001.mcap.k3j2.tmp",
        "extra.mcap",
        "val/train_000000.mcap",
    ]
    for i, name in enumerate(names):
        c = work / f"names{i}"
        shutil.copytree(base, c)
        src = c / "train" / f"train_{int(rng.integers(0, 2)):06d}.mcap"
        shutil.copyfile(src, c / name)
        classify_verify_finds(fam, run(datagen("verify", str(c), "--quiet"), work), name)
        r = run(datagen("export", str(c), "--quiet"), work)
        if r.rc == 0 and "exported 14 episode(s)" in r.out:
            fam.add("correct", r)
        else:
            fam.add("anything else", r, f"export of a corpus holding {name!r}")
        r = run(datagen("verify", str(c), "--fix", "--quiet"), work)
        if r.rc == 0 and problems(r) == [] and not (c / name).exists():
            fam.add("correct", r)
        else:
            fam.add("anything else", r, f"verify --fix did not remove {name!r}")
    return fam


def fam_padded(base: Path, work: Path, rng: np.random.Generator) -> Family:
    from schemas.episode import read_episode
    from schemas.manifest import FileEntry, load_manifest, save_manifest, sha256_file

    fam = Family("padded frames")
    honest = verify_clean(base, work)
    limit = 2 * max(honest.rss, 1.0) + 64  # within 2x of an honest verify (+ slack)
    cases = [  # pads, and whether verify must refuse the file (7 MiB frames are within limits)
        ({0: 40 << 20}, True),
        ({2: 10 << 20}, True),
        ({0: 40 << 20, 1: 40 << 20}, True),
        ({k: 8 << 20 for k in range(8)}, True),
        ({k: 7 << 20 for k in range(8)}, False),
    ]
    for i, (pads, refused) in enumerate(cases):
        c = work / f"padded{i}"
        shutil.copytree(base, c)
        rel = f"{['train', 'test'][int(rng.integers(0, 2))]}/"
        rel += f"{rel[:-1]}_{int(rng.integers(0, 2)):06d}.mcap"
        path = c / rel
        episode = read_episode(path)
        pads = {k: v for k, v in pads.items() if k < len(episode.stream)}
        fuzz_kit.write_padded(path, episode, pads)
        manifest = load_manifest(c)
        files = [
            FileEntry(e.path, path.stat().st_size, sha256_file(path), e.split, e.subset)
            if e.path == rel
            else e
            for e in manifest.files
        ]
        save_manifest(c, replace(manifest, files=files))
        r = run(datagen("verify", str(c), "--quiet"), work)
        if refused:
            classify_verify_finds(fam, r, rel, limit)
            continue
        # Within the limits: decoded, only the shard exported before the change is stale.
        found = problems(r)
        ok = found is not None and not any(p.startswith(rel) for p in found) and r.rss <= limit
        fam.add("correct" if ok else "anything else", r, "frames padded within the limits")
    return fam


def _npy_header(shape: tuple[int, ...]) -> bytes:
    out = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        out, {"descr": "<f8", "fortran_order": False, "shape": shape}
    )
    return out.getvalue()


def _bomb(archive: zipfile.ZipFile, name: str, shape: tuple[int, ...], zeros: int) -> None:
    with archive.open(f"{name}.npy", "w", force_zip64=True) as fh:
        fh.write(_npy_header(shape))
        block = bytes(1 << 20)
        for _ in range(zeros >> 20):
            fh.write(block)


def fam_bombs(base: Path, work: Path, rng: np.random.Generator) -> Family:
    fam = Family("memory bombs")
    honest_file = work / "honest.npz"
    r = run(smsp("predict", str(base), "--out", str(honest_file), "--predictor",
                 "expert", "--split", "test", "--quiet"), work)  # fmt: skip
    if r.rc != 0:
        fam.add("anything else", r, "could not write the honest predictions")
        return fam

    def score(path: Path) -> Run:
        return run(smsp("eval", str(base), "--split", "test", "--predictions",
                        str(path), "--out", str(work / "eval-out"), "--quiet"), work)  # fmt: skip

    honest = score(honest_file)
    ok = honest.rc == 0
    fam.add("correct" if ok else "anything else", honest, "the honest predictions")
    limit = 2 * honest.rss
    cases = [  # (member, declared shape, zero bytes written, kept honest members, expect)
        ("test_000000", (4_000_000, 3), 96 << 20, False, r"declares .* bytes"),
        ("test_000000", (100_000_000_000, 3), 0, False, r"poses"),
        ("test_000001", (int(rng.integers(10**6, 10**9)), 3), 32 << 20, False, r"\S"),
        ("train_000000", (40_000_000, 3), 96 << 20, True, r"not in the evaluated splits"),
    ]
    for i, (name, shape, zeros, keep, pattern) in enumerate(cases):
        path = work / f"bomb{i}.npz"
        if keep:  # the bomb beside every honest member
            shutil.copyfile(honest_file, path)
            with zipfile.ZipFile(path, "a", zipfile.ZIP_DEFLATED) as archive:
                _bomb(archive, name, shape, zeros)
        else:  # the bomb in place of an honest member
            with zipfile.ZipFile(honest_file) as src, zipfile.ZipFile(path, "w") as dst:
                for info in src.infolist():
                    if info.filename != f"{name}.npy":
                        dst.writestr(info, src.read(info))
                _bomb(dst, name, shape, zeros)
        r = score(path)
        if r.rss > limit:
            fam.add("anything else", r, f"peak RSS {r.rss:.0f} MiB over 2x honest ({limit:.0f})")
        else:
            fam.add("error" if is_error(r, pattern) else "anything else", r, "an npz bomb")
    for i, fname in enumerate(["croissant.json", "manifest.json"]):  # deep JSON
        c = work / f"deep{i}"
        shutil.copytree(base, c)
        (c / fname).write_text("[" * 200_000 + "]" * 200_000)
        r = run(datagen("verify", str(c), "--quiet"), work)
        found = problems(r)
        if r.rc in (1, 2) and "Traceback" not in r.out + r.err and (found or is_error(r, "")):
            fam.add("error", r)
        else:
            fam.add("anything else", r, f"200,000-deep {fname}")
    return fam


def small_disk_ok() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = ["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=1m tmpfs /mnt"]
    return subprocess.run(probe, capture_output=True, check=False).returncode == 0


def fam_disk(base: Path, work: Path, rng: np.random.Generator) -> Family:
    fam = Family("small tmpfs")
    if not small_disk_ok():
        fam.note = "skipped: this machine does not let a user namespace mount a tmpfs"
        print(f"small tmpfs: {fam.note}", flush=True)
        return fam

    def on_tmpfs(size: str, mount: Path, argv: list[str]) -> Run:
        mount.mkdir(parents=True, exist_ok=True)
        shell = 'mount -t tmpfs -o size="$1" tmpfs "$2" && shift 2 && exec "$@"'
        return run(["unshare", "-rm", "sh", "-c", shell, "sh", size, str(mount), *argv], work)

    space = r"(?i)no space|disk|full|free"
    for size in ("300k", "100k"):
        m = work / f"disk-build-{size}"
        r = on_tmpfs(size, m, build_args(m / "c", "--split", "train", "--episodes", "4"))
        fam.add("error" if is_error(r, space) else "anything else", r, f"build on {size}")
    for size in ("100k", "300k"):
        m = work / f"disk-export-{size}"
        r = on_tmpfs(size, m, datagen("export", str(base), "--out", str(m / "d"), "--quiet"))
        fam.add("error" if is_error(r, space) else "anything else", r, f"export on {size}")
    for size in ("64k", "1m"):
        m = work / f"disk-train-{size}"
        argv = smsp("train", str(base), "--out", str(m / "r"), "--max-steps", "2")
        r = on_tmpfs(size, m, [*argv, "--batch-size", "2", "--quiet"])
        fam.add("error" if is_error(r, space) else "anything else", r, f"train on {size}")
    return fam


FAMILIES = [fam_pairs, fam_kill, fam_names, fam_padded, fam_bombs, fam_disk]


def main(argv: list[str] | None = None) -> int:
    from figures_file import FiguresFile, settings_of

    record = FiguresFile("bench_commands")
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=HelpFormatter)
    p.add_argument("--seed", type=int, default=0, help="seed of every random choice")
    p.add_argument("--work", type=Path, help="scratch folder (default: a temporary one)")
    record.add_argument(p)
    a = p.parse_args(argv)
    rng = np.random.default_rng(a.seed)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(dir=a.work) as tmp:
        work = Path(tmp)
        base = work / "corpus"
        r = run(build_args(base, "--split", "all", "--episodes", "2"), work)
        if r.rc != 0:
            print(r.show())
            return 2
        r = run(datagen("export", str(base), "--quiet"), work)
        if r.rc != 0:
            print(r.show())
            return 2
        families = []
        for make in FAMILIES:
            f0 = time.perf_counter()
            fam = make(base, work, rng)
            print(f"{fam.name}: {len(fam.outcomes)} commands in {time.perf_counter() - f0:.0f} s",
                  flush=True)  # fmt: skip
            families.append(fam)
    print()
    print("| family | cases | correct | error | anything else | max peak RSS MiB |")
    print("| --- | --- | --- | --- | --- | --- |")
    total = dict.fromkeys(KINDS, 0)
    for fam in families:
        counts = {k: sum(1 for kind, _ in fam.outcomes if kind == k) for k in KINDS}
        for k in KINDS:
            total[k] += counts[k]
        rss = f"{max(r for _, r in fam.outcomes):.0f}" if fam.outcomes else "–"
        cells = " | ".join(str(counts[k]) for k in KINDS)
        print(f"| {fam.name}{' (' + fam.note + ')' if fam.note else ''} | "
              f"{len(fam.outcomes)} | {cells} | {rss} |")  # fmt: skip
    print(f"| all | {sum(total.values())} | " + " | ".join(str(total[k]) for k in KINDS) + " | |")
    print(f"\n{time.perf_counter() - t0:.0f} s in all")
    odd = [o for fam in families for o in fam.odd]
    for o in odd:
        print("\n" + o)
    print(json.dumps({"anything_else": len(odd)}))
    figures = {
        "families": [
            {
                "family": fam.name,
                "note": fam.note,
                "cases": len(fam.outcomes),
                **{k: sum(1 for kind, _ in fam.outcomes if kind == k) for k in KINDS},
                "max_peak_rss_mib": max((r for _, r in fam.outcomes), default=None),
            }
            for fam in families
        ],
        "all": {"cases": sum(total.values()), **total},
        "anything_else": len(odd),
        "seconds": time.perf_counter() - t0,
    }
    record.write(a.json, figures, settings_of(a))
    return 1 if odd else 0


if __name__ == "__main__":
    sys.exit(main())
