"""The truncated support of the sparse backend: the cubes' candidate tests against brute force over all pairs."""

from __future__ import annotations

import numpy as np
import pytest

from RobotSlicer.Logic.ot import support_index


@pytest.mark.parametrize(("block", "split"), [(None, False), (8.0, False), (30.0, True)])
def test_truncated_pairs_are_exactly_the_pairs_below_the_bound(block, split, monkeypatch):
    # block None: one global query; 8.0: the moving points split into cubes of 8 mm, each queried on its own;
    # split: cubes of 30 mm halved again and again (down to 8 points), each part with its own change of variables
    if block is not None:
        monkeypatch.setattr(support_index, "BLOCK_MIN_POINTS", 0)
    if split:
        monkeypatch.setattr(support_index, "SPLIT_TESTS", 0)
        monkeypatch.setattr(support_index, "SPLIT_MIN_POINTS", 8)
    rng = np.random.default_rng(0)
    p, q = rng.normal(size=(300, 3)) * 10, rng.normal(size=(280, 3)) * 10 + 3
    # potentials with a strong quadratic trend (moved into the positions by the change of variables) and noise
    fp = rng.normal(size=300) * 20 + p @ [1.0, -2.0, 0.5] + 0.2 * (p**2).sum(1)
    gq = rng.normal(size=280) * 20 - 150.0
    cost = ((p[:, None] - q[None]) ** 2).sum(-1) / 2
    bound = float(np.quantile(cost - fp[:, None] - gq[None], 0.05))
    i, j, gap_ij, fp2, gq2 = support_index.truncated_pairs(p, q, fp, gq, bound, *([] if block is None else [block]))
    got = set(zip(i.tolist(), j.tolist(), strict=True))
    assert len(got) == len(i)  # no duplicates
    gap = cost - fp2[:, None] - gq2[None]
    assert got == set(zip(*np.nonzero(gap <= bound), strict=True))  # exactly the pairs below the bound
    assert np.allclose(gap_ij, gap[i, j], rtol=0, atol=1e-8)  # and their gaps
    # potentials only ever raised, and only where a row or column would otherwise be empty (hard c-transform)
    assert np.all(fp2 >= fp - 1e-9) and np.all(gq2 >= gq - 1e-9)
    assert np.bincount(i, minlength=300).min() > 0 and np.bincount(j, minlength=280).min() > 0
    assert np.all(gap.min(1)[fp2 > fp + 1e-9] <= 1e-6)  # a raised row reaches gap 0 at its best pair
    if split:  # the parts are many more than the cubes of 30 mm
        cubes = int(support_index.cell_index(p, p.min(0), block).max()) + 1
        assert len(support_index.BlockIndex(p, q, fp2, gq2, bound, block=block).cubes) > 5 * cubes


@pytest.mark.parametrize("split", [False, True])
def test_block_index_queries_at_moved_potentials_are_exact(monkeypatch, split):
    # the candidates stored by a support's index (built at fp, gq) give exactly the pairs below the bound of any moving
    # or fixed points at potentials that moved by less than its slack (brute force over all pairs), and refuse
    # (None) once they moved by more; split: the cubes halved down to 16 points (parts with their own variables)
    monkeypatch.setattr(support_index, "BLOCK_MIN_POINTS", 0)
    if split:
        monkeypatch.setattr(support_index, "SPLIT_TESTS", 0)
        monkeypatch.setattr(support_index, "SPLIT_MIN_POINTS", 16)
    rng = np.random.default_rng(5)
    p, q = rng.uniform(-100, 100, (1500, 3)), rng.uniform(-100, 100, (1400, 3))
    fp, gq = rng.normal(size=1500) * 5 + p @ [0.5, 0.0, -0.3], rng.normal(size=1400) * 5
    bound, slack = 150.0, 25.0
    index = support_index.BlockIndex(p, q, fp, gq, bound, slack, block=30.0)
    assert len(index.cubes) > 100  # many cubes, each with the fixed points near it only
    assert sum(len(c.cand) for c in index.cubes) < 0.2 * len(index.cubes) * len(q)
    rows, cols = rng.choice(1500, 200, replace=False), rng.choice(1400, 150, replace=False)
    moved_rows = np.zeros(1500, bool)
    moved_rows[rows] = True
    fp2, gq2 = fp + rng.uniform(-4, 4, 1500), gq + rng.uniform(-4, 4, 1400)  # every point drifts a little,
    fp2[rows] += rng.uniform(0, 8, 200)  # the moved ones rise: max dfp + max dgq <= 24 < slack
    gq2[cols] += rng.uniform(0, 8, 150)
    cost = ((p[:, None] - q[None]) ** 2).sum(-1) / 2
    below = cost - fp2[:, None] - gq2[None] <= bound
    for (i, j, gap), want in ((index.query_rows(rows, fp2, gq2), below & moved_rows[:, None]),
                              (index.query_cols(cols, fp2, gq2, ~moved_rows),
                               below & ~moved_rows[:, None] & np.isin(np.arange(1400), cols)[None])):
        assert want.sum() > 300 and len(i) == want.sum() and want[i, j].all()  # exactly the pairs, once each
        assert np.allclose(gap, cost[i, j] - fp2[i] - gq2[j], rtol=0, atol=1e-8)
    fp2[rows[0]] += 30.0
    gq2[cols[0]] += 30.0
    assert index.query_rows(rows, fp2, gq2) is None and index.query_cols(cols, fp2, gq2, ~moved_rows) is None


def test_pairs_stop_at_their_limit_without_testing_the_cubes_left(monkeypatch):
    """A support denser than allowed (blur comparable to the clouds) is refused after about ``limit`` pairs, not
    built whole and refused afterwards: the cubes after the limit are not tested."""
    monkeypatch.setattr(support_index, "BLOCK_MIN_POINTS", 0)
    rng = np.random.default_rng(1)
    p, q = rng.normal(size=(400, 3)) * 10, rng.normal(size=(400, 3)) * 10
    fp, gq = np.zeros(400), np.zeros(400)
    index = support_index.BlockIndex(p, q, fp, gq, 1e6, block=4.0)  # every pair is below the bound
    assert len(index.cubes) > 10
    i, j, _ = index.pairs()
    assert i.size == 400 * 400
    tested = []
    original = support_index.sparse_kernels.candidate_pairs
    monkeypatch.setattr(support_index.sparse_kernels, "candidate_pairs",
                        lambda *args: tested.append(1) or original(*args))
    assert index.pairs(limit=10_000) is None
    assert len(tested) < len(index.cubes) / 2
    assert index.pairs(limit=400 * 400) is not None
    assert support_index.indexed_pairs(p, q, fp, gq, 1e6, block=4.0, limit=10_000) is None
