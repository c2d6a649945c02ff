"""The learner interface (the optax pattern: a NamedTuple of pure functions).

A learner is built for one environment spec and one static configuration:

  learner = kdpp(env.spec, capacity=512)
  state = learner.init(key, hparams)
  psi = learner.preferences(state, hparams, obs)            # [A]: Ψ (DPP family) or Q
  state, metrics = learner.fit(state, buffer, batch, hparams)

`fit` sees the whole sample-reuse buffer (all iterations so far, this one included)
and the iteration's new batch separately, because the kernel learners grow their
dictionary from the new samples only (§5.1.3) and report the Bellman error over them
(eq. 5.10). `metrics` is a dict of scalars with the same keys every iteration.

`snapshot(state)` returns what `preferences` needs of a state and nothing more (the
kernel learners drop their C × C Gram and factor); the loop keeps the snapshot of the
best test so far when `TrainConfig.keep_best` is set. The default keeps the whole state.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple


class Learner(NamedTuple):
  name: str
  init: Callable[..., Any]
  preferences: Callable[..., Any]
  fit: Callable[..., tuple[Any, dict]]
  config: Any  # static configuration (a frozen dataclass), saved beside checkpoints
  snapshot: Callable[[Any], Any] | None = None  # state -> the part `preferences` reads


def policy_snapshot(learner: Learner, state):
  """`learner.snapshot(state)`, or the whole state for a learner that defines none."""
  return state if learner.snapshot is None else learner.snapshot(state)
