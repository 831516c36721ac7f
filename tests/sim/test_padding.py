import numpy as np
import pytest

from sim.padding import pad_rows


def test_pad_rows_repeats_row_zero_and_keeps_the_rest():
    a = np.arange(12, dtype=np.float64).reshape(3, 2, 2)
    p = pad_rows(a, 5)
    assert p.shape == (5, 2, 2) and p.dtype == np.float64
    np.testing.assert_array_equal(p[:3], a)
    np.testing.assert_array_equal(p[3:], np.stack([a[0], a[0]]))
    assert pad_rows(a, 3) is a and pad_rows(a, 2) is a  # nothing to pad: the same array
    assert pad_rows(a.tolist(), 4, np.float32).dtype == np.float32


def test_pad_rows_empty_needs_a_row():
    with pytest.raises(ValueError, match="no row to repeat"):
        pad_rows(np.zeros((0, 3)), 2)
    assert pad_rows(np.zeros((0, 3)), 0).shape == (0, 3)
