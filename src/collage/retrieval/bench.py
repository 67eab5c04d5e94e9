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

import logging
import os
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from collage.errors import UserError
from collage.features.types import FrameEmbeddings
from collage.retrieval import prune
from collage.retrieval.blocks import single_threaded_blas
from collage.retrieval.engine import (
    EngineOptions,
    Hit,
    auto_prune_dims,
    search,
)
from collage.retrieval.sdtw import SDTWParams, sdtw_pair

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
    peak_rss_bytes: int | None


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
    """Write the synthetic prior as a float32 memmap; return (vectors, offsets, task ids)."""
    rng = np.random.default_rng(cfg.seed)
    lengths = rng.integers(cfg.mean_len // 2, cfg.mean_len * 3 // 2 + 1, cfg.episodes)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    tasks = rng.integers(0, cfg.tasks, cfg.episodes)
    paths = _task_paths(cfg, 2 * cfg.mean_len)
    path = folder / "prior.f32"
    mm = np.lib.format.open_memmap(
        path, mode="w+", dtype=np.float32, shape=(int(offsets[-1]), cfg.dim)
    )
    for e in tqdm(range(cfg.episodes), desc="synthetic prior", disable=not progress, leave=False):
        if cfg.iid:
            mm[offsets[e] : offsets[e + 1]] = rng.standard_normal(
                (int(lengths[e]), cfg.dim), dtype=np.float32
            )
        else:
            mm[offsets[e] : offsets[e + 1]] = _episode(rng, paths[tasks[e]], int(lengths[e]))
    mm.flush()
    del mm
    return np.load(path, mmap_mode="r"), offsets, tasks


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
    q: np.ndarray, vectors: np.ndarray, offsets: np.ndarray, k: int, params: SDTWParams
) -> list[Hit]:
    """The straightforward loop: one float64 cost matrix and S-DTW per (query, episode)."""
    hits = []
    for e in range(len(offsets) - 1):
        a = sdtw_pair(q, vectors[offsets[e] : offsets[e + 1]], params)
        if a is not None:
            hits.append(Hit(a.cost, e, a.start, a.end))
    return sorted(hits)[:k]


def _peak_rss() -> int | None:
    try:
        import resource

        return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024
    except (ImportError, OSError):
        return None


def gemm_rate(x: np.ndarray, vectors: np.ndarray, offsets: np.ndarray, reps: int = 3) -> float:
    """Flops/s of `x @ y.T` for all query rows x against a block of the engine's size
    (64 MiB of prior rows) already in memory: the floor's rate, this process, now."""
    rows = min(int(offsets[-1]), (64 << 20) // (4 * max(vectors.shape[1], len(x))))
    y = np.ascontiguousarray(vectors[:rows], dtype=np.float32)
    x @ y.T
    t0 = time.perf_counter()
    for _ in range(reps):
        x @ y.T
    return reps * 2.0 * len(x) * rows * vectors.shape[1] / (time.perf_counter() - t0)


def run_bench(
    cfg: BenchConfig, workdir: str | os.PathLike[str] | None = None, progress: bool = True
) -> BenchResult:
    params = SDTWParams(cfg.pattern)  # type: ignore[arg-type]
    if workdir is not None and not Path(workdir).is_dir():
        raise UserError(f"--workdir {workdir}: no such folder")
    with tempfile.TemporaryDirectory(prefix="collage-bench-", dir=workdir) as tmp:
        if cfg.prior is None:
            vectors, offsets, _ = make_prior(cfg, Path(tmp), progress)
            queries = make_queries(cfg, cfg.tasks)
        else:
            real = _store(cfg.prior, "--prior")
            vectors, offsets = real.vectors, real.offsets
            source = real if cfg.query_store is None else _store(cfg.query_store, "--query-store")
            if source.vectors.shape[1] != vectors.shape[1]:
                raise UserError(
                    f"--query-store: {source.vectors.shape[1]}-d vectors, the "
                    f"prior's are {vectors.shape[1]}-d"
                )
            queries = real_queries(cfg, source)
        opts = EngineOptions(
            backend=cfg.backend, device=cfg.device, progress=progress, prune_dims=cfg.prune_dims
        )
        # compile the kernels outside the timing (a small prior may have under 500 frames)
        n_warm = min(500, int(offsets[-1]))
        search(
            [queries[0][:3]],
            vectors[:n_warm],
            np.array([0, n_warm // 2, n_warm]),
            1,
            params,
            EngineOptions(backend=cfg.backend, device=cfg.device, progress=False),
        )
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
        t0, c0 = time.perf_counter(), time.process_time()
        got = search(queries, vectors, offsets, cfg.k, params, opts, projection=proj)
        engine_s = (time.perf_counter() - t0) / len(queries)
        engine_cpu = (time.process_time() - c0) / len(queries)
        rate = 0.5 * (rate0 + gemm_rate(x_all, vectors, offsets))
        floor_s = 2.0 * x_all.size * int(offsets[-1]) / rate / len(queries)
        n_ref = max(1, min(cfg.reference_queries, len(queries)))
        t0 = time.perf_counter()
        with single_threaded_blas():  # the per-pair loop's best setting, as for the re-rank
            ref = [
                reference_topk(q, vectors, offsets, cfg.k, params)
                for q in tqdm(queries[:n_ref], desc="reference", disable=not progress, leave=False)
            ]
        ref_s = (time.perf_counter() - t0) / n_ref
        equal = all(got[i] == ref[i] for i in range(n_ref))
        frames, episodes, dim = int(offsets[-1]), len(offsets) - 1, int(vectors.shape[1])
        del vectors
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
        topk_equal=equal,
        reference_queries=n_ref,
        queries=len(queries),
        episodes=episodes,
        frames=frames,
        dim=dim,
        k=cfg.k,
        prior_bytes=frames * dim * 4,
        peak_rss_bytes=_peak_rss(),
    )


def as_dict(r: BenchResult) -> dict[str, object]:
    return asdict(r)
