"""The folder lock: one writer at a time, never through a link, readers beside readers."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from schemas.locks import LOCK_NAME, FolderInUseError, LockError, folder_lock
from tests.helpers.lock_holder import held


def _take(root: Path, what: str, *, shared: bool = False) -> None:
    with folder_lock(root, what, shared=shared):
        pass


def test_a_second_writer_is_refused_with_the_holders_pid(tmp_path: Path) -> None:
    with held(tmp_path) as pid:
        with pytest.raises(FolderInUseError, match=rf"in use by PID {pid} \(datagen export\)"):
            _take(tmp_path, "datagen build")
        with pytest.raises(FolderInUseError, match="cannot read it"):
            _take(tmp_path, "datagen verify", shared=True)
    with folder_lock(tmp_path, "datagen build"):  # released when the holder ends
        assert (tmp_path / LOCK_NAME).read_text().startswith(f"{os.getpid()} datagen build")


def test_readers_share_a_folder_and_keep_writers_out(tmp_path: Path) -> None:
    (tmp_path / LOCK_NAME).touch()
    with held(tmp_path, "datagen verify", shared=True):
        with folder_lock(tmp_path, "datagen verify", shared=True):
            pass
        with pytest.raises(FolderInUseError):
            _take(tmp_path, "datagen build")


def test_a_symlinked_lock_file_is_refused_and_its_target_left_alone(tmp_path: Path) -> None:
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me\n")
    corpus = tmp_path / "c"
    corpus.mkdir()
    (corpus / LOCK_NAME).symlink_to("../victim.txt")
    with pytest.raises(LockError, match="symbolic link"):
        _take(corpus, "datagen build")
    assert victim.read_text() == "keep me\n"


def test_a_lock_file_that_is_a_fifo_is_refused(tmp_path: Path) -> None:
    os.mkfifo(tmp_path / LOCK_NAME)
    with pytest.raises(LockError, match="not a regular file"):
        _take(tmp_path, "datagen build")


def test_the_same_process_takes_a_held_folder_again(tmp_path: Path) -> None:
    with folder_lock(tmp_path, "bench release"):
        with folder_lock(tmp_path, "datagen export"):
            pass
        with folder_lock(tmp_path, "datagen verify", shared=True):
            pass


def test_a_reader_of_a_folder_never_written_takes_no_lock(tmp_path: Path) -> None:
    with folder_lock(tmp_path, "datagen verify", shared=True):
        pass
    assert not (tmp_path / LOCK_NAME).exists()
