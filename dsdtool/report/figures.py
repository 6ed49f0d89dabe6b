"""Figure plumbing shared by the plots: an Agg canvas per figure and deterministic PNGs."""

from __future__ import annotations

from pathlib import Path


def new_figure(width_in: float, height_in: float, dpi: int, *, layout: str | None = "constrained"):
    """A matplotlib Figure on its own Agg canvas (no pyplot, no global backend state).

    ``layout=None``: the caller places every axes itself (fig.add_axes), e.g. a grid of images
    whose sizes are known, where the constrained layout's search costs most of the drawing."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=dpi, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def save_png(fig, path: Path) -> Path:
    """Write ``fig`` as PNG without Software/date metadata, so the same input gives the same bytes."""
    fig.savefig(path, format="png", metadata={"Software": None})
    return path


def colour(i: int):
    """The i-th colour of the tab10 cycle."""
    from matplotlib import colormaps

    return colormaps["tab10"](i % 10)
