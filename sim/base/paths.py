"""Where results go: ``$DRIVEFED_RESULTS`` or ``results/`` (every command reads and writes there)."""
from __future__ import annotations

import os
from pathlib import Path


def results_dir() -> Path:
    """``$DRIVEFED_RESULTS`` or ``results/`` (relative to the working directory).

    An empty ``DRIVEFED_RESULTS=`` counts as unset (as the XDG base-directory variables
    do): ``results/``, never the working directory itself.
    """
    return Path(os.environ.get("DRIVEFED_RESULTS") or "results")
