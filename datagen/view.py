"""``datagen view``: an episode in Rerun, logged natively (see :mod:`schemas.viz`)."""

from __future__ import annotations

from pathlib import Path

from schemas.episode import read_episode
from schemas.viz import log_episode, rerun_module


def view_episode(
    path: str | Path, save: str | Path | None = None, spawn: bool = True
) -> Path | None:
    """Open an episode in the Rerun viewer, or save it as an ``.rrd`` recording."""
    rr = rerun_module()
    episode = read_episode(path)
    rec = rr.RecordingStream("warehouse_stl", recording_id=episode.episode_id)
    if save is not None:
        out = Path(save)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.tmp")
        rec.save(str(tmp))
        log_episode(episode, rec)
        rec.flush()
        rec.disconnect()
        tmp.replace(out)
        return out
    if spawn:
        rec.spawn()
    log_episode(episode, rec)
    return None
