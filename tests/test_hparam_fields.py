"""Each learner's `hparam_fields` is what it reads, and sweeping another field is refused.

The declaration is pinned by behaviour, not by a list: a few iterations of the real loop
change when a declared field changes, and are bit-identical when any other field (outside
the loop's own `LOOP_FIELDS`) changes.
"""

import jax
import numpy as np
import pytest

from dpp_jax import HParams, make_sweep
from dpp_jax.features import rbf_grid
from dpp_jax.learners import deep_dpp, deep_fqi, kdpp, klspe, klspi, lspe, lspi, ludpp, lulspi, sadpp
from dpp_jax.learners.base import LOOP_FIELDS, check_swept_fields
from dpp_jax.train import TrainConfig, make_trainer
from toy_env import LineWorld

ENV = LineWorld()
CFG = TrainConfig(iterations=3, rollouts=2, steps=30)
BASE = HParams(eta=1.0, eta_explore=2.0, gamma=0.9, sigma=0.1, tol=0.05, state_bandwidth=0.7, action_bandwidth=1.0,
               beta=0.5, learning_rate=1e-2)
# Each field moved to another valid value.
MOVED = dict(eta=3.0, gamma=0.7, sigma=0.5, tol=0.3, state_bandwidth=0.3, action_bandwidth=0.4, beta=0.9,
             learning_rate=3e-2)

GRID = rbf_grid(ENV.spec, low=-1, high=1, per_state_dim=7, state_width=0.5, action_width=0.6)
LEARNERS = {
  "kdpp": lambda: kdpp(ENV.spec, capacity=32, prior="zero"),
  "klspi": lambda: klspi(ENV.spec, capacity=32, prior="zero"),
  "klspe": lambda: klspe(ENV.spec, capacity=32, prior="zero"),
  "deep_dpp": lambda: deep_dpp(ENV.spec, hidden=(8,), steps=5, batch_size=16),
  "deep_fqi": lambda: deep_fqi(ENV.spec, hidden=(8,), steps=5, batch_size=16),
  "sadpp": lambda: sadpp(ENV.spec, grid=GRID),
  "lspi": lambda: lspi(ENV.spec, grid=GRID),
  "lspe": lambda: lspe(ENV.spec, grid=GRID),
  "ludpp": lambda: ludpp(ENV.spec, grid=GRID, num_nearest=2, capacity=32),
  "lulspi": lambda: lulspi(ENV.spec, grid=GRID, num_nearest=2, capacity=32),
}


def _runner(learner):
  """One compiled run (hparams traced), so every moved field reuses the program."""
  trainer = make_trainer(ENV, learner, CFG)
  run = jax.jit(lambda k, h: trainer.run(trainer.init(k, h), h, CFG.iterations))

  def outcome(hp):
    state, metrics = run(jax.random.PRNGKey(0), hp.as_arrays())
    return np.concatenate([np.ravel(x) for x in jax.tree.leaves((state.learner_state, metrics["test_reward"]))])
  return outcome


@pytest.mark.parametrize("name", sorted(LEARNERS))
def test_declared_fields_are_the_ones_that_change_a_run(name):
  learner = LEARNERS[name]()
  outcome = _runner(learner)
  base = outcome(BASE)
  for field, value in MOVED.items():
    moved = outcome(BASE._replace(**{field: value}))
    changed = not np.array_equal(base, moved)  # bit-equal by construction when unread: one program
    assert changed == (field in learner.hparam_fields), (name, field)


def test_expected_declarations():
  fields = {name: set(make().hparam_fields) for name, make in LEARNERS.items()}
  assert "eta" in fields["kdpp"] and "eta" not in fields["klspi"] | fields["klspe"]
  assert "beta" in fields["klspe"] and "beta" not in fields["kdpp"] | fields["klspi"]
  assert fields["deep_dpp"] == {"eta", "gamma", "learning_rate"} and "eta" not in fields["deep_fqi"]
  assert LOOP_FIELDS == ("eta_explore",)


def test_sweeping_a_field_the_learner_does_not_read_is_refused():
  learner = klspi(ENV.spec, capacity=32)
  with pytest.raises(ValueError, match="eta: not a hyperparameter of klspi"):
    make_sweep(BASE, seeds=[0], grid={"eta": [0.1, 1.0]}, learner=learner)
  with pytest.raises(ValueError, match="beta"):
    check_swept_fields(learner, ["tol", "beta"])
  sweep = make_sweep(BASE, seeds=[0], grid={"tol": [0.1, 0.2], "eta_explore": [1.0, 2.0]}, learner=learner)
  assert sweep.size == 4
  check_swept_fields(learner._replace(hparam_fields=None), ["eta"])  # undeclared: not checked
