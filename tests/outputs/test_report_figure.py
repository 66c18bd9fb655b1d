"""The report figure's tree projections: every point counted, on the pixel of its own coordinates."""

from __future__ import annotations

import numpy as np

from RobotSlicer.Logic.outputs.report_figure import FIXED_RGB, MOVING_RGB, _projection, _trees_image


def test_projection_counts_every_point_on_the_pixel_of_its_coordinates():
    edges = (np.arange(0.0, 11.0), np.arange(0.0, 6.0))  # 10 pixels along the horizontal axis, 5 vertical
    points = np.array([[2.5, 7.0, 3.5], [2.5, -4.0, 3.5], [9.5, 0.0, 0.5]])  # (L, P, S); the view is (L, S)
    alpha = _projection(points, 0, 2, edges)
    assert alpha.shape == (5, 10)  # [vertical, horizontal]
    assert np.isclose(alpha[3, 2], 1.0 - np.exp(-2.0 / 2.0))  # two points, whatever their P
    assert np.isclose(alpha[0, 9], 1.0 - np.exp(-0.5))
    assert np.count_nonzero(alpha) == 2


def test_trees_image_draws_the_shown_tree_over_the_fixed_one_on_white():
    edges = (np.arange(0.0, 4.0), np.arange(0.0, 2.0))
    fixed = np.array([[0.5, 0.0, 0.5]] * 50 + [[1.5, 0.0, 0.5]] * 50)
    shown = np.array([[1.5, 0.0, 0.5]] * 50)
    image = _trees_image(_projection(fixed, 0, 2, edges), shown, 0, 2, edges)
    assert np.allclose(image[0, 0], FIXED_RGB, atol=1e-6)
    assert np.allclose(image[0, 1], MOVING_RGB, atol=1e-6)
    assert np.allclose(image[0, 2], 1.0)
