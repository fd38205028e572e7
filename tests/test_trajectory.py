"""spider_deploy.trajectory: the spline, the banded solve and the limit smoothing."""

from __future__ import annotations

import numpy as np
import pytest

from spider_deploy.errors import ConfigError
from spider_deploy.robots import get_robot_spec
from spider_deploy.trajectory import (
    _banded_solve,
    _peaks,
    cubic_spline,
    gaussian_smooth,
    smooth_within_limits,
)

DT = 0.01


def test_cubic_spline_interpolates_and_differentiates():
    t = np.arange(0, 2, DT)
    q = np.stack([np.sin(3 * t), 0.5 * t**2], axis=1)
    tm = t[5:-6] + 0.004
    P, V, A = cubic_spline(q, DT, tm)
    np.testing.assert_allclose(P[:, 0], np.sin(3 * tm), atol=2e-6)
    np.testing.assert_allclose(V[:, 0], 3 * np.cos(3 * tm), atol=2e-4)
    np.testing.assert_allclose(A[:, 0], -9 * np.sin(3 * tm), atol=2e-2)
    np.testing.assert_allclose(P[:, 1], 0.5 * tm**2, atol=1e-8)
    np.testing.assert_allclose(V[:, 1], tm, atol=1e-6)
    # through the samples exactly
    P0, _, _ = cubic_spline(q, DT, t)
    np.testing.assert_allclose(P0, q, atol=1e-12)


def test_banded_solve_matches_dense():
    rng = np.random.default_rng(3)
    N, n = 60, 3
    w = rng.uniform(0.05, 1.0, (N, n))
    lam = np.array([0.5, 20.0, 1e-3])
    rhs = rng.normal(size=(N, n))
    x = _banded_solve(w, lam, rhs, 3)
    D = np.diff(np.eye(N), 3, axis=0)
    for j in range(n):
        np.testing.assert_allclose(x[:, j], np.linalg.solve(np.diag(w[:, j]) + lam[j] * D.T @ D, rhs[:, j]), atol=1e-10)


def test_gaussian_smooth_keeps_constants_and_lines():
    x = np.stack([np.full(50, 2.0), np.linspace(0, 1, 50)], axis=1)
    y = gaussian_smooth(x, 2.0)
    np.testing.assert_allclose(y[:, 0], 2.0)
    np.testing.assert_allclose(y[10:-10, 1], x[10:-10, 1], atol=1e-12)  # linear inside
    np.testing.assert_array_equal(gaussian_smooth(x, 0.0), x)



# one smoother with two end treatments; the expected values are the outputs of the two
# smoothers it replaced (retargeting's edge-padded one, the streamer's tapered one) on this
# input, to the last bit
_SMOOTH_T = np.arange(12) * 0.01
_SMOOTH_X = np.stack([np.sin(3 * _SMOOTH_T) + 0.1 * np.cos(17 * _SMOOTH_T),
                      _SMOOTH_T**2 - 0.2 * _SMOOTH_T + 0.05 * np.sin(40 * _SMOOTH_T)], axis=1)
_SMOOTH_TAPER = [[0.1, 0.0], [0.12852280355959445, 0.017539683478333994],
                 [0.15362791649561647, 0.03106752084993397], [0.175865628254839, 0.038030686684719386],
                 [0.1954162134506588, 0.03716532304851188], [0.21267921637534043, 0.029237808274434177],
                 [0.2291048383335702, 0.01896105416206785], [0.24452442697497537, 0.0056174177226610104],
                 [0.25822099786762587, -0.012195471033750634], [0.2707309946313877, -0.031214190391157075],
                 [0.2826369039361352, -0.04777302721970779], [0.2945670930951423, -0.0574801036944758]]
_SMOOTH_HOLD = [[0.1156507484830319, 0.009135820569761012], [0.1321077505387457, 0.01796941862540775],
                [0.15290761639951037, 0.027499693272468102], [0.17458432930283319, 0.03422786514725831],
                [0.1949002354197785, 0.035602858928754255], [0.21318003756007728, 0.030713395383402828],
                [0.2295157641084126, 0.02004416061881576], [0.2442169460062327, 0.005121620940267622],
                [0.2575974707774818, -0.011804108263402864], [0.2697217497724379, -0.028144044418960717],
                [0.280078777295133, -0.041504438316388656], [0.28769677728837384, -0.05044430585302046]]


def test_gaussian_smooth_matches_the_two_smoothers_it_replaced():
    np.testing.assert_array_equal(gaussian_smooth(_SMOOTH_X, 1.5), _SMOOTH_HOLD)
    np.testing.assert_array_equal(gaussian_smooth(_SMOOTH_X, 0.015, dt=0.01), _SMOOTH_HOLD)
    taper = gaussian_smooth(_SMOOTH_X, 0.02, dt=0.01, ends="taper")
    np.testing.assert_array_equal(taper, _SMOOTH_TAPER)
    np.testing.assert_array_equal(taper[[0, -1]], _SMOOTH_X[[0, -1]])  # the ends are kept
    with pytest.raises(ConfigError, match="ends"):
        gaussian_smooth(_SMOOTH_X, 1.0, ends="mirror")

def _limits(n, vel=2.0, acc=10.0, jerk=1000.0):
    return dict(lower=np.full(n, -3.0), upper=np.full(n, 3.0), vel=np.full(n, vel), acc=np.full(n, acc),
                jerk=np.full(n, jerk))


def _within(x, lim, fraction):
    v, a, j, _ = _peaks(x, DT, 10)
    return (np.abs(v).max(0) <= lim["vel"] * fraction + 1e-9).all() and \
        (np.abs(a).max(0) <= lim["acc"] * fraction + 1e-9).all() and \
        (np.abs(j).max(0) <= lim["jerk"] * fraction + 1e-9).all()


