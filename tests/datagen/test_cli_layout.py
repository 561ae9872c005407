"""The ``datagen layout`` verb."""

from __future__ import annotations

import subprocess
import sys

import cv2

from datagen.cli import main


def test_layout_writes_preview(tmp_path, capsys) -> None:
    out = tmp_path / "preview.png"
    assert main(["layout", "--family", "ood2", "--seed", "3", "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] >= 480 and img.shape[1] > 720
    assert "ood2-000003" in capsys.readouterr().out
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_unknown_family_is_one_line_error(tmp_path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "datagen.cli",
            "layout",
            "--family",
            "ood7",
            "--seed",
            "1",
            "--out",
            str(tmp_path / "x.png"),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert lines[0].startswith("usage: datagen layout")  # an argument error: usage, then one line
    errors = [ln for ln in lines if ln.startswith("datagen layout: error:")]
    assert len(errors) == 1 and "ood7" in errors[0] and lines[-1] == errors[0]
    assert "Traceback" not in proc.stderr


def test_unwritable_path_is_one_line_error(tmp_path, capsys) -> None:
    rc = main(
        [
            "layout",
            "--family",
            "id",
            "--seed",
            "1",
            "--out",
            str(tmp_path / "no" / "such" / "dir" / "x.png"),
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not exist" in err[0]
    assert main(["layout", "--family", "id", "--seed", "-4", "--out", str(tmp_path / "x.png")]) == 2
    assert not (tmp_path / "x.png").exists()
