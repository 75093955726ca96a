"""Progress bars (tqdm) for long loops: shown on a terminal, silent in logs and CI unless asked for."""

from __future__ import annotations

import sys
from typing import Any, TextIO

from tqdm.auto import tqdm

__all__ = ["progress_enabled", "progress_bar"]


def progress_enabled(progress: bool | str | None, stream: TextIO | None = None) -> bool:
    """Whether a progress bar is shown.

    Parameters
    ----------
    progress : bool, "auto" or None
        ``True``: always; ``False`` or ``None``: never; ``"auto"``: when ``stream`` is a terminal (so a run in a
        terminal shows a live bar and a log file, a pipe or a CI job gets no bar noise).
    stream : file, optional
        Where the bar is drawn; default ``sys.stderr``.

    Returns
    -------
    bool
    """
    if progress is None or progress is False:
        return False
    if progress is True:
        return True
    if progress != "auto":
        raise ValueError(f"progress must be True, False, None or 'auto'; got {progress!r}")
    stream = sys.stderr if stream is None else stream
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(isatty()) if isatty is not None else False
    except ValueError:  # closed stream
        return False


def progress_bar(total: int, progress: bool | str | None = "auto", *, desc: str | None = None,
                 unit: str = "step", stream: TextIO | None = None) -> Any:
    """A tqdm bar over ``total`` iterations, or a disabled one (every method a no-op) when
    :func:`progress_enabled` says no.

    Parameters
    ----------
    total : int
        Expected number of iterations.
    progress : bool, "auto" or None
        See :func:`progress_enabled`.
    desc : str, optional
        Label in front of the bar.
    unit : str
        Name of one iteration.
    stream : file, optional
        Where the bar is drawn; default ``sys.stderr``.

    Returns
    -------
    tqdm.tqdm
        Use ``bar.update()``, ``bar.set_postfix_str(...)``, ``bar.write(...)`` and ``bar.close()``.
    """
    stream = sys.stderr if stream is None else stream
    enabled = progress_enabled(progress, stream)
    return tqdm(total=total, desc=desc, unit=unit, file=stream, disable=not enabled, dynamic_ncols=True,
                leave=True, mininterval=0.2)
