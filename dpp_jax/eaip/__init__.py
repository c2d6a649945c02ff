"""Environment-adaptive Interaction Primitives (thesis Appendix A): DMPs, DTW phase estimation, (Ea)IPs.

Import as ``import dpp_jax.eaip as eaip``. The validated, batched entry points are in
`dpp_jax.eaip.api` (re-exported here); the pure single-trajectory kernels in
`dpp_jax.eaip.dmp` (A.1–A.4), `.dtw` (A.5) and `.ip` (A.6–A.14); the §A.3 toy task in
`.toy` and its evaluation in `.study`.
"""

from dpp_jax.eaip.api import (
  IPModel,
  dtw_distances,
  estimate_phase,
  fit,
  fit_dmp,
  n_env,
  predict,
  rollout,
  sample_posterior,
)
from dpp_jax.eaip.dmp import DMPConfig, dmp_config
from dpp_jax.eaip.ip import ParamGaussian, Prediction, condition, covariance, fit_gaussian

__all__ = [
  "DMPConfig",
  "IPModel",
  "ParamGaussian",
  "Prediction",
  "condition",
  "covariance",
  "dmp_config",
  "dtw_distances",
  "estimate_phase",
  "fit",
  "fit_dmp",
  "fit_gaussian",
  "n_env",
  "predict",
  "rollout",
  "sample_posterior",
]
