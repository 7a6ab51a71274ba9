"""The one definition of a number in requests, files and arguments (``amrd.validation``)."""

import math

import numpy as np
import pytest

from amrd.validation import as_finite, as_number


@pytest.mark.parametrize("v, want", [(1, 1.0), (-2.5, -2.5), (np.float32(0.5), 0.5), (np.int64(3), 3.0)])
def test_real_numbers_are_read_as_floats(v, want):
    assert as_number(v) == want and as_finite(v) == want
    assert type(as_finite(v)) is float


@pytest.mark.parametrize("v", [True, False, np.bool_(True), "5", b"5", None, [1.0], 1j])
def test_bools_strings_and_containers_are_not_numbers(v):
    assert as_number(v) is None and as_finite(v) is None


def test_inf_and_nan_are_numbers_but_not_finite():
    for v in (math.inf, -math.inf, math.nan, np.float64("nan")):
        assert as_number(v) is not None and as_finite(v) is None
