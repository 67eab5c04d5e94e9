"""S-DTW: hand-computed cases, the brute-force definition, and the fast engine's exactness."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from collage.errors import UserError
from collage.retrieval.blocks import single_threaded_blas
from collage.retrieval.engine import (
    AUTO_PRUNE_DIMS,
    AUTO_PRUNE_MIN_FRAMES,
    EngineOptions,
    auto_prune_dims,
    search,
)
from collage.retrieval.sdtw import SDTWParams, cost_matrix, sdtw_costs, sdtw_pair

FAST = EngineOptions(progress=False)


def dtw_pinned(c: np.ndarray, pattern: str) -> float:
    """Plain DTW with both ends pinned, straight from the definition (tests only)."""
    n, m = c.shape
    d = np.full((n, m), np.inf)
    d[0, 0] = c[0, 0]
    if pattern == "symmetric":
        for j in range(1, m):
            d[0, j] = d[0, j - 1] + c[0, j]
    for i in range(1, n):
        for j in range(m):
            if pattern == "strap":
                steps = [
                    d[i - 1, j - 1] if j >= 1 else np.inf,
                    d[i - 1, j - 2] if j >= 2 else np.inf,
                ]
            else:
                steps = [d[i - 1, j - 1] if j >= 1 else np.inf, d[i - 1, j]]
                steps.append(d[i, j - 1] if j >= 1 else np.inf)
            d[i, j] = c[i, j] + min(steps)
    return float(d[n - 1, m - 1])


def brute_force(c: np.ndarray, pattern: str) -> float:
    """min over all (s, e) of DTW(X, Y[s:e + 1]): the S-DTW definition."""
    m = c.shape[1]
    return min(dtw_pinned(c[:, s : e + 1], pattern) for s in range(m) for e in range(s, m))


def col(v: list[float]) -> np.ndarray:
    return np.asarray(v, dtype=np.float32)[:, None]


# x = [0, 1], y = [5, 0, 3, 1, 9], cost |x - y|:
#   row 0: 5 0 3 1 9          strap row 1: inf 6 2 0 9   -> best 0 at j=3, from start 1
#   row 1: 4 1 2 0 8      symmetric row 1: 9   1 2 1 9   -> best 1 at j=1 (first), start 1
X1, Y1 = col([0, 1]), col([5, 0, 3, 1, 9])


def test_hand_strap() -> None:
    a = sdtw_pair(X1, Y1, SDTWParams("strap"))
    assert a is not None
    assert (a.cost, a.start, a.end) == (0.0, 1, 4)  # spans 3 = 2n - 1 frames


def test_hand_symmetric() -> None:
    a = sdtw_pair(X1, Y1, SDTWParams("symmetric"))
    assert a is not None
    assert (a.cost, a.start, a.end) == (1.0, 1, 2)


def test_hand_squared() -> None:
    # squares: row 0 25 0 9 1 81, row 1 16 1 4 0 64; strap j=3: 0 + min(9, 0) = 0.
    a = sdtw_pair(X1, Y1, SDTWParams("strap", "sqeuclidean"))
    assert a is not None and (a.cost, a.start, a.end) == (0.0, 1, 4)
    b = sdtw_pair(col([0, 2]), col([1, 2]), SDTWParams("symmetric", "sqeuclidean"))
    # row 0: 1 4; row 1: 9+1=10, 0+min(1, 4, 10)=1 -> cost 1, match [0, 2)
    assert b is not None and (b.cost, b.start, b.end) == (1.0, 0, 2)


def test_no_wraparound_at_column_zero() -> None:
    # STRAP's back-tracking at (1, 1) compares D[0, -1] (the last column) with D[0, 0];
    # here the last column is the cheapest first-row cell, the start must still be 0.
    x, y = col([0, 1]), col([2, 1, 0])
    a = sdtw_pair(x, y, SDTWParams("strap"))
    assert a is not None and (a.cost, a.start, a.end) == (2.0, 0, 2)


def test_short_episode() -> None:
    x, y = col([0, 1, 2]), col([0, 1])
    assert sdtw_pair(x, y, SDTWParams("strap")) is None  # a strap match needs n frames
    a = sdtw_pair(x, y, SDTWParams("symmetric"))
    assert a is not None and a.cost == pytest.approx(1.0) and (a.start, a.end) == (0, 2)


def test_cost_clamped_before_sqrt() -> None:
    x = np.full((3, 8), 0.1, dtype=np.float32)
    c = cost_matrix(x, x)
    assert np.isfinite(c).all() and (c >= 0).all()


small = st.integers(min_value=-3, max_value=3)


@st.composite
def pairs(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    n = draw(st.integers(1, 4))
    m = draw(st.integers(1, 7))
    d = draw(st.integers(1, 2))
    x = np.array(draw(st.lists(small, min_size=n * d, max_size=n * d)), dtype=np.float32)
    y = np.array(draw(st.lists(small, min_size=m * d, max_size=m * d)), dtype=np.float32)
    return x.reshape(n, d), y.reshape(m, d)


@pytest.mark.parametrize("pattern", ["strap", "symmetric"])
@pytest.mark.parametrize("metric", ["euclidean", "sqeuclidean"])
@settings(max_examples=60, deadline=None)
@given(xy=pairs())
def test_matches_brute_force(pattern: str, metric: str, xy: tuple[np.ndarray, np.ndarray]) -> None:
    x, y = xy
    params = SDTWParams(pattern, metric)  # type: ignore[arg-type]
    c = cost_matrix(x, y, squared=params.squared)
    expected = brute_force(c, pattern)
    a = sdtw_pair(x, y, params)
    if not np.isfinite(expected):
        assert a is None
        return
    assert a is not None
    assert a.cost == pytest.approx(expected, rel=1e-9, abs=1e-12)
    # the reported span really achieves the cost, and respects the pattern's span limits
    assert dtw_pinned(c[:, a.start : a.end], pattern) == pytest.approx(a.cost, rel=1e-9, abs=1e-12)
    if pattern == "strap":
        assert len(x) <= a.end - a.start <= 2 * len(x) - 1


def _prior(rng: np.random.Generator, n_ep: int, dim: int) -> tuple[np.ndarray, np.ndarray]:
    lengths = rng.integers(3, 40, n_ep)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    steps = rng.normal(size=(int(offsets[-1]), dim)).astype(np.float32)
    return steps.cumsum(axis=0).astype(np.float32) * 0.1, offsets


def _reference(queries, vectors, offsets, k, params):  # type: ignore[no-untyped-def]
    with single_threaded_blas():  # many tiny products
        return _reference_loop(queries, vectors, offsets, k, params)


def _reference_loop(queries, vectors, offsets, k, params):  # type: ignore[no-untyped-def]
    out = []
    for q in queries:
        hits = []
        for e in range(len(offsets) - 1):
            a = sdtw_pair(q, vectors[offsets[e] : offsets[e + 1]], params)
            if a is not None:
                hits.append((a.cost, e, a.start, a.end))
        out.append(sorted(hits)[:k])
    return out


def _as_tuples(res):  # type: ignore[no-untyped-def]
    return [[(h.cost, h.episode, h.start, h.end) for h in hits] for hits in res]


@pytest.mark.parametrize("pattern", ["strap", "symmetric"])
@pytest.mark.parametrize("metric", ["euclidean", "sqeuclidean"])
def test_engine_equals_reference(pattern: str, metric: str) -> None:
    rng = np.random.default_rng(1)
    vectors, offsets = _prior(rng, 60, 24)
    # near-duplicates of one episode: float32 costs tie where float64 ones do not
    base = vectors[offsets[5] : offsets[6]]
    dup = [base + rng.normal(scale=1e-6, size=base.shape).astype(np.float32) for _ in range(8)]
    vectors = np.concatenate([vectors, *dup])
    offsets = np.concatenate([offsets, offsets[-1] + np.cumsum([len(d) for d in dup])])
    queries = [vectors[offsets[5] + 1 : offsets[5] + 4] + 0.01, rng.normal(size=(5, 24)) * 0.3]
    queries = [q.astype(np.float32) for q in queries]
    params = SDTWParams(pattern, metric)  # type: ignore[arg-type]
    ref = _reference(queries, vectors, offsets, 7, params)
    # small blocks so episodes span several GEMM blocks and query groups
    opts = EngineOptions(progress=False, block_bytes=24 * 4 * 50, query_rows=4)
    assert _as_tuples(search(queries, vectors, offsets, 7, params, opts)) == ref
    assert _as_tuples(search(queries, vectors, offsets, 7, params, FAST)) == ref


@pytest.mark.parametrize("pattern", ["strap", "symmetric"])
@pytest.mark.parametrize("dims", [1, 4, 24])
def test_pruned_equals_reference(pattern: str, dims: int) -> None:
    rng = np.random.default_rng(4)
    vectors, offsets = _prior(rng, 80, 24)
    base = vectors[offsets[7] : offsets[8]]
    dup = [base + rng.normal(scale=1e-6, size=base.shape).astype(np.float32) for _ in range(6)]
    vectors = np.concatenate([vectors, *dup])
    offsets = np.concatenate([offsets, offsets[-1] + np.cumsum([len(d) for d in dup])])
    queries = [vectors[offsets[7] : offsets[7] + 3] + 0.01, vectors[offsets[40] + 1 :][:5]]
    queries = [q.astype(np.float32) for q in queries]
    params = SDTWParams(pattern)  # type: ignore[arg-type]
    ref = _reference(queries, vectors, offsets, 6, params)
    opts = EngineOptions(progress=False, prune_dims=dims, block_bytes=24 * 4 * 40)
    assert _as_tuples(search(queries, vectors, offsets, 6, params, opts)) == ref


@pytest.mark.parametrize("pattern", ["strap", "symmetric"])
def test_blocks_side_by_side_give_the_one_thread_result(pattern: str) -> None:
    """Blocks run concurrently on serial kernels (`blocks.map_blocks`) when numba has
    several threads, one after another on the parallel kernels with one: same kernels'
    arithmetic, same top-k, on the full scan and the pruned path."""
    import numba

    from collage.retrieval import kernels, prune

    rng = np.random.default_rng(11)
    vectors, offsets = _prior(rng, 70, 24)
    queries = [vectors[offsets[3] + 1 : offsets[3] + 6] + 0.02, rng.normal(size=(4, 24)) * 0.3]
    queries = [q.astype(np.float32) for q in queries]
    params = SDTWParams(pattern)  # type: ignore[arg-type]
    ref = _reference(queries, vectors, offsets, 5, params)
    found: dict[tuple[int, object], object] = {}
    old = numba.get_num_threads()
    try:
        for threads in sorted({1, min(3, numba.config.NUMBA_NUM_THREADS)}):
            numba.set_num_threads(threads)
            for dims in (0, 4):
                opts = EngineOptions(progress=False, prune_dims=dims, block_bytes=24 * 4 * 45)
                hits = search(queries, vectors, offsets, 5, params, opts)
                found[threads, dims] = _as_tuples(hits)
            # a projection built in many blocks of rows
            proj = prune.build_projection(vectors, offsets, 4, block_rows=50, progress=False)
            opts = EngineOptions(progress=False, prune_dims=4)
            hits = search(queries, vectors, offsets, 5, params, opts, projection=proj)
            found[threads, "built in blocks"] = _as_tuples(hits)
    finally:
        numba.set_num_threads(old)
    assert all(v == ref for v in found.values())
    # the two compiled variants of a kernel compute the same floats
    x = queries[0]
    y = vectors[: offsets[10]]
    g = x @ y.T
    xx = np.einsum("ij,ij->i", x, x).astype(np.float32)
    args = (
        g,
        xx,
        kernels.SERIAL.sqnorms(y).astype(np.float32),
        np.array([0], dtype=np.int64),
        np.array([len(x)], dtype=np.int64),
        offsets[:10].astype(np.int64),
        offsets[1:11].astype(np.int64),
    )
    assert np.array_equal(kernels.SERIAL.sqnorms(y), kernels.PARALLEL.sqnorms(y))
    for a, b in zip(
        kernels.SERIAL.block_sdtw(*args, params.pattern_id, False),
        kernels.PARALLEL.block_sdtw(*args, params.pattern_id, False),
        strict=True,
    ):
        assert np.array_equal(a, b)


def _devices() -> list[str]:
    torch = pytest.importorskip("torch")
    return ["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"]


@pytest.mark.parametrize("pattern", ["strap", "symmetric"])
@pytest.mark.parametrize("kind", ["walk", "iid", "far", "copies"])
def test_error_radius_bounds_the_float32_path(pattern: str, kind: str) -> None:
    # the radius (with each pair's smallest computed distance) holds on every pair:
    # random walks, i.i.d. frames, large norms with small differences, exact copies
    from collage.retrieval.engine import _path_len, _scan, error_radius

    rng = np.random.default_rng(11)
    if kind == "iid":
        offsets = np.arange(0, 30 * 25 + 1, 25)
        vectors = rng.normal(size=(int(offsets[-1]), 64)).astype(np.float32)
    else:
        vectors, offsets = _prior(rng, 30, 64)
    if kind == "far":
        vectors = vectors + np.float32(40.0)
    q = vectors[offsets[2] : offsets[2] + 6].copy()
    if kind != "copies":
        q += rng.normal(scale=0.05, size=q.shape).astype(np.float32)
    params = SDTWParams(pattern)  # type: ignore[arg-type]
    costs, y_max, low = _scan([q], vectors, offsets, params, EngineOptions(progress=False))
    ok = np.isfinite(costs[0])
    lengths = np.diff(offsets)[ok]
    r = error_radius(
        q, y_max[ok], _path_len(params, len(q), lengths), costs[0][ok], params, low[0][ok]
    )
    loose = error_radius(q, y_max[ok], _path_len(params, len(q), lengths), costs[0][ok], params)
    assert (r <= loose).all() and (r > 0).all()
    exact = [
        sdtw_pair(q, vectors[offsets[e] : offsets[e + 1]], params).cost  # type: ignore[union-attr]
        for e in np.flatnonzero(ok)
    ]
    assert (np.abs(costs[0][ok] - np.array(exact)) <= r).all()


@pytest.mark.parametrize("pattern", ["strap", "symmetric"])
def test_pruned_exact_ties_at_rank_k(pattern: str, caplog: pytest.LogCaptureFixture) -> None:
    # 8 exact copies of one episode tie at the k-th cost: the episode index decides, as in
    # the reference; and the bound leaves only a few episodes for the float64 re-score
    rng = np.random.default_rng(9)
    vectors, offsets = _prior(rng, 120, 16)
    base = vectors[offsets[5] : offsets[6]]
    vectors = np.concatenate([vectors, *[base] * 8])
    offsets = np.concatenate([offsets, offsets[-1] + len(base) * np.arange(1, 9)])
    queries = [base[1:4] + np.float32(0.02)]
    params = SDTWParams(pattern)  # type: ignore[arg-type]
    ref = _reference(queries, vectors, offsets, 5, params)
    assert len({round(c[0], 12) for c in ref[0]}) < len(ref[0])  # ties inside the top-k
    opts = EngineOptions(progress=False, prune_dims=4)
    with caplog.at_level("DEBUG", logger="collage.retrieval.engine"):
        assert _as_tuples(search(queries, vectors, offsets, 5, params, opts)) == ref
    rescored = [
        int(r.getMessage().split(", ")[-1].split()[0])
        for r in caplog.records
        if r.getMessage().startswith("pruned")
    ]
    assert rescored and rescored[0] < 5 + max(16, 5)


@pytest.mark.parametrize("device", _devices())
@pytest.mark.parametrize("pattern", ["strap", "symmetric"])
def test_torch_path_equals_reference(pattern: str, device: str) -> None:
    rng = np.random.default_rng(2)
    vectors, offsets = _prior(rng, 40, 16)
    queries = [vectors[offsets[3] + 2 : offsets[3] + 8].copy(), vectors[:4] * 0.5]
    params = SDTWParams(pattern)  # type: ignore[arg-type]
    opts = EngineOptions(backend="torch", device=device, progress=False, block_bytes=16 * 4 * 100)
    ref = _reference(queries, vectors, offsets, 5, params)
    assert _as_tuples(search(queries, vectors, offsets, 5, params, opts)) == ref


def test_inexact_path_close_to_reference() -> None:
    rng = np.random.default_rng(3)
    vectors, offsets = _prior(rng, 30, 8)
    q = [vectors[offsets[2] : offsets[2] + 3].copy()]
    ref = _reference(q, vectors, offsets, 3, SDTWParams())
    got = search(q, vectors, offsets, 3, None, EngineOptions(exact=False, progress=False))[0]
    assert [(h.episode, h.start, h.end) for h in got] == [r[1:] for r in ref[0]]
    # float32 cross-terms: √(rounding) near zero distance, hence the absolute tolerance
    assert [h.cost for h in got] == pytest.approx([r[0] for r in ref[0]], rel=1e-4, abs=1e-2)


def test_ties_broken_by_episode_then_start() -> None:
    ep = col([0, 1, 2, 3])
    vectors = np.concatenate([ep, ep, ep])
    offsets = np.array([0, 4, 8, 12])
    hits = search([col([1, 2])], vectors, offsets, 3, None, FAST)[0]
    assert [(h.cost, h.episode, h.start) for h in hits] == [(0.0, 0, 1), (0.0, 1, 1), (0.0, 2, 1)]


def test_sdtw_costs_empty() -> None:
    assert sdtw_costs(np.zeros((0, 3))) is None


def test_bad_queries() -> None:
    vectors, offsets = col([0, 1, 2]), np.array([0, 3])
    with pytest.raises(UserError, match="NaN"):
        search([col([np.nan, 1])], vectors, offsets, 1, None, FAST)
    with pytest.raises(UserError, match="dimension"):
        search([np.zeros((2, 4), np.float32)], vectors, offsets, 1, None, FAST)
    with pytest.raises(UserError, match="empty"):
        search([np.zeros((0, 1), np.float32)], vectors, offsets, 1, None, FAST)
    bad = vectors.copy()
    bad[1, 0] = np.inf
    with pytest.raises(UserError, match="episode 0"):
        search([col([0, 1])], bad, offsets, 1, None, FAST)
    with pytest.raises(UserError, match="pattern"):
        SDTWParams("itakura")  # type: ignore[arg-type]
    # the same in a later block of many, whichever thread computed it
    many = np.tile(col([0, 1, 2, 3]), (20, 1))
    many[13 * 4 + 2, 0] = np.nan
    opts = EngineOptions(progress=False, block_bytes=4 * 4 * 2, prune_dims=0)
    with pytest.raises(UserError, match="episode 13"):
        search([col([1, 2])], many, np.arange(0, 81, 4), 2, None, opts)


@st.composite
def priors(draw: st.DrawFn) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, int]:
    d = draw(st.integers(1, 3))
    lengths = draw(st.lists(st.integers(1, 9), min_size=1, max_size=8))
    total = sum(lengths)
    vals = draw(st.lists(small, min_size=total * d, max_size=total * d))
    vectors = np.array(vals, dtype=np.float32).reshape(total, d)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    n_q = draw(st.integers(1, 3))
    queries = []
    for _ in range(n_q):
        n = draw(st.integers(1, 4))
        q = draw(st.lists(small, min_size=n * d, max_size=n * d))
        queries.append(np.array(q, dtype=np.float32).reshape(n, d))
    return queries, vectors, offsets, draw(st.integers(1, 4))


@pytest.mark.parametrize("pattern", ["strap", "symmetric"])
@settings(max_examples=40, deadline=None)
@given(data=priors())
def test_engine_property(pattern: str, data) -> None:  # type: ignore[no-untyped-def]
    # small integers: exact cost ties between episodes and starts are common
    queries, vectors, offsets, k = data
    params = SDTWParams(pattern)  # type: ignore[arg-type]
    ref = _reference(queries, vectors, offsets, k, params)
    assert _as_tuples(search(queries, vectors, offsets, k, params, FAST)) == ref
    pruned = EngineOptions(progress=False, prune_dims=1)
    assert _as_tuples(search(queries, vectors, offsets, k, params, pruned)) == ref


@pytest.mark.parametrize("pattern", ["strap", "symmetric"])
@settings(max_examples=25, deadline=None)
@given(data=priors(), dims=st.integers(1, 3))
def test_lower_bounds_never_exceed_reference(pattern: str, data, dims: int) -> None:  # type: ignore[no-untyped-def]
    from collage.retrieval import prune

    queries, vectors, offsets, _ = data
    proj = prune.build_projection(vectors, offsets, dims, progress=False)
    lb = prune.lower_bounds(queries, proj, offsets, progress=False)
    params = SDTWParams(pattern)  # type: ignore[arg-type]
    for qi, q in enumerate(queries):
        for e in range(len(offsets) - 1):
            a = sdtw_pair(q, vectors[offsets[e] : offsets[e + 1]], params)
            if a is not None:
                assert lb[qi, e] <= a.cost


def test_projection_reused_and_fallback() -> None:
    from collage.retrieval import prune

    rng = np.random.default_rng(5)
    vectors, offsets = _prior(rng, 50, 12)
    queries = [vectors[offsets[9] : offsets[9] + 4].copy(), rng.normal(size=(3, 12)) * 5]
    queries = [q.astype(np.float32) for q in queries]
    proj = prune.build_projection(vectors, offsets, 4, progress=False)
    ref = _reference(queries, vectors, offsets, 3, SDTWParams())
    got = search(queries, vectors, offsets, 3, None, FAST, projection=proj)
    assert _as_tuples(got) == ref
    other = prune.build_projection(vectors[:100], np.array([0, 100]), 4, progress=False)
    with pytest.raises(ValueError, match="another prior"):
        search(queries, vectors, offsets, 3, None, FAST, projection=other)


def test_pruned_survivors_rescored(caplog: pytest.LogCaptureFixture) -> None:
    # a cluster of 60 near-copies: the 19 best bounds cannot hold it, so survivors of the
    # bound go through the chunked fast pass and the radius re-rank
    rng = np.random.default_rng(6)
    vectors, offsets = _prior(rng, 140, 8)
    base = rng.normal(size=(20, 8)).astype(np.float32)
    copies = [base + rng.normal(scale=0.05, size=base.shape).astype(np.float32) for _ in range(60)]
    vectors = np.concatenate([vectors, *copies])
    offsets = np.concatenate([offsets, offsets[-1] + 20 * np.arange(1, 61)])
    queries = [base[2:8] + np.float32(0.01), base[10:16].copy()]
    for pattern in ("strap", "symmetric"):
        params = SDTWParams(pattern)  # type: ignore[arg-type]
        ref = _reference(queries, vectors, offsets, 3, params)
        opts = EngineOptions(progress=False, prune_dims=4, block_bytes=8 * 4 * 50)
        caplog.clear()
        with caplog.at_level("DEBUG", logger="collage.retrieval.engine"):
            got = search(queries, vectors, offsets, 3, params, opts)
        assert _as_tuples(got) == ref
        scored = [r.getMessage() for r in caplog.records if r.getMessage().startswith("pruned")]
        assert scored and all(" + 0 " not in m for m in scored)


def test_pruning_is_automatic_only_for_large_priors() -> None:
    # Only the shape matters: broadcast views cost no memory.
    large = np.broadcast_to(np.float32(0), (AUTO_PRUNE_MIN_FRAMES, 768))
    small = np.broadcast_to(np.float32(0), (AUTO_PRUNE_MIN_FRAMES - 1, 768))
    narrow = np.broadcast_to(np.float32(0), (AUTO_PRUNE_MIN_FRAMES, AUTO_PRUNE_DIMS))
    auto = EngineOptions(progress=False)
    assert auto_prune_dims(large, auto) == AUTO_PRUNE_DIMS
    assert auto_prune_dims(small, auto) == 0
    assert auto_prune_dims(narrow, auto) == 0
    assert auto_prune_dims(large, EngineOptions(prune_dims=0)) == 0
    assert auto_prune_dims(small, EngineOptions(prune_dims=16)) == 16


def _tied_prior(rng: np.random.Generator, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """A prior whose episodes come in runs of exact copies (float64 costs tie exactly, the
    order falls to episode index), of lengths 3-39 frames, one longer than small blocks."""
    vectors, offsets = _prior(rng, 30, dim)
    eps = [vectors[offsets[e] : offsets[e + 1]] for e in range(len(offsets) - 1)]
    eps.insert(10, rng.normal(size=(120, dim)).astype(np.float32))  # longer than a block
    out = []
    for i, ep in enumerate(eps):
        out += [ep] * (1 + i % 3)  # runs of 1, 2 and 3 copies
    lengths = [len(ep) for ep in out]
    return np.concatenate(out), np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)


@pytest.mark.parametrize("pattern", ["strap", "symmetric"])
def test_blocked_scan_equals_unblocked_with_ties_at_block_edges(pattern: str) -> None:
    """Blocks of whole episodes (never split), from one episode each to the whole prior:
    block edges fall inside runs of exact copies, and the top-k is the unblocked one and
    the reference's, ties in (episode, start) order included."""
    from collage.retrieval.blocks import episode_blocks

    rng = np.random.default_rng(21)
    dim = 8
    vectors, offsets = _tied_prior(rng, dim)
    queries = [
        vectors[offsets[4] : offsets[4] + 3] + 0.01,
        vectors[offsets[20] + 1 : offsets[20] + 5] - 0.02,
        rng.normal(size=(3, dim)) * 0.2,
    ]
    queries = [q.astype(np.float32) for q in queries]
    params = SDTWParams(pattern)  # type: ignore[arg-type]
    k = 9  # runs of up to 3 tied copies: ties straddle rank k
    ref = _reference(queries, vectors, offsets, k, params)
    whole = EngineOptions(progress=False, block_bytes=1 << 40, prune_dims=0)
    unblocked = search(queries, vectors, offsets, k, params, whole)
    assert _as_tuples(unblocked) == ref
    assert any(a[0] == b[0] for hits in ref for a, b in itertools.pairwise(hits))  # real ties
    row_bytes = dim * 4 * 3  # the engine's block rows are max(dim, query rows) * 4 bytes
    for rows in (1, 7, 40, 41, 100, 119, 500):
        blocks = episode_blocks(offsets, rows)
        assert [a for a, _ in blocks[1:]] == [b for _, b in blocks[:-1]]  # consecutive
        assert all(b - a == 1 or offsets[b] - offsets[a] <= rows for a, b in blocks)
        opts = EngineOptions(progress=False, block_bytes=rows * row_bytes, prune_dims=0)
        assert search(queries, vectors, offsets, k, params, opts) == unblocked


