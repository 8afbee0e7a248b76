"""Mach blending of neighbouring step-response ROMs (seed sec. 5.4)."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from aerorom_service.online.blend import MachBlend

MACHS = np.array([0.3, 0.9, 1.05, 1.1, 3.0])


@given(st.floats(0.0, 4.0), st.sampled_from(["1", "2"]))
def test_weights_are_a_partition_of_unity_over_at_most_two_neighbours(mach, method):
    w = MachBlend(MACHS, method).weights(mach).copy()
    assert np.all(w >= 0) and abs(w.sum() - 1.0) < 1e-15
    nz = np.flatnonzero(w)
    assert 1 <= nz.size <= 2 and (nz.size == 1 or nz[1] == nz[0] + 1)


@given(st.floats(0.3, 3.0))
def test_method_1_is_linear_in_mach(mach):
    """Method 1: y = (L2/L) y(Ms1) + (L1/L) y(Ms2), so blending the Machs themselves returns M."""
    w = MachBlend(MACHS, "1").weights(mach)
    assert abs(w @ MACHS - mach) < 1e-12


def test_method_2_picks_the_nearest_and_ends_hold():
    b = MachBlend(MACHS, "2")
    assert b.weights(0.5).tolist() == [1, 0, 0, 0, 0]
    assert b.weights(0.7).tolist() == [0, 1, 0, 0, 0]
    assert b.weights(2.5).tolist() == [0, 0, 0, 0, 1]
    lin = MachBlend(MACHS, "1")
    assert lin.weights(0.1).tolist() == [1, 0, 0, 0, 0]
    assert lin.weights(5.0).tolist() == [0, 0, 0, 0, 1]
    assert lin.weights(1.05).tolist() == [0, 0, 1, 0, 0]


def test_bad_step_machs_and_methods_are_refused():
    with pytest.raises(ValueError, match="strictly increasing"):
        MachBlend(np.array([1.0, 1.0]))
    with pytest.raises(ValueError, match="blend method"):
        MachBlend(MACHS, "3")
