"""A release end to end: build, verify, export, publish to a folder and to S3, download a split.

Run: ``python benchmarks/bench_release.py --out WORKDIR [--preset v1] [--from-stage STAGE]``.
Each stage is the ``datagen`` command a user would type, run in a child process while a
sampler adds up the resident memory of that process tree every 0.5 s. The S3 stages run
against moto's S3 server, started on 127.0.0.1 in its own process with objects spilled to disk
under ``WORKDIR`` (a real S3 API; point ``AWS_ENDPOINT_URL`` at MinIO or AWS for the same run
elsewhere). The folder copy is deleted once published, to leave room for the S3 copy (pass
``--keep`` to keep it). Prints a markdown table of wall time, rate, bytes and peak memory per
stage and the bytes per split, and writes the same figures to ``WORKDIR/release_figures.json``.

Stages, in order: ``build`` (``datagen build --preset P``), ``verify`` (``datagen verify``:
every episode decoded, certificates and splits re-checked), ``export`` (Parquet shards and
``croissant.json``), ``publish-folder`` and ``publish-s3`` (``datagen publish --files-only``:
sizes and SHA-256 of every file checked before the upload), ``download`` (``datagen download
--split SPLIT`` from S3, every file's SHA-256 checked). ``--from-stage`` skips the stages before
it (their figures are kept from an earlier run's JSON when there is one).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from figures_file import FiguresFile, settings_of

from schemas.manifest import load_manifest

STAGES = ("build", "verify", "export", "publish-folder", "publish-s3", "download")
BUCKET = "warehouse-stl"
S3_ENV = {
    "AWS_ACCESS_KEY_ID": "testing",
    "AWS_SECRET_ACCESS_KEY": "testing",
    "AWS_DEFAULT_REGION": "us-east-1",
}


def _tree(pid: int) -> list[int]:
    pids = [pid]
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as f:
                for child in f.read().split():
                    pids += _tree(int(child))
    except OSError:
        pass
    return pids


def _rss_bytes(pids: list[int]) -> int:
    total = 0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1]) * 1024
        except OSError:
            pass
    return total


def run_measured(cmd: list[str], env: dict[str, str] | None = None) -> dict[str, float]:
    """Run ``cmd``; its wall time and the peak summed RSS of its process tree (0.5 s samples)."""
    started = time.monotonic()
    proc = subprocess.Popen(cmd, env=env)
    peak = 0
    done = threading.Event()

    def sample() -> None:
        nonlocal peak
        while not done.is_set():
            peak = max(peak, _rss_bytes(_tree(proc.pid)))
            done.wait(0.5)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    rc = proc.wait()
    done.set()
    sampler.join()
    if rc != 0:
        sys.exit(f"error: {' '.join(cmd)} exited with {rc}")
    return {"wall_s": time.monotonic() - started, "peak_rss_bytes": float(peak)}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class MotoServer:
    """moto's S3 server in a child process on loopback, objects spilled to ``spill`` on disk."""

    def __init__(self, spill: Path) -> None:
        spill.mkdir(parents=True, exist_ok=True)
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = {**os.environ, **S3_ENV, "TMPDIR": str(spill)}
        env["MOTO_S3_DEFAULT_KEY_BUFFER_SIZE"] = str(64 << 10)  # keep objects out of memory
        cmd = [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(self.port)]
        self.proc = subprocess.Popen(cmd, env=env, stderr=subprocess.DEVNULL)
        for _ in range(300):
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=1).close()
                break
            except OSError:
                time.sleep(0.1)
        import boto3

        boto3.client("s3", endpoint_url=self.url, **_boto_credentials()).create_bucket(
            Bucket=BUCKET
        )

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(30)


def _boto_credentials() -> dict[str, str]:
    return {
        "aws_access_key_id": S3_ENV["AWS_ACCESS_KEY_ID"],
        "aws_secret_access_key": S3_ENV["AWS_SECRET_ACCESS_KEY"],
        "region_name": S3_ENV["AWS_DEFAULT_REGION"],
    }


