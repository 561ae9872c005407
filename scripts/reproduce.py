#!/usr/bin/env python3
"""Reproduce the paper's tables: build a corpus, train S-MSP and the baseline, evaluate.

    python scripts/reproduce.py --profile cpu            # this machine's scale (CPU)
    python scripts/reproduce.py --profile gpu-short      # one H100, 16 cores, < 10 minutes
    python scripts/reproduce.py --profile gpu-short --smoke   # the same steps at smoke size
    python scripts/reproduce.py --profile paper --device cuda   # the published configuration

Writes under ``results/<profile>/``: the corpus, one run folder per trained model, one eval
folder per model and per reference predictor (expert, stand-still, retrieval of the nearest
training expert), ``table1.md`` (the paper's Table I over ``schemas.splits.EVAL_SPLITS``, a
row per method and criterion: strict and the authors'), ``table2.md`` (the γ / k / resolution
ablations of Table II and the design ablations of the tiny preset, All on val and test, both
criteria), ``comparison.png`` and ``learning_curves.png`` (free-running validation success
against optimiser steps; the ladder's rows also include S-MSP reading the retrieved expert
path, ``model.retrieval_residual``, and S-MSP given the map as tokens, ``--encoder geometry``).
Every step resumes: re-running skips a built corpus, continues a training run from its last
checkpoint and reuses finished evaluations (re-running those written in an older results
format).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from datagen.build import tiny_build_args
from schemas.cli import HelpFormatter


@dataclass(frozen=True)
class Profile:
    """What a reproduction run builds and trains."""

    corpus: list[str]  # extra `datagen build` arguments
    model_config: str  # `smsp train --config`
    epochs: int  # epochs of the main runs (when steps is None)
    batch_size: int  # episodes per step
    ablation_epochs: int  # epochs of each ablation run (0: no ablations)
    gammas: tuple[float, ...] = (0.0, 0.2, 1.0)  # Table IIa
    ks: tuple[float, ...] = (10.0, 300.0, 10000.0)  # Table IIb
    image_sizes: tuple[str, ...] = ()  # Table IIc (HxW); the first is the default
    steps: int | None = None  # length of the main runs in optimiser steps (None: epochs)
    ablation_steps: int | None = None  # length of each ablation run (None: ablation_epochs)
    eval_limit: int | None = None  # first N episodes per split
    extra_train: list[str] = field(default_factory=list)
    device: str = "cpu"  # default --device
    jobs: int = 1  # default --jobs
    workers: int | None = None  # default --workers (None: every core)

    def smoke(self) -> Profile:
        """This profile at smoke size: the smoke corpus and 2 steps per run, everything else
        (ladder, jobs, extra arguments) as it is, for a quick end-to-end check on a CPU."""
        small = PROFILES["smoke"]
        return dataclasses.replace(
            self,
            corpus=small.corpus,
            batch_size=small.batch_size,
            steps=small.steps,
            ablation_steps=small.ablation_steps,
            ablation_epochs=min(self.ablation_epochs, small.ablation_epochs),
            extra_train=[],  # no loader workers on the smoke corpus
            device="cpu",
            workers=None,
        )


PROFILES: dict[str, Profile] = {
    "smoke": Profile(
        corpus=["--episodes", "5", *tiny_build_args(episodes_per_layout=5)],
        model_config="tiny",
        epochs=1,
        batch_size=2,
        ablation_epochs=1,
        gammas=(0.0, 0.2),
        ks=(10.0, 300.0),
        image_sizes=("64x96", "96x144"),
        steps=2,
        ablation_steps=2,
    ),
    "cpu": Profile(
        corpus=["--preset", "cpu"],
        model_config="tiny",
        epochs=12,
        batch_size=16,
        ablation_epochs=4,
        image_sizes=("96x144", "64x96"),
        # About 27 min per model alone on 2 idle CPU cores (the 0.4.0 tiny image models train
        # ~40 samples/s there after the first epoch: results/benchmarks/
        # bench_models_training.json); the three 0.3.0 models took 1 h 49 min with --jobs 3:
        # 4,000 steps of 16 are 64k samples, 32 passes over the 2,000 episodes.
        steps=4000,
        ablation_steps=2000,
    ),
    # One H100 with 16 cores, one command of at most 10 minutes: the cpu corpus built by 16
    # workers (~1 min), the four rungs trained side by side (--jobs 4) at batch 64 with four
    # loader workers each, every rung evaluated with TSP; no ablations.
    "gpu-short": Profile(
        corpus=["--preset", "cpu"],
        model_config="tiny",
        epochs=12,
        batch_size=64,
        ablation_epochs=0,
        steps=1500,
        extra_train=["--num-workers", "3"],
        device="cuda",
        jobs=4,
        workers=16,
    ),
    "paper": Profile(
        corpus=["--preset", "v1"],
        model_config="paper",
        epochs=24,
        batch_size=12,
        ablation_epochs=24,
        gammas=(0.0, 0.1, 0.2, 0.5, 0.8, 1.0),
        ks=(1.0, 5.0, 10.0, 100.0, 1000.0, 10000.0),
        image_sizes=("480x720", "320x480", "640x960"),
    ),
}


#: Table IId: the tiny preset's design choices, each switched off alone (the first row is the
#: default run the other groups share).
DESIGN_ROWS: list[tuple[str, list[str]]] = [
    ("default: zones bound, tree positions, K = 6, parallel", []),
    ("zones not bound (Eq. 7's tokens alone)", ["--set", "model.bind_zones=false"]),
    (
        "no tree positions, windows as fractions only",
        ["--set", "model.tree_positions=false", "--set", "model.window_steps=false"],
    ),
    ("K = 1 candidate", ["--set", "model.candidates=1"]),
    (
        "barrier averaged over the steps (the paper's)",
        ["--set", "loss.obs_reduce=mean", "--set", "loss.w_obs=1"],
    ),
    (
        "autoregressive, scheduled sampling (K = 1)",
        [
            "--decoding",
            "autoregressive",
            "--set",
            "model.head=bounded",
            "--set",
            "model.candidates=1",
        ],
    ),
]


def say(line: str) -> None:
    """Print one whole line (steps running side by side do not interleave their lines)."""
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


class StepFailed(RuntimeError):
    """A step of the reproduction exited non-zero."""


def run(cmd: list[str], log: Path, threads: int | None = None) -> None:
    """Run one step, tee its output to ``log``, raise :class:`StepFailed` if it fails.

    Args:
        cmd: the command line.
        log: file the step's output is appended to.
        threads: CPU threads the step may use (``OMP_NUM_THREADS``); None: torch's default.
    """
    say(f"$ {' '.join(cmd)}")
    log.parent.mkdir(parents=True, exist_ok=True)
    env = None
    if threads is not None:
        env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    start = time.perf_counter()
    with open(log, "a", encoding="utf-8") as fh:
        fh.write(f"$ {' '.join(cmd)}\n")
        fh.flush()
        proc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, check=False, env=env)
    say(f"  -> exit {proc.returncode} in {time.perf_counter() - start:.0f} s (log {log})")
    if proc.returncode != 0:
        raise StepFailed(f"step failed: {' '.join(cmd)} (see {log})")


def tool(name: str) -> str:
    """The console script next to this interpreter (the project's venv)."""
    local = Path(sys.executable).with_name(name)
    return str(local) if local.exists() else (shutil.which(name) or name)


def train(
    profile: Profile,
    corpus: Path,
    out: Path,
    model: str,
    device: str,
    log: Path,
    epochs: int,
    steps: int | None,
    extra: list[str],
    threads: int | None = None,
) -> Path:
    ckpt = out / "checkpoints" / "last.pt"
    done = out / "DONE"
    if not done.exists():
        cmd = [
            tool("smsp"),
            "train",
            str(corpus),
            "--model",
            model,
            "--config",
            profile.model_config,
            "--out",
            str(out),
            "--epochs",
            str(epochs),
            "--batch-size",
            str(profile.batch_size),
            "--device",
            device,
            "--quiet",
            *extra,
            *profile.extra_train,
        ]
        if steps is not None:
            cmd += ["--max-steps", str(steps)]
        if ckpt.exists():
            cmd.append("--resume")
        run(cmd, log, threads)
        done.write_text("ok\n")
    best = out / "checkpoints" / "best.pt"
    return best if best.exists() else ckpt


def evaluate(
    profile: Profile,
    corpus: Path,
    out: Path,
    log: Path,
    predictor: str,
    checkpoint: Path | None,
    splits: str,
    device: str,
    tsp: bool,
    threads: int | None = None,
) -> dict:
    """``smsp eval`` of one predictor into ``out``, reused when it is there already for the
    same splits in the current results format and newer than the corpus and the checkpoint."""
    from models.evaluate import EvalError
    from models.report import load_results

    results = out / "results.json"
    try:
        done = load_results(results)
        # Reused for the same splits, unless the corpus was (re)built or the checkpoint changed
        # since (a resumed run): results committed with an older corpus are not reused.
        inputs = [corpus / "manifest.json"] + ([checkpoint] if checkpoint is not None else [])
        stale = any(results.stat().st_mtime < p.stat().st_mtime for p in inputs)
        same = done["splits"] == splits.split(",") and bool(done.get("tsp")) == tsp
        if same and not stale:
            return done
    except EvalError:  # not there yet, or written in an older format: (re)run it
        pass
    cmd = [
        tool("smsp"),
        "eval",
        str(corpus),
        "--predictor",
        predictor,
        "--split",
        splits,
        "--out",
        str(out),
        "--device",
        device,
        "--quiet",
    ]
    if checkpoint is not None:
        cmd += ["--checkpoint", str(checkpoint)]
    if tsp:
        cmd.append("--tsp")
    if profile.eval_limit is not None:
        cmd += ["--limit", str(profile.eval_limit)]
    run(cmd, log, threads)
    return load_results(results)


def ablation_table(title: str, rows: list[tuple[str, dict]]) -> list[str]:
    """One Table II block: All success on val and test (strict and with the authors' criteria),
    and STL met and collision-free on test."""
    lines = [
        f"**{title}**",
        "",
        "| setting | Val Acc. | Test Acc. | Val Acc. (authors') | Test Acc. (authors') "
        "| Test STL met | Test collision-free |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, data in rows:
        cells = [
            _pct(data[criterion].get(split, {}).get("all"))
            for criterion in ("success", "success_authors")
            for split in ("val", "test")
        ]
        cells += [
            _pct(data[key].get("test", {}).get("all")) for key in ("stl_ok", "collision_free")
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{v:.2f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=HelpFormatter
    )
    parser.add_argument(
        "--profile", choices=sorted(PROFILES), default="cpu", help="corpus and model sizes"
    )
    parser.add_argument("--out", default=None, help="output folder (default: results/<profile>)")
    parser.add_argument(
        "--device", default=None, help="training/eval device: cpu or cuda (default: the profile's)"
    )
    parser.add_argument(
        "--workers", type=int, default=None, help="corpus build workers (default: the profile's)"
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="models trained side by side, each on cores/jobs threads (default: the profile's)",
    )
    parser.add_argument(
        "--ablations",
        choices=("all", "design", "none"),
        default="all",
        help="Table II: every group, only d) (the formula reading, decoding and candidates "
        "of the geometry model), or none",
    )
    parser.add_argument(
        "--no-ablations",
        dest="ablations",
        action="store_const",
        const="none",
        help="skip Table II (the same as --ablations none)",
    )
    parser.add_argument(
        "--smoke",
        action="store_true",
        help="the profile at smoke size on the CPU (a 35-episode corpus, 2 steps per run)",
    )
    args = parser.parse_args(argv)
    profile = PROFILES[args.profile]
    if args.smoke:
        profile = profile.smoke()
    args.device = args.device or profile.device
    args.jobs = args.jobs or profile.jobs
    args.workers = args.workers or profile.workers or os.cpu_count() or 1
    if args.jobs < 1:
        parser.error("--jobs must be at least 1")
    out = Path(args.out or f"results/{args.profile}")
    corpus, logs = out / "corpus", out / "logs"
    started = time.perf_counter()

    run(
        [
            tool("datagen"),
            "build",
            "--out",
            str(corpus),
            "--workers",
            str(args.workers),
            "--quiet",
            *profile.corpus,
        ],
        logs / "build.log",
    )
    run([tool("datagen"), "verify", str(corpus), "--quiet"], logs / "verify.log")

    from schemas.splits import EVAL_SPLITS

    eval_splits = ",".join(EVAL_SPLITS)
    evals = []
    for predictor in ("expert", "stand-still", "retrieval"):
        evals.append(
            evaluate(
                profile,
                corpus,
                out / "eval" / predictor,
                logs / "eval.log",
                predictor,
                None,
                eval_splits,
                args.device,
                # The floor with the safety filter too, so each "+ TSP" row has its like.
                tsp=predictor == "retrieval",
            )
        )
    # The learning ladder: the image models, then S-MSP given the map as tokens (privileged:
    # the upper bound of the planning head alone). With --jobs N they train side by side, each
    # on its share of the cores; each is evaluated as soon as it has trained.
    ladder = (
        ("baseline", "baseline", []),
        ("smsp", "smsp", []),
        ("smsp", "smsp-residual", ["--set", "model.retrieval_residual=true"]),
        ("smsp", "smsp-geometry", ["--encoder", "geometry"]),
    )
    names = {
        "smsp": "S-MSP",
        "baseline": "Baseline (no-MoE)",
        "smsp-residual": "S-MSP, retrieval residual",
        "smsp-geometry": "S-MSP, geometry tokens (privileged)",
    }
    threads = None if args.jobs == 1 else max(1, (os.cpu_count() or 1) // args.jobs)

    def train_and_evaluate(
        model: str,
        tag: str,
        extra: list[str],
        epochs: int,
        steps: int | None,
        splits: str,
        tsp: bool,
    ) -> dict:
        """Train run ``tag`` (or finish it) and evaluate its checkpoint."""
        ckpt = train(
            profile,
            corpus,
            out / "runs" / tag,
            model,
            args.device,
            logs / f"train-{tag}.log",
            epochs,
            steps,
            extra,
            threads,
        )
        return evaluate(
            profile,
            corpus,
            out / "eval" / tag,
            logs / f"eval-{tag}.log",
            "model",
            ckpt,
            splits,
            args.device,
            tsp=tsp,
            threads=threads,
        )

    def rung(model: str, tag: str, extra: list[str]) -> dict:
        data = train_and_evaluate(
            model, tag, extra, profile.epochs, profile.steps, eval_splits, tsp=True
        )
        data["predictor"] = names[tag]
        return data

    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        evals += list(pool.map(lambda r: rung(*r), ladder))

    from models.report import markdown_table, plot_comparison  # the project's own tables

    table1 = markdown_table(evals)
    (out / "table1.md").write_text(table1)
    plot_comparison(
        [
            str(out / "eval" / m)
            for m in ("retrieval", "baseline", "smsp", "smsp-residual", "smsp-geometry")
        ],
        out / "comparison.png",
    )
    print(table1)
    from models.curves import plot_learning_curves

    plot_learning_curves(
        {
            "S-MSP": out / "runs" / "smsp",
            "baseline": out / "runs" / "baseline",
            "S-MSP, retrieval residual": out / "runs" / "smsp-residual",
            "S-MSP, geometry": out / "runs" / "smsp-geometry",
        },
        out / "learning_curves.png",
    )

    if args.ablations != "none" and profile.ablation_epochs > 0:
        lines = [
            "Ablations of S-MSP (success rate on all of val and test, %, strict and with the "
            "authors' criteria), "
            + (
                f"{profile.ablation_steps} steps each."
                if profile.ablation_steps
                else f"{profile.ablation_epochs} epochs each."
            ),
            "",
        ]
        # The design rows train the geometry model: the choices they switch off act on how the
        # formula is read against the map, which the image models at this scale do not yet
        # locate (their rows would all read 0).
        design = [(name, ["--encoder", "geometry", *extra]) for name, extra in DESIGN_ROWS]
        groups = [
            ("a) margin γ", [(f"γ = {g}", ["--gamma", str(g)]) for g in profile.gammas]),
            ("b) sharpness k", [(f"k = {k:g}", ["--stl-k", str(k)]) for k in profile.ks]),
            ("c) image resolution", [(f"{s}", ["--image-size", s]) for s in profile.image_sizes]),
            ("d) reading the formula, decoding, candidates (the map as tokens)", design),
        ]
        if args.ablations == "design":
            groups = groups[-1:]

        def ablation_tag(extra: list[str]) -> str:
            # The default setting of each factor is the same run: train it once.
            if extra in (
                [],
                ["--gamma", "0.2"],
                ["--stl-k", "300.0"],
                ["--image-size", profile.image_sizes[0]],
            ):
                return "ablation-default"
            words = "-".join(extra).replace("--", "").replace("set-", "")
            return "ablation-" + words.replace("model.", "").replace("=", "-").replace(".", "p")

        def ablation(tag: str, extra: list[str]) -> dict:
            return train_and_evaluate(
                "smsp",
                tag,
                extra,
                profile.ablation_epochs,
                profile.ablation_steps,
                "val,test",
                tsp=False,
            )

        runs = {ablation_tag(extra): extra for _, settings in groups for _, extra in settings}
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            done = dict(zip(runs, pool.map(lambda kv: ablation(*kv), runs.items()), strict=True))
        for title, settings in groups:
            rows = [(name, done[ablation_tag(extra)]) for name, extra in settings]
            lines += ablation_table(title, rows)
        (out / "table2.md").write_text("\n".join(lines))
        print("\n".join(lines))
    print(
        f"reproduction finished in {(time.perf_counter() - started) / 60:.1f} min; tables in {out}"
    )
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except StepFailed as exc:
        sys.exit(str(exc))
