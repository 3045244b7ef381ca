"""The figures' shared look and their files: matplotlib on its Agg backend, the mode colours, atomic PNG writes."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from hybrid.data.files import atomic_write

MODE_COLOURS = ("#dfe8f5", "#fbe3c4", "#f6c9c9")
"""Background shades of KEEP, PREPARE and CHANGE."""
LINE_COLOURS = ("#1f5fa8", "#e08a14", "#c0282d")
"""Line colours of the first three modes (KEEP, PREPARE, CHANGE); further modes take matplotlib's cycle."""


def save_figure(fig, path) -> Path:
    """Save ``fig`` to ``path`` atomically (temporary file in the same folder, then rename) and close it."""
    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=130, bbox_inches="tight"))
    finally:
        plt.close(fig)