def test_read_rows_gives_mapped_pages_back(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A scan through `read_rows` keeps the memory map's resident pages to about a block;
    slicing the map and copying keeps every page it touched (the 23 GB-prior problem)."""
    from collage.retrieval.blocks import read_rows, release_pages

    status = Path("/proc/self/status")
    if not status.is_file():
        pytest.skip("needs Linux /proc")

    def rss_file() -> int:
        line = next(x for x in status.read_text().splitlines() if x.startswith("RssFile:"))
        return int(line.split()[1]) * 1024

    rows, dim = 16384, 512  # 32 MiB
    path = tmp_path / "v.npy"
    np.save(path, np.arange(rows * dim, dtype=np.float32).reshape(rows, dim))
    for block, release in ((1024, True), (3, True), (1024, False)):  # 2 MiB, 6 KiB reads
        mm = np.load(path, mmap_mode="r")
        before = rss_file()
        total = 0.0
        for r0 in range(0, rows, block):
            y = read_rows(mm, r0, r0 + block) if release else np.array(mm[r0 : r0 + block])
            assert y.dtype == np.float32 and y.flags.c_contiguous
            total += float(y[:, 0].sum())
        grown = rss_file() - before
        assert total == float(np.arange(0, rows * dim, dim, dtype=np.float64).sum())
        if release:  # small reads too: the kernel's fault-around maps their neighbours
            assert grown < 8 << 20, (block, grown)
        else:
            assert grown > 24 << 20, grown
        del mm
    # a strided sample (the projection's) maps much of the file; release_pages drops it
    mm = np.load(path, mmap_mode="r")
    before = rss_file()
    np.array(mm[::64])
    assert rss_file() - before > 16 << 20
    release_pages(mm)
    assert rss_file() - before < 1 << 20
    del mm
    # not a read-only map: a plain array (no copy), a copy-on-write map left alone
    a = np.ones((4, 3), dtype=np.float32)
    assert read_rows(a, 1, 3).base is a
    cow = np.load(path, mmap_mode="c")
    assert np.array_equal(read_rows(cow, 0, 2), np.asarray(cow[:2]))
