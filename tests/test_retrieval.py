"""Retrieval above the kernel: K split, shards, language, per-state, tables, retrieved sets."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from collage.data.episode import Camera, Dataset, Episode, Provenance, episode_fingerprint
from collage.errors import UserError
from collage.features.types import FrameEmbeddings
from collage.retrieval import (
    EngineOptions,
    LanguageParams,
    Match,
    TargetSegment,
    merge_shards,
    read_matches,
    retrieve_language,
    retrieve_states,
    retrieve_subtrajectories,
    segment_episodes,
    split_k,
    spread_budget,
    write_matches,
)
from collage.retrieval.materialize import iter_windows, window_indices

OPTS = EngineOptions(progress=False)


def embeddings(
    lengths: list[int], dim: int, seed: int, *, per_episode: bool = False, prefix: str = "demo"
) -> FrameEmbeddings:
    rng = np.random.default_rng(seed)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    v = rng.normal(size=(int(offsets[-1]), dim)).astype(np.float32).cumsum(axis=0) * 0.1
    return FrameEmbeddings(
        v.astype(np.float32),
        offsets,
        tuple(f"{prefix}_{i}" for i in range(len(lengths))),
        "enc",
        "fp",
        per_episode,
    )


def shard(fe: FrameEmbeddings, e0: int, e1: int) -> FrameEmbeddings:
    r0, r1 = int(fe.offsets[e0]), int(fe.offsets[e1])
    return FrameEmbeddings(
        fe.vectors[r0:r1],
        fe.offsets[e0 : e1 + 1] - r0,
        fe.episode_keys[e0:e1],
        fe.encoder_id,
        fe.dataset_fingerprint,
    )


def test_split_k() -> None:
    assert split_k(100, 3) == 33
    assert split_k(100, 100) == 1
    assert split_k(5, 8) == 1  # STRAP: at least one match per segment
    with pytest.raises(UserError):
        split_k(0, 3)
    with pytest.raises(UserError):
        split_k(10, 0)


def _target_and_prior() -> tuple[FrameEmbeddings, FrameEmbeddings, list[TargetSegment]]:
    prior = embeddings([int(n) for n in np.random.default_rng(9).integers(8, 40, 50)], 12, 0)
    target = embeddings([30, 25], 12, 1, prefix="target")
    segs = [TargetSegment(0, 0, 12), TargetSegment(0, 12, 30), TargetSegment(1, 0, 25)]
    return target, prior, segs


def test_k_split_over_segments_and_per_segment_mode() -> None:
    target, prior, segs = _target_and_prior()
    m = retrieve_subtrajectories(target, segs, prior, modality="visual", k=10, options=OPTS)
    per_seg = [
        sum(1 for x in m if (x.target_episode, x.seg_start) == key)
        for key in [("target_0", 0), ("target_0", 12), ("target_1", 0)]
    ]
    assert per_seg == [3, 3, 3]  # 10 // 3
    m2 = retrieve_subtrajectories(
        target, segs, prior, modality="visual", k=4, per_segment=True, options=OPTS
    )
    assert len(m2) == 12
    for seg in {x.segment for x in m2}:
        ranked = [x for x in m2 if x.segment == seg]
        assert [x.rank for x in ranked] == [0, 1, 2, 3]
        assert [x.sort_key() for x in ranked] == sorted(x.sort_key() for x in ranked)
        assert all(x.seg_end - x.seg_start <= x.end - x.start for x in ranked)  # strap span


def test_shards_merge_into_single_result() -> None:
    target, prior, segs = _target_and_prior()
    k = 5
    whole = retrieve_subtrajectories(
        target, segs, prior, modality="v", k=k, per_segment=True, prior_dataset="p", options=OPTS
    )
    parts = []
    for e0, e1 in [(0, 17), (17, 18), (18, 50)]:
        parts.append(
            retrieve_subtrajectories(
                target,
                segs,
                shard(prior, e0, e1),
                modality="v",
                k=k,
                per_segment=True,
                prior_dataset="p",
                episode_base=e0,
                options=OPTS,
            )
        )
    merged = merge_shards(parts, k)
    key = lambda m: (m.segment, m.rank)  # noqa: E731
    assert sorted(merged, key=key) == sorted(whole, key=key)


def test_bad_input() -> None:
    target, prior, segs = _target_and_prior()
    nan_target = dataclasses.replace(target, vectors=target.vectors.copy())
    nan_target.vectors[3, 0] = np.nan
    with pytest.raises(UserError, match="NaN"):
        retrieve_subtrajectories(nan_target, segs, prior, modality="v", k=3, options=OPTS)
    nan_prior = dataclasses.replace(prior, vectors=prior.vectors.copy())
    nan_prior.vectors[-1, 0] = np.nan
    with pytest.raises(UserError, match="NaN"):
        retrieve_subtrajectories(target, segs, nan_prior, modality="v", k=3, options=OPTS)
    empty = FrameEmbeddings(np.zeros((0, 12), np.float32), np.zeros(1, np.int64), (), "e", "f")
    with pytest.raises(UserError, match="empty target"):
        retrieve_subtrajectories(empty, segs, prior, modality="v", k=3, options=OPTS)
    with pytest.raises(UserError, match="no segments"):
        retrieve_subtrajectories(target, [], prior, modality="v", k=3, options=OPTS)
    other = embeddings([30, 25], 7, 1)
    with pytest.raises(UserError, match="dimension 7 does not match"):
        retrieve_subtrajectories(other, segs, prior, modality="v", k=3, options=OPTS)
    with pytest.raises(UserError, match="out of range"):
        retrieve_subtrajectories(
            target, [TargetSegment(1, 0, 99)], prior, modality="v", k=3, options=OPTS
        )


def test_segment_episodes_indexes_episodes() -> None:
    still = np.zeros((30, 3), np.float32)
    moving = np.cumsum(np.full((50, 3), 0.01, np.float32), axis=0)
    segs = segment_episodes([moving, still])
    assert segs[0] == TargetSegment(0, 0, 50)
    assert {s.episode for s in segs} == {0, 1} and segs[-1].end == 30


def test_spread_budget() -> None:
    assert spread_budget(10, [100, 100, 100]) == [4, 3, 3]
    assert spread_budget(10, [2, 100, 100]) == [2, 4, 4]
    assert spread_budget(500, [2, 3]) == [2, 3]
    assert sum(spread_budget(1000, [50, 300, 700, 10])) == 1000


def _lang(rows: np.ndarray, prefix: str) -> FrameEmbeddings:
    n = len(rows)
    return FrameEmbeddings(
        rows.astype(np.float32),
        np.arange(n + 1, dtype=np.int64),
        tuple(f"{prefix}_{i}" for i in range(n)),
        "minilm",
        "fp",
        True,
    )


def test_language_threshold_budget_and_fallback(caplog: pytest.LogCaptureFixture) -> None:
    target = _lang(np.array([[1.0, 0.0, 0.0]]), "t")
    prior = _lang(np.array([[1, 0.1, 0], [0, 1, 0], [1, 0, 0], [0.5, 0.5, 0.7]]), "p")
    m = retrieve_language(
        target, prior, [100, 100, 40, 100], 90, params=LanguageParams(threshold=0.9)
    )
    assert [x.episode_key for x in m] == ["p_2", "p_0"]  # most similar first
    assert [x.length for x in m] == [40, 50]  # p_2 has only 40 frames; p_0 takes the rest
    assert (m[1].start, m[1].end) == (25, 75)  # the one window cut from its demo: phase 1/2
    assert m[0].cost == pytest.approx(0.0)
    caplog.set_level("WARNING")
    far = _lang(np.array([[0.0, 0.0, 1.0]]), "t")
    m = retrieve_language(
        far, prior, [100, 100, 40, 100], 30, params=LanguageParams(threshold=0.99)
    )
    assert [x.episode_key for x in m] == ["p_3"] and m[0].length == 30
    assert "falling back" in caplog.text
    with pytest.raises(UserError, match="NaN"):
        retrieve_language(_lang(np.array([[np.nan, 0, 0]]), "t"), prior, [1] * 4, 3)


def test_language_windows_hold_every_phase_of_the_task() -> None:
    """40 equally similar demos of 100 frames share a 1,000-frame budget: 25 frames each.
    Their windows tile the demos' phases, so the set holds the task's first and last
    frames and every phase between (centred windows, revision 0, all held frames 37-62:
    a precise set that missed the task's start and end, found by the positive control)."""
    target = _lang(np.array([[1.0, 0.0, 0.0]]), "t")
    prior = _lang(np.tile([[1.0, 0.0, 0.0]], (40, 1)), "p")
    m = retrieve_language(target, prior, [100] * 40, 1000)
    assert len(m) == 40 and all(x.length == 25 for x in m)
    held = np.zeros(100, bool)
    for x in m:
        held[x.start : x.end] = True
    assert held.all()  # every frame index of the demos, from 0 to 99, is in some window
    starts = [x.start for x in m]
    assert starts == sorted(starts) and starts[0] <= 2 and starts[-1] >= 73
    # Demos given whole (budget above their frames) start at 0, as before.
    whole = retrieve_language(target, prior, [10] * 40, 1000)
    assert {(x.start, x.end) for x in whole} == {(0, 10)}


def test_per_state_top_fraction() -> None:
    prior = embeddings([50, 50, 100], 6, 3)
    target_rows = prior.vectors[[10, 120]] + 1e-3
    target = FrameEmbeddings(target_rows.astype(np.float32), np.array([0, 2]), ("t",), "vae", "f")
    m = retrieve_states(target, prior, fraction=0.01, progress=False)
    assert len(m) == 2  # ceil(1% of 200)
    assert {(x.episode_key, x.start, x.end) for x in m} == {("demo_0", 10, 11), ("demo_2", 20, 21)}
    # brute force: the kept rows are the smallest nearest-target distances
    d = np.sqrt(((prior.vectors[:, None, :] - target_rows[None]) ** 2).sum(-1)).min(1)
    assert sorted(x.cost for x in m) == pytest.approx(np.sort(d)[:2], abs=1e-3)
    with pytest.raises(UserError, match="fraction"):
        retrieve_states(target, prior, fraction=0.0)


def test_matches_table_roundtrip(tmp_path) -> None:  # type: ignore[no-untyped-def]
    target, prior, segs = _target_and_prior()
    m = retrieve_subtrajectories(
        target, segs, prior, modality="visual", k=6, prior_dataset="prior.hdf5", options=OPTS
    )
    path = write_matches(tmp_path / "m.parquet", m)
    assert read_matches(path) == m
    with pytest.raises(UserError, match="already exists"):
        write_matches(path, m)
    import pyarrow.parquet as pq

    cols = pq.read_table(path).column_names
    for c in [
        "modality",
        "target_episode",
        "seg_start",
        "seg_end",
        "prior_dataset",
        "episode_key",
        "start",
        "end",
        "cost",
        "rank",
    ]:
        assert c in cols


def test_window_indices_repeat_edges() -> None:
    assert list(window_indices(1, 3, 5, 2, 3)) == [0, 0, 1, 2, 3, 4, 4]


def _episode(key: str, t: int) -> Episode:
    steps = np.arange(t, dtype=np.float32)
    rgb = np.repeat(steps.astype(np.uint8)[:, None, None, None], 4, axis=1)
    rgb = np.repeat(np.repeat(rgb, 4, axis=2), 3, axis=3)
    return Episode(
        key=key,
        instruction="open the drawer",
        actions=np.stack([steps, -steps], axis=1),
        ee_pos=np.stack([steps, steps, steps], axis=1),
        low_dim={"state": steps[:, None]},
        cameras={"front": Camera(rgb=rgb)},
        provenance=Provenance(source="prior.hdf5", episode_key=key, task="drawer-open"),
    )


def test_retrieved_set_windows_and_provenance(tmp_path) -> None:  # type: ignore[no-untyped-def]
    prior = Dataset([_episode("a", 10), _episode("b", 6)], path="prior.hdf5")
    match = Match("visual", "t0", 0, 4, "prior.hdf5", "b", 1, 1, 4, 0.5, 0)
    (ep,) = list(iter_windows([match], prior, frame_stack=2, action_chunk=3))
    np.testing.assert_array_equal(ep.actions[:, 0], [0, 0, 1, 2, 3, 4, 5, 5])
    np.testing.assert_array_equal(ep.cameras["front"].rgb[:, 0, 0, 0], [0, 0, 1, 2, 3, 4, 5, 5])
    # Where it came from, and what the source episode held (its content fingerprint).
    assert ep.provenance == Provenance(
        "prior.hdf5", "b", "drawer-open", 1, 4, fingerprint=episode_fingerprint(prior[1])
    )
    assert ep.attrs["modality"] == "visual" and ep.attrs["cost"] == 0.5
    bad = dataclasses.replace(match, episode_key="zzz")
    with pytest.raises(UserError, match="no episode"):
        list(iter_windows([bad], prior, frame_stack=2, action_chunk=3))
    pytest.importorskip("h5py")
    from collage.data import open_dataset
    from collage.retrieval.materialize import write_retrieved_set

    out = write_retrieved_set(
        tmp_path / "set.hdf5", [match, match], prior, frame_stack=2, action_chunk=3
    )
    back = open_dataset(out)
    assert len(back) == 2 and len(back[0]) == 8
    assert back[0].provenance is not None and back[0].provenance.episode_key == "b"
    assert (back[0].provenance.start, back[0].provenance.end) == (1, 4)


def test_a_lean_set_stores_what_the_policy_reads_and_restores_the_rest(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from collage.data import open_dataset
    from collage.data.frames import resize_frames
    from collage.retrieval.materialize import Frames, PriorFrames, is_lean, write_retrieved_set

    prior = Dataset([_episode("a", 10), _episode("b", 6)], path="prior.hdf5")
    match = Match("visual", "t0", 0, 4, "prior.hdf5", "b", 1, 1, 4, 0.5, 0)
    (full,) = list(iter_windows([match], prior, frame_stack=2, action_chunk=3))
    (none,) = list(iter_windows([match], prior, frame_stack=2, action_chunk=3, frames=Frames(())))
    assert none.cameras == {} and is_lean(none) and not is_lean(full)
    np.testing.assert_array_equal(none.actions, full.actions)
    (small,) = list(
        iter_windows([match], prior, frame_stack=2, action_chunk=3, frames=Frames(("front",), 2))
    )
    # The policy's own resize of the full window: training reads the same pixels.
    np.testing.assert_array_equal(
        small.cameras["front"].rgb, resize_frames(full.cameras["front"].rgb, 2)
    )
    with pytest.raises(UserError, match="no RGB camera 'wrist'"):
        list(iter_windows([match], prior, frame_stack=2, action_chunk=3, frames=Frames(("wrist",))))
    pytest.importorskip("h5py")
    back = open_dataset(
        write_retrieved_set(
            tmp_path / "s.hdf5",
            [match],
            prior,
            frame_stack=2,
            action_chunk=3,
            frames=Frames(("front",), 2),
        )
    )[0]
    assert is_lean(back) and back.cameras["front"].rgb.shape == (8, 2, 2, 3)
    restored = PriorFrames(prior).restore(back)
    np.testing.assert_array_equal(restored.cameras["front"].rgb, full.cameras["front"].rgb)
    assert not is_lean(restored)
    with pytest.raises(UserError, match="no episode 'b'"):
        PriorFrames(Dataset([_episode("a", 10)])).restore(back)


def test_the_retrieve_key_names_the_frames_its_policies_read() -> None:
    from collage.experiment.stages.retrieval import Retrieve, frames_read_by
    from collage.policy.config import ModelConfig
    from collage.retrieval.kinds import RetrievalOptions
    from collage.retrieval.materialize import Frames

    low = ModelConfig(obs_keys=("ee_pos",))
    pix = ModelConfig(obs_keys=("ee_pos",), cameras=("front",), image_size=84)
    assert frames_read_by(low) == Frames((), 0)
    assert frames_read_by(pix) == Frames(("front",), 84)
    vis = ModelConfig(obs_keys=("ee_pos",), visual_features="dinov2")
    assert frames_read_by(vis) == Frames()  # the store's cameras are not known yet

    def params(frames: Frames) -> dict:
        return Retrieve(
            "visual", "visual", "sdtw", RetrievalOptions(), 1, 1, frames=frames
        ).params()

    assert "frames" not in params(Frames())  # full sets: keys as before
    assert params(frames_read_by(low)) != params(frames_read_by(pix))
    assert params(frames_read_by(pix))["frames"] == {"cameras": ["front"], "size": 84}


def _stored(folder, vectors: np.ndarray, offsets: np.ndarray):  # type: ignore[no-untyped-def]
    """vectors/offsets written as an embedding store and read back (memory-mapped)."""
    from collage.features.store import check_entry, load_embeddings
    from collage.retrieval.bench import write_prior_store

    eps = (vectors[offsets[e] : offsets[e + 1]] for e in range(len(offsets) - 1))
    write_prior_store(folder, eps, offsets, vectors.shape[1], "test-prior")
    assert check_entry(folder) == []
    fe = load_embeddings(folder)
    assert isinstance(fe.vectors, np.memmap) and np.array_equal(fe.vectors, vectors)
    return fe.vectors, fe.offsets


def test_sharded_stores_equal_the_single_store(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The prior written as one store and as 3 stores of uneven episode ranges (one of a
    single episode), exact copies of episodes on both sides of every cut: the merged
    top-k is the single store's, ties in global (episode, start) order included."""
    from collage.retrieval.engine import search
    from collage.retrieval.shards import search_shards, split_episodes

    rng = np.random.default_rng(5)
    dim = 6
    eps = [rng.normal(size=(int(n), dim)).astype(np.float32) for n in rng.integers(4, 30, 24)]
    eps = eps[:7] + [eps[3]] * 2 + eps[7:15] + [eps[3], eps[12]] + eps[15:]  # ties across cuts
    offsets = np.concatenate([[0], np.cumsum([len(e) for e in eps])]).astype(np.int64)
    vectors = np.concatenate(eps)
    queries = [eps[3][1:4] + 0.01, eps[12][:3] - 0.01, rng.normal(size=(3, dim)).astype(np.float32)]
    queries = [q.astype(np.float32) for q in queries]
    k = [5, 4, 30]  # 30: more than a shard holds
    single = search(queries, *_stored(tmp_path / "one", vectors, offsets), k, None, OPTS)
    cuts = [0, 8, 9, 20, len(eps)]  # episode ranges; the cut at 8 sits inside a run of copies
    shards = []
    for i, (a, b) in enumerate(itertools.pairwise(cuts)):
        part_off = offsets[a : b + 1] - offsets[a]
        shards.append(_stored(tmp_path / f"s{i}", vectors[offsets[a] : offsets[b]], part_off))
    assert search_shards(queries, shards, k, None, OPTS) == single
    costs = [h.cost for h in single[0]]
    assert len(set(costs)) < len(costs)  # the copies really tie
    # views of the one store, cut by frames (what `bench sdtw --shards` does)
    one = _stored(tmp_path / "again", vectors, offsets)
    for n in (1, 2, 5, len(eps)):
        parts = split_episodes(*one, n)
        assert sum(len(o) - 1 for _, o in parts) == len(eps)
        assert search_shards(queries, parts, k, None, OPTS) == single


def test_synthetic_prior_store_is_reused(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from collage.retrieval.bench import BenchConfig, make_prior

    cfg = BenchConfig(episodes=6, mean_len=20, dim=4, tasks=2)
    v1, o1, _ = make_prior(cfg, tmp_path / "p", progress=False)
    stamp = (tmp_path / "p" / "vectors.npy").stat().st_mtime_ns
    v2, o2, _ = make_prior(cfg, tmp_path / "p", progress=False)
    assert (tmp_path / "p" / "vectors.npy").stat().st_mtime_ns == stamp  # not rewritten
    assert np.array_equal(v1, v2) and np.array_equal(o1, o2)
    other = dataclasses.replace(cfg, seed=1)
    v3, _, _ = make_prior(other, tmp_path / "p", progress=False)  # another prior: rewritten
    assert not np.array_equal(v3[: len(v1)], v1[: len(v3)])
