"""One torch thread for the small networks that run inside a seeded loop (TRACE's sampler, the physics
controllers). Their matrix products split their sums by thread count: the tracking policy's actions differ
by ~1e-7 between 1 and 2 threads, and a closed loop of bodies and replans grows that into other falls (the
demo: 8 against 21 failed bodies of 100, docs/results/system.md). On one thread a scene and seed give the
same result on any machine's thread count."""
from __future__ import annotations

from contextlib import contextmanager

import torch


@contextmanager
def one_thread():
    """torch on one thread inside the block; the caller's thread count afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
