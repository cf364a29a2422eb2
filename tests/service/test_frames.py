"""Tests of service.frames' single-shot binning: parity split of alternating bSSFP, frame size."""

import numpy as np
import pytest
from scipy import ndimage

from blochmap.service.config import ReconConfig
from blochmap.service.errors import InputError
from blochmap.service.flip_angles import sine_flip_angles
from blochmap.service.frames import (BINNING_TOLERANCE, PARITY_THRESHOLD, binning_bend,
                                     binning_signals, organise_frames, parity_alternation,
                                     sequence_of, single_shot_frames)
from blochmap.service.phantom import SEQUENCE_DEFAULTS, PhantomSpec, SequenceSpec, make_phantom
from blochmap.solver import protocols
from blochmap.solver.parameters import Tissue
from blochmap.solver.pulses import PulseShape
from blochmap.solver.simulate import simulate

PLATEAUS = sine_flip_angles(np.radians(45), np.radians(25), 300, 600, hold=50)


def single_shot(sequence: SequenceSpec):
    spec = PhantomSpec(image_size=16, n_coils=1, trajectory="radial-single-shot", sequence=sequence)
    raw, _ = make_phantom(spec, signal_fn=lambda t1, t2, b1: np.ones((t1.size, sequence.repetitions),
                                                                        complex))
    return raw


def test_a_flip_angle_jump_splits_bssfp_into_two_alternating_states():
    """Without relaxation and with hard pulses, the catalysed state of α1 (±α1/2 about z in the
    alternating frame) meets a jump to α2: the magnetisation then alternates between the tilts
    α2 − α1/2 and α1/2, so the demodulated |signal| alternates between |sin(α2 − α1/2)| and
    sin(α1/2) for ever; the frame mean of both stands for neither."""
    a1, a2, jump = np.radians(30.0), np.radians(70.0), 40
    angles = np.where(np.arange(80) < jump, a1, a2)
    sequence = protocols.ir_bssfp(4e-3, 2e-3, angles, 80, PulseShape("hard", 0.0))
    signal = simulate(sequence, Tissue.from_times([1e6], [1e6], 1.0, 1.0)).signal[0]
    demodulated = np.abs(signal * np.exp(-1j * sequence.receiver_phases()))
    np.testing.assert_allclose(demodulated[:jump], np.sin(a1 / 2), atol=1e-6)
    np.testing.assert_allclose(demodulated[jump::2], abs(np.sin(a2 - a1 / 2)), atol=1e-6)
    np.testing.assert_allclose(demodulated[jump + 1::2], np.sin(a1 / 2), atol=1e-6)
    # frames of 20 TRs: frames 0–1 before the jump do not alternate, frames 2–3 by the two tilts
    first, second = abs(np.sin(a2 - a1 / 2)), np.sin(a1 / 2)
    expected = np.sqrt(2 * (first - second) ** 2 / (2 * second**2 + 2 * ((first + second) / 2) ** 2))
    assert parity_alternation(demodulated[None], 20) == pytest.approx(expected, rel=1e-5)


def test_plateau_trains_bin_even_and_odd_trs_apart():
    """The 45° + 25°·sin plateaus alternate by ~50 %: "auto" splits each frame into its even and
    odd TRs and bins 10 instead of 20 TRs, since frames of 20 straddle the 50-TR plateaus."""
    raw = single_shot(SequenceSpec(repetitions=600, flip_angles=PLATEAUS))
    signal = binning_signals(SequenceSpec(repetitions=600, flip_angles=PLATEAUS).sequence())
    assert parity_alternation(signal, 20) > 0.4
    assert binning_bend(signal, single_shot_frames(600, 20, True)) > 3 * BINNING_TOLERANCE
    assert binning_bend(signal, single_shot_frames(600, 10, True)) <= BINNING_TOLERANCE
    frames = organise_frames(raw, ReconConfig())
    assert frames.data.shape[0] == 120 and frames.spokes == 5
    members = [np.flatnonzero(frames.frame_of_tr == f) for f in range(120)]
    assert all(np.all(np.diff(trs) == 2) and trs[0] // 10 == f // 2 and trs[0] % 2 == f % 2
               for f, trs in enumerate(members))
    assert "alternates by 52.9 %" in frames.binning and "10 instead of 20" in frames.binning
    fixed = organise_frames(raw, ReconConfig(frame_binning="mean"))
    assert fixed.data.shape[0] == 30 and fixed.spokes == 20 and fixed.binning == ""
    parity = organise_frames(raw, ReconConfig(frame_binning="parity"))
    assert parity.data.shape[0] == 60 and parity.spokes == 10


