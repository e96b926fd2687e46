"""The OpenCV line charts of summary.png and forces.png (bemtrack_cli/chart.py) and the one-frame
reader of contour.csv that the summary uses."""

from __future__ import annotations

import numpy as np
import pytest

from bemtrack_cli import chart, plots


@pytest.mark.parametrize("low, high, integer, expected", [
    (-0.35, 7.35, True, [0, 2, 4, 6]),
    (0.99625, 0.99885, False, [0.9965, 0.997, 0.9975, 0.998, 0.9985]),
    (0.0, 1.75, False, [0.0, 0.5, 1.0, 1.5]),
    (0.0, 1.2, False, [0.0, 0.25, 0.5, 0.75, 1.0]),
    (0.9899, 1.0026, False, [0.99, 0.9925, 0.995, 0.9975, 1.0, 1.0025]),
    (-0.36, 0.29, False, [-0.3, -0.2, -0.1, 0.0, 0.1, 0.2]),
    (318.6, 329.5, False, [320, 322, 324, 326, 328]),
    (0.0, 0.4, True, [0]),
])
def test_nice_ticks_are_round_steps_inside_the_range(low, high, integer, expected):
    ticks = chart.nice_ticks(low, high, integer=integer)
    np.testing.assert_allclose(ticks, expected, atol=1e-12)
    assert ticks.min() >= low and ticks.max() <= high


def test_flat_or_empty_data_still_has_a_range():
    assert chart._data_range([np.array([3.0, 3.0])]) == (2.5, 3.5)
    assert chart._data_range([np.array([np.nan])]) == (0.0, 1.0)
    low, high = chart._data_range([np.array([1.0, 2.0]), np.array([np.nan, 0.0])])
    assert low == pytest.approx(-0.1) and high == pytest.approx(2.1)


@pytest.mark.parametrize("ticks, expected", [
    ([0, 2, 4, 6], ["0", "2", "4", "6"]),
    ([0.9965, 0.997, 0.9975], ["0.9965", "0.9970", "0.9975"]),
    ([0.0, 0.25, 0.5], ["0.00", "0.25", "0.50"]),
    ([-0.1, 0.0, 0.1], ["-0.1", "0.0", "0.1"]),
    ([-2e-7, 0.0, 2e-7, 4e-7], ["-2.0e-07", "0.0e+00", "2.0e-07", "4.0e-07"]),
    ([1e5, 2e5], ["1.0e+05", "2.0e+05"]),
])
def test_tick_labels_have_the_digits_the_step_needs(ticks, expected):
    assert chart.tick_labels(np.array(ticks, float)) == expected


def test_a_panel_draws_its_series_inside_its_axes():
    figure = chart.Chart(400, 300, rows=1, columns=1, title="t")
    panel = figure.add(chart.Panel("x (px)", "frame", integer_x=True), 0, 0)
    panel.add([0, 1, 2, 3], [0.0, 1.0, np.nan, 3.0], chart.RED, label="a")
    panel.legend = "upper left"
    image = figure.render()
    assert image.shape == (300, 400, 3) and image.dtype == np.uint8
    red = (image[:, :, 2] > 150) & (image[:, :, 0] < 100) & (image[:, :, 1] < 100)
    assert red.sum() > 30                              # line, markers and the legend sample
    rows, cols = np.nonzero(red)
    assert cols.min() > 20 and rows.max() < 280        # right of the y labels, above the x labels


def _centroid(mask: np.ndarray) -> np.ndarray:
    rows, cols = np.nonzero(mask)
    assert len(rows)
    return np.array([rows.mean(), cols.mean()])


def test_the_image_of_a_view_lands_where_its_data_coordinates_say():
    """A bright pixel at image (x=30, y=10) is drawn where a marker at data (30, 10) is, and a
    crop drawn from its origin is the same picture."""
    frame = np.zeros((40, 60, 3), np.uint8)
    frame[10, 30] = 255
    view = {"xlim": (19.5, 40.5), "ylim": (0.5, 21.5), "equal_aspect": True, "y_down": True}

    def render(panel):
        figure = chart.Chart(300, 300, rows=1, columns=1)
        figure.add(panel, 0, 0)
        return figure.render()

    drawn = render(chart.Panel(image=frame, **view))
    dark = drawn.sum(axis=2) < 30                 # the black frame in view (and tick labels)
    rows, cols = np.flatnonzero(dark.mean(axis=1) > 0.5), np.flatnonzero(dark.mean(axis=0) > 0.5)
    inside = drawn[rows.min():rows.max() + 1, cols.min():cols.max() + 1, 0] > 200
    bright = _centroid(inside) + [rows.min(), cols.min()]
    marked = chart.Panel(**view)
    marked.add([30.0], [10.0], chart.RED, line=False, marker="o")
    canvas = render(marked)
    red = _centroid((canvas[:, :, 2] > 150) & (canvas[:, :, 0] < 100))
    np.testing.assert_allclose(bright, red, atol=1.5)
    crop = chart.Panel(image=frame[0:23, 19:42], image_origin=(19, 0), **view)
    np.testing.assert_array_equal(render(crop), render(chart.Panel(image=frame, **view)))


def test_frame_points_reads_one_frame_block_in_point_order(tmp_path):
    path = tmp_path / "contour.csv"
    path.write_text("frame,point,x,y\n0,1,2.5,3.5\n0,0,1.0,2.0\n10,0,9,9\n1,0,5,6\n1,1,7,\n")
    np.testing.assert_array_equal(plots.frame_points(path, "point", 0), [[1.0, 2.0], [2.5, 3.5]])
    np.testing.assert_array_equal(plots.frame_points(path, "point", 1), [[5.0, 6.0], [7.0, np.nan]])
    np.testing.assert_array_equal(plots.frame_points(path, "point", 10), [[9.0, 9.0]])
    assert plots.frame_points(path, "point", 2).shape == (0, 2)
    assert plots.frame_points(tmp_path / "none.csv", "point", 0).shape == (0, 2)
    (tmp_path / "other.csv").write_text("point,frame,x,y\n0,0,1,2\n")
    assert plots.frame_points(tmp_path / "other.csv", "point", 0).shape == (0, 2)


def test_best_legend_goes_where_the_data_are_not():
    plot = np.zeros((100, 200, 3), np.uint8)
    points = np.column_stack([np.linspace(110, 195, 50), np.linspace(5, 45, 50)])  # upper right
    chart._draw_legend(plot, [chart.Series([0], [0], label="series a")], "best", 1, points)
    rows, cols = np.nonzero(np.all(plot == chart._LEGEND_EDGE, axis=2))
    assert len(rows) and not (cols.mean() > 100 and rows.mean() < 50)
    boxes = {corner: chart._legend_box(plot.shape, [chart.Series([0], [0], label="series a")],
                                       corner, 1) for corner in chart._CORNERS}
    assert chart._covered(boxes["upper right"], points) > 0 == chart._covered(boxes["lower left"], points)


def test_a_negative_zero_tick_is_labelled_zero():
    assert chart.tick_labels(np.array([-0.0, 1e-7]))[0] == "0.0e+00"
    assert chart.tick_labels(np.array([-1.0, -0.0, 1.0])) == ["-1", "0", "1"]
