"""``datagen view``: an episode in Rerun, logged natively (see :mod:`schemas.rerun_logging`)."""

from __future__ import annotations

from pathlib import Path

from schemas.episode import read_episode
from schemas.rerun_logging import log_episode, open_viewer, rerun_module

#: What ``datagen view`` suggests when no viewer can open.
HEADLESS_HINT = (
    "; write a recording with --save FILE.rrd (then `rerun --serve-web FILE.rrd` shows it in "
    "a browser), or draw the episode with `datagen render EPISODE --out ep.png`"
)


def view_episode(
    path: str | Path,
    save: str | Path | None = None,
    spawn: bool = True,
    connect: str | None = None,
) -> Path | None:
    """Open an episode in the Rerun viewer, or save it as an ``.rrd`` recording.

    Args:
        path: The episode file.
        save: Write the recording here instead of showing it.
        spawn: Without ``save``: send the recording to a viewer (``connect``, else a spawned
            one); False logs it nowhere.
        connect: A running viewer or relay (``rerun --serve-web`` prints one) to send the
            recording to, as a port or ``rerun+http://HOST:PORT/relay``.

    Returns:
        The saved recording, or None when it went to a viewer.

    Raises:
        ViewerUnavailableError: Rerun is not installed, or (without ``save``) no viewer can
            open: no display and no ``connect``, or the viewer did not start.
    """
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
        open_viewer(rec, connect=connect, hint=HEADLESS_HINT)
    log_episode(episode, rec)
    return None
