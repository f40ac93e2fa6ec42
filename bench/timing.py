"""Small timing helpers shared by the benchmark modules."""
from __future__ import annotations

import statistics
import time


def median_time(fn, *, repeat: int = 20, warmup: int = 2, min_time: float = 0.0) -> float:
    """Median wall time [s] of ``fn()`` over ``repeat`` calls (after ``warmup`` calls).

    With ``min_time`` > 0, each sample runs ``fn`` in a loop for at least that
    long and divides (for sub-microsecond to microsecond functions).
    """
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeat):
        n = 0
        t0 = time.perf_counter()
        while True:
            fn()
            n += 1
            dt = time.perf_counter() - t0
            if dt >= min_time:
                break
        samples.append(dt / n)
    return statistics.median(samples)


def fmt_time(s: float) -> str:
    if s < 1e-3:
        return f"{s * 1e6:.1f} µs"
    if s < 1.0:
        return f"{s * 1e3:.2f} ms"
    return f"{s:.2f} s"


from reproductions.tables import md_table  # noqa: E402,F401  (one implementation, in the installed package)
