"""PNG quick-looks of T1/T2/M0 maps with colour bars in seconds (matplotlib, headless)."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np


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
    target = Path(path)
    handle, temporary = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".png",
                                         dir=target.resolve().parent)
    os.close(handle)
    try:
        figure.savefig(temporary, dpi=100)
        os.replace(temporary, target)
    finally:
        pyplot.close(figure)
        if os.path.exists(temporary):
            os.remove(temporary)
