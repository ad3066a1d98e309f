"""The link-wise range screens agree with their dense (L × L) forms, entry for entry.

``ranges_at_epoch`` and ``contradicting_reporters`` work on the measured links only (a
1000-UAV round measures ~1.4 % of its pairs); the dense references below are the forms
they replaced, kept here as the second implementation they are checked against.
"""

from __future__ import annotations

import numpy as np
import pytest

from localization.ranges import contradicting_reporters, directed_links, ranges_at_epoch


def _dense_at_epoch(d, slot_s, p, v, sigma, sv):
    n = d.shape[0]
    seen = np.isfinite(d)
    np.fill_diagonal(seen, False)
    rx, tx = np.nonzero(seen)
    dp = p[rx] - p[tx]
    dist = np.linalg.norm(dp, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rate = np.einsum("ij,ij->i", dp, v[rx] - v[tx]) / dist
    dt = slot_s[tx]
    ok = np.isfinite(rate) & (dist > 0)
    out = d.copy()
    out[rx[ok], tx[ok]] = d[rx[ok], tx[ok]] - rate[ok] * dt[ok]
    sig = np.array(np.broadcast_to(np.asarray(sigma, dtype=np.float64), d.shape))
    svb = np.broadcast_to(np.asarray(sv, dtype=np.float64), (n,))
    sig[rx, tx] = np.sqrt(sig[rx, tx] ** 2 + (svb[rx] ** 2 + svb[tx] ** 2) * dt**2)
    return out, sig


def _dense_contradicting(d, sigma, k_sigma=8.0, slack_m=1.0, min_pairs=3):
    sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64), d.shape)
    both = np.isfinite(d) & np.isfinite(d.T)
    np.fill_diagonal(both, False)
    with np.errstate(invalid="ignore"):
        bad = both & (np.abs(d - d.T) > k_sigma * np.sqrt(sig**2 + sig.T**2) + slack_m)
    pairs = both.sum(axis=1)
    return np.flatnonzero((pairs >= min_pairs) & (bad.sum(axis=1) > 0.5 * pairs))


def _round(rng: np.random.Generator, n: int, fill: float) -> tuple[np.ndarray, np.ndarray]:
    """A sparse, asymmetric round: one-way and two-way links, a few liars."""
    p = rng.uniform(0, 800.0, (n, 3))
    d = np.linalg.norm(p[:, None] - p[None], axis=2) + 0.3 * rng.standard_normal((n, n))
    d[rng.random((n, n)) > fill] = np.inf
    liars = rng.choice(n, size=3, replace=False)
    d[liars] = np.where(np.isfinite(d[liars]), rng.uniform(1, 900, (3, n)), np.inf)
    np.fill_diagonal(d, 0.0)
    return d, p


@pytest.mark.parametrize("n", [6, 40, 150])
@pytest.mark.parametrize("fill", [0.1, 0.6])
def test_links_are_the_finite_off_diagonal_entries_in_row_major_order(rng, n, fill):
    d, _ = _round(rng, n, fill)
    d[0, 0] = np.inf  # a diagonal entry is never a link, whatever it holds
    seen = np.isfinite(d)
    np.fill_diagonal(seen, False)
    rx, tx = directed_links(d)
    want = np.nonzero(seen)
    np.testing.assert_array_equal(rx, want[0])
    np.testing.assert_array_equal(tx, want[1])


@pytest.mark.parametrize("n", [8, 120])
@pytest.mark.parametrize("sigma_kind", ["scalar", "matrix"])
def test_epoch_correction_matches_the_dense_form(rng, n, sigma_kind):
    d, p = _round(rng, n, 0.3)
    v = rng.normal(0, 8.0, (n, 3))
    p[1] = np.nan  # an unknown UAV: its links keep their value, their sigma widened
    v[2] = np.nan
    p[4] = p[5]  # coincident: no direction
    slots = rng.uniform(0, 0.06, n)
    sv = rng.uniform(0, 2.0, n)
    sigma = 0.4 if sigma_kind == "scalar" else rng.uniform(0.2, 1.0, (n, n))
    want = _dense_at_epoch(d, slots, p, v, sigma, sv)
    for links in (None, directed_links(d)):
        got = ranges_at_epoch(d, slots, p, v, sigma, velocity_std_mps=sv, links=links)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(g, w)
    assert not np.shares_memory(got[1], sigma)  # a new sigma, the caller's untouched


@pytest.mark.parametrize("n", [10, 200])
@pytest.mark.parametrize("sigma_kind", ["scalar", "matrix", "row"])
def test_contradiction_screen_matches_the_dense_form(rng, n, sigma_kind):
    d, _ = _round(rng, n, 0.5)
    sigma = {"scalar": 0.3, "matrix": rng.uniform(0.1, 1.0, (n, n)), "row": rng.uniform(0.1, 1.0, n)}[sigma_kind]
    if sigma_kind == "matrix":
        sigma[3, 4] = np.nan  # a link without a sigma: never a disagreement, in either form
    want = _dense_contradicting(d, sigma)
    assert want.size >= 1  # the liars are there to be found
    np.testing.assert_array_equal(contradicting_reporters(d, sigma), want)
    np.testing.assert_array_equal(contradicting_reporters(d, sigma, links=directed_links(d)), want)
    for kw in ({"k_sigma": 2.0}, {"slack_m": 50.0}, {"min_pairs": 20}):
        np.testing.assert_array_equal(contradicting_reporters(d, sigma, **kw), _dense_contradicting(d, sigma, **kw))


def test_contradiction_screen_skips_candidate_links_no_longer_measured(rng):
    d, _ = _round(rng, 60, 0.5)
    links = directed_links(d)
    cut = d.copy()
    liars = _dense_contradicting(d, 0.3)
    cut[liars, :] = np.inf  # their rows dropped after the links were listed
    cut[liars, liars] = 0.0
    np.testing.assert_array_equal(contradicting_reporters(cut, 0.3, links=links), _dense_contradicting(cut, 0.3))


def test_a_reporter_contradicted_by_exactly_half_of_its_pairs_is_kept():
    # UAV 0 measured both ways with 1..4; it disagrees with 1 and 2 (half): not "more than half"
    d = np.full((5, 5), 100.0)
    np.fill_diagonal(d, 0.0)
    d[0, 1] = d[0, 2] = 300.0
    assert contradicting_reporters(d, 0.3).tolist() == []
    d[0, 3] = 300.0  # three of four
    assert contradicting_reporters(d, 0.3).tolist() == [0]
    np.testing.assert_array_equal(_dense_contradicting(d, 0.3), [0])
