"""The S-DTW benchmark: the engine against the straightforward per-pair float64 reference on
the same synthetic, memory-mapped, LIBERO-90-shaped prior, in one process.

The prior imitates a multi-task dataset: each of `tasks` tasks has a smooth base path in
embedding space; an episode follows its task's path with random speed, offset and frame
noise. Queries are noisy ~query_len-frame pieces of other demos of those tasks, as target
sub-trajectories would be. With `iid`, every frame is an independent Gaussian vector
instead (no structure: the PCA bound of `prune.py` has nothing to hold on to). With
`prior`, a real embedding store is the prior instead, and the queries are ~query_len-frame
pieces of the episodes of `query_store` (default: the prior itself, so each query also
finds its own episode at cost 0).

The floor is the full-prior float32 GEMM of all query rows (n·N·D·2 flops) at the GEMM
rate measured in this process, before and after the engine's run, on blocks of the
prior already in memory; `floor_ratio` is the engine's time over it. With pruning, the
PCA projection is built once before the timed search (as a prior store's own stage would
build it) and its build time is reported apart (`projection_s`).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import itertools
import json
import logging
import os
import tempfile
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from collage.atomic import atomic_file
from collage.errors import UserError
from collage.features.types import FrameEmbeddings
from collage.hashing import stable_hash
from collage.retrieval import prune
from collage.retrieval.blocks import read_rows, single_threaded_blas
from collage.retrieval.engine import (
    EngineOptions,
    Hit,
    auto_prune_dims,
    search,
)
from collage.retrieval.sdtw import SDTWParams, sdtw_pair
from collage.retrieval.shards import search_shards, split_episodes

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BenchConfig:
    episodes: int = 4500
    mean_len: int = 200
    dim: int = 768
    queries: int = 20
    query_len: int = 50
    reference_queries: int = 2
    k: int = 5
    tasks: int = 90
    seed: int = 0
    pattern: str = "strap"
    backend: str = "numba"
    device: str = "cpu"
    prune_dims: int | None = None  # None: the engine's automatic choice
    iid: bool = False  # i.i.d. Gaussian frames instead of task paths
    prior: str | None = None  # a real embedding store instead of the synthetic prior
    query_store: str | None = None  # where real queries are cut (default: the prior)
    shards: int = 1  # > 1: also search the prior cut into this many stores, merge, compare
    keep_prior: str | None = None  # a folder for the synthetic store, kept and reused


@dataclass(frozen=True)
class BenchResult:
    engine_s_per_query: float
    reference_s_per_query: float
    engine_cpu_s_per_query: float
    speedup: float
    projection_s: float
    floor_s_per_query: float
    floor_ratio: float
    floor_ratio_with_projection: float
    gemm_gflops: float
    topk_equal: bool
    reference_queries: int
    queries: int
    episodes: int
    frames: int
    dim: int
    k: int
    prior_bytes: int
    peak_rss_bytes: int | None  # during the engine's timed search only (Linux)
    setup_peak_rss_bytes: int | None = None  # before it: writing the prior, the projection
    checks_peak_rss_bytes: int | None = None  # after it: the shards' search, the reference
    shards: int = 1
    shards_s_per_query: float = 0.0
    shards_equal: bool | None = None  # the sharded top-K against the single store's
    prior_dtype: str = "float32"


def _task_paths(cfg: BenchConfig, n_pts: int) -> np.ndarray:
    rng = np.random.default_rng([cfg.seed, 1])  # the prior and the queries share the tasks
    steps = rng.standard_normal((cfg.tasks, n_pts, cfg.dim), dtype=np.float32)
    paths = np.cumsum(steps, axis=1) * np.float32(0.05)
    return paths + rng.standard_normal((cfg.tasks, 1, cfg.dim), dtype=np.float32)


def _episode(rng: np.random.Generator, path: np.ndarray, length: int) -> np.ndarray:
    n_pts = path.shape[0]
    lo = rng.uniform(0, n_pts * 0.3)
    hi = rng.uniform(n_pts * 0.7, n_pts - 1)
    t = np.sort(rng.uniform(lo, hi, length))
    idx = np.clip(t.astype(np.int64), 0, n_pts - 1)
    noise = rng.standard_normal((length, path.shape[1]), dtype=np.float32) * np.float32(0.02)
    return path[idx] + noise


def make_prior(
    cfg: BenchConfig, folder: Path, progress: bool = True
) -> tuple[np.memmap, np.ndarray, np.ndarray]:
    """The synthetic prior as an embedding store in `folder` (`write_prior_store`, reused
    when it already holds this config's); return (vectors memory-mapped, offsets, task ids)."""
    rng = np.random.default_rng(cfg.seed)
    lengths = rng.integers(cfg.mean_len // 2, cfg.mean_len * 3 // 2 + 1, cfg.episodes)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    tasks = rng.integers(0, cfg.tasks, cfg.episodes)
    paths = _task_paths(cfg, 2 * cfg.mean_len)

    def episodes() -> Iterator[np.ndarray]:
        bar = dict(desc="synthetic prior", disable=not progress, leave=False)
        for e in tqdm(range(cfg.episodes), **bar):  # type: ignore[call-overload]
            if cfg.iid:
                yield rng.standard_normal((int(lengths[e]), cfg.dim), dtype=np.float32)
            else:
                yield _episode(rng, paths[tasks[e]], int(lengths[e]))

    ident = _prior_identity(cfg)
    fe = _load_if_same(folder, ident)
    if fe is None:
        write_prior_store(folder, episodes(), offsets, cfg.dim, ident)
        fe = _store(str(folder), "synthetic prior")
    return fe.vectors, fe.offsets, tasks


def _prior_identity(cfg: BenchConfig) -> str:
    """What the synthetic prior depends on, as its store's encoder id."""
    fields = ("episodes", "mean_len", "dim", "tasks", "seed", "iid")
    return "synthetic-bench/" + stable_hash({f: getattr(cfg, f) for f in fields})[:16]


def _load_if_same(folder: Path, ident: str) -> FrameEmbeddings | None:
    from collage.features.store import load_embeddings

    try:
        fe = load_embeddings(folder)
    except UserError:  # damaged or half-written: written afresh
        return None
    return fe if fe is not None and fe.encoder_id == ident else None


def write_prior_store(
    folder: Path, episodes: Iterable[np.ndarray], offsets: np.ndarray, dim: int, ident: str
) -> None:
    """A `[N, dim]` float32 embedding store (`collage.features.store`'s layout: vectors.npy,
    checksums.json, then meta.json as the completion mark) from episodes' rows in order.

    Plain file writes, hashed as they go, so memory is one episode whatever N is (a
    writable memory map would hold every dirty page it touched)."""
    from collage.features import store as st
    from collage.integrity import write_manifest

    folder.mkdir(parents=True, exist_ok=True)
    for name in (st.META, st.VECTORS):  # the completion mark first: never a stale store
        (folder / name).unlink(missing_ok=True)
    n_rows = int(offsets[-1])
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": "<f4", "fortran_order": False, "shape": (n_rows, dim)}
    )
    digest = hashlib.blake2b(digest_size=16)
    with atomic_file(folder / st.VECTORS, overwrite=True) as tmp, open(tmp, "wb") as f:
        for chunk in itertools.chain([header.getvalue()], map(_le32, episodes)):
            f.write(chunk)
            digest.update(chunk)
        size = f.tell()
        if size != len(header.getvalue()) + n_rows * dim * 4:
            raise RuntimeError(f"{tmp}: {size} bytes written; the episodes do not match offsets")
    meta = {
        "layout": st.LAYOUT,
        "dataset_fingerprint": ident,
        "encoder_id": ident,
        "modality": "visual",
        "per_episode": False,
        "n_rows": n_rows,
        "dim": dim,
        "episode_keys": [f"demo_{e}" for e in range(len(offsets) - 1)],
        "offsets": [int(o) for o in offsets],
    }
    data = (json.dumps(meta) + "\n").encode()
    write_manifest(
        folder, [], pending={st.META: data}, known={st.VECTORS: (size, digest.hexdigest())}
    )
    with atomic_file(folder / st.META, overwrite=True) as tmp:
        tmp.write_bytes(data)


def _le32(a: np.ndarray) -> memoryview:
    return memoryview(np.ascontiguousarray(a, dtype="<f4")).cast("B")


def make_queries(cfg: BenchConfig, n_tasks: int) -> list[np.ndarray]:
    rng = np.random.default_rng([cfg.seed, 2])
    paths = _task_paths(cfg, 2 * cfg.mean_len)
    out = []
    for _ in range(cfg.queries):
        if cfg.iid:
            demo = rng.standard_normal((cfg.mean_len, cfg.dim), dtype=np.float32)
        else:
            demo = _episode(rng, paths[rng.integers(0, n_tasks)], cfg.mean_len)
        n = int(rng.integers(cfg.query_len * 4 // 5, cfg.query_len * 6 // 5 + 1))
        s = int(rng.integers(0, len(demo) - n + 1))
        out.append(np.ascontiguousarray(demo[s : s + n]))
    return out


def _store(path: str, what: str) -> FrameEmbeddings:
    from collage.features.store import load_embeddings

    fe = load_embeddings(path)
    if fe is None:
        raise UserError(f"{what} {path}: not a completed embedding store (no meta.json)")
    if fe.per_episode:
        raise UserError(f"{what} {path}: one vector per episode (language); S-DTW needs frames")
    return fe


def real_queries(cfg: BenchConfig, store: FrameEmbeddings) -> list[np.ndarray]:
    """cfg.queries pieces of ~query_len frames from random episodes long enough for them."""
    rng = np.random.default_rng([cfg.seed, 3])
    lengths = np.diff(store.offsets)
    longest = cfg.query_len * 6 // 5
    usable = np.flatnonzero(lengths >= longest)
    if not usable.size:
        raise UserError(
            f"--query-len {cfg.query_len}: no episode of the query store has "
            f"{longest} frames (longest: {int(lengths.max())})"
        )
    out = []
    for e in rng.choice(usable, cfg.queries):
        n = int(rng.integers(cfg.query_len * 4 // 5, longest + 1))
        s = int(store.offsets[e] + rng.integers(0, lengths[e] - n + 1))
        out.append(np.array(store.vectors[s : s + n], dtype=np.float32))
    return out


def reference_topk(
    queries: Sequence[np.ndarray],
    vectors: np.ndarray,
    offsets: np.ndarray,
    k: int,
    params: SDTWParams,
    progress: bool = False,
) -> list[list[Hit]]:
    """The straightforward loop: one float64 cost matrix and S-DTW per (query, episode),
    over every episode of the prior. Episode by episode, so the prior is read once for all
    queries (and its mapped pages given back: `read_rows`)."""
    hits: list[list[Hit]] = [[] for _ in queries]
    bar = dict(desc="reference", unit="episode", disable=not progress, leave=False)
    for e in tqdm(range(len(offsets) - 1), **bar):  # type: ignore[call-overload]
        y = read_rows(vectors, int(offsets[e]), int(offsets[e + 1]))
        for qi, q in enumerate(queries):
            a = sdtw_pair(q, y, params)
            if a is not None:
                hits[qi].append(Hit(a.cost, e, a.start, a.end))
    return [sorted(h)[:k] for h in hits]


def reset_peak_rss() -> None:
    """Start the peak-RSS watermark afresh (Linux: clear_refs 5; elsewhere a no-op, and
    the peak is the process's)."""
    with contextlib.suppress(OSError):
        Path("/proc/self/clear_refs").write_text("5")


def _peak_rss() -> int | None:
    """The peak resident set since `reset_peak_rss` (VmHWM), else since the start."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    try:
        import resource

        return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024
    except (ImportError, OSError):
        return None


def gemm_rate(x: np.ndarray, vectors: np.ndarray, offsets: np.ndarray, reps: int = 3) -> float:
    """Flops/s of `x @ y.T` for all query rows x against a block of the engine's size
    (64 MiB of prior rows) already in memory: the floor's rate, this process, now."""
    rows = min(int(offsets[-1]), (64 << 20) // (4 * max(vectors.shape[1], len(x))))
    y = read_rows(vectors, 0, rows)
    x @ y.T
    t0 = time.perf_counter()
    for _ in range(reps):
        x @ y.T
    return reps * 2.0 * len(x) * rows * vectors.shape[1] / (time.perf_counter() - t0)


def run_bench(
    cfg: BenchConfig, workdir: str | os.PathLike[str] | None = None, progress: bool = True
) -> BenchResult:
    if workdir is not None and not Path(workdir).is_dir():
        raise UserError(f"--workdir {workdir}: no such folder")
    with tempfile.TemporaryDirectory(prefix="collage-bench-", dir=workdir) as tmp:
        if cfg.prior is None:
            where = Path(cfg.keep_prior) if cfg.keep_prior else Path(tmp) / "prior"
            vectors, offsets, _ = make_prior(cfg, where, progress)
            queries = make_queries(cfg, cfg.tasks)
        else:
            vectors, offsets, queries = _real_prior(cfg)
        result = _measure(cfg, vectors, offsets, queries, progress)
        del vectors
    return result


def _real_prior(cfg: BenchConfig) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    assert cfg.prior is not None
    real = _store(cfg.prior, "--prior")
    source = real if cfg.query_store is None else _store(cfg.query_store, "--query-store")
    if source.vectors.shape[1] != real.vectors.shape[1]:
        raise UserError(
            f"--query-store: {source.vectors.shape[1]}-d vectors, the "
            f"prior's are {real.vectors.shape[1]}-d"
        )
    return real.vectors, real.offsets, real_queries(cfg, source)


def _warm_up(cfg: BenchConfig, q: np.ndarray, vectors: np.ndarray, offsets: np.ndarray) -> None:
    """Compile the kernels outside the timing (a small prior may have under 500 frames)."""
    n_warm = min(500, int(offsets[-1]))
    search(
        [q[:3]],
        read_rows(vectors, 0, n_warm),
        np.array([0, n_warm // 2, n_warm]),
        1,
        SDTWParams(cfg.pattern),  # type: ignore[arg-type]
        EngineOptions(backend=cfg.backend, device=cfg.device, progress=False),
    )


def _measure(
    cfg: BenchConfig,
    vectors: np.ndarray,
    offsets: np.ndarray,
    queries: list[np.ndarray],
    progress: bool,
) -> BenchResult:
    params = SDTWParams(cfg.pattern)  # type: ignore[arg-type]
    opts = EngineOptions(
        backend=cfg.backend, device=cfg.device, progress=progress, prune_dims=cfg.prune_dims
    )
    _warm_up(cfg, queries[0], vectors, offsets)
    x_all = np.concatenate(queries)
    # The projection is built once per prior store and reused by every search; its
    # build is timed on its own (engine_s_per_query excludes it).
    proj, proj_s = None, 0.0
    dims = auto_prune_dims(vectors, opts)
    if dims > 0 and prune.supported(params):
        t0 = time.perf_counter()
        proj = prune.build_projection(vectors, offsets, dims, progress=progress)
        proj_s = time.perf_counter() - t0
    rate0 = gemm_rate(x_all, vectors, offsets)
    setup_peak = _peak_rss()
    reset_peak_rss()
    t0, c0 = time.perf_counter(), time.process_time()
    got = search(queries, vectors, offsets, cfg.k, params, opts, projection=proj)
    engine_s = (time.perf_counter() - t0) / len(queries)
    engine_cpu = (time.process_time() - c0) / len(queries)
    peak = _peak_rss()
    rate = 0.5 * (rate0 + gemm_rate(x_all, vectors, offsets))
    floor_s = 2.0 * x_all.size * int(offsets[-1]) / rate / len(queries)
    shards_s, shards_equal = 0.0, None
    reset_peak_rss()
    if cfg.shards > 1:
        t0 = time.perf_counter()
        parts = split_episodes(vectors, offsets, cfg.shards)
        sharded = search_shards(queries, parts, cfg.k, params, opts)
        shards_s = (time.perf_counter() - t0) / len(queries)
        shards_equal = sharded == got
    n_ref = max(1, min(cfg.reference_queries, len(queries)))
    t0 = time.perf_counter()
    with single_threaded_blas():  # the per-pair loop's best setting, as for the re-rank
        ref = reference_topk(queries[:n_ref], vectors, offsets, cfg.k, params, progress)
    ref_s = (time.perf_counter() - t0) / n_ref
    checks_peak = _peak_rss()
    frames, episodes, dim = int(offsets[-1]), len(offsets) - 1, int(vectors.shape[1])
    return BenchResult(
        engine_s_per_query=engine_s,
        reference_s_per_query=ref_s,
        engine_cpu_s_per_query=engine_cpu,
        speedup=ref_s / engine_s if engine_s > 0 else float("inf"),
        projection_s=proj_s,
        floor_s_per_query=floor_s,
        floor_ratio=engine_s / floor_s,
        floor_ratio_with_projection=(engine_s + proj_s / len(queries)) / floor_s,
        gemm_gflops=rate / 1e9,
        topk_equal=all(got[i] == ref[i] for i in range(n_ref)),
        reference_queries=n_ref,
        queries=len(queries),
        episodes=episodes,
        frames=frames,
        dim=dim,
        k=cfg.k,
        prior_bytes=frames * dim * vectors.dtype.itemsize,
        peak_rss_bytes=peak,
        setup_peak_rss_bytes=setup_peak,
        checks_peak_rss_bytes=checks_peak,
        shards=cfg.shards,
        shards_s_per_query=shards_s,
        shards_equal=shards_equal,
        prior_dtype=str(vectors.dtype),
    )


def as_dict(r: BenchResult) -> dict[str, object]:
    return asdict(r)
