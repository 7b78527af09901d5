"""Peak memory of the current process (used by the benchmarks and their Dask workers)."""

from __future__ import annotations

import resource


def peak_rss_mb() -> float:
    """This process's peak resident memory (MB).

    ``VmHWM`` of ``/proc/self/status`` where there is one: it starts afresh at ``exec``, while
    ``ru_maxrss`` carries over the forking parent's peak (a subprocess of a large parent would
    report the parent's size). ``ru_maxrss`` elsewhere.
    """
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