def test_short_plateaus_split_just_above_the_threshold():
    """7-TR plateaus alternate by 6.2 %, just above PARITY_THRESHOLD: split, and since every
    frame of more than 4 TRs straddles a jump, frames of 4 TRs (2 per parity)."""
    sequence = SequenceSpec(repetitions=600, flip_angles=sine_flip_angles(
        np.radians(45), np.radians(25), 300, 600, hold=7))
    alternation = parity_alternation(binning_signals(sequence.sequence()), 20)
    assert PARITY_THRESHOLD < alternation < 1.5 * PARITY_THRESHOLD
    frames = organise_frames(single_shot(sequence), ReconConfig())
    assert frames.spokes == 2 and frames.data.shape[0] == 300
    assert "2 per parity" in frames.binning


@pytest.mark.parametrize("sequence", [
    SequenceSpec(repetitions=600), SequenceSpec(repetitions=1122), SequenceSpec(repetitions=100),
    SequenceSpec(repetitions=100, flip_angle=np.radians(70)),
    SequenceSpec(repetitions=600, flip_angle=np.radians(90)),
    SequenceSpec(repetitions=400, sequence_type="IR-FLASH", **SEQUENCE_DEFAULTS["FLASH"])],
    ids=["ir-bssfp-600", "thesis-1122", "ir-bssfp-100", "70-degrees", "90-degrees", "ir-flash"])
