"""Wall time of the Monte-Carlo EKF evaluation (:func:`cop_app.estimation.evaluate.evaluate_estimation`)."""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from cop_app.config import EstimationOptions, MetricOptions, VehicleParams
from cop_app.estimation.evaluate import evaluate_estimation

log = logging.getLogger(__name__)


def benchmark_estimation(
    t: np.ndarray,
    x_true: np.ndarray,
    u_true: np.ndarray,
    p_true: np.ndarray,
    vehicle: VehicleParams,
    metrics: MetricOptions,
    options: EstimationOptions,
    *,
    repeats: int = 3,
) -> float:
    """Best wall time (s) of :func:`evaluate_estimation` over ``repeats`` calls, after one warm-up
    call that builds (and caches) the CasADi functions."""
    evaluate_estimation(t, x_true, u_true, p_true, vehicle, metrics, options)
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        evaluate_estimation(t, x_true, u_true, p_true, vehicle, metrics, options)
        best = min(best, time.perf_counter() - t0)
    return best
