"""The sample stream both phases draw their batches from: a pure function of (seed, phase, step),
so a resumed run draws exactly the batches an uninterrupted one would have."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator

import torch


def stream_seed(seed: int, phase: str, epoch: int) -> int:
    digest = hashlib.sha256(f"hvd:{seed}:{phase}:{epoch}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & ((1 << 63) - 1)


def sample_indices(pool: torch.Tensor, batch_size: int, seed: int, phase: str,
                   start_step: int = 0,
                   probabilities: torch.Tensor | None = None) -> Iterator[torch.Tensor]:
    """Endless shuffled epochs over `pool` (indices of the samples a phase trains on).

    With `probabilities` [len(pool)] (policy_sampling "weighted"), an epoch is len(pool) draws
    with replacement in proportion to them (inverse CDF of one seeded uniform draw each),
    instead of a permutation; the rest is the same.

    Epoch e's order is a permutation drawn from a generator seeded by (seed, phase, e), so the
    batch of step s depends on (seed, phase, s) only: a resumed run at step s re-creates
    exactly the batches an uninterrupted run would have drawn. An epoch is
    max(len(pool) // batch_size, 1) batches (the remainder is dropped; a pool smaller than
    one batch is yielded whole).
    """
    n = len(pool)
    per_epoch = max(n // batch_size, 1)
    epoch, position = divmod(start_step, per_epoch)
    if probabilities is not None:
        cdf = torch.cumsum(probabilities.double(), 0)
        if len(cdf) != n or not cdf[-1] > 0:
            raise ValueError(f"sampling probabilities: {len(cdf)} for a pool of {n} samples "
                             "(need one per sample, not all 0)")
        cdf = cdf / cdf[-1]
    while True:
        gen = torch.Generator().manual_seed(stream_seed(seed, phase, epoch))
        if probabilities is None:
            order = pool[torch.randperm(n, generator=gen)]
        else:
            drawn = torch.searchsorted(cdf, torch.rand(n, generator=gen, dtype=torch.float64))
            order = pool[drawn.clamp(max=n - 1)]
        for b in range(position, per_epoch):
            yield order if n < batch_size else order[b * batch_size:(b + 1) * batch_size]
        position, epoch = 0, epoch + 1
