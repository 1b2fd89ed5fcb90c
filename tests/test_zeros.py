"""Poles and transmission zeros: MODEL.md §3–5 check values, scipy's QZ on the numpy
transcription, python-control / slycot, actuator states (no spurious zeros), special systems,
non-square systems, gradients and vmap."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference_model as ref
import scipy.linalg
import scipy.optimize
from helpers import make_lin, perturbed

import hsvjax as hj

H_NOM, V_NOM = 85_000.0, 7702.0808
ACT_INPUTS = ("Phi_c", "delta_e_c")

# MODEL.md §3: rigid (h, V, alpha, theta, Q) poles.
RIGID_POLES = [1.6939, -1.7636, complex(-1.8e-5, 0.03926), complex(-1.8e-5, -0.03926), 0.0]
# MODEL.md §4: parker2007 poles and the seven (Phi, delta_e) -> (V, gamma) zeros.
PARKER_POLES = [
    1.6986,
    -1.7687,
    complex(-0.2497, 12.637),
    complex(-0.2497, -12.637),
    complex(-0.5172, 25.979),
    complex(-0.5172, -25.979),
    complex(-1.8e-5, 0.03926),
    complex(-1.8e-5, -0.03926),
    0.0,
]
PARKER_ZEROS = [
    -3.3141,
    3.3139,
    0.0,
    complex(-0.2499, 12.647),
    complex(-0.2499, -12.647),
    complex(-0.5172, 25.982),
    complex(-0.5172, -25.982),
]
# MODEL.md §5: three_mode pitch zeros (negative, positive) against the canard gang gain k_ec,
# each to 1e-4 relative (the spec prints four or five significant digits: half a unit of the last
# digit where that is looser), and the first flexible zero pair.
THREE_PITCH_ZEROS = {
    0.0: (-7.6306, 7.6360, 5e-4, 5e-4),
    -0.82: (-14.852, 14.847, 5e-4, 5e-4),
    -1.2: (-24.333, 24.282, 5e-4, 5e-4),
    -1.5: (-75.79, 75.74, 5e-3, 5e-3),
}
THREE_FLEX_ZERO = {
    0.0: complex(-0.4806, 25.034),
    -0.82: complex(-0.4732, 23.835),
    -1.2: complex(-0.4417, 22.509),
    -1.5: complex(-0.3562, 20.614),
}
# MODEL.md §5: three_mode open-loop poles at k_ec = 0 (the altitude pole at the origin aside).
THREE_POLES = [
    3.8768,
    -4.0222,
    complex(-0.4755, 23.905),
    complex(-0.4755, -23.905),
    complex(-1.0361, 51.789),
    complex(-1.0361, -51.789),
    complex(-2.054, 102.680),
    complex(-2.054, -102.680),
]


def match(actual, expected):
    """Pair each expected value with a distinct actual one (optimal assignment); returns the
    actual values in the order of ``expected``."""
    actual = np.asarray(actual, dtype=complex)
    expected = np.asarray(expected, dtype=complex)
    assert actual.size == expected.size, (np.sort_complex(actual), np.sort_complex(expected))
    cost = np.abs(actual[:, None] - expected[None, :])
    rows, cols = scipy.optimize.linear_sum_assignment(cost)
    out = np.empty_like(expected)
    out[cols] = actual[rows]
    return out


def assert_same_set(actual, expected, rtol, atol=0.0):
    got = match(actual, expected)
    err = np.abs(got - np.asarray(expected, dtype=complex))
    bound = rtol * np.abs(expected) + atol
    assert np.all(err <= bound), (got, expected, err)


def has_slycot():
    try:
        import slycot  # noqa: F401
    except ImportError:
        return False
    return True


def control_zeros(lin):
    control = pytest.importorskip("control")
    return control.ss(*(np.asarray(getattr(lin, k)) for k in "ABCD")).zeros()


@pytest.fixture(scope="module")
def nominal(parker, three, parker_trim, three_trim):
    """Linearizations and pole/zero sets of both presets, without and with actuator states."""
    out = {}
    for name, veh, tp in (("parker2007", parker, parker_trim), ("three_mode", three, three_trim)):
        for act, inputs in ((False, ("Phi", "delta_e")), (True, ACT_INPUTS)):
            lin = hj.linearize(veh, tp, inputs=inputs)
            out[name, act] = (lin, hj.poles_zeros(lin))
    return out


@pytest.fixture(scope="module")
def three_ganged(three, nominal_condition):
    """three_mode zeros for each k_ec of MODEL.md §5."""
    out = {}
    for k in THREE_PITCH_ZEROS:
        veh = eqx.tree_at(lambda v: v.k_ec, three, jnp.asarray(k, dtype=jnp.float64))
        lin = hj.linearize(veh, hj.trim(veh, nominal_condition))
        out[k] = hj.poles_zeros(lin).finite_zeros()
    return out


# ---- MODEL.md check values ---------------------------------------------------------------------------


def test_rigid_poles_reference():
    """§3 rigid poles, from the numpy transcription's 5-state Jacobian (central differences)."""
    nv = ref.NumpyVehicle.from_preset("parker2007").rigid()
    x0, u0 = nv.trim(H_NOM, V_NOM)
    A, _, _, _ = nv.jacobians(x0, u0, method="central")
    poles = np.linalg.eigvals(A)
    got = match(poles, RIGID_POLES)
    assert got[0].real == pytest.approx(1.6939, abs=5e-5)
    assert got[1].real == pytest.approx(-1.7636, abs=5e-5)
    for z in got[2:4]:
        assert z.real == pytest.approx(-1.8e-5, abs=5e-7)
        assert abs(z.imag) == pytest.approx(0.03926, abs=5e-6)
    assert abs(got[4]) < 1e-8


