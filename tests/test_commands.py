"""Command normalisation: the safe range maps to [-1, 1] and deltas are differences of normalised commands."""

import numpy as np
from hypothesis import given, strategies as st

from njf_data.commands import denormalize, denormalize_delta, normalize, normalize_delta

LOW, HIGH = np.array([-1.5, 0.0]), np.array([0.5, 0.02])


def test_safe_range_maps_to_minus_one_one() -> None:
    np.testing.assert_allclose(normalize(LOW, LOW, HIGH), [-1, -1])
    np.testing.assert_allclose(normalize(HIGH, LOW, HIGH), [1, 1])
    np.testing.assert_allclose(normalize((LOW + HIGH) / 2, LOW, HIGH), [0, 0], atol=1e-12)


@given(st.lists(st.floats(-1, 1), min_size=2, max_size=2), st.lists(st.floats(-1, 1), min_size=2, max_size=2))
def test_delta_is_difference_of_normalised_commands(a: list[float], b: list[float]) -> None:
    ua, ub = denormalize(np.array(a), LOW, HIGH), denormalize(np.array(b), LOW, HIGH)
    np.testing.assert_allclose(normalize_delta(ub - ua, LOW, HIGH), normalize(ub, LOW, HIGH) - normalize(ua, LOW, HIGH),
                               atol=1e-9)
    np.testing.assert_allclose(denormalize_delta(normalize_delta(ub - ua, LOW, HIGH), LOW, HIGH), ub - ua, atol=1e-12)
