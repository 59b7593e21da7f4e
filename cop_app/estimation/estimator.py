"""The estimation layer's public names in one place (the EKF of :mod:`cop_app.estimation.ekf`).

Modules: :mod:`~cop_app.estimation.error_state` (augmented state, ⊞/⊟), :mod:`~cop_app.estimation.results`
(result objects), :mod:`~cop_app.estimation.functions` (CasADi step and measurement functions, compiled
through :mod:`cop_app.core.codegen`), :mod:`~cop_app.estimation.measurements` (sensor synthesis),
:mod:`~cop_app.estimation.ekf` (the filter) and :mod:`~cop_app.estimation.evaluate` (Monte-Carlo
evaluation of one flight). The benchmark is :func:`cop_app.benchmark.estimation.benchmark_estimation`.
"""

from cop_app.estimation.ekf import DIVERGENCE_FACTOR, PARAM_RANDOM_WALK_REL, nees_bounds, run_ekf
from cop_app.estimation.error_state import ERR_PARAMS, IDX_KF, IDX_KM, NE, NXA, NZ, boxplus, state_error
from cop_app.estimation.evaluate import INITIAL_STATE_STD, MIN_PARAM_STD_REL, evaluate_estimation, initial_covariance
from cop_app.estimation.measurements import augmented_truth, synthesize_measurements
from cop_app.estimation.results import EstimateHistory, EstimationResult, Measurements

__all__ = [
    "DIVERGENCE_FACTOR",
    "ERR_PARAMS",
    "IDX_KF",
    "IDX_KM",
    "INITIAL_STATE_STD",
    "MIN_PARAM_STD_REL",
    "NE",
    "NXA",
    "NZ",
    "PARAM_RANDOM_WALK_REL",
    "EstimateHistory",
    "EstimationResult",
    "Measurements",
    "augmented_truth",
    "boxplus",
    "evaluate_estimation",
    "initial_covariance",
    "nees_bounds",
    "run_ekf",
    "state_error",
    "synthesize_measurements",
]