def test_parker_poles(nominal):
    _, pz = nominal["parker2007", False]
    got = match(np.asarray(pz.poles), PARKER_POLES)
    for g, e in zip(got[:6], PARKER_POLES[:6]):
        assert abs(g - e) <= 1e-4 * abs(e), (g, e)
    for g in got[6:8]:
        assert g.real == pytest.approx(-1.8e-5, abs=5e-7)
        assert abs(g.imag) == pytest.approx(0.03926, abs=5e-6)
    assert abs(got[8]) < 1e-9
    # The flexible poles sit near omega_i / sqrt(k_i), k_i = 1 + psi_i^2 / Iyy, moved by coupling.
    for w, psi, pole in ((12.86, 120.0, got[2]), (26.1, -70.0, got[4])):
        assert abs(pole) == pytest.approx(w / math.sqrt(1 + psi**2 / 5e5), rel=0.03)


def test_parker_seven_zeros(nominal):
    _, pz = nominal["parker2007", False]
    z = pz.finite_zeros()
    assert z.size == 7
    assert int(pz.n_zeros()) == 7
    assert_same_set(z, PARKER_ZEROS, rtol=1e-4, atol=1e-9)
    # The non-minimum-phase zero is the rightmost one.
    assert complex(pz.rightmost_zero()).real == pytest.approx(3.3139, rel=1e-4)
    assert np.sum(np.asarray(pz.is_zero)) == 7
    assert np.all(np.isinf(np.asarray(pz.zeros)[~np.asarray(pz.is_zero)]))


def test_three_mode_pitch_zeros_and_canard_migration(three_ganged):
    flex = {}
    for k, (neg, pos, tol_neg, tol_pos) in THREE_PITCH_ZEROS.items():
        z = three_ganged[k]
        assert z.size == 9, (k, z)  # pitch pair, origin, three flexible pairs
        real = z[np.abs(z.imag) < 1e-9].real
        zneg, zpos = real.min(), real.max()
        assert zneg == pytest.approx(neg, abs=tol_neg + 1e-12), k
        assert zpos == pytest.approx(pos, abs=tol_pos + 1e-12), k
        assert np.min(np.abs(real)) < 1e-8  # the altitude zero at the origin
        cplx = z[z.imag > 1e-9]
        flex[k] = cplx[np.argmin(np.abs(cplx))]  # the first (lowest) flexible zero
        assert np.all(cplx.real < 0)
    # Parker et al.: the pitch zeros move away from the axis, the first flexible pair toward it.
    ks = sorted(THREE_PITCH_ZEROS, reverse=True)  # 0, -0.82, -1.2, -1.5
    pitch = [three_ganged[k][np.abs(three_ganged[k].imag) < 1e-9].real.max() for k in ks]
    assert np.all(np.diff(pitch) > 0)
    damp = [-flex[k].real for k in ks]
    assert np.all(np.diff(damp) < 0), damp
    for k in ks:
        want = THREE_FLEX_ZERO[k]
        assert flex[k].real == pytest.approx(want.real, abs=5e-5), k
        assert flex[k].imag == pytest.approx(want.imag, rel=1e-4), k


