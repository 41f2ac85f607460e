"""Batched, memory-bounded k-means for the BeT bins.

The reference builds an N x K x D distance tensor (200k chunks x 64 bins x 70 numbers is
3.6 GB in fp32). Here every pass streams the data in row blocks and computes distances as
|x|^2 - 2 x.c + |c|^2, so peak memory is O(block * K) besides the data itself. Init is
k-means++ (one streamed pass per center); empty bins are re-seeded with the points that
are currently worst served, and iterations stop when no assignment changes.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch
from tqdm.auto import tqdm


def _block(n_centers: int, budget: int = 1 << 22) -> int:
    # Rows per block so that the [block, K] distance matrix stays around 16 MB.
    return max(256, budget // max(n_centers, 1))


def assign(x: torch.Tensor, centers: torch.Tensor, block: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest center of every row: x [N, D], centers [K, D] -> (index long [N], squared distance [N])."""
    block = block or _block(len(centers))
    c2 = (centers * centers).sum(1)
    idx, dist = [], []
    for i in range(0, len(x), block):
        xb = x[i:i + block]
        d = (xb * xb).sum(1, keepdim=True) - 2.0 * xb @ centers.T + c2  # [b, K]
        m, j = d.min(1)
        idx.append(j)
        dist.append(m.clamp_min(0.0))
    return torch.cat(idx), torch.cat(dist)


def _kmeanspp(x: torch.Tensor, k: int, gen: torch.Generator) -> torch.Tensor:
    n = len(x)
    centers = [x[torch.randint(n, (1,), generator=gen)].squeeze(0)]
    best = ((x - centers[0]) ** 2).sum(1)
    for _ in range(1, k):
        total = best.sum()
        if total <= 0:  # fewer distinct points than bins: duplicate (later re-seeding cannot help either)
            j = torch.randint(n, (1,), generator=gen)
        else:
            j = torch.multinomial(best / total, 1, generator=gen)
        c = x[j].squeeze(0)
        centers.append(c)
        best = torch.minimum(best, ((x - c) ** 2).sum(1))
    return torch.stack(centers)


@torch.no_grad()
def kmeans(data: np.ndarray | torch.Tensor, k: int, iters: int = 100, seed: int = 0,
           log: Callable[[str], None] = print, progress: bool = True) -> torch.Tensor:
    """Cluster rows of data [N, D] into k centers; returns float32 centers [k, D] (on data's device).

    Deterministic for a given seed. Stops early when no assignment changes between iterations.
    """
    x = torch.as_tensor(np.asarray(data) if not torch.is_tensor(data) else data, dtype=torch.float32)
    if x.ndim != 2 or len(x) == 0:
        raise ValueError(f"kmeans needs a non-empty [N, D] array, got shape {tuple(x.shape)}")
    gen = torch.Generator(device="cpu").manual_seed(seed)
    n, d = x.shape
    if n < k:  # too little data: every point is a center, the rest are copies
        log(f"kmeans: only {n} points for {k} bins; repeating points")
        return x[torch.arange(k) % n].clone()
    centers = _kmeanspp(x, k, gen)
    prev = None
    # disable=None: a bar only when stderr is a terminal (no carriage-return noise in log files).
    bar = tqdm(range(iters), desc=f"k-means (N={n}, K={k}, D={d})", disable=None if progress else True, leave=False)
    inertia = float("nan")
    for it in bar:
        idx, dist = assign(x, centers)
        inertia = float(dist.mean())
        sums = torch.zeros_like(centers).index_add_(0, idx, x)
        counts = torch.bincount(idx, minlength=k).to(x.dtype)
        empty = counts == 0
        centers = torch.where(empty.unsqueeze(1), centers, sums / counts.clamp_min(1.0).unsqueeze(1))
        if empty.any():  # re-seed empty bins with the currently worst-served points
            worst = torch.topk(dist, int(empty.sum())).indices
            centers[empty] = x[worst]
        changed = n if prev is None else int((idx != prev).sum())
        prev = idx
        bar.set_postfix(inertia=f"{inertia:.4g}", changed=changed, refresh=False)
        if changed == 0 and not empty.any():
            break
    bar.close()
    log(f"kmeans: {k} bins on {n} chunks of {d} numbers, {it + 1} iterations, mean squared distance {inertia:.4g}")
    return centers
