"""Writes tests/data/checkpoint_v0: a checkpoint of format dpp_jax.checkpoint/1, which
tests/test_checkpoint.py checks is refused in one line (format 2 does not read format 1).

It was run with the library as of commit 7851580^ (an early format-1 writer: its manifest
has no CRC-32s yet), with that commit's API (`ck.train_with_checkpoints`), e.g.

  git archive 7851580^ dpp_jax envs_mjx tests | tar -x -C /tmp/v0
  PYTHONPATH=/tmp/v0 TESTS_DIR=/tmp/v0/tests python tests/data/make_checkpoint_v0.py OUT

A 2-run kdpp sweep on the toy line world (capacity 16, T = 4, I = 2, J = 8), saved after
2 iterations: step 2, 80 KB.
"""

import os
import sys

sys.path.insert(0, os.environ.get("TESTS_DIR", os.path.join(os.path.dirname(__file__), "..")))

import jax  # noqa: E402

from dpp_jax import checkpoint as ck  # noqa: E402
from dpp_jax.hparams import HParams  # noqa: E402
from dpp_jax.learners import kdpp  # noqa: E402
from dpp_jax.sweep import make_sweep  # noqa: E402
from dpp_jax.train import TrainConfig, make_trainer  # noqa: E402
from toy_env import LineWorld  # noqa: E402

env = LineWorld()
learner = kdpp(env.spec, capacity=16)
config = TrainConfig(iterations=4, rollouts=2, steps=8)
trainer = make_trainer(env, learner, config)
sweep = make_sweep(HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.1, tol=0.05), seeds=[0, 1])
meta = ck.run_meta(env, learner, config, sweep.host_hparams, seeds=[0, 1])
state = jax.jit(jax.vmap(trainer.init))(sweep.keys, sweep.hparams)
with jax.numpy_dtype_promotion("strict"), jax.numpy_rank_promotion("raise"):
  ck.train_with_checkpoints(trainer, state, sweep.hparams, 2, 2, ck.Checkpointer(sys.argv[1], max_to_keep=1), meta=meta)
