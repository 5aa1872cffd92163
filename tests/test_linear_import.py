"""Linear controller import: zero-order hold against closed forms, and the block's run."""

import numpy as np
import pytest

from hil.estimation.linear_import import LinearBlock, discretize


@pytest.mark.parametrize("T", [1e-3, 6e-3, 0.25])
def test_zoh_of_a_double_integrator_is_its_closed_form(T):
    A = [[0.0, 1.0], [0.0, 0.0]]
    B = [[0.0], [1.0]]
    Ad, Bd, Cd, Dd = discretize(A, B, [[1.0, 0.0]], [[0.0]], T)
    np.testing.assert_allclose(Ad, [[1.0, T], [0.0, 1.0]], rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(Bd, [[T * T / 2], [T]], rtol=1e-12, atol=1e-18)
    np.testing.assert_array_equal(Cd, [[1.0, 0.0]])
    np.testing.assert_array_equal(Dd, [[0.0]])


def test_zoh_block_is_exact_for_a_held_input():
    """A first-order lag k/(tau s + 1) driven by a held step: y(nT) = k u (1 - e^(-nT/tau))."""
    k, tau, T = 2.5, 0.03, 1e-3
    block = LinearBlock.from_transfer_function([k], [tau, 1.0], T)
    ys = [block.step([0.8])[0] for _ in range(200)]
    n = np.arange(200)
    np.testing.assert_allclose(ys, k * 0.8 * (1 - np.exp(-n * T / tau)), rtol=1e-10,
                               atol=1e-12)


def test_block_runs_a_double_integrator_from_its_transfer_function():
    """1/s^2 from a transfer function: position after n held unit steps is (nT)^2 / 2."""
    T = 6e-3
    block = LinearBlock.from_transfer_function([1.0], [1.0, 0.0, 0.0], T)
    for _ in range(100):
        y = block.step([1.0])[0]
    np.testing.assert_allclose(y, (99 * T) ** 2 / 2, rtol=1e-10)
    block.reset()
    assert block.step([1.0])[0] == 0.0


def test_pure_gain_and_multi_io():
    g = LinearBlock.from_state_space([], np.zeros((0, 2)), np.zeros((1, 0)), [[2.0, -1.0]],
                                     1e-3)
    np.testing.assert_allclose(g.step([3.0, 1.0]), [5.0])


def test_dimensions_are_checked_with_the_name():
    with pytest.raises(ValueError, match="B: must be 2 x"):
        discretize(np.eye(2), np.ones((3, 1)), np.ones((1, 2)), [[0.0]], 1e-3)
    with pytest.raises(ValueError, match="D: must be 1 x 1"):
        discretize(np.eye(2), np.ones((2, 1)), np.ones((1, 2)), np.zeros((2, 1)), 1e-3)
    with pytest.raises(ValueError, match="proper"):
        LinearBlock.from_transfer_function([1.0, 0.0, 0.0], [1.0, 1.0], 1e-3)
    with pytest.raises(ValueError, match="period_s"):
        discretize(np.eye(1), [[1.0]], [[1.0]], [[0.0]], 0.0)
