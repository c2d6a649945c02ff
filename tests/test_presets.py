"""Presets: the thesis's stated values, literally and under the reading study's reading."""

import pytest

from dpp_jax.presets import RAW_RADIAN_ACTION_BANDWIDTH, get_preset


@pytest.mark.parametrize("dof,rollouts,tol,capacity", [(5, 5, 0.025, 1024), (40, 10, 0.05, 4096)])
def test_thesis_literal_is_section_5_2_1(dof, rollouts, tol, capacity):
  p = get_preset("thesis-literal", dof)
  assert (p.train.iterations, p.train.rollouts, p.train.steps) == (50, rollouts, 100)
  hp = p.hparams
  assert (hp.gamma, hp.sigma, hp.eta, hp.tol) == (0.95, 0.1, 0.01, tol)
  assert (hp.state_bandwidth, hp.action_bandwidth) == (1.0, 1.0)
  assert p.learner == dict(capacity=capacity, ridge="feature", prior="zero", regularizer="sigma2_n")


def test_thesis_differs_from_the_literal_reading_in_two_choices_only():
  literal, reading = get_preset("thesis-literal", 5), get_preset("thesis", 5)
  assert reading.train == literal.train
  assert reading.hparams._replace(action_bandwidth=1.0) == literal.hparams
  assert reading.hparams.action_bandwidth == pytest.approx(1 / 0.0875) == RAW_RADIAN_ACTION_BANDWIDTH
  assert reading.learner == dict(literal.learner, regularizer="sigma2")


def test_unknown_preset_names_the_known_ones():
  with pytest.raises(ValueError, match="thesis-literal"):
    get_preset("thesis_literal", 5)
