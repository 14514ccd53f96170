"""Waypoints in the reasoning answer (edge/answer.py)."""
from __future__ import annotations

import numpy as np
import pytest

from edge.answer import format_waypoints, parse_waypoints

WP = np.array([[0.0, -1.234], [0.1, -2.5], [0.256, -3.75], [-0.4, -5.0], [-0.004, -6.25]])


def test_format_exact():
    assert format_waypoints(WP) == ("Waypoints: (0.00, -1.23), (0.10, -2.50), (0.26, -3.75), "
                                    "(-0.40, -5.00), (0.00, -6.25)")     # -0.004 -> 0.00


def test_round_trip():
    got = parse_waypoints("The road is clear; keep the lane. " + format_waypoints(WP))
    assert got.shape == (5, 2) and got.dtype == np.float32
    np.testing.assert_allclose(got, WP, atol=0.005 + 1e-6)


@pytest.mark.parametrize("text", [
    ("Plan waypoints: (9, 9), (9, 9), (9, 9), (9, 9), (9, 9). Final answer. "   # the last
     "WAYPOINTS: (1, 2), (3, 4), (5, 6), (7, 8), (9, 10)"),                     # marker wins
    "Waypoints:(1,2),(3,4),(5,6),(7,8),(9,10)",
    "waypoints = [(1, 2), (3, 4), (5, 6), (7, 8), (9, 10)]",
    "Waypoints: [[1, 2], [3, 4], [5, 6], [7, 8], [9, 10]]",
    "Waypoints:  ( 1 , 2 ) ( 3 , 4 ) ( 5 , 6 ) ( 7 , 8 ) ( 9 , 10 ) and then stop.",
    "Waypoints: (1.0, 2.0); (3.0, 4.0); (5.0, 6.0); (7.0, 8.0); (9.0, 1e1)",
])
def test_tolerant_forms(text):
    np.testing.assert_array_equal(parse_waypoints(text), np.arange(1, 11).reshape(5, 2))


@pytest.mark.parametrize("text", [
    "",
    "No plan here: (1, 2), (3, 4), (5, 6), (7, 8), (9, 10)",
    "Waypoints: (1, 2), (3, 4), (5, 6), (7, 8)",                 # 4 pairs
    "Waypoints: (1, 2), (3, x), (5, 6), (7, 8), (9, 10)",
    "Waypoints: (1, 2), (3, 4), (5, 6), (7, 8), (9, 10). Waypoints: pending",   # last is bad
    "Waypoints: (1, 2), (3, 4), (5, 6), (7, 8), (9, 1e999)",     # overflow -> inf
])
def test_absent_or_malformed_is_none(text):
    assert parse_waypoints(text) is None


def test_format_rejects_wrong_shape():
    with pytest.raises(ValueError, match="expected"):
        format_waypoints(np.zeros((4, 2)))
