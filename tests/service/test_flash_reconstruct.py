"""End-to-end IR-FLASH reconstruction (issue #13) on data made another way than the model:
exact matrix-exponential tube signals (service/phantom.py ``exact_signals``, no CVODE) and
analytic k-space of discs with analytic coils; T1 and M0 estimated, T2 fixed and not written."""
import time

import numpy as np
import pytest

from blochmap.service.config import ReconConfig
from blochmap.service.phantom import PhantomSpec, SequenceSpec, exact_signals, make_phantom
from blochmap.service.reconstruct import reconstruct


@pytest.mark.slow
def test_ir_flash_single_shot_meets_the_t1_target():
    """24×24, 4 coils, 1 % noise, radial single shot, TR 3 ms, TE 1.5 ms, 6°, 0.6 ms sinc of
    bwtp 2, TI 0, 600 TRs, defaults: per-tube median T1 error on interior pixels ≤ 2 %
    (measured 1.2 %; the 32×32, 1000-TR target protocol: 0.34 %, docs/reconstruction.md)."""
    sequence = SequenceSpec.for_type("IR-FLASH", repetitions=600)
    spec = PhantomSpec(image_size=24, trajectory="radial-single-shot", sequence=sequence)
    raw, truth = make_phantom(spec, np.random.default_rng(0), exact_signals(sequence))
    messages = []
    start = time.perf_counter()
    result = reconstruct(raw, ReconConfig(), log=messages.append)
    assert time.perf_counter() - start < 120
    assert "T2" not in result.maps and set(result.maps) == {"T1", "M0", "coils"}
    assert any("IR-FLASH: T2 fixed at 0.1 s (spoiled gradient echo does not encode T2); "
               "estimating T1, M0" in message for message in messages)
    errors = []
    for tube in range(1, 10):
        inside = (truth["label"] == tube) & (truth["interior"] > 0)
        errors.append(np.median(result.maps["T1"][inside]) / truth["T1"][inside][0] - 1)
    assert np.abs(errors).max() <= 0.02, errors
    assert result.converged and result.reports[-1].residual < 0.2 * result.reports[0].residual