def _tree_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def main() -> None:
    record = FiguresFile("bench_release")
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", type=Path, required=True, help="work folder (corpus, copies)")
    ap.add_argument("--corpus", type=Path, default=None, help="corpus folder (default: OUT/corpus)")
    ap.add_argument("--preset", default="v1", help="build preset")
    ap.add_argument("--seed", type=int, default=0, help="build seed")
    ap.add_argument("--split", default="test", help="split downloaded back from S3")
    ap.add_argument("--from-stage", choices=STAGES, default="build", help="first stage to run")
    ap.add_argument("--keep", action="store_true", help="keep the folder copy")
    record.add_argument(ap)
    args = ap.parse_args()
    if args.from_stage == "download":
        ap.error("the S3 copy lives only while the run does: start at publish-s3 or earlier")
    work = args.out.expanduser().resolve()
    work.mkdir(parents=True, exist_ok=True)
    corpus = args.corpus.expanduser().resolve() if args.corpus else work / "corpus"
    folder, down = work / "published", work / "downloaded"
    figures_path = work / "release_figures.json"
    figures: dict[str, Any] = json.loads(figures_path.read_text()) if figures_path.exists() else {}
    figures.setdefault("stages", {})
    datagen = [sys.executable, "-m", "datagen.cli"]
    todo = STAGES[STAGES.index(args.from_stage) :]
    server = None
    try:
        for stage in todo:
            print(f"== {stage}", flush=True)
            env = None
            if stage == "build":
                cmd = [*datagen, "build", "--preset", args.preset, "--seed", str(args.seed)]
                cmd += ["--out", str(corpus), "--quiet"]
            elif stage == "verify":
                cmd = [*datagen, "verify", str(corpus), "--quiet"]
            elif stage == "export":
                cmd = [*datagen, "export", str(corpus), "--quiet"]
            elif stage == "publish-folder":
                shutil.rmtree(folder, ignore_errors=True)
                cmd = [*datagen, "publish", str(corpus), "--to", str(folder), "--files-only"]
                cmd += ["--quiet"]
            else:
                if server is None:
                    server = MotoServer(work / "s3-spill")
                env = {**os.environ, **S3_ENV, "AWS_ENDPOINT_URL": server.url}
                url = f"s3://{BUCKET}/warehouse-stl-{args.preset}"
                if stage == "publish-s3":
                    cmd = [*datagen, "publish", str(corpus), "--to", url, "--files-only"]
                    cmd += ["--quiet"]
                else:
                    shutil.rmtree(down, ignore_errors=True)
                    cmd = [*datagen, "download", url, "--split", args.split, "--to", str(down)]
                    cmd += ["--quiet"]
            result = run_measured(cmd, env)
            manifest = load_manifest(corpus)
            if stage.startswith("publish"):
                counted = manifest.files
            elif stage == "download":
                counted = [f for f in manifest.files if f.split == args.split]
            else:
                counted = [f for f in manifest.files if f.path.endswith(".mcap")]
            result["items"] = len(counted)
            if stage == "export":
                result["bytes"] = sum(
                    f.bytes for f in manifest.files if f.path.endswith(".parquet")
                )
            elif stage == "download":
                result["bytes"] = _tree_bytes(down)
            else:
                result["bytes"] = sum(f.bytes for f in counted)
            figures["stages"][stage] = result
            print(f"   {result}", flush=True)
            if stage == "publish-folder" and not args.keep:
                shutil.rmtree(folder)
    finally:
        if server is not None:
            server.stop()
            shutil.rmtree(work / "s3-spill", ignore_errors=True)
    manifest = load_manifest(corpus)
    per_split: dict[str, dict[str, int]] = {}
    for f in manifest.files:
        if f.path.endswith(".mcap"):
            row = per_split.setdefault(f.split, {"episodes": 0, "bytes": 0})
            row["episodes"] += 1
            row["bytes"] += f.bytes
    figures.update(preset=args.preset, seed=args.seed, splits=per_split)
    # One entry per invocation (a resumed run adds one): which stages, on what, under what load.
    facts = {**record.run_facts(settings_of(args)), "stages": todo}
    figures["runs"] = [*figures.get("runs", []), facts]
    tmp = figures_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(figures, indent=2) + "\n")
    tmp.replace(figures_path)
    print_tables(figures)
    record.write(args.json, figures, settings_of(args))


def print_tables(figures: dict[str, Any]) -> None:
    """Markdown tables of the stages and of the splits."""
    print("\n| stage | wall | items | items/s | bytes | MiB/s | peak memory |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for stage in STAGES:
        r = figures["stages"].get(stage)
        if r is None:
            continue
        wall = r["wall_s"]
        print(
            f"| {stage} | {wall / 60:.1f} min | {r['items']:,} | {r['items'] / wall:.2f} "
            f"| {r['bytes'] / 2**30:.2f} GiB | {r['bytes'] / 2**20 / wall:.1f} "
            f"| {r['peak_rss_bytes'] / 2**30:.2f} GiB |"
        )
    print("\n| split | episodes | bytes | MiB per episode |")
    print("| --- | ---: | ---: | ---: |")
    for split, row in figures["splits"].items():
        mib = row["bytes"] / 2**20
        per_episode = mib / row["episodes"]
        print(f"| {split} | {row['episodes']:,} | {mib / 1024:.2f} GiB | {per_episode:.2f} |")


if __name__ == "__main__":
    main()
