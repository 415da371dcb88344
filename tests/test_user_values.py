"""Values a user hands in are checked where they enter: Feature and Approach
fields, booleans that must be booleans (issue 34, classes 5 and 6)."""

import dataclasses

import numpy as np
import pytest
from helpers import user_approach

import jaxflock
from jaxflock.task import approaches
from jaxflock.task.approaches import Feature

V2 = approaches.VECTOR2


approach = user_approach


@pytest.mark.parametrize(
    "size, needle",
    [
        (-3, "size must be an integer in 1..65536, got -3"),
        (0, "got 0"),
        (2.5, "got 2.5"),
        ("3", "got '3'"),
        (True, "True"),
    ],
)
def test_a_feature_size_is_a_positive_integer(size, needle):
    with pytest.raises(ValueError, match=needle):
        Feature("x", size, "meaning", "units")
    assert Feature("x", np.int64(3), "m", "u").size == 3  # a numpy integer is an integer


def test_a_feature_needs_a_name_and_string_texts():
    with pytest.raises(ValueError, match="non-empty name"):
        Feature("", 1, "m", "u")
    with pytest.raises(ValueError, match="meaning must be a string"):
        Feature("x", 1, None, "u")


def test_features_from_a_generator_are_read_once():
    a = approach(features=(f for f in V2.features))
    assert a.obs_size == V2.obs_size and a.features == V2.features


def test_duplicate_feature_names_are_refused():
    with pytest.raises(ValueError, match=r"\['x'\] appear twice"):
        approach(features=(Feature("x", 1, "m", "u"), Feature("x", 2, "m", "u")))


def test_numpy_bounds_are_numbers_and_bools_are_not():
    a = approach(action_low=np.float32(-1.0), action_high=np.float64(1.0))
    assert (a.action_low, a.action_high) == (-1.0, 1.0) and type(a.action_low) is float
    with pytest.raises(ValueError, match="action_low must be a number, got True"):
        approach(action_low=True)
    with pytest.raises(ValueError, match="action_high must be a number, got nan"):
        approach(action_high=float("nan"))
    with pytest.raises(ValueError, match="action_low < action_high"):
        approach(action_low=1.0, action_high=-1.0)


def test_action_size_and_per_drone_and_description_are_checked():
    with pytest.raises(ValueError, match="action_size must be an integer in 1..1024, got 1000000000"):
        approach(action_size=10**9)
    with pytest.raises(ValueError, match="per_drone must be True or False, got 'no'"):
        approach(per_drone="no")
    with pytest.raises(ValueError, match="description must be a string"):
        approach(description=None)
    assert dataclasses.replace(approach(), per_drone=False).per_drone is False


def test_load_policy_takes_a_boolean_deterministic():
    with pytest.raises(ValueError, match="deterministic must be true or false, got 'no'"):
        jaxflock.load_policy("vector1_small", deterministic="no")


def test_the_adapters_take_a_boolean_random_starts():
    pytest.importorskip("pettingzoo")
    from jaxflock.interop import FlockParallelEnv

    with pytest.raises(ValueError, match="random_starts must be true or false, got 'no'"):
        FlockParallelEnv("vector1", random_starts="no")
