"""dpp_jax: Dynamic Policy Programming and its kernel / local-update extensions in JAX.

The public API; internals may move. No MuJoCo here: environments live in `envs_mjx`.
"""

import importlib.metadata

from dpp_jax import operators, tabular
from dpp_jax.xla_flags import configure_cpu
from dpp_jax.buffer import Buffer, Transitions, buffer_add, buffer_init
from dpp_jax.dictionary import (
  KernelDictionary,
  ald_scores,
  dictionary_features,
  dictionary_init,
  dictionary_insert,
)
from dpp_jax.env import Env, EnvShapes, EnvSpec, Recipe, check_env
from dpp_jax.hparams import HParams, check_hparams_shapes, raise_if_invalid, validate_hparams
from dpp_jax.kernels import gaussian_kernel, gaussian_kernel_matrix
from dpp_jax.learners import (
  KDPPConfig,
  KDPPState,
  KernelConfig,
  KernelExecution,
  KernelState,
  Learner,
  kdpp,
  kernel_learner,
  klspe,
  klspi,
  make_learner,
)
from dpp_jax.operators import (
  bellman_error,
  boltzmann_softmax,
  dpp_target,
  greedy_action,
  scaled_log_sum_exp,
  softmax_policy,
)
from dpp_jax.checkpoint import Checkpointer
from dpp_jax.chunked import train_with_checkpoints
from dpp_jax.host import GymnasiumHostEnv, HostEnv, HostLoopError, HostTrainer, make_host_trainer
from dpp_jax.recipe import Setup, from_recipe, recipe_of
from dpp_jax.resources import check_learner_run_fits, learner_run_bytes
from dpp_jax.sharding import batch_mesh, gather_to_host, run_sharded_sweep, shard_runs
from dpp_jax.success import (
  GroupDistribution,
  binomial_interval,
  cumulative_success,
  first_success,
  group_success_distribution,
  success_ever,
  success_summary,
)
from dpp_jax.sweep import Sweep, make_sweep, run_sweep, select_run
from dpp_jax.train import (TrainConfig, Trainer, TrainState, check_learner_env, check_state, make_train, make_trainer,
                           rollout)

try:
  __version__ = importlib.metadata.version("dpp-jax")
except importlib.metadata.PackageNotFoundError:  # a source tree that was never installed
  __version__ = "0+unknown"

__all__ = [
  "ald_scores",
  "batch_mesh",
  "bellman_error",
  "binomial_interval",
  "boltzmann_softmax",
  "Buffer",
  "buffer_add",
  "buffer_init",
  "check_env",
  "check_hparams_shapes",
  "check_learner_env",
  "check_learner_run_fits",
  "check_state",
  "Checkpointer",
  "configure_cpu",
  "cumulative_success",
  "dictionary_features",
  "dictionary_init",
  "dictionary_insert",
  "dpp_target",
  "Env",
  "EnvShapes",
  "EnvSpec",
  "first_success",
  "gather_to_host",
  "gaussian_kernel",
  "gaussian_kernel_matrix",
  "from_recipe",
  "greedy_action",
  "group_success_distribution",
  "GroupDistribution",
  "GymnasiumHostEnv",
  "HostEnv",
  "HostLoopError",
  "HostTrainer",
  "HParams",
  "kdpp",
  "KDPPConfig",
  "KDPPState",
  "kernel_learner",
  "KernelConfig",
  "KernelDictionary",
  "KernelExecution",
  "KernelState",
  "klspe",
  "klspi",
  "Learner",
  "learner_run_bytes",
  "make_host_trainer",
  "make_learner",
  "make_sweep",
  "make_train",
  "make_trainer",
  "operators",
  "raise_if_invalid",
  "Recipe",
  "recipe_of",
  "rollout",
  "run_sharded_sweep",
  "run_sweep",
  "scaled_log_sum_exp",
  "select_run",
  "Setup",
  "shard_runs",
  "softmax_policy",
  "success_ever",
  "success_summary",
  "Sweep",
  "tabular",
  "train_with_checkpoints",
  "TrainConfig",
  "Trainer",
  "TrainState",
  "Transitions",
  "validate_hparams",
]