def test_three_mode_poles_check_values(three, three_trim):
    lin = hj.linearize(three, three_trim, inputs=("Phi", "delta_e"), outputs=("V", "gamma"))
    p = np.asarray(hj.poles_zeros(lin).poles)
    fast = p[np.abs(p) > 1.0]  # short period and the three flexible pairs
    assert_same_set(fast, THREE_POLES, rtol=1e-4, atol=1e-9)


# ---- against scipy and python-control -----------------------------------------------------------------


@pytest.mark.parametrize("name", ["parker2007", "three_mode"])
def test_zeros_match_scipy_qz_on_reference(nominal, name):
    """Independent chain: numpy trim -> complex-step Jacobians -> QZ of the Rosenbrock pencil."""
    lin, pz = nominal[name, False]
    nv = ref.NumpyVehicle.from_preset(name)
    x0, u0 = nv.trim(H_NOM, V_NOM)
    A, B, C, D = nv.jacobians(x0, u0, method="complex")
    expected = ref.transmission_zeros(A, B, C, D)
    assert_same_set(pz.finite_zeros(), expected, rtol=1e-7, atol=1e-9)
    assert_same_set(np.asarray(pz.poles), np.linalg.eigvals(A), rtol=1e-8, atol=1e-10)
    # ... and the QZ zeros of the library's own matrices.
    expected_lib = ref.transmission_zeros(*(np.asarray(getattr(lin, k)) for k in "ABCD"))
    assert_same_set(pz.finite_zeros(), expected_lib, rtol=1e-8, atol=1e-9)


