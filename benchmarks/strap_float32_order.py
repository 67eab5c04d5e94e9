"""Why STRAP's top-k can differ from collage's exact one at a near-tie (issue 18).

STRAP's released `get_distance_matrix` computes sqrt(‖x‖² − 2x·y + ‖y‖²) in the
embeddings' dtype (float32; no clamp), so each cell carries the float32 cancellation error
of a ~‖x‖² sized sum, and a 50-frame path accumulates it (1e-3 to 3e-3 on the benchmark's
prior). collage's top-k is the float64 per-pair reference's (engine.error_radius). Two
episodes whose exact costs differ by less than STRAP's error can therefore come out in
either order from STRAP. Here episode B is episode A plus a tiny perturbation; the script
counts the B whose order against A differs between the exact cost and STRAP's float32 one.

    .venv/bin/python benchmarks/strap_float32_order.py
"""

from __future__ import annotations

import numpy as np
from threadpoolctl import threadpool_limits

from collage.retrieval.sdtw import cost_matrix, sdtw_costs


def strap_cost(q: np.ndarray, y: np.ndarray) -> float:
    """STRAP's float32 distance matrix, then the same strap recurrence."""
    qq = np.sum(q**2, axis=1)[:, None]
    yy = np.sum(y**2, axis=1)[None, :]
    with np.errstate(invalid="ignore"):
        c = np.sqrt(qq - 2 * np.dot(q, y.T) + yy)
    return sdtw_costs(c.astype(np.float64)).cost  # type: ignore[union-attr]


def exact_cost(q: np.ndarray, y: np.ndarray) -> float:
    return sdtw_costs(cost_matrix(q, y)).cost  # type: ignore[union-attr]


def main(trials: int = 400, d: int = 768, n: int = 50, m: int = 200) -> None:
    rng = np.random.default_rng(0)
    f32 = np.float32
    path = np.cumsum(rng.standard_normal((m, d), dtype=f32), 0) * f32(0.05)
    path += rng.standard_normal((1, d), dtype=f32)
    a = path + rng.standard_normal((m, d), dtype=f32) * f32(0.02)
    q = path[60 : 60 + n] + rng.standard_normal((n, d), dtype=f32) * f32(0.02)
    ca, sa = exact_cost(q, a), strap_cost(q, a)
    print(f"episode A: exact {ca:.6f}, STRAP float32 {sa:.6f} ({sa - ca:+.1e})")
    flips = 0
    for t in range(trials):
        b = a + rng.standard_normal(a.shape, dtype=f32) * f32(2e-4)
        cb, sb = exact_cost(q, b), strap_cost(q, b)
        if (cb < ca) != (sb < sa):
            flips += 1
            if flips <= 3:
                print(f"  B#{t}: exact B - A = {cb - ca:+.1e}, STRAP B - A = {sb - sa:+.1e}")
    print(f"{flips} of {trials} copies B are ordered against A differently by STRAP's float32")


if __name__ == "__main__":
    with threadpool_limits(1, user_api="blas"):  # many small products
        main()
