"""A figure outside pyplot, and its file in the format of the file's suffix.

Every figure of the project (:mod:`eamp.experiments.plots`, :mod:`eamp.experiments.bars`,
Experiment 1's) is a :class:`matplotlib.figure.Figure` on its own Agg canvas: the process's
backend and pyplot's figure list are left as they were (a notebook keeps its own), and a
figure is freed with its last reference, also when drawing it raised.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from matplotlib.figure import Figure


@contextmanager
def figure(width_in: float, height_in: float, layout: str | None = None) -> Iterator[Figure]:
    """A figure outside pyplot (no backend switch, nothing to close), cleared on the way out
    so that a traceback holding it keeps no drawing alive."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), layout=layout)
    FigureCanvasAgg(fig)
    try:
        yield fig
    finally:
        fig.clear()


def save_figure(fig: Figure, path: Path, dpi: int = 200) -> Path:
    """Write ``fig`` in the format of ``path``'s suffix, cropped to what is drawn."""
    fmt = Path(path).suffix.lstrip(".").lower()
    known = fig.canvas.get_supported_filetypes()
    if fmt not in known:
        raise ValueError(f"{path}: no figure format {fmt!r}; known: {', '.join(sorted(known))}")
    fig.savefig(path, format=fmt, dpi=dpi, bbox_inches="tight", pad_inches=0.03)
    return Path(path)


def why_not_drawn(exc: BaseException) -> str:
    """A figure's failure in one line: the figures come after the results are on disk, so
    a caller reports this as a warning rather than lose the results' report to it."""
    first = (str(exc).splitlines() or [""])[0]
    return f"{type(exc).__name__}: {first}" if first else type(exc).__name__
