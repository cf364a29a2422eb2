"""The pixel-wise initial maps of ``init = "pixelwise"``: gridded frames, coil combination and
the analytic IR-bSSFP three-parameter fit (service/fitting.py)."""
from __future__ import annotations

import numpy as np

from blochmap.service import fitting
from blochmap.service.config import ReconConfig
from blochmap.service.frames import frame_images, sequence_of

#: Range [s] the pixel-wise initial T1 and T2 are clipped to; failed fits fall back to defaults.
INITIAL_T1_RANGE = (0.05, 5.0)
INITIAL_T2_RANGE = (0.005, 2.0)


def pixelwise_initial(raw, config: ReconConfig, support: np.ndarray) -> tuple:
    """Quick T1, T2 maps [s] from gridded frames and the analytic IR-bSSFP three-parameter fit
    (Schmitt et al. 2004; service/fitting.py), clipped to plausible ranges.

    The analytic model needs a constant flip angle: for variable flip-angle data (per-TR angles
    that differ) it returns the default initial maps, ``config.t1_init`` and ``config.t2_init``
    everywhere, as ``init = "default"`` would."""
    if raw.protocol.variable_flip_angles:
        return np.full(support.shape, config.t1_init), np.full(support.shape, config.t2_init)
    images, frame_of_tr = frame_images(raw, config.spokes_per_frame)
    signal, _, _ = fitting.combine_coils(images)
    times = sequence_of(raw).readout_times()
    result = fitting.fit_ir_bssfp(signal[:, support].T, times, fitting.frame_average(frame_of_tr))
    relaxation = fitting.ir_bssfp_relaxation(result, fitting.constant_flip_angle(raw))
    maps = []
    for name, default, (low, high) in (("T1", config.t1_init, INITIAL_T1_RANGE),
                                       ("T2", config.t2_init, INITIAL_T2_RANGE)):
        values = np.asarray(relaxation[name], float)
        image = np.full(support.shape, default)
        image[support] = np.where(np.isfinite(values), np.clip(values, low, high), default)
        maps.append(image)
    return tuple(maps)
