"""Compiled calls (compiled.calls): the entry point computes what the dispatcher computes
for every array its declared kind takes, an argument of another kind is refused when bound
(naming it, its kind and the declared one), and the blocks give the same result for any
input array their kinds take, in place changes included."""

import numpy as np
import pytest
from numba import njit

from compiled.calls import FLOAT, INT, Kernel, array
from hil.control.impedance import ThreePartImpedance
from hil.control.observer import PerturbationObserver
from hil.maths.kinematics import rig_kinematics
from hil.maths.model import controller_model


@njit(cache=False)
def _weighted(a, w, out):
    s = 0.0
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            s += a[i, j] * w * (i + 2 * j + 1)
    out[0] = s
    return s


def _kernel(layout="A"):
    return Kernel(_weighted, a=array("float64", 2, layout, readonly=True), w=FLOAT,
                  out=array("float64", 1))


def test_entry_point_agrees_with_the_dispatcher_for_each_layout():
    k = _kernel()
    a = np.arange(12.0).reshape(3, 4)
    out = np.zeros(1)
    entries = set()
    for x in (a, np.asfortranarray(a), a[:, ::2], a[::2], a.T):
        entry = k.bind(a=x, w=0.5, out=out)
        want = _weighted.py_func(x, 0.5, np.zeros(1))
        assert entry(x, 0.5, out) == want == out[0]
        entries.add(entry)
    assert len(entries) == 1  # one compilation, for the declared kinds


def test_a_read_only_array_is_taken_where_the_kernel_only_reads():
    k = _kernel("C")
    a = np.arange(6.0).reshape(2, 3)
    a.flags.writeable = False
    out = np.zeros(1)
    assert k.bind(a=a, w=2.0, out=out)(a, 2.0, out) == _weighted.py_func(a, 2.0, out)


@pytest.mark.parametrize(("name", "value", "kind"), [
    ("a", np.ones((2, 2), dtype=np.float32), "array(float32, 2d, C)"),
    ("a", np.ones(4), "array(float64, 1d, C)"),
    ("a", np.ones((4, 4))[:, ::2], "array(float64, 2d, A)"),
    ("a", np.asfortranarray(np.ones((3, 2))), "array(float64, 2d, F)"),
    ("a", [[1.0, 2.0]], "reflected list(reflected list(float64)"),
    ("w", 1j, "complex128"),
    ("out", np.ones(1, dtype=np.int64), "array(int64, 1d, C)"),
])
def test_an_argument_of_another_kind_is_refused_when_bound(name, value, kind):
    k = _kernel("C")
    good = {"a": np.ones((2, 2)), "w": 1.0, "out": np.zeros(1)}
    with pytest.raises(TypeError) as err:
        k.bind(**dict(good, **{name: value}))
    assert f"_weighted: argument {name} is {kind}" in str(err.value)
    assert f"expected {k.kinds[name]}" in str(err.value)


def test_a_read_only_array_is_refused_where_the_kernel_writes():
    out = np.zeros(1)
    out.flags.writeable = False
    with pytest.raises(TypeError, match="argument out is readonly array"):
        _kernel().bind(out=out)


def test_an_int_is_refused_for_a_float_the_other_way_round():
    k = Kernel(_weighted, a=array("float64", 2), w=INT, out=array("float64", 1))
    with pytest.raises(TypeError, match="argument w is float64, expected int64"):
        k.bind(w=0.5)


def test_kinds_must_name_every_argument_in_order():
    with pytest.raises(TypeError, match=r"its arguments are \['a', 'w', 'out'\]"):
        Kernel(_weighted, a=array("float64", 2), out=array("float64", 1), w=FLOAT)


def _impedance():
    return ThreePartImpedance(rig_kinematics(), [controller_model("physical")] * 2, 12.0,
                              900.0, 200.0)


def test_impedance_result_does_not_depend_on_the_input_arrays_kind_or_identity():
    rng = np.random.default_rng(3)
    q = rng.uniform(-1.0, 1.0, (5, 2, 2))
    qd = rng.uniform(-2.0, 2.0, (5, 2, 2))
    x_d = rng.uniform(0.2, 0.5, (5, 2, 2))
    fresh, reused, mixed = _impedance(), _impedance(), _impedance()
    q_in, qd_in, x_in = np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2))
    for k in range(5):
        # the reused arrays are changed in place, as the loop does with its measurement
        q_in[...], qd_in[...], x_in[...] = q[k], qd[k], x_d[k]
        want = fresh.update(q[k].copy(), qd[k].copy(), x_d[k].copy()).copy()
        np.testing.assert_array_equal(reused.update(q_in, qd_in, x_in), want)
        # one block given C-ordered arrays, then Fortran-ordered ones, then C again
        pick = np.asfortranarray if k % 2 else np.ascontiguousarray
        np.testing.assert_array_equal(mixed.update(pick(q[k]), pick(qd[k]), pick(x_d[k])),
                                      want)


def test_impedance_refuses_an_input_of_another_dtype():
    q = np.zeros((2, 2), dtype=np.float32)
    with pytest.raises(TypeError, match="argument q is array\\(float32, 2d, C\\)"):
        _impedance().update(q, np.zeros((2, 2)), np.zeros((2, 2)))


def test_observer_reads_a_strided_acceleration_view():
    """The estimator bank's EKF feeds are column views (not C-contiguous): the observer
    must read them as such, tick after tick."""
    models = [controller_model("physical")] * 2
    comp = _impedance().comp
    a = PerturbationObserver(models, comp, 1e-3, filter_hz=None, lag=1.0)
    b = PerturbationObserver(models, comp, 1e-3, filter_hz=None, lag=1.0)
    rng = np.random.default_rng(4)
    state = np.zeros((2, 6))
    view = state[:, 4:6]  # as EkfDynamic.x[:, 4:6]
    q = np.zeros((2, 2))
    qdd_c = np.zeros((2, 2))
    for _ in range(6):
        state[...] = rng.normal(size=(2, 6))
        q[...] = rng.uniform(-1.0, 1.0, (2, 2))
        qdd_c[...] = rng.normal(size=(2, 2))
        np.testing.assert_array_equal(a.update(q, view, qdd_c),
                                      b.update(q.copy(), view.copy(), qdd_c.copy()))


def test_rebind_checks_each_new_object_and_refuses_one_of_another_kind():
    k = _kernel("C")
    a, out = np.ones((2, 2)), np.zeros(1)
    seen = k.rebind(("a", "out"), (None, None), (a, out))
    assert seen == (a, out)
    b = np.ones((2, 2), dtype=np.float32)
    with pytest.raises(TypeError, match=r"argument a is array\(float32, 2d, C\)"):
        k.rebind(("a", "out"), seen, (b, out))