def test_constant_trains_keep_spokes_per_frame(sequence):
    """Whatever their alternation (5–7 % for short or high-angle trains, mostly at the
    inversion's zero crossing), constant trains keep the frames their accuracy was measured
    with: 20 consecutive TRs each, the TRs after the last full frame unused."""
    raw = single_shot(sequence)
    frames = organise_frames(raw, ReconConfig())
    assert frames.spokes == 20 and frames.binning == ""
    n = sequence.repetitions
    expected = np.arange(n) // 20
    expected[expected >= n // 20] = -1
    np.testing.assert_array_equal(frames.frame_of_tr, expected)


def test_auto_with_an_odd_frame_and_leftover_trs():
    """spokes_per_frame 21 on 605 plateau TRs: split frames of at most 20 TRs, all equal, the
    leftover TRs unused."""
    sequence = SequenceSpec(repetitions=605, flip_angles=sine_flip_angles(
        np.radians(45), np.radians(25), 300, 605, hold=50))
    frames = organise_frames(single_shot(sequence), ReconConfig(spokes_per_frame=21))
    size = 2 * frames.spokes
    assert size <= 20 and frames.data.shape[0] == 2 * (605 // size)
    assert np.all(frames.frame_of_tr[(605 // size) * size:] == -1)
    assert np.all(np.bincount(frames.frame_of_tr[frames.frame_of_tr >= 0]) == frames.spokes)


def test_parity_binning_needs_an_even_frame():
    with pytest.raises(InputError, match="even spokes_per_frame"):
        ReconConfig(frame_binning="parity", spokes_per_frame=5)
    with pytest.raises(InputError, match="frame_binning must be one of"):
        ReconConfig(frame_binning="odd")


def test_a_sequence_files_plateaus_are_split_and_its_constant_train_is_not():
    """A sequence file (protocol.sequence) is judged by its pulses, not by the header's angle."""
    import dataclasses

    for angles, split in ((PLATEAUS, True), (None, False)):
        sequence = SequenceSpec(repetitions=600, flip_angles=angles)
        raw = single_shot(SequenceSpec(repetitions=600))
        raw = dataclasses.replace(raw, protocol=dataclasses.replace(
            raw.protocol, sequence=sequence.sequence()))
        frames = organise_frames(raw, ReconConfig())
        assert (frames.spokes == 5) is split and (frames.spokes == 20) is not split


def test_a_named_protocol_builds_its_sequence_once(monkeypatch):
    """The receiver phases, the frame binning and the Bloch set-up of a reconstruction share one
    sequence per protocol (service/frames.py sequence_of): a variable flip-angle train is built
    once, not once per caller."""
    from blochmap.service import frames as frames_module
    from blochmap.service.reconstruct import bloch_setup
    from blochmap.solver import protocols

    raw = single_shot(SequenceSpec(repetitions=600, flip_angles=tuple(PLATEAUS)))
    frames_module._named_sequence.cache_clear()
    built = []
    original = protocols.named_sequence
    monkeypatch.setattr(protocols, "named_sequence",
                        lambda *args: built.append(args) or original(*args))
    config = ReconConfig()
    frames = organise_frames(raw, config)
    setup = bloch_setup(raw, frames, config)
    assert len(built) == 1
    assert setup.sequence is sequence_of(raw) and "split" in frames.binning


# --- the support and what it leaves out (a third campaign's tissues, December 24) -----------


def _discs(*discs, size=32):
    """An image of discs (row, column, radius, value) on zeros."""
    rows, columns = np.mgrid[:size, :size]
    image = np.zeros((size, size))
    for row, column, radius, value in discs:
        image[(rows - row) ** 2 + (columns - column) ** 2 <= radius ** 2] = value
    return image


def test_the_support_takes_a_tube_bright_in_either_half_of_the_frames():
    """A tube whose signal crosses zero in the second half cancels itself in that half's
    gridded image; the second half alone had left it out (T1 = T2 = 0)."""
    from blochmap.service.frames import support_mask

    late = _discs((8, 8, 3, 1.0), (20, 20, 3, 0.02))  # the second tube at its zero crossing
    early = _discs((8, 8, 3, 0.6), (20, 20, 3, 0.7))
    assert not support_mask(late, threshold=0.08)[20, 20]
    both = support_mask(late, early, threshold=0.08)
    assert both[20, 20] and both[8, 8] and not both[0, 31]


def test_weaker_signal_outside_the_support_is_warned_about():
    from blochmap.service.frames import left_out_warning, support_mask

    image = _discs((8, 8, 3, 1.0), (24, 24, 3, 0.06))  # 6 %: above 4 %, below mask_threshold 8 %
    support = support_mask(image, threshold=0.08)
    warning = left_out_warning(support, 0.08, image)
    assert warning.startswith("warning: 1 region(s) of weaker signal (29 voxels")
    assert "mask_threshold (e.g. 0.02)" in warning
    assert left_out_warning(support, 0.08, _discs((8, 8, 3, 1.0), (24, 24, 3, 0.03))) == ""
    touching = _discs((8, 8, 3, 1.0), (8, 12, 2, 0.06))  # a weak rim of a kept tube: no region
    assert left_out_warning(support_mask(touching, threshold=0.08), 0.08, touching) == ""


def test_weak_signal_is_warned_about_only_where_the_second_half_shows_it():
    """The first half's gridded image (fast contrast after the inversion) has streaks 3–13
    pixels from the object, which BART's phantoms had reported as weaker signal; the second
    half's image decides."""
    from blochmap.service.frames import left_out_warning, support_mask

    bright = (8, 8, 3, 1.0)
    weak, faint = _discs(bright, (24, 24, 3, 0.06)), _discs(bright, (24, 24, 3, 0.02))
    for second, first, warned in ((weak, weak, True), (weak, faint, True), (faint, weak, False)):
        support = support_mask(second, first, threshold=0.08)
        warning = left_out_warning(support, 0.08, second, first)
        assert warning.startswith("warning: 1 region(s)") if warned else warning == ""


def _radial_frames(shape: tuple, reach: tuple, cartesian: bool = False):
    """Frames of 8 spokes reaching (kx, ky) = ``reach`` [cycles per FOV] (or Cartesian)."""
    from blochmap.service.frames import Frames

    angles = np.pi * np.arange(8) / 8
    samples = 2 * max(shape)
    radius = np.linspace(-1, 1, samples)
    trajectory = np.stack([reach[0] * np.cos(angles)[:, None] * radius,
                           reach[1] * np.sin(angles)[:, None] * radius], -1).reshape(1, -1, 2)
    return Frames(np.zeros((1, 1, 8 * samples), complex), None if cartesian else trajectory,
                  None, np.zeros(8, int), 8, 8 * samples)


def test_a_checkerboard_in_m0_beyond_the_sampled_disc_is_warned_about():
    from blochmap.service.frames import m0_checkerboard_warning, sampled_radius

    config = ReconConfig()
    assert sampled_radius(_radial_frames((32, 64), (32, 16)), (32, 64)) == pytest.approx(0.5)
    assert sampled_radius(_radial_frames((32, 64), (8, 16)), (32, 64)) == pytest.approx(0.5)
    smooth = _discs((10, 10, 5, 1.0), (22, 20, 6, 0.5)).astype(complex)
    frames = _radial_frames((32, 32), (16, 16))
    assert m0_checkerboard_warning(smooth, frames, config) == ""
    rows, columns = np.mgrid[:32, :32]
    checkered = smooth * (1 + 2 * (-1.0) ** (rows + columns))  # 76 % beyond the disc
    warning = m0_checkerboard_warning(checkered, frames, config)
    assert warning.startswith("warning: 76 % ") and "refine_threshold 0.1" in warning
    kept = ReconConfig(refine_threshold=0.1)
    assert "refine_threshold" not in m0_checkerboard_warning(checkered, frames, kept)
    # the refinement left out nothing (4 voxels: no region of tissue): not blamed, noise named
    assert m0_checkerboard_warning(checkered, frames, config, 5) == warning
    quiet = m0_checkerboard_warning(checkered, frames, config, 4)
    assert quiet.startswith("warning: 76 % ") and "refine_threshold" not in quiet
    assert "not from the support refinement (it left out 4 voxels): most likely noise" in quiet
    noise = np.random.default_rng(0).standard_normal((32, 32)) * (smooth > 0)
    assert m0_checkerboard_warning(noise, frames, config) == ""  # white noise: 21.5 %
    assert m0_checkerboard_warning(checkered, _radial_frames((32, 32), (16, 16), True),
                                   config) == ""
    wide = np.zeros((32, 64), complex)
    wide[:, :32] = checkered
    assert m0_checkerboard_warning(wide, _radial_frames((32, 64), (32, 16)), config)


def test_m0_is_written_without_the_frequencies_the_trajectory_does_not_sample():
    from blochmap.service.frames import band_limited_m0

    rows, columns = np.mgrid[:32, :32]
    smooth = np.exp(-((rows - 16) ** 2 + (columns - 15) ** 2) / 200 + 0.3j * rows / 32)
    inside = np.hypot(*np.meshgrid(np.fft.fftfreq(32), np.fft.fftfreq(32))) < 0.4
    band = np.fft.ifft2(np.fft.fft2(smooth) * inside)  # within the sampled disc (0.5)
    checkered = (band + 0.2 * (-1.0) ** (rows + columns)).astype(np.complex64)  # the corner
    frames = _radial_frames((32, 32), (16, 16))
    everywhere = np.ones((32, 32), bool)
    limited = band_limited_m0(checkered, frames, everywhere)
    assert limited.dtype == np.complex64 and np.allclose(limited, band, atol=1e-6)
    support = _discs((10, 10, 5, 1.0), (22, 20, 6, 1.0)) > 0
    limited = band_limited_m0(checkered, frames, support)
    assert np.all(limited[~support] == 0) and np.allclose(limited[support], band[support],
                                                          atol=1e-6)
    for cartesian in (_radial_frames((32, 32), (16, 16), True),
                      _radial_frames((32, 32), (32, 32))):  # the corners sampled: unchanged
        assert np.array_equal(band_limited_m0(checkered, cartesian, support), checkered)


def test_t2_at_its_bound_in_tissue_is_warned_about():
    """BART's logo at 20° (T2 not encoded) came out with T2 = 20 s, the bound, in 33 of its 181
    voxels of signal, while the only warning blamed the frames."""
    from blochmap.service.frames import bound_warning

    support = _discs((16, 16, 8, 1.0)) > 0  # 197 voxels
    maps = {"T1": np.where(support, 1.0, 0.0), "T2": np.where(support, 0.1, 0.0),
            "M0": support.astype(complex)}
    assert bound_warning(maps, support) == ""
    stuck = np.flatnonzero(support)[:10]
    maps["T2"].flat[stuck] = 20.0
    assert bound_warning(maps, support).startswith("warning: 10 voxels have T2 at its bound of "
                                                   "20 s (of 197 voxels of signal)")
    maps["T2"].flat[stuck[3:]] = 0.1  # 3 voxels: not worth a warning
    assert bound_warning(maps, support) == ""
    dark = maps["M0"].copy()
    dark.flat[stuck] = 0.01  # dim voxels (rims) do not count
    maps["T2"].flat[stuck] = 20.0
    assert bound_warning(dict(maps, M0=dark), support) == ""


def _two_tubes(t1, t2, other_t1, other_t2):
    """(maps, support) of two 29-voxel tubes on a 32² image, the second with other times."""
    support = _discs((8, 8, 3, 1), (20, 20, 3, 1)) > 0
    other = _discs((20, 20, 3, 1)) > 0
    t1_map, t2_map = np.where(support, t1, 0.0), np.where(support, t2, 0.0)
    t1_map[other], t2_map[other] = other_t1, other_t2
    return {"T1": t1_map, "T2": t2_map, "M0": support.astype(complex)}, support


def _single_shot(sequence_type="IR-bSSFP", spokes_per_tr=1, flip_angle_deg=45.0, tr=4.5e-3):
    """What frame_length_warning reads of raw data: 400 TRs of 4.5 ms, 45°."""
    from types import SimpleNamespace

    protocol = SimpleNamespace(sequence_type=sequence_type, flip_angle_deg=flip_angle_deg, tr=tr,
                               flip_angles_deg=None)
    return SimpleNamespace(repetition=np.repeat(np.arange(400 // spokes_per_tr), spokes_per_tr),
                           protocol=protocol)


def _frames(per_frame):
    from types import SimpleNamespace

    return SimpleNamespace(frame_of_tr=np.arange(400) // per_frame)


def test_tissue_with_t2_close_to_t1_in_long_frames_is_warned_about():
    """Frames of 20 TRs gave T2 −43 % for T1 2 s / T2 1.6 s (independent 24² data)."""
    from blochmap.service.frames import frame_length_warning

    maps, support = _two_tubes(1.0, 0.1, 1.0, 0.8)
    warning = frame_length_warning(maps, support, _single_shot(), _frames(20))
    # 25 of the tube's 29: its 4 tips have 2 neighbours of signal, whose 5-voxel median is 0
    assert "25 voxels have T2 above 0.75 × T1 (around pixel x = 20, y = 20), where" in warning
    assert "frames of 20 TRs" in warning and "the tissue around them too" in warning
    assert "--spokes-per-frame 4" in warning and "T1*" not in warning
    assert frame_length_warning(maps, support, _single_shot(), _frames(4)) == ""
    multi = _single_shot(spokes_per_tr=4)  # every TR sees 4 spokes
    assert frame_length_warning(maps, support, multi, _frames(20)) == ""
    maps, support = _two_tubes(1.0, 0.1, 1.0, 0.6)  # T2/T1 0.6: within 2.4 % in 20-TR frames
    assert frame_length_warning(maps, support, _single_shot(), _frames(20)) == ""


def test_single_voxels_of_t2_close_to_t1_in_a_tube_are_noise():
    """Noise lifts single voxels of a CSF-like tube (T2/T1 0.5) above 0.75 × T1 (independent
    48² data at 2.5 % noise: 5–6 voxels of 0.96–1.09, three seeds); the median of a voxel and
    its 4 neighbours judges them as the tube they lie in."""
    from blochmap.service.frames import frame_demand

    maps, support = _two_tubes(1.0, 0.1, 4.0, 2.0)
    rows, columns = np.nonzero(_discs((20, 20, 3, 1)) > 0)
    for k in range(0, 29, 5):  # 6 scattered voxels at T2/T1 = 1.05
        maps["T2"][rows[k], columns[k]] = 4.2
    assert frame_demand(maps, support, _single_shot(), _frames(20)).close is None
    maps["T2"][(maps["T1"] == 4.0)] = 3.6  # the whole tube at 0.9
    assert frame_demand(maps, support, _single_shot(), _frames(20)).close is not None


def test_tissue_relaxing_within_a_frame_or_two_is_warned_about():
    """BART's NIST tube of T1 0.18 s / T2 0.011 s (T1* 55 ms) read T2 +33 % in frames of 20 TRs
    (90 ms); the thesis's shortest tube (T1 0.819 s / T2 0.054 s, T1* 0.27 s) is fine."""
    from blochmap.service.frames import frame_length_warning

    maps, support = _two_tubes(0.819, 0.054, 0.18, 0.011)
    warning = frame_length_warning(maps, support, _single_shot(), _frames(20))
    assert "29 voxels relax with T1* down to about 55 ms" in warning and "(90 ms)" in warning
    assert "--spokes-per-frame 4" in warning
    assert frame_length_warning(maps, support, _single_shot(), _frames(4)) == ""
    steady = _single_shot("bSSFP")  # no inversion: the α/2-prepared transient, 2.5 frames
    assert "29 voxels relax" in frame_length_warning(maps, support, steady, _frames(20))
    maps, support = _two_tubes(0.819, 0.054, 0.819, 0.054)
    assert frame_length_warning(maps, support, _single_shot(), _frames(20)) == ""
    assert frame_length_warning(maps, support, steady, _frames(20)) == ""


def test_flash_tissue_relaxing_within_a_few_frames_is_warned_about():
    """BART's IR-FLASH (TR 3 ms, 8°, frames of 20 TRs = 60 ms): T1 0.2 s (T1* 121 ms, 2.0
    frames) read −5.4 %, −0.7 % in frames of 4; FLASH maps have no T2."""
    from blochmap.service.frames import frame_length_warning

    maps, support = _two_tubes(1.0, 0.05, 0.2, 0.05)
    del maps["T2"]
    flash = _single_shot("IR-FLASH", flip_angle_deg=8.0, tr=3e-3)
    warning = frame_length_warning(maps, support, flash, _frames(20))
    assert "29 voxels relax with T1* down to about 121 ms" in warning and "bias T1 (" in warning
    assert frame_length_warning(maps, support, flash, _frames(4)) == ""
    maps, support = _two_tubes(1.0, 0.05, 1.0, 0.05)  # T1* 235 ms, 3.9 frames
    del maps["T2"]
    assert frame_length_warning(maps, support, flash, _frames(20)) == ""


def test_the_relaxation_thresholds_per_sequence_type():
    """Pinned by the measured cases (frames of 20 TRs): bSSFP T1 0.4 s / T2 0.05 s at 2.2
    frames read −2.9 / −6.1 %; IR-FLASH (3 ms, 8°) warns at 2.0 frames, not at 2.7; FLASH
    without an inversion was fine at 1.4 frames."""
    from types import SimpleNamespace

    from blochmap.service.frames import frame_length_warning

    def warned(sequence_type, t1, t2, **protocol):
        maps, support = _two_tubes(1.0, 0.1, t1, t2)
        if "FLASH" in sequence_type:
            del maps["T2"]
        raw = _single_shot(sequence_type, **protocol)
        return "voxels relax" in frame_length_warning(maps, support, raw, _frames(20))

    flash = {"flip_angle_deg": 8.0, "tr": 3e-3}
    assert warned("bSSFP", 0.4, 0.05)  # T1* 198 ms = 2.2 frames of 90 ms
    assert warned("IR-FLASH", 0.2, 0.05, **flash)  # 121 ms = 2.0 frames of 60 ms
    assert not warned("IR-FLASH", 0.35, 0.05, **flash)  # 163 ms = 2.7 frames
    assert not warned("FLASH", 0.12, 0.05, **flash)  # 86 ms = 1.4 frames
    assert warned("FLASH", 0.05, 0.05, **flash)  # 43 ms = 0.7 frames
    # a variable train is judged at its largest angle: 90° gives the thesis tube T1* 101 ms
    maps, support = _two_tubes(1.0, 0.1, 0.819, 0.054)
    raw = _single_shot()
    assert frame_length_warning(maps, support, raw, _frames(20)) == ""
    ramp = SimpleNamespace(repetition=raw.repetition, protocol=SimpleNamespace(
        **{**vars(raw.protocol), "flip_angles_deg": (45.0, 90.0)}))
    assert "voxels relax" in frame_length_warning(maps, support, ramp, _frames(20))


def test_the_bound_warning_needs_both_a_count_and_a_share():
    from blochmap.service.frames import bound_warning

    support = _discs((20, 20, 11, 1.0), size=48) > 0  # 377 voxels
    maps = {"T1": np.where(support, 1.0, 0.0), "M0": support.astype(complex)}  # FLASH: no T2
    stuck = np.flatnonzero(support)
    maps["T1"].flat[stuck[:6]] = 20.0  # 6 voxels, 1.6 %: below the 2 % share
    assert bound_warning(maps, support) == ""
    maps["T1"].flat[stuck[:12]] = 0.005  # the lower bound, 3.2 %
    assert bound_warning(maps, support).startswith("warning: 12 voxels have T1 at its bound "
                                                   "of 0.005 s (of 377 voxels of signal)")


def test_the_gridded_evidence_scales_each_half_by_its_own_level():
    """The support refinement's evidence: the larger of the halves, each over its own 99th
    percentile; a half without signal adds zeros, not the NaN of 0/0."""
    import warnings

    from blochmap.service.frames import gridded_evidence

    rng = np.random.default_rng(0)
    second = rng.uniform(0, 2, (16, 16))
    first = 0.2 * second[::-1]  # a darker first half, as after an inversion
    evidence = gridded_evidence(second, first)
    expected = np.fmax(second / np.percentile(second, 99), first / np.percentile(first, 99))
    np.testing.assert_allclose(evidence, expected)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        alone = gridded_evidence(second, np.zeros_like(second))
    np.testing.assert_allclose(alone, second / np.percentile(second, 99))


def test_shorter_frames_follow_the_tissue():
    """T2 close to T1 or short T1*: a second run in frames of 4 TRs (of 20 or 15); the
    thesis's tissue, Cartesian frames, frames of even and odd TRs or of 4 TRs: none."""
    from types import SimpleNamespace

    from blochmap.service.frames import frame_demand, shorter_frames

    def radial(spokes):
        return SimpleNamespace(frame_of_tr=np.arange(400) // spokes, spokes=spokes, binning="",
                               trajectory=np.zeros((20, 1, 2)), data=np.zeros((400 // spokes,)))

    cases = ((1.0, 0.8, 4), (0.18, 0.011, 4), (0.3, 0.028, 4), (0.819, 0.054, None))
    for t1, t2, expected in cases:
        maps, support = _two_tubes(1.0, 0.1, t1, t2)
        demand = frame_demand(maps, support, _single_shot(), radial(20))
        assert shorter_frames(demand, radial(20)) == expected, (t1, t2)
    maps, support = _two_tubes(1.0, 0.1, 0.18, 0.011)
    fifteen = radial(15)  # 68 ms: T1* 55 ms is within 1.5 frames (in 7-TR frames it is not)
    assert shorter_frames(frame_demand(maps, support, _single_shot(), fifteen), fifteen) == 4
    seven = radial(7)
    assert frame_demand(maps, support, _single_shot(), seven).fast is None
    demand = frame_demand(maps, support, _single_shot(), radial(20))
    parity = SimpleNamespace(**{**vars(radial(20)), "binning": "even and odd TRs apart"})
    assert shorter_frames(demand, parity) is None
    cartesian = SimpleNamespace(**{**vars(radial(20)), "trajectory": None})
    assert shorter_frames(frame_demand(maps, support, _single_shot(), cartesian),
                          cartesian) is None
    assert frame_demand(maps, support, _single_shot(), radial(4)) is None
    maps, support = _two_tubes(1.0, 0.1, 1.0, 20.0)  # T2 at its bound: not determined, not long
    assert frame_demand(maps, support, _single_shot(), radial(20)).close is None


def test_the_second_run_judges_interior_voxels_only():
    """Rim voxels may read T2 above T1; the demand of frame_refinement (``interior=True``)
    counts only voxels whose 4 neighbours have signal too."""
    from types import SimpleNamespace

    from blochmap.service.frames import frame_demand

    radial = SimpleNamespace(frame_of_tr=np.arange(400) // 20, spokes=20,
                             trajectory=np.zeros((20, 1, 2)))
    maps, support = _two_tubes(1.0, 0.1, 1.0, 0.1)
    rim = support & ~ndimage.binary_erosion(support)
    maps["T2"] = np.where(rim, 2.0, maps["T2"])
    assert frame_demand(maps, support, _single_shot(), radial).close is not None
    assert frame_demand(maps, support, _single_shot(), radial, interior=True).close is None
    maps, support = _two_tubes(1.0, 0.1, 1.0, 0.8)  # a whole tube of T2 close to T1
    assert frame_demand(maps, support, _single_shot(), radial, interior=True).close is not None


def test_cartesian_frames_hold_the_mean_of_a_line_acquired_several_times():
    """Lines that rotate over the inversions (TR r of inversion s on line (s + r) mod 8): each
    frame of 3 TRs acquires every line 3 times, and holds their mean. Assigning kept only the
    last (independent 24² data: T1 up to +5.2 %, T2 -5.6 %, reported converged)."""
    import dataclasses

    from blochmap.service.config import ReconConfig
    from blochmap.service.frames import organise_frames
    from blochmap.service.phantom import PhantomSpec, SequenceSpec, make_phantom
    raw, _ = make_phantom(PhantomSpec(image_size=8, n_coils=2, trajectory="cartesian",
                                      sequence=SequenceSpec(repetitions=12)))
    rotated = dataclasses.replace(raw, spoke=(raw.inversion + raw.repetition) % 8)
    frames = organise_frames(rotated, ReconConfig(trs_per_frame=3))
    assert frames.data.shape == (4, 2, 8, 8) and np.all(frames.mask == 1.0)
    for frame in range(4):
        for line in range(8):
            chosen = (rotated.repetition // 3 == frame) & (rotated.spoke == line)
            assert chosen.sum() == 3
            np.testing.assert_allclose(frames.data[frame, :, line],
                                       raw.kspace[chosen].mean(axis=0), rtol=1e-6, atol=1e-7)