@pytest.mark.parametrize("name", ["parker2007", "three_mode"])
@pytest.mark.parametrize("actuators", [False, True], ids=["airframe", "actuators"])
def test_zeros_match_python_control(nominal, name, actuators):
    if actuators and not has_slycot():
        pytest.skip("python-control without slycot uses plain QZ, unreliable with actuators")
    lin, pz = nominal[name, actuators]
    expected = control_zeros(lin)
    assert_same_set(pz.finite_zeros(), expected, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("name", ["parker2007", "three_mode"])
def test_actuator_states_add_no_spurious_zeros(nominal, name):
    """Relative degree 3 through the fuel actuator: the infinite zeros form Jordan blocks and a
    naive method finds spurious zeros near 4e5 (MODEL.md §9). Only the airframe's zeros remain."""
    lin_a, pz_a = nominal[name, False]
    lin_c, pz_c = nominal[name, True]
    assert lin_c.A.shape[0] == lin_a.A.shape[0] + 3
    z = pz_c.finite_zeros()
    assert z.size == pz_a.finite_zeros().size == (7 if name == "parker2007" else 9)
    assert np.max(np.abs(z)) < 200.0
    assert_same_set(z, pz_a.finite_zeros(), rtol=1e-8, atol=1e-9)
    if name == "parker2007":
        assert_same_set(z, PARKER_ZEROS, rtol=1e-4, atol=1e-9)
    # The actuator poles are there: -14 +- 14.28j (zeta 0.7, omega 20) and -20 (tau 0.05).
    act_poles = [
        complex(-14.0, 20 * math.sqrt(1 - 0.49)),
        complex(-14.0, -20 * math.sqrt(1 - 0.49)),
        -20.0,
    ]
    poles = np.asarray(pz_c.poles)
    for p in act_poles:
        assert np.min(np.abs(poles - p)) < 1e-9


# ---- special systems ----------------------------------------------------------------------------------


def test_zero_at_origin():
    # G(s) = s / ((s + 1)(s + 2))
    pz = hj.poles_zeros(make_lin([[0, 1], [-2, -3]], [[0], [1]], [[0, 1]]))
    z = pz.finite_zeros()
    assert z.size == 1 and abs(z[0]) < 1e-12
    assert_same_set(np.asarray(pz.poles), [-1.0, -2.0], rtol=1e-12)


def test_repeated_zero_siso():
    # G(s) = (s + 1)^2 / ((s + 2)(s + 3)(s + 4)): a double zero (a Jordan pair, accuracy ~sqrt(eps)).
    A = [[0, 1, 0], [0, 0, 1], [-24, -26, -9]]
    pz = hj.poles_zeros(make_lin(A, [[0], [0], [1]], [[1, 2, 1]]))
    z = pz.finite_zeros()
    assert z.size == 2
    np.testing.assert_allclose(z, [-1.0, -1.0], atol=1e-6)


def test_repeated_zero_mimo():
    # diag((s + 1) / ((s + 1.5)(s + 2)), (s + 1) / ((s + 2)(s + 3))): a semisimple double zero at -1.
    A = scipy.linalg.block_diag([[0, 1], [-3, -3.5]], [[0, 1], [-6, -5]])
    B = [[0, 0], [1, 0], [0, 0], [0, 1]]
    C = [[1, 1, 0, 0], [0, 0, 1, 1]]
    lin = make_lin(A, B, C)
    z = hj.poles_zeros(lin).finite_zeros()
    np.testing.assert_allclose(z, [-1.0, -1.0], atol=1e-10)
    assert_same_set(z, control_zeros(lin), rtol=1e-9)


def test_no_finite_zeros():
    # G(s) = 1 / ((s + 1)(s + 2))
    pz = hj.poles_zeros(make_lin([[0, 1], [-2, -3]], [[0], [1]], [[1, 0]]))
    assert pz.finite_zeros().size == 0
    assert int(pz.n_zeros()) == 0
    assert not np.any(np.asarray(pz.is_zero))


def test_rightmost_zero_without_zeros_is_minus_inf():
    pz = hj.poles_zeros(make_lin([[0, 1], [-2, -3]], [[0], [1]], [[1, 0]]))
    assert np.real(complex(pz.rightmost_zero())) == -np.inf


def test_direct_feedthrough():
    # G(s) = 1 + 1 / (s + 1) = (s + 2) / (s + 1): zero at -2 from D.
    pz = hj.poles_zeros(make_lin([[-1.0]], [[1.0]], [[1.0]], [[1.0]]))
    np.testing.assert_allclose(pz.finite_zeros(), [-2.0], atol=1e-12)


# ---- non-square systems ---------------------------------------------------------------------------------


def _check_rank_definition(lin, zeros, sx, su, sy):
    """Every reported zero makes the (scaled) Rosenbrock matrix rank deficient."""
    A = np.asarray(lin.A) * sx[None, :] / sx[:, None]
    B = np.asarray(lin.B) * su[None, :] / sx[:, None]
    C = np.asarray(lin.C) * sx[None, :] / sy[:, None]
    D = np.asarray(lin.D) * su[None, :] / sy[:, None]
    for z in zeros:
        assert ref.rank_ratio(A, B, C, D, z) < 1e-10, z


def test_tall_hand_made_system():
    # Two channels with the same zero at -1, a third output summing them (3 outputs, 2 inputs).
    A = scipy.linalg.block_diag([[0, 1], [-2, -3]], [[0, 1], [-6, -5]])
    B = [[0, 0], [1, 0], [0, 0], [0, 1]]
    C = [[1, 1, 0, 0], [0, 0, 1, 1], [1, 1, 1, 1]]
    lin = make_lin(A, B, C)
    z = hj.poles_zeros(lin).finite_zeros()
    np.testing.assert_allclose(z, [-1.0, -1.0], atol=1e-10)
    one = np.ones(4)
    _check_rank_definition(lin, z, one, np.ones(2), np.ones(3))
    if has_slycot():
        assert_same_set(z, control_zeros(lin), rtol=1e-9)


def _scales(lin):
    table = {**ref.TYPICAL, "gamma": 0.01}
    s = lambda names: np.array(
        [table.get(n.rstrip("0123456789").removesuffix("_c"), 1.0) for n in names]
    )
    return s(lin.state_names), s(lin.input_names), s(lin.output_names)


@pytest.fixture(scope="module")
def wide_output_models(parker, parker_trim):
    """parker2007 linearized with outputs (V, gamma, h, alpha), without and with actuators;
    non-square models are made from these by selecting output rows."""
    return {
        act: hj.linearize(parker, parker_trim, inputs=inputs, outputs=("V", "gamma", "h", "alpha"))
        for act, inputs in ((False, ("Phi", "delta_e")), (True, ACT_INPUTS))
    }


def select_outputs(lin, names):
    rows = np.array([lin.output_names.index(n) for n in names])
    return hj.Linearization(
        A=lin.A,
        B=lin.B,
        C=lin.C[rows],
        D=lin.D[rows],
        state_names=lin.state_names,
        input_names=lin.input_names,
        output_names=tuple(names),
        x0=lin.x0,
        u0=lin.u0,
    )


@pytest.mark.parametrize(
    "actuators, outputs",
    [
        (False, ("V", "gamma", "h")),  # tall: 2 inputs, 3 outputs
        (False, ("gamma",)),  # fat: 2 inputs, 1 output
        (True, ("V", "gamma", "h")),  # tall, with actuator states
    ],
    ids=["tall", "fat", "tall-actuators"],
)
def test_non_square_parker(wide_output_models, actuators, outputs):
    lin = select_outputs(wide_output_models[actuators], outputs)
    z = hj.poles_zeros(lin).finite_zeros()
    _check_rank_definition(lin, z, *_scales(lin))
    if has_slycot():
        assert_same_set(z, control_zeros(lin), rtol=1e-7, atol=1e-9)
    if outputs == ("V", "gamma", "h"):
        # Measuring h removes the altitude zero at the origin; the other six remain.
        assert_same_set(z, [p for p in PARKER_ZEROS if p != 0.0], rtol=1e-4)
    else:
        # From (Phi, delta_e) to gamma alone only the altitude zero at the origin is left.
        assert z.size == 1 and abs(z[0]) < 1e-9


def test_non_square_parker_without_zeros(wide_output_models):
    lin = select_outputs(wide_output_models[False], ("V", "gamma", "alpha"))
    if has_slycot():
        assert control_zeros(lin).size == 0
    z = hj.poles_zeros(lin).finite_zeros()
    assert z.size == 0, z


# ---- gradients -------------------------------------------------------------------------------------------

GRAD_FIELDS = ("CM_alpha", "CL_de", "m", "Iyy")


def _rightmost_zero(p):
    veh = hj.presets.parker2007()
    veh = eqx.tree_at(lambda v: tuple(getattr(v, f) for f in GRAD_FIELDS), veh, tuple(p))
    tp = hj.trim(veh, hj.FlightCondition(h=H_NOM, V=V_NOM), throw=False)
    return jnp.real(hj.poles_zeros(hj.linearize(veh, tp)).rightmost_zero())


def _ref_rightmost_zero(p):
    nv = ref.NumpyVehicle.from_preset("parker2007", **dict(zip(GRAD_FIELDS, p)))
    x0, u0 = nv.trim(H_NOM, V_NOM)
    z = ref.transmission_zeros(*nv.jacobians(x0, u0, method="complex"))
    return np.max(z.real)


def test_rightmost_zero_gradient_vs_finite_differences(parker):
    p0 = np.array([float(getattr(parker, f)) for f in GRAD_FIELDS])
    assert float(_rightmost_zero(jnp.asarray(p0))) == pytest.approx(
        _ref_rightmost_zero(p0), rel=1e-9
    )
    grad = np.asarray(jax.grad(_rightmost_zero)(jnp.asarray(p0)))
    for j, field in enumerate(GRAD_FIELDS):
        dp = np.zeros_like(p0)
        dp[j] = 1e-4 * abs(p0[j])
        fd = (_ref_rightmost_zero(p0 + dp) - _ref_rightmost_zero(p0 - dp)) / (2 * dp[j])
        assert grad[j] == pytest.approx(fd, rel=1e-4), field
    # Pitch stiffness and inertia matter: a stiffer or lighter pitch axis moves the zero.
    assert np.all(grad != 0.0)


# ---- vmap ---------------------------------------------------------------------------------------------------


def test_vmap_equals_member_zeros(parker, key, nominal_condition):
    vehs = perturbed(parker, key, 6)
    batch = jax.tree.map(lambda *a: jnp.stack(a), *vehs)
    one = lambda v: hj.linearize(v, hj.trim(v, nominal_condition, throw=False))
    lins = jax.vmap(one)(batch)
    pzb = jax.vmap(hj.poles_zeros)(lins)
    pz_direct = hj.poles_zeros(lins)  # leading batch axes are handled natively too
    assert pzb.zeros.shape == (6, 9)
    np.testing.assert_array_equal(np.asarray(pzb.n_zeros()), 7)
    for i, v in enumerate(vehs):
        pzi = hj.poles_zeros(one(v))
        for got in (pzb, pz_direct):
            np.testing.assert_array_equal(np.asarray(got.is_zero)[i], np.asarray(pzi.is_zero))
            zi = np.asarray(pzi.zeros)[np.asarray(pzi.is_zero)]
            zb = np.asarray(got.zeros)[i][np.asarray(got.is_zero)[i]]
            np.testing.assert_allclose(zb, zi, rtol=1e-9, atol=1e-12)
            assert_same_set(np.asarray(got.poles)[i], np.asarray(pzi.poles), rtol=1e-9, atol=1e-12)
        assert complex(pzb.rightmost_zero()[i]) == pytest.approx(
            complex(pzi.rightmost_zero()), rel=1e-9
        )
    assert pzb.finite_zeros().size == 6 * 7
