"""dpp_jax: Dynamic Policy Programming and its kernel / local-update extensions in JAX.

The public API; internals may move. No MuJoCo here: environments live in `envs_mjx`.
"""

from dpp_jax import operators, tabular  # noqa: E402
from dpp_jax.xla_flags import configure_cpu  # noqa: E402
from dpp_jax.buffer import Buffer, Transitions, buffer_add, buffer_init  # noqa: E402
from dpp_jax.dictionary import (  # noqa: E402
  KernelDictionary,
  ald_scores,
  dictionary_features,
  dictionary_init,
  dictionary_insert,
)
from dpp_jax.env import Env, EnvSpec  # noqa: E402
from dpp_jax.hparams import HParams, validate_hparams  # noqa: E402
from dpp_jax.kernels import gaussian_kernel, gaussian_kernel_matrix  # noqa: E402
from dpp_jax.learners import (  # noqa: E402
  KDPPConfig,
  KDPPState,
  KernelConfig,
  KernelState,
  Learner,
  kdpp,
  kernel_learner,
  klspe,
  klspi,
  make_learner,
)
from dpp_jax.operators import (  # noqa: E402
  bellman_error,
  boltzmann_softmax,
  dpp_target,
  greedy_action,
  scaled_log_sum_exp,
  softmax_policy,
)
from dpp_jax.checkpoint import Checkpointer  # noqa: E402
from dpp_jax.chunked import train_with_checkpoints  # noqa: E402
from dpp_jax.host import GymnasiumHostEnv, HostEnv, HostLoopError, HostTrainer, make_host_trainer  # noqa: E402
from dpp_jax.presets import get_preset  # noqa: E402
from dpp_jax.sharding import batch_mesh, gather_to_host, run_sharded_sweep, shard_runs  # noqa: E402
from dpp_jax.sweep import Sweep, make_sweep, run_sweep, select_run  # noqa: E402
from dpp_jax.train import TrainConfig, Trainer, TrainState, make_train, make_trainer, rollout  # noqa: E402

__version__ = "0.1.0"

__all__ = [
  "ald_scores",
  "batch_mesh",
  "bellman_error",
  "boltzmann_softmax",
  "Buffer",
  "buffer_add",
  "buffer_init",
  "Checkpointer",
  "configure_cpu",
  "dictionary_features",
  "dictionary_init",
  "dictionary_insert",
  "dpp_target",
  "Env",
  "EnvSpec",
  "gather_to_host",
  "gaussian_kernel",
  "gaussian_kernel_matrix",
  "get_preset",
  "greedy_action",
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
  "KernelState",
  "klspe",
  "klspi",
  "Learner",
  "make_host_trainer",
  "make_learner",
  "make_sweep",
  "make_train",
  "make_trainer",
  "operators",
  "rollout",
  "run_sharded_sweep",
  "run_sweep",
  "scaled_log_sum_exp",
  "select_run",
  "shard_runs",
  "softmax_policy",
  "Sweep",
  "tabular",
  "train_with_checkpoints",
  "TrainConfig",
  "Trainer",
  "TrainState",
  "Transitions",
  "validate_hparams",
]
