"""services.domain.errors.check_array: accepts exactly the arrays of the expected shape (None a
free axis) and finite values, returns a float64 copy, and names what was wrong."""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.domain.errors import DarcValueError, check_array

dims = st.lists(st.integers(0, 4), min_size=0, max_size=3)


@settings(deadline=None)
@given(found=dims, expected=dims, free=st.lists(st.booleans(), min_size=3, max_size=3),
       kind=st.sampled_from(["tuple", "list", "ndarray"]))
def test_accepts_exactly_the_expected_shape(found, expected, free, kind):
    shape = [None if f else e for e, f in zip(expected, free)]
    if kind == "ndarray":  # an array of axis lengths (no free axis)
        shape = [e if e is not None else 0 for e in shape]
        shape = np.array(shape, dtype=np.int64)
    elif kind == "tuple":
        shape = tuple(shape)
    value = np.arange(int(np.prod(found)), dtype=np.int64).reshape(found)
    fits = len(found) == len(shape) and all(e is None or e == f for e, f in zip(shape, found))
    if fits:
        arr = check_array("x", value, shape)
        assert arr.dtype == np.float64 and arr.shape == tuple(found) and np.array_equal(arr, value)
        assert not np.shares_memory(arr, value)
    else:
        pretty = "(" + ", ".join("N" if e is None else str(e) for e in shape) + (",)" if len(shape) == 1 else ")")
        with pytest.raises(DarcValueError, match=rf"^x: expected shape {re.escape(pretty)} but found "):
            check_array("x", value, shape)


def test_names_the_first_non_finite_entry_and_a_non_numeric_value():
    with pytest.raises(DarcValueError, match=r"^v: expected finite values but found nan at index \(1, 0\)$"):
        check_array("v", [[1.0, 2.0], [np.nan, np.inf]], (2, 2))
    assert np.isnan(check_array("v", [np.nan], (1,), finite=False)[0])
    with pytest.raises(DarcValueError, match=r"^v: expected a numeric array but found str"):
        check_array("v", "abc", (3,))
