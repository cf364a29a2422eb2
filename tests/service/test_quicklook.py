"""Quick-look PNG: one row per slice (T1, T2, |M0|), T1/T2 drawn only where |M0| marks signal."""
import numpy as np
import pytest
from matplotlib import image as mpimage
from matplotlib import pyplot

from blochmap.service import quicklook

SIZE = 32


def _slice_maps(n_slices: int) -> dict:
    """Disc phantoms (|M0| = 1 inside, 0.02 outside) whose background holds smooth, plausible
    T1/T2 values as a regularised reconstruction leaves them; (ny, nx) for one slice."""
    y, x = np.mgrid[:SIZE, :SIZE]
    disc = np.hypot(y - SIZE / 2, x - SIZE / 2) < 8
    m0 = np.where(disc, 1.0, 0.02) * np.exp(0.3j)
    t1 = np.where(disc, 1.2, 0.9 + 0.01 * x)  # smooth background "T1" [s]
    t2 = np.where(disc, 0.08, 0.06)
    stack = lambda image, k: image * (1 + 0.1 * k)  # noqa: E731  slices differ a little
    maps = {"T1": np.stack([stack(t1, k) for k in range(n_slices)]),
            "T2": np.stack([stack(t2, k) for k in range(n_slices)]),
            "M0": np.stack([stack(m0, k) for k in range(n_slices)])}
    return {name: image[0] for name, image in maps.items()} if n_slices == 1 else maps


def test_signal_mask_is_per_slice():
    m0 = np.ones((2, SIZE, SIZE))
    m0[0, :4] = 0.05  # below 0.1 × p99 = 0.1
    m0[1] *= 100  # a brighter slice keeps its own level
    m0[1, :4] = 20  # 0.2 × p99: signal
    mask = quicklook.signal_mask(m0)
    assert not mask[0, :4].any() and mask[0, 4:].all() and mask[1].all()
    assert not quicklook.signal_mask(np.zeros((SIZE, SIZE))).any()


def test_background_t1_t2_are_not_drawn():
    maps = _slice_maps(3)
    rows = quicklook.shown_slices(maps)
    assert len(rows) == 3
    inside = np.abs(maps["M0"][0]) > 0.5
    for k, row in enumerate(rows):
        assert np.isnan(row["T1"][~inside]).all() and np.isnan(row["T2"][~inside]).all()
        np.testing.assert_array_equal(row["T1"][inside], maps["T1"][k][inside])
        np.testing.assert_allclose(row["M0"], np.abs(maps["M0"][k]))
    figure = quicklook.quicklook_figure(maps)
    try:
        figure.canvas.draw()
        pixels = np.asarray(figure.canvas.buffer_rgba())
        t1_axis = [axis for axis in figure.axes if axis.images][0]
        background, disc = (_drawn(pixels, t1_axis, at) for at in ((2, 2), (SIZE // 2, SIZE // 2)))
        assert (background == 255).all()  # the white figure shows through
        assert (disc < 250).any()  # the disc is drawn in colour
    finally:
        pyplot.close(figure)


def _drawn(pixels: np.ndarray, axis, at: tuple[int, int]) -> np.ndarray:
    """RGB of the rendered figure at image pixel `at` = (iy, ix) of `axis`."""
    column, row = axis.transData.transform((at[1], at[0]))
    return pixels[pixels.shape[0] - int(round(row)), int(round(column)), :3]


def test_three_slices_give_three_rows(tmp_path):
    figure = quicklook.quicklook_figure(_slice_maps(3), title="three slices")
    try:
        image_axes = [axis for axis in figure.axes if axis.images]
        assert len(image_axes) == 9
        rows = sorted({round(axis.get_position().y0, 3) for axis in image_axes})
        columns = sorted({round(axis.get_position().x0, 3) for axis in image_axes})
        assert len(rows) == 3 and len(columns) == 3
    finally:
        pyplot.close(figure)
    quicklook.write_quicklook(tmp_path / "one.png", _slice_maps(1))
    quicklook.write_quicklook(tmp_path / "three.png", _slice_maps(3))
    one, three = (mpimage.imread(tmp_path / name) for name in ("one.png", "three.png"))
    assert one.shape[1] == three.shape[1]
    assert three.shape[0] / one.shape[0] == pytest.approx(3, rel=0.02)
    assert sorted(path.name for path in tmp_path.iterdir()) == ["one.png", "three.png"]


def test_non_square_pixels_are_drawn_to_scale():
    """A 32×24 grid of pixels 1.33× as tall as wide (FOV 0.2 × 0.2 m): each panel is drawn
    as tall as wide, so a disc stays round (it was 1.33:1 before)."""
    maps = _slice_maps(1)
    figure = quicklook.quicklook_figure(maps, pixel_aspect=4 / 3)
    try:
        figure.canvas.draw()
        for axis in (axis for axis in figure.axes if axis.images):
            box = axis.get_window_extent()
            ny, nx = axis.images[0].get_array().shape
            assert box.height / box.width == pytest.approx(ny * 4 / 3 / nx, rel=0.03)
    finally:
        pyplot.close(figure)