def test_feasible_motion_passes_almost_unchanged():
    t = np.arange(0, 3, DT)
    q = (0.3 * (1 - np.cos(1.5 * t)))[:, None]  # 0.68 rad/s, 0.7 rad/s^2, from rest
    lim = _limits(1)
    x, rep = smooth_within_limits(q, DT, fraction=0.8, **lim)
    assert rep.ok and rep.rounds == 1
    assert rep.max_shift[0] < 2e-3
    assert x[0, 0] == pytest.approx(q[0, 0], abs=1e-6)


def test_glitch_is_bridged_within_limits_and_rejoined():
    t = np.arange(0, 4, DT)
    q = np.stack([0.3 * np.sin(1.2 * t), 0.2 * np.cos(0.8 * t)], axis=1)
    q[150:153, 0] += 0.08  # a three-sample mocap glitch: ~8 rad/s and ~500 rad/s^2
    lim = _limits(2)
    assert not _within(q, lim, 1.0)
    x, rep = smooth_within_limits(q, DT, fraction=0.8, **lim)
    assert rep.ok
    assert _within(x, lim, 0.8)
    assert (rep.vel_peak <= 0.8 + 1e-9).all() and (rep.acc_peak <= 0.8 + 1e-9).all()
    clean = np.stack([0.3 * np.sin(1.2 * t), 0.2 * np.cos(0.8 * t)], axis=1)
    far = np.r_[0:100, 220:380]
    assert np.abs(x[far] - clean[far]).max() < 0.01  # away from the glitch it follows the motion
    assert np.abs(x[:, 1] - clean[:, 1]).max() < 0.01  # the other joint is untouched
    assert np.abs(x[150:153, 0] - clean[150:153, 0]).max() < 0.03  # the glitch itself is cut


def test_motion_too_fast_for_the_robot_is_reported():
    t = np.arange(0, 1, DT)
    q = (1.0 * np.sin(2 * np.pi * 4 * t))[:, None]  # 25 rad/s against a 2 rad/s limit
    lim = _limits(1)
    x, rep = smooth_within_limits(q, DT, fraction=0.8, max_rounds=3, **lim)
    assert rep.ok == _within(x, lim, 0.8)
    assert not rep.ok  # three rounds cannot tame it: said so, not hidden
    assert rep.to_dict(["j"])["ok"] is False


def test_output_stays_in_the_position_range():
    t = np.arange(0, 2, DT)
    q = np.clip(1.2 * np.sin(3 * t), -1.0, 1.0)[:, None]
    lim = _limits(1, vel=5.0, acc=30.0)
    lim["lower"][:] = -1.0
    lim["upper"][:] = 1.0
    x, _ = smooth_within_limits(q, DT, fraction=0.9, **lim)
    assert x.min() >= -1.0 and x.max() <= 1.0


def test_bad_inputs_are_refused():
    lim = _limits(2)
    with pytest.raises(ConfigError, match="finite"):
        smooth_within_limits(np.full((10, 2), np.nan), DT, **lim)
    with pytest.raises(ConfigError, match="fraction"):
        smooth_within_limits(np.zeros((10, 2)), DT, fraction=1.5, **lim)
    bad = dict(lim, acc=np.array([1.0, 0.0]))
    with pytest.raises(ConfigError, match="acc"):
        smooth_within_limits(np.zeros((10, 2)), DT, **bad)
    with pytest.raises(ConfigError, match="3 values|2 values"):
        smooth_within_limits(np.zeros((10, 3)), DT, **lim)


def test_franka_allegro_limits_are_what_the_preflight_checks():
    # the smoother reads the same spec arrays the pre-flight checks against
    spec = get_robot_spec("franka_allegro")
    lim = spec.limits()
    t = np.arange(0, 2, DT)
    q = np.asarray(spec.home, float)[None] + 0.05 * np.sin(8 * t)[:, None]
    x, rep = smooth_within_limits(q, DT, fraction=0.8, lower=lim["lower"], upper=lim["upper"], vel=lim["vel"],
                                  acc=lim["acc"], jerk=lim["jerk"])
    assert rep.ok and x.shape == q.shape


def test_rest_ends_start_and_stop_at_rest():
    t = np.arange(0, 2, DT)
    q = (0.4 * np.sin(2.0 * t + 0.5))[:, None]  # moving at both ends
    lim = _limits(1)
    x, rep = smooth_within_limits(q, DT, fraction=0.8, rest_s=0.1, **lim)
    assert rep.ok
    _, V, _ = cubic_spline(x, DT, np.array([0.0, 0.05, t[-1] - 0.05, t[-1]]))
    assert np.abs(V).max() < 1e-3  # at rest through the held ends
    assert np.abs(x[-10:] - x[-1]).max() < 1e-5 and np.abs(x[:10] - x[0]).max() < 1e-5
    assert x[0, 0] == pytest.approx(q[0, 0], abs=1e-6)  # the start sample itself is kept
    mid = slice(60, 140)
    assert np.abs(x[mid] - q[mid]).max() < 0.02  # follows the motion in between


def test_short_sequences_with_violations_are_handled():
    # the violation window grows past the sequence length: still bounded and within limits
    q = np.zeros((12, 1))
    q[6:] = 0.05  # a 5 cm step in 10 ms, then 60 ms to settle
    lim = _limits(1)
    x, rep = smooth_within_limits(q, DT, fraction=0.8, max_rounds=25, **lim)
    assert x.shape == q.shape and np.isfinite(x).all()
    assert rep.ok == _within(x, lim, 0.8)
