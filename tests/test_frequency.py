"""Frequency responses, loop transfers and closed loops against python-control."""

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hsvjax as hj


def _lin(sys, names=None):
    return hj.Linearization.from_control(sys, state_names=names)


def flexible_plant(wf=2.0, zf=0.02):
    """Two inputs, two outputs: a rigid pitch-like part and a lightly damped mode at wf."""
    A = np.array(
        [
            [0.0, 1.0, 0.0, 0.0, 0.0],
            [-0.5, -0.8, 0.3, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0, 0.0],
            [0.0, 0.2, -(wf**2), -2 * zf * wf, 0.0],
            [1.0, 0.0, 0.0, 0.0, -3.0],
        ]
    )
    B = np.array([[0.0, 0.0], [1.0, 0.2], [0.0, 0.0], [0.5, 1.0], [0.0, 1.0]])
    C = np.array([[1.0, 0.0, 0.4, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0]])
    D = np.array([[0.0, 0.0], [0.0, 0.1]])
    return control.ss(A, B, C, D)


W = np.logspace(-2, 2, 300)


def test_frequency_response_matches_python_control():
    sys = flexible_plant()
    fr = hj.frequency_response(_lin(sys), W)
    ref = sys(1j * W)  # (p, m, n_w)
    got = np.moveaxis(np.asarray(fr.response), 0, -1)
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=0)
    mag, _phase, _ = sys.frequency_response(W)
    np.testing.assert_allclose(np.moveaxis(np.asarray(fr.magnitude), 0, -1), mag, rtol=1e-6)
    jitted = jax.jit(lambda lin, w: hj.frequency_response(lin, w).response)(_lin(sys), W)
    np.testing.assert_allclose(jitted, fr.response, rtol=1e-12)


def test_batched_response_and_singular_values():
    systems = [flexible_plant(wf) for wf in (1.5, 2.0, 2.5)]
    lins = [_lin(s) for s in systems]
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *lins)
    H = hj.frequency_response(batch, W).response
    assert H.shape == (3, len(W), 2, 2)
    for i, s in enumerate(systems):
        np.testing.assert_allclose(np.moveaxis(np.asarray(H[i]), 0, -1), s(1j * W), rtol=1e-6)
    sv = hj.singular_values(batch, W)
    ref = control.singular_values_response(systems[1], W)
    np.testing.assert_allclose(np.asarray(sv[1]).T, ref.magnitude[:, 0, :], rtol=1e-6)


def test_gradient_of_response_matches_finite_differences():
    def mag(wf):
        sys = flexible_plant()
        A = jnp.asarray(sys.A).at[3, 2].set(-(wf**2))
        lin = hj.Linearization(
            A=A,
            B=jnp.asarray(sys.B),
            C=jnp.asarray(sys.C),
            D=jnp.asarray(sys.D),
            state_names=tuple("abcde"),
            input_names=("u0", "u1"),
            output_names=("y0", "y1"),
            x0=jnp.zeros(5),
            u0=jnp.zeros(2),
        )
        return jnp.abs(hj.frequency_response(lin, jnp.array([1.9])).response[0, 0, 1])

    g = jax.grad(mag)(2.0)
    h = 1e-6
    fd = (mag(2.0 + h) - mag(2.0 - h)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-5)


def test_loop_at_a_time_feedback_and_sensitivity():
    sys = flexible_plant()
    L = _lin(sys)
    # loop 0 with loop 1 closed (negative feedback), by python-control
    K1 = control.ss([], [], [], [[0.0, 0.0], [0.0, 1.0]])
    closed1 = control.feedback(sys, K1)
    ref = closed1[0, 0]
    L0 = hj.loop_at_a_time(L, 0)
    np.testing.assert_allclose(
        np.asarray(hj.frequency_response(L0, W).response)[:, 0, 0], ref(1j * W), rtol=1e-6
    )
    T = hj.feedback(L)
    np.testing.assert_allclose(
        np.moveaxis(np.asarray(hj.frequency_response(T, W).response), 0, -1),
        control.feedback(sys, np.eye(2))(1j * W),
        rtol=1e-6,
        atol=1e-12,
    )
    S = hj.sensitivity(L)
    Sref = control.feedback(control.ss([], [], [], np.eye(2)), sys)
    np.testing.assert_allclose(
        np.moveaxis(np.asarray(hj.frequency_response(S, W).response), 0, -1),
        Sref(1j * W),
        rtol=1e-6,
        atol=1e-12,
    )
    with pytest.raises(ValueError, match="out of range"):
        hj.loop_at_a_time(L, 2)


