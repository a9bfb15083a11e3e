"""models.evaluation.road_curvature: the road's curvature under a wandering driver, as steering."""
from __future__ import annotations

import math

import numpy as np
import pytest

from models.core.vehicle import MAX_STEER_ANGLE_DEG
from models.evaluation.road_curvature import road_curvature_steering

L = 2.87


def _wandering_driver(kappa_road: float, n: int = 400, ds_m: float = 0.9):
    """A road of constant curvature and a driver who swings +-0.08 rad around its direction."""
    arc = np.arange(n) * ds_m
    psi = 0.08 * np.sin(2 * np.pi * arc / 25.0)               # heading relative to the road
    theta = kappa_road * arc + psi                              # the driver's path heading
    return arc, theta, np.zeros(n, int), psi


def _steering(kappa: float) -> float:
    return math.degrees(math.atan(kappa * L)) / MAX_STEER_ANGLE_DEG


def test_the_roads_curvature_is_read_through_the_drivers_wander():
    arc, theta, seg, psi = _wandering_driver(1 / 60)
    got = road_curvature_steering(arc, theta, seg, psi, L, window_m=10.0)
    inside = np.isfinite(got)
    assert inside.mean() > 0.95
    assert got[inside] == pytest.approx(_steering(1 / 60), abs=1e-9)
    # the driver's own path curvature over the same window swings with the wander: that is what it removes
    driver = np.array([_steering((theta[min(i + 5, 399)] - theta[max(i - 5, 0)]) /
                                 (arc[min(i + 5, 399)] - arc[max(i - 5, 0)])) for i in range(400)])
    assert np.ptp(driver) > 0.1 and np.ptp(got[inside]) < 1e-9


def test_unknown_headings_are_bridged_inside_the_window_and_unknown_beyond_it():
    arc, theta, seg, psi = _wandering_driver(-1 / 80)
    psi = psi.copy()
    psi[100:104] = np.nan                                      # a short gap: the window's ends are still known
    psi[200:240] = np.nan                                      # 36 m unknown: no two known frames 5 m apart
    got = road_curvature_steering(arc, theta, seg, psi, L, window_m=10.0)
    assert got[102] == pytest.approx(_steering(-1 / 80))
    assert np.isnan(got[220])
    assert np.isnan(road_curvature_steering(arc, theta, seg, np.full(400, np.nan), L)).all()


def test_a_window_never_spans_two_recorded_segments():
    """Each segment's arc and heading start again from 0 (PathGeometry): joining them would read a
    turn that never happened."""
    arc, theta, _, psi = _wandering_driver(0.0, n=200)
    arc2, theta2, _, psi2 = _wandering_driver(1 / 50, n=200)
    seg = np.r_[np.zeros(200, int), np.ones(200, int)]
    got = road_curvature_steering(np.r_[arc, arc2], np.r_[theta, theta2 + 3.0], seg, np.r_[psi, psi2], L, 10.0)
    assert got[:200][np.isfinite(got[:200])] == pytest.approx(0.0, abs=1e-9)
    assert np.isfinite(got[:200]).mean() > 0.9 and np.isfinite(got[200:]).mean() > 0.9
    assert got[200:][np.isfinite(got[200:])] == pytest.approx(_steering(1 / 50))


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="one entry per frame"):
        road_curvature_steering(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(2), L)
    with pytest.raises(ValueError, match="window_m"):
        road_curvature_steering(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), L, window_m=0.0)
