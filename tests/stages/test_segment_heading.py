"""The motion-resolved heading: unwrap the mod-pi axis over a run, vote the sign by motion."""

from __future__ import annotations

import numpy as np
import pytest

from stages.segment.heading import heading_lag, resolve_heading


def _mod_pi(a: np.ndarray) -> np.ndarray:
    """An axis angle as the moment ellipse gives it: in (-pi/2, pi/2]."""
    a = (a + np.pi / 2) % np.pi - np.pi / 2
    return np.where(a == -np.pi / 2, np.pi / 2, a)


def _walk(heading: np.ndarray, speed: float, seed: int = 0):
    """Centroids of an animal walking forwards along ``heading`` at ``speed`` px/frame."""
    rng = np.random.default_rng(seed)
    v = speed * (1 + 0.3 * rng.random(len(heading)))
    cx = 100 + np.cumsum(v * np.cos(heading)) + rng.normal(0, 0.3, len(heading))
    cy = 80 + np.cumsum(v * np.sin(heading)) + rng.normal(0, 0.3, len(heading))
    return cx, cy


def _agree(h: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.cos(h - truth) > np.cos(np.deg2rad(30))


def test_forward_walk_with_noisy_mod_pi_axis_recovers_the_heading():
    rng = np.random.default_rng(1)
    n = 300
    # A winding path that turns through more than a full circle.
    truth = np.cumsum(rng.normal(0, 0.05, n)) + np.linspace(0, 2.5 * np.pi, n)
    cx, cy = _walk(truth, 2.0)
    angle = _mod_pi(truth + rng.normal(0, 0.1, n))
    h = resolve_heading(cx, cy, angle, np.ones(n, bool), lag=2)
    assert h.dtype == np.float64 and np.isfinite(h).all()
    assert ((h >= -np.pi) & (h < np.pi)).all()
    assert _agree(h, truth).all()
    # The result is angle or angle + pi.
    d = np.angle(np.exp(1j * (h - angle)))
    assert np.minimum(np.abs(d), np.pi - np.abs(d)).max() < 1e-9


def test_a_reversal_between_runs_gets_the_new_sign():
    """Walk east, vanish for a few frames, walk west: each run has its own sign."""
    n = 120
    truth = np.where(np.arange(n) < 60, 0.1, np.pi + 0.1)
    cx, cy = _walk(truth, 1.5, seed=2)
    present = np.ones(n, bool)
    present[58:62] = False
    cx[~present] = cy[~present] = np.nan
    angle = _mod_pi(truth + np.random.default_rng(3).normal(0, 0.05, n))
    h = resolve_heading(cx, cy, angle, present)
    assert np.isnan(h[~present]).all()
    assert _agree(h[present], truth[present]).all()


def test_a_sharp_turn_breaks_the_run():
    """A 115-degree turn in one frame: mod pi it looks like a 65-degree turn the other way."""
    n = 80
    truth = np.where(np.arange(n) < 40, 0.0, 2.0)
    cx, cy = _walk(truth, 1.5, seed=4)
    angle = _mod_pi(truth)
    h = resolve_heading(cx, cy, angle, np.ones(n, bool))
    assert _agree(h, truth).all()
    # Without the break, the turn is unwrapped the wrong way and one sign is voted for both.
    h = resolve_heading(cx, cy, angle, np.ones(n, bool), max_turn=np.pi)
    assert _agree(h, truth).mean() < 0.6


def test_skipped_frame_numbers_break_the_run():
    """North, then (after a gap in the frame numbers) south: mod pi the axis barely turns."""
    n = 80
    truth = np.where(np.arange(n) < 40, -np.pi / 2, np.pi / 2 + 0.2)
    cx, cy = _walk(truth, 1.5, seed=6)
    angle = _mod_pi(truth)
    frames = np.r_[np.arange(40), np.arange(50, 90)]
    assert _agree(resolve_heading(cx, cy, angle, np.ones(n, bool), frames=frames), truth).all()
    # As one run (consecutive frames), a single sign serves both halves.
    assert _agree(resolve_heading(cx, cy, angle, np.ones(n, bool)), truth).mean() < 0.6


def test_absent_frames_and_a_standing_run():
    n = 60
    truth = np.full(n, 2.0)
    cx, cy = _walk(truth, 2.0, seed=5)
    present = np.ones(n, bool)
    present[[0, 30, 31, 59]] = False
    # Frames 32-45 stand still: no vote, so that run keeps the sign nearest the previous one.
    cx[32:46], cy[32:46] = cx[32], cy[32]
    h = resolve_heading(cx, cy, _mod_pi(truth), present, lag=1)
    assert np.isnan(h[~present]).all() and np.isfinite(h[present]).all()
    assert _agree(h[1:30], truth[1:30]).all() and _agree(h[46:59], truth[46:59]).all()
    assert _agree(h[32:46], truth[32:46]).all()
    assert np.isnan(resolve_heading([], [], [], np.zeros(0, bool))).all()
    assert np.isnan(resolve_heading(cx, cy, _mod_pi(truth), np.zeros(n, bool))).all()


def test_bad_arguments_and_the_lag():
    with pytest.raises(ValueError, match="same length"):
        resolve_heading([1.0, 2.0], [1.0], [0.0, 0.0], [True, True])
    with pytest.raises(ValueError, match="lag"):
        resolve_heading([1.0], [1.0], [0.0], [True], lag=0)
    assert heading_lag(30) == 6 and heading_lag(2) == 1 and heading_lag(None) == 1


def test_round_masks_hold_the_heading_instead_of_flipping():
    n = 120
    truth = np.full(n, 0.4)
    cx, cy = _walk(truth, 2.0)
    angle = _mod_pi(truth.copy())
    elong = np.full(n, 2.5)
    # frames 50-69: the mask is nearly round and its axis is garbage (90 degrees off)
    angle[50:70] = _mod_pi(truth[50:70] + np.pi / 2)
    elong[50:70] = 1.05
    h = resolve_heading(cx, cy, angle, np.ones(n, bool), lag=2, elongation=elong)
    assert _agree(h, truth).all()
    # without the elongation the garbage axis breaks the run
    h_plain = resolve_heading(cx, cy, angle, np.ones(n, bool), lag=2)
    assert not _agree(h_plain[50:70], truth[50:70]).all()