def test_bad_inputs():
    L = _lin(flexible_plant())
    with pytest.raises(ValueError, match="1-D"):
        hj.frequency_response(L, np.ones((2, 2)))
    with pytest.raises(TypeError, match="Linearization"):
        hj.frequency_response(np.eye(2), W)


# ------------------------------------------------------------------ the vehicle (shared loop)


@pytest.fixture(scope="module")
def c1_setup(parker):
    scen = hj.scenarios.get("parker_climb", parker)
    ctrl = hj.controllers.FeedbackLinearization.parker2007(parker, integral=True)
    return parker, ctrl, scen


def test_c1_loop_closes_to_the_closed_loop_linearization(c1_setup):
    veh, ctrl, scen = c1_setup
    L = hj.loop_transfer(veh, ctrl, scen)
    assert L.input_names == ("Phi_c", "delta_e_c")
    np.testing.assert_allclose(L.mismatch, 0.0, atol=1e-9)
    cl = hj.closed_loop_linearization(veh, ctrl, hj.trim(veh, scen.condition))
    ref = np.linalg.eigvals(np.asarray(cl.A))
    got = np.linalg.eigvals(np.asarray(hj.feedback(L).A))
    # every pole of the closed-loop linearization is a pole of the closed loop; the extra ones
    # are the reference-model poles at -omega_ref (= -1), held here at the setpoint
    for p in ref:
        assert np.min(np.abs(got - p)) < 1e-6 * (1.0 + abs(p))
    extra = [p for p in got if np.min(np.abs(ref - p)) > 1e-6 * (1.0 + abs(p))]
    np.testing.assert_allclose(np.real(extra), -1.0, atol=1e-4)
    # frequency response against python-control on the same matrices
    w = np.logspace(-2, 2, 50)
    Lc = L.to_control()
    np.testing.assert_allclose(
        np.moveaxis(np.asarray(hj.frequency_response(L, w).response), 0, -1), Lc(1j * w), rtol=1e-6
    )
    with pytest.raises(ValueError, match="input"):
        hj.loop_transfer(veh, ctrl, scen, at="middle")


def test_output_loop_names(c1_setup):
    veh, ctrl, scen = c1_setup
    Lo = hj.loop_transfer(veh, ctrl, scen, at="output")
    assert Lo.input_names == ("h", "V", "alpha", "theta", "Q", "Phi", "Phi_dot")
    # the same closed loop, whichever side it is broken on
    pi = np.sort_complex(
        np.linalg.eigvals(np.asarray(hj.feedback(hj.loop_transfer(veh, ctrl, scen)).A))
    )
    po = np.sort_complex(np.linalg.eigvals(np.asarray(hj.feedback(Lo).A)))
    np.testing.assert_allclose(np.sort(np.abs(pi)), np.sort(np.abs(po)), rtol=1e-6, atol=1e-9)


def test_from_control_round_trip():
    """Linearization.from_control keeps the matrices and the labels; to_control inverts it."""
    sys = control.ss(
        [[0.0, 1.0], [-2.0, -0.3]],
        [[0.0], [1.0]],
        [[1.0, 0.0]],
        [[0.0]],
        states=["q", "w"],
        inputs=["f"],
        outputs=["pos"],
    )
    lin = hj.Linearization.from_control(sys)
    assert (lin.state_names, lin.input_names, lin.output_names) == (("q", "w"), ("f",), ("pos",))
    back = lin.to_control()
    for a, b in ((back.A, sys.A), (back.B, sys.B), (back.C, sys.C), (back.D, sys.D)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="state names"):
        hj.Linearization.from_control(sys, state_names=("a",))
