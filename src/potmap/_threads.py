"""Torch intra-op thread scoping: the one place potmap changes ``torch.set_num_threads``.

The transport's small batched solves and ABHM's fits are faster on few intra-op threads, and
timings on a shared machine are steadier; every caller that wants a thread count for a block
uses :func:`torch_threads`, which restores the previous count afterwards.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

__all__ = ["torch_threads", "set_torch_threads"]


def set_torch_threads(n: int) -> int:
    """Set torch's intra-op thread count to ``n``; return the previous count.

    A plain function (not a context manager) so that it can be sent to Dask workers with
    ``client.run``.
    """
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(int(n))
    return old


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads, restoring the previous count after.

    ``n=None`` leaves torch alone, and so does a machine without torch.

    Examples
    --------
    >>> with torch_threads(1):
    ...     pass
    """
    if n is None:
        yield
        return
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a dependency
        yield
        return
    old = torch.get_num_threads()
    change = int(n) != old
    if change:
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        if change:
            torch.set_num_threads(old)
