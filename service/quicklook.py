"""PNG quick-looks of T1/T2/M0 maps with colour bars in seconds (matplotlib, headless)."""
from __future__ import annotations

import numpy as np

from service import atomic


def write_quicklook(path, maps: dict, title: str = "") -> None:
    """Write T1 [s], T2 [s] and |M0| side by side, atomically (temporary name, then rename)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot

    figure, axes = pyplot.subplots(1, 3, figsize=(11, 3.4))
    panels = [("T1 [s]", maps["T1"], (0, 2.0)), ("T2 [s]", maps["T2"], (0, 0.3)),
              ("|M0| [a.u.]", np.abs(maps["M0"]), (0, None))]
    for axis, (label, image, (low, high)) in zip(axes, panels):
        shown = axis.imshow(image, cmap="viridis", vmin=low, vmax=high, origin="upper")
        axis.set_title(label)
        axis.set_axis_off()
        figure.colorbar(shown, ax=axis, fraction=0.046)
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    try:
        with atomic.replacing(path, keep_suffix=True) as temporary:
            figure.savefig(temporary, dpi=100, format="png")
    finally:
        pyplot.close(figure)
