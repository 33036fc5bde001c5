"""Progress bars: tqdm, switched off for the whole process by :func:`quiet` (a worker of a pool
whose parent draws one bar for all of them, so bars of several processes do not overwrite each other)."""
from __future__ import annotations

from tqdm import tqdm

_quiet = False


def quiet() -> None:
    """No progress bars from this process from now on."""
    global _quiet
    _quiet = True


def progress_bar(*args, disable: bool = False, **kwargs) -> tqdm:
    """``tqdm(*args, **kwargs)``, disabled when asked or after :func:`quiet`."""
    return tqdm(*args, disable=disable or _quiet, **kwargs)
