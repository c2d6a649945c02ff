"""The learner interface (the optax pattern: a NamedTuple of pure functions).

A learner is built for one environment spec and one static configuration:

  learner = kdpp(env.spec, capacity=512)
  state = learner.init(key, hparams)
  psi = learner.preferences(state, hparams, obs)            # [A]: Ψ (DPP family) or Q
  state, metrics = learner.fit(state, buffer, batch, hparams)

`fit` sees the whole sample-reuse buffer (all iterations so far, this one included)
and the iteration's new batch separately, because the kernel learners grow their
dictionary from the new samples only (§5.1.3) and report the Bellman error over them
(eq. 5.10). `metrics` is a dict of scalars with the same keys every iteration. The batch
is the buffer's newest rows (the loops append it just before the fit), and the library's
learners read its values from there (`buffer.newest_rows`): a non-finite sample is
quarantined by the buffer (stored as zeros, `Buffer.valid` False), and every learner
leaves such rows out of every fit through `buffer.buffer_valid_mask` and out of the
batch's uses through the mask `newest_rows` returns (`dpp_jax.buffer`).

`snapshot(state)` returns what `preferences` needs of a state and nothing more (the
kernel learners drop their C × C Gram and factor); the loop keeps the snapshot of the
best test so far when `TrainConfig.keep_best` is set. The default keeps the whole state.

`capacity` (a `CapacityPlan`, the kernel learners') lets the training loop run the
iterations at a smaller capacity while the state fits (`train.loop_run`).

`target_range(iteration, reward_bound, hparams) -> (lower, upper)` bounds the regression
targets of iteration k while the iterate has not diverged (`dpp_target_range`,
`greedy_target_range`); the loop flags a run whose targets leave it by far
(`dpp_jax.train.target_divergence`). ``None``: no such check.

`hparam_fields` names the `HParams` fields the learner reads (the training loop adds
`LOOP_FIELDS`: η_explore of the exploration policy). All learners share one `HParams`
pytree, so that one vmapped sweep takes any learner; a grid over a field the chosen learner
does not read would run identical copies, so `check_swept_fields` (called by `make_sweep`
and `dpp-train`) refuses it. ``None`` (a learner that does not declare its fields) skips
the check.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

from dpp_jax import operators


class CapacityPlan(NamedTuple):
  """How a learner with a fixed-capacity state (a kernel dictionary) runs at a smaller
  capacity while its state fits, so that an iteration's cost follows what the state
  holds, not what it could hold (`train.bucketed_run`; `KernelConfig.buckets`).

  Attributes:
    ladder: the capacities, ascending; the last is the learner's own.
    at_capacity: ``c -> Learner``, the same learner built for c slots (without a plan).
    resize: ``(state, c) -> state``, a state or its snapshot moved to c slots (exact
      while what it holds fits).
    embed: ``(full, part) -> full``, `full` with the slots of `part` (a `resize` of it
      to fewer slots, since grown within them) written in.
    size: ``state -> int32 []``, the slots in use.
    overflowed: ``(state, new_state) -> bool []``, whether the fit from `state` to
      `new_state` needed more slots than its capacity had (then the loop repeats that
      iteration at the next capacity).
  """

  ladder: tuple[int, ...]
  at_capacity: Callable[[int], Any]
  resize: Callable[[Any, int], Any]
  embed: Callable[[Any, Any], Any]
  size: Callable[[Any], Any]
  overflowed: Callable[[Any, Any], Any]


class Learner(NamedTuple):
  name: str
  init: Callable[..., Any]
  preferences: Callable[..., Any]
  fit: Callable[..., tuple[Any, dict]]
  config: Any  # static configuration (a frozen dataclass), saved beside checkpoints
  snapshot: Callable[[Any], Any] | None = None  # state -> the part `preferences` reads
  hparam_fields: tuple[str, ...] | None = None  # HParams fields init/preferences/fit read
  capacity: CapacityPlan | None = None  # smaller capacities the loop may run at (None: always this one)
  target_range: Callable[..., Any] | None = None  # (k, R, hparams) -> the targets' (lower, upper)


# What the training loop itself reads of HParams (the exploration policy, eq. 5.9).
LOOP_FIELDS = ("eta_explore",)


def dpp_target_range(num_actions: int, iteration, reward_bound, hparams):
  """The range of the DPP targets OΨ_k (eq. 3.17) of iteration k: exact DPP's Ψ_{k+1}
  (`operators.dpp_preference_bounds`)."""
  return operators.dpp_preference_bounds(iteration + 1, reward_bound, hparams.gamma, hparams.eta, num_actions)


def greedy_target_range(iteration, reward_bound, hparams):
  """The range of the greedy targets r + γ·max_a Q_k(s', a) (fitted Q-iteration, LSPE) and of
  LSPI's Q^π: |Q| ≤ R/(1 − γ) for every policy's values and every iterate from Q_0 = 0."""
  del iteration
  bound = reward_bound / (1 - hparams.gamma)
  return -bound, bound


def target_range_for(target: str, num_actions: int):
  """`Learner.target_range` of a target kind: ``"dpp"`` (OΨ_k, eq. 3.17) or ``"greedy"``."""
  if target == "dpp":
    return functools.partial(dpp_target_range, num_actions)
  return greedy_target_range


def check_swept_fields(learner: Learner, names) -> None:
  """ValueError when a swept hyperparameter is one that `learner` (and the loop) never reads."""
  if learner.hparam_fields is None:
    return
  used = set(learner.hparam_fields) | set(LOOP_FIELDS)
  unused = [n for n in names if n not in used]
  if unused:
    raise ValueError(f"{', '.join(unused)}: not a hyperparameter of {learner.name} (it reads "
                     f"{', '.join(sorted(used))}); sweeping it would run identical copies")


def policy_snapshot(learner: Learner, state):
  """`learner.snapshot(state)`, or the whole state for a learner that defines none."""
  return state if learner.snapshot is None else learner.snapshot(state)


class ExecutionOptions:
  """Base of a learner's execution settings: how it computes, not what it computes.

  Checkpoints record them but do not compare them: a run may resume with other ones.
  """
