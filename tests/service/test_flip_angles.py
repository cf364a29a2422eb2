"""The --fa-sine flip-angle schedules (service/flip_angles.py)."""
import numpy as np
import pytest

from blochmap.service.errors import InputError
from blochmap.service.flip_angles import DEFAULT_HOLD, fa_sine_angles, sine_flip_angles


def test_sine_schedule_holds_each_angle():
    """HOLD TRs per angle: few distinct pulses (block reuse stays cheap)."""
    angles = sine_flip_angles(45.0, 10.0, 8, 8, hold=2)
    np.testing.assert_allclose(angles, [45, 45, 55, 55, 45, 45, 35, 35], atol=1e-12)
    assert len(set(sine_flip_angles(45.0, 25.0, 300, 600, hold=50))) == 3  # 45, 45 ± 25·sin 60°


def test_option_text_gives_the_schedule_and_its_default_hold():
    angles = fa_sine_angles("10,8", 45.0, 2 * DEFAULT_HOLD)
    assert angles == sine_flip_angles(45.0, 10.0, 8, 2 * DEFAULT_HOLD, DEFAULT_HOLD)
    assert len(set(angles)) == 2


@pytest.mark.parametrize("option, words", [("10", "AMPLITUDE,PERIOD"), ("10,0", "positive number"),
                                           ("10,8,0", "HOLD"), ("50,8,1", "between 0 and 180")])
def test_bad_option_text_is_one_clear_error(option, words):
    with pytest.raises(InputError, match=words):
        fa_sine_angles(option, 145.0 if words.startswith("between") else 45.0, 16)
