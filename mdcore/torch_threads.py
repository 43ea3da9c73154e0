"""torch on one thread for a block of many small operations (torch imported on use)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """torch on one thread inside the block, as many threads as before after it: thousands of
    operations on small tensors (a bootstrap's replicates, a tiny model's training steps) run
    up to tens of times slower on a busy machine's thread pool, whose threads wait on each
    other longer than the work takes."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
