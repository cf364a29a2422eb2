"""PNG quick-looks of T1/T2/M0 maps with colour bars in seconds (matplotlib, headless).

One row per slice (columns T1 [s], T2 [s], |M0|; a 2D map is one row). T1 and T2 are drawn
only where |M0| marks signal, |M0| > :data:`SIGNAL_FRACTION` × its 99th percentile in that
slice: a regularised reconstruction fills the signal-free background with smooth, plausible
T1/T2 values that would otherwise look like tissue. Elsewhere they are NaN, which matplotlib
leaves transparent (the figure's white shows through).
"""
from __future__ import annotations

import numpy as np

from blochmap.service.io import files

SIGNAL_FRACTION = 0.1
"""T1/T2 pixels are drawn where |M0| exceeds this fraction of its per-slice 99th percentile [1]."""
LIMITS = {"T1": (0.0, 2.0), "T2": (0.0, 0.3)}
"""Colour ranges of the T1 and T2 panels [s]."""
ROW_HEIGHT = 3.4
"""Height of one slice's row [inch]."""
MAX_FIGURE_HEIGHT = 60.0
"""Rows shrink so that many slices stay within this height [inch]."""


def _stack(image) -> np.ndarray:
    """(ny, nx) or (n_slices, ny, nx) as (n_slices, ny, nx)."""
    array = np.asarray(image)
    return array[None] if array.ndim == 2 else array


def signal_mask(m0: np.ndarray) -> np.ndarray:
    """Pixels with signal: |M0| > SIGNAL_FRACTION × the 99th percentile of |M0| of their slice;
    (ny, nx) or (n_slices, ny, nx) as `m0` (a slice without signal has no pixel)."""
    magnitude = np.nan_to_num(np.abs(np.asarray(m0)))
    level = np.percentile(_stack(magnitude), 99, axis=(1, 2))[:, None, None]
    return ((_stack(magnitude) > SIGNAL_FRACTION * level) & (level > 0)).reshape(magnitude.shape)


def shown_slices(maps: dict) -> list[dict[str, np.ndarray]]:
    """Per slice the images drawn: ``T1``, ``T2`` [s] (float, NaN outside :func:`signal_mask`)
    and ``M0`` (|M0|), each (ny, nx)."""
    magnitude = _stack(np.abs(np.asarray(maps["M0"]))).astype(float)
    mask = signal_mask(magnitude)
    not_estimated = np.full(np.shape(maps["T1"]), np.nan)  # no /T2: T2 fixed (IR-FLASH)
    t1, t2 = (_stack(np.real(maps.get(name, not_estimated))).astype(float) for name in ("T1", "T2"))
    return [{"T1": np.where(mask[k], t1[k], np.nan), "T2": np.where(mask[k], t2[k], np.nan),
             "M0": magnitude[k]} for k in range(magnitude.shape[0])]


def quicklook_figure(maps: dict, title: str = "", pixel_aspect: float = 1.0):
    """The matplotlib figure of :func:`write_quicklook` (close it with ``pyplot.close``);
    ``pixel_aspect``: a pixel's height over its width (fov_y/ny over fov_x/nx), so that round
    tubes look round on a grid of non-square pixels."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot

    rows = shown_slices(maps)
    m0_high = max(float(np.max(np.nan_to_num(row["M0"]))) for row in rows) or None
    height = min(ROW_HEIGHT, MAX_FIGURE_HEIGHT / len(rows))
    figure, axes = pyplot.subplots(len(rows), 3, figsize=(11, height * len(rows) + 0.4 * bool(title)),
                                   squeeze=False)
    for k, (row, row_axes) in enumerate(zip(rows, axes)):
        t2_label = "T2 [s]" if "T2" in maps else "T2: not estimated"
        panels = [("T1 [s]", row["T1"], LIMITS["T1"]), (t2_label, row["T2"], LIMITS["T2"]),
                  ("|M0| [a.u.]", row["M0"], (0, m0_high))]
        for axis, (label, image, (low, high)) in zip(row_axes, panels):
            shown = axis.imshow(image, cmap="viridis", vmin=low, vmax=high, origin="upper",
                                aspect=pixel_aspect)
            axis.set_title(label if len(rows) == 1 else f"slice {k}: {label}")
            axis.set_axis_off()
            figure.colorbar(shown, ax=axis, fraction=0.046)
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    return figure


def write_quicklook(path, maps: dict, title: str = "", pixel_aspect: float = 1.0) -> None:
    """Write T1 [s], T2 [s] and |M0| side by side, one row per slice, atomically (temporary
    name, then rename); ``pixel_aspect`` as in :func:`quicklook_figure`."""
    figure = quicklook_figure(maps, title, pixel_aspect)
    from matplotlib import pyplot

    try:
        with files.atomic_output(path, keep_suffix=True) as temporary:
            figure.savefig(temporary, dpi=100, format="png")
    finally:
        pyplot.close(figure)
