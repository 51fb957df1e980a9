"""matplotlib behind the Agg backend (files only, no display), imported on first use."""

from __future__ import annotations

from typing import Any


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend; a clear error when matplotlib is missing."""
    try:
        import matplotlib
    except ImportError as error:
        raise RuntimeError(
            "plotting needs matplotlib (pip install matplotlib); the numbers need only NumPy"
        ) from error
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
