"""Wall time of the Monte-Carlo EKF evaluation (:func:`cop_app.estimation.evaluate.evaluate_estimation`)."""

from __future__ import annotations

import math
import time

from cop_app.estimation.evaluate import evaluate_estimation


def benchmark_estimation(*args, repeats: int = 3, **kwargs) -> float:
    """Best wall time (s) of ``evaluate_estimation(*args, **kwargs)`` (same arguments: t, x_true, u_true,
    p_true, vehicle, metrics, options) over ``repeats`` calls, after one warm-up call that builds (and
    caches) the CasADi functions."""
    evaluate_estimation(*args, **kwargs)
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        evaluate_estimation(*args, **kwargs)
        best = min(best, time.perf_counter() - t0)
    return best
