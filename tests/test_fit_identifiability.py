"""Identifiability (Brun et al. 2001): collinearity index and selection on known matrices."""

from __future__ import annotations

import numpy as np

from preterm_lung_sim.fitting import identifiability as ident


def test_collinearity_index_limits():
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(200, 3)))
    assert abs(ident.collinearity_index(q * [1.0, 5.0, 0.1]) - 1.0) < 1e-9  # orthogonal: 1
    a = rng.normal(size=200)
    b = a + 0.01 * rng.normal(size=200)  # 1% independent
    g = ident.collinearity_index(np.column_stack([a, b]))
    assert 50 < g < 500
    assert ident.collinearity_index(np.column_stack([a, 2 * a])) > 1e6


def test_selection_drops_the_collinear_and_the_uninformed():
    rng = np.random.default_rng(1)
    n = 500
    a, b, c, d = rng.normal(size=(4, n))
    dy = np.column_stack([a, b, a + 0.02 * c, 1e-3 * d, c])  # x2 ~ x0; x3 tiny
    names = ["forced", "b", "copy_of_forced", "tiny", "c"]
    weights = np.full(n, 1.0)  # noise SD 1
    res = ident.select(names, dy, weights, np.ones(n), np.full(5, 1.0), forced=["forced"])
    by = {r.name: r for r in res.ranked}
    assert by["forced"].selected and by["forced"].forced
    assert by["b"].selected and by["c"].selected
    assert not by["copy_of_forced"].selected and "collinear" in by["copy_of_forced"].reason
    assert not by["tiny"].selected and "below the noise" in by["tiny"].reason
    assert res.gamma_selected < ident.GAMMA_MAX
    assert [r.rank for r in res.ranked] == sorted(r.rank for r in res.ranked)


def test_noise_decides_what_is_informed():
    rng = np.random.default_rng(2)
    n = 400
    dy = rng.normal(size=(n, 2)) * [1.0, 0.05]
    loud = ident.select(["a", "b"], dy, np.full(n, 1.0 / 10.0), np.ones(n), np.ones(2), [])
    quiet = ident.select(["a", "b"], dy, np.full(n, 1.0 / 0.01), np.ones(n), np.ones(2), [])
    assert loud.selected == ["a"]
    assert sorted(quiet.selected) == ["a", "b"]
