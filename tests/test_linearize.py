"""Linearization: the library's vector field and its exact Jacobians against the independent
numpy transcription (central finite differences), outputs, python-control export, vmap."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference_model as ref
from helpers import perturbed
from jax.flatten_util import ravel_pytree

import hsvjax as hj

H_NOM, V_NOM = 85_000.0, 7702.0808
ACT_INPUTS = ("Phi_c", "delta_e_c")
ALL_OUTPUTS = ("V", "gamma", "h", "alpha", "theta", "Q", "Mach", "qbar", "eta1", "eta_dot2")


def typical(names):
    """Typical magnitude of each named state/output (for scaled comparisons)."""
    extra = dict(gamma=0.01, Mach=0.1, qbar=100.0)
    return np.array([{**ref.TYPICAL, **extra}.get(n.rstrip("0123456789"), 1.0) for n in names])


def assert_matrix_close(actual, desired, row_scale, col_scale, rtol=1e-5, atol_rel=1e-8, msg=""):
    """Compare ``actual`` and ``desired`` after scaling rows by 1/row_scale and columns by
    col_scale: entrywise ``rtol`` plus an absolute floor ``atol_rel`` times the largest scaled
    entry (finite differences cannot resolve entries below that floor)."""
    a = np.asarray(actual) * col_scale[None, :] / row_scale[:, None]
    d = np.asarray(desired) * col_scale[None, :] / row_scale[:, None]
    np.testing.assert_allclose(a, d, rtol=rtol, atol=atol_rel * np.max(np.abs(d)), err_msg=msg)


@pytest.fixture(scope="module")
def models(parker, three, parker_trim, three_trim):
    """(vehicle, trim, numpy vehicle) per preset."""
    return {
        "parker2007": (parker, parker_trim, ref.NumpyVehicle.from_preset("parker2007")),
        "three_mode": (three, three_trim, ref.NumpyVehicle.from_preset("three_mode")),
    }


# ---- the vector field itself ------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["parker2007", "three_mode"])
@pytest.mark.parametrize("actuators", [False, True], ids=["airframe", "actuators"])
def test_vector_field_matches_reference_off_trim(models, name, actuators):
    veh, tp, nv = models[name]
    x = tp.state(phi_actuator=actuators, surface_actuators=actuators)
    x0, unravel = ravel_pytree(x)
    rng = np.random.default_rng(7)
    scale = typical(nv.state_names(actuators))
    fn = jax.jit(
        lambda xf, u: ravel_pytree(
            hj.dynamics(0.0, unravel(xf), hj.Inputs(u[0], u[1]), veh, saturation="none")
        )[0]
    )
    for _ in range(4):
        xr = np.asarray(x0) + scale * rng.standard_normal(x0.size)
        ur = np.array([0.3, 0.2]) + np.array([0.05, 0.05]) * rng.standard_normal(2)
        got = np.asarray(fn(jnp.asarray(xr), jnp.asarray(ur)))
        want = nv.f(xr, ur)
        np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-11 * np.max(np.abs(want)))


def test_forces_match_reference(models):
    for name in ("parker2007", "three_mode"):
        veh, tp, nv = models[name]
        n = nv.n_modes
        # At trim (where M vanishes) and off trim, with an independent canard part.
        for dx, dc in ((0.0, None), (1.0, 0.03)):
            x = hj.State(
                tp.x.h + 3000 * dx,
                tp.x.V - 200 * dx,
                tp.x.alpha + 0.02 * dx,
                tp.x.theta,
                tp.x.Q,
                tp.x.eta + 0.3 * dx,
                tp.x.eta_dot,
            )
            Phi, de = tp.u.Phi + 0.1 * dx, tp.u.delta_e - 0.05 * dx
            fl = hj.forces(veh, x, Phi, de, None if dc is None else jnp.asarray(dc))
            fr = nv.forces(
                float(x.h),
                float(x.V),
                float(x.alpha),
                np.asarray(x.eta),
                float(Phi),
                float(de),
                0.0 if dc is None else dc,
            )
            big = float(fr.qbar) * nv.S * nv.cbar
            for k in ("T", "L", "D", "M", "qbar", "alpha_eff"):
                assert float(getattr(fl, k)) == pytest.approx(
                    float(getattr(fr, k)), rel=1e-12, abs=1e-13 * big
                ), (name, k, dx)
            np.testing.assert_allclose(np.asarray(fl.N), fr.N, rtol=1e-12)
            assert np.asarray(fl.N).shape == (n,)


# ---- A, B against finite differences ----------------------------------------------------------------


@pytest.mark.parametrize("name", ["parker2007", "three_mode"])
@pytest.mark.parametrize("actuators", [False, True], ids=["airframe", "actuators"])
def test_A_B_match_finite_differences(models, name, actuators):
    veh, tp, nv = models[name]
    inputs = ACT_INPUTS if actuators else ("Phi", "delta_e")
    lin = hj.linearize(veh, tp, inputs=inputs)
    assert lin.state_names == nv.state_names(actuators)
    assert lin.input_names == inputs
    x0, u0 = np.asarray(lin.x0), np.asarray(lin.u0)
    np.testing.assert_allclose(u0, [float(tp.u.Phi), float(tp.u.delta_e)], rtol=1e-15)
    np.testing.assert_allclose(nv.f(x0, u0), 0.0, atol=1e-8)  # an equilibrium of the reference
    A, B, _, _ = nv.jacobians(x0, u0, method="central")
    sx = typical(lin.state_names)
    su = np.array([0.1, 0.01])
    assert_matrix_close(lin.A, A, sx, sx, msg="A")
    assert_matrix_close(lin.B, B, sx, su, msg="B")
    # Complex-step derivatives are exact to rounding: a much tighter check.
    Ac, Bc, _, _ = nv.jacobians(x0, u0, method="complex")
    assert_matrix_close(lin.A, Ac, sx, sx, rtol=1e-10, atol_rel=1e-14, msg="A (complex step)")
    assert_matrix_close(lin.B, Bc, sx, su, rtol=1e-10, atol_rel=1e-14, msg="B (complex step)")
    if actuators:
        # Inputs enter only through the actuators.
        np.testing.assert_array_equal(np.asarray(lin.B)[: nv.n_airframe], 0.0)
        assert float(lin.B[nv.n_airframe + 1, 0]) == pytest.approx(400.0)  # omega^2
        assert float(lin.B[nv.n_airframe + 2, 1]) == pytest.approx(20.0)  # 1 / tau


def test_ganged_canard_linearization(three, nominal_condition):
    veh = eqx.tree_at(lambda v: v.k_ec, three, jnp.asarray(-1.2, dtype=jnp.float64))
    tp = hj.trim(veh, nominal_condition)
    lin = hj.linearize(veh, tp)
    nv = ref.NumpyVehicle.from_preset("three_mode", k_ec=-1.2)
    x0, u0 = nv.trim(H_NOM, V_NOM)
    np.testing.assert_allclose(np.asarray(lin.x0), x0, rtol=1e-9, atol=1e-13)
    A, B, _, _ = nv.jacobians(np.asarray(lin.x0), np.asarray(lin.u0))
    sx = typical(lin.state_names)
    assert_matrix_close(lin.A, A, sx, sx, msg="A")
    assert_matrix_close(lin.B, B, sx, np.array([0.1, 0.01]), msg="B")


def test_independent_canard_input(three, three_trim):
    lin = hj.linearize(three, three_trim, inputs=("Phi", "delta_e", "delta_c"))
    nv = ref.NumpyVehicle.from_preset("three_mode")
    u0 = np.concatenate([np.asarray(lin.u0)[:2], [0.0]])
    A, B, _, _ = nv.jacobians(np.asarray(lin.x0), u0)
    sx = typical(lin.state_names)
    assert_matrix_close(lin.B, B, sx, np.array([0.1, 0.01, 0.01]), msg="B")


# ---- C, D -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("actuators", [False, True], ids=["airframe", "actuators"])
def test_C_D_match_finite_differences(models, actuators):
    veh, tp, nv = models["parker2007"]
    outputs = ALL_OUTPUTS + (("Phi", "delta_e") if actuators else ())
    inputs = ACT_INPUTS if actuators else ("Phi", "delta_e")
    lin = hj.linearize(veh, tp, inputs=inputs, outputs=outputs)
    assert lin.output_names == outputs
    assert lin.C.shape == (len(outputs), nv.n_airframe + (3 if actuators else 0))
    x0, u0 = np.asarray(lin.x0), np.asarray(lin.u0)
    _, _, C, D = nv.jacobians(x0, u0, outputs=outputs, method="central")
    sy = typical(outputs)
    sx = typical(lin.state_names)
    assert_matrix_close(lin.C, C, sy, sx, msg="C")
    np.testing.assert_array_equal(np.asarray(lin.D), 0.0)
    np.testing.assert_allclose(D, 0.0, atol=1e-9)
    # Spot checks of the rows that are not plain selections.
    Cl = np.asarray(lin.C)
    i = outputs.index("gamma")
    np.testing.assert_array_equal(Cl[i, :5], [0.0, 0.0, -1.0, 1.0, 0.0])
    i = outputs.index("qbar")
    q = ref.dynamic_pressure(H_NOM, V_NOM)
    assert Cl[i, 0] == pytest.approx(-q / ref.HS, rel=1e-12)
    assert Cl[i, 1] == pytest.approx(2 * q / V_NOM, rel=1e-12)
    i = outputs.index("Mach")
    assert Cl[i, 1] == pytest.approx(1.0 / float(ref.speed_of_sound(H_NOM)), rel=1e-12)
    assert Cl[i, 0] < 0.0  # warmer air above 20 km: Mach falls with altitude


def test_bad_names(parker, parker_trim):
    with pytest.raises(ValueError, match="Unknown linearization input"):
        hj.linearize(parker, parker_trim, inputs=("Phi", "throttle"))
    with pytest.raises(ValueError, match="same channel"):
        hj.linearize(parker, parker_trim, inputs=("Phi", "Phi_c"))
    with pytest.raises(ValueError, match="Unknown output"):
        hj.linearize(parker, parker_trim, outputs=("V", "load_factor"))
    with pytest.raises(ValueError, match="modes 1..2"):
        hj.linearize(parker, parker_trim, outputs=("V", "eta3"))
    with pytest.raises(ValueError, match="actuator state"):
        hj.linearize(parker, parker_trim, outputs=("V", "Phi"))


# ---- python-control -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def batch(parker, key, nominal_condition):
    """Six perturbed parker2007 vehicles, their stacked batch and vmapped linearizations."""
    vehs = perturbed(parker, key, 6)
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *vehs)
    one = lambda v: hj.linearize(v, hj.trim(v, nominal_condition, throw=False))
    return vehs, jax.vmap(one)(stacked), one


def test_to_control_names(parker, parker_trim):
    control = pytest.importorskip("control")
    for inputs in (("Phi", "delta_e"), ACT_INPUTS):
        lin = hj.linearize(parker, parker_trim, inputs=inputs)
        sys = lin.to_control()
        assert isinstance(sys, control.StateSpace)
        assert sys.state_labels == list(lin.state_names)
        assert sys.input_labels == list(inputs)
        assert sys.output_labels == ["V", "gamma"]
        for m in "ABCD":
            np.testing.assert_array_equal(getattr(sys, m), np.asarray(getattr(lin, m)))
    assert sys.state_labels == [
        "h",
        "V",
        "alpha",
        "theta",
        "Q",
        "eta1",
        "eta2",
        "eta_dot1",
        "eta_dot2",
        "Phi",
        "Phi_dot",
        "delta_e",
    ]


def test_to_control_of_a_batch_is_one_state_space_per_member(batch):
    pytest.importorskip("control")
    systems = batch[1].to_control()
    assert isinstance(systems, list) and len(systems) == 6
    for i, sys in enumerate(systems):
        one = jax.tree.map(lambda a: a[i], batch[1]).to_control()
        for m in ("A", "B", "C", "D"):
            np.testing.assert_array_equal(getattr(sys, m), getattr(one, m))


# ---- vmap ---------------------------------------------------------------------------------------------


def test_vmap_equals_member_linearizations(batch):
    vehs, lins, one = batch
    assert lins.A.shape == (6, 9, 9)
    for i, v in enumerate(vehs):
        li = one(v)
        for m in ("A", "B", "C", "D", "x0", "u0"):
            np.testing.assert_allclose(
                np.asarray(getattr(lins, m))[i],
                np.asarray(getattr(li, m)),
                rtol=1e-10,
                atol=1e-12 * np.max(np.abs(getattr(li, m))),
                err_msg=f"member {i} {m}",
            )


def test_off_design_linearization(parker, parker_trim, batch):
    """A perturbed vehicle linearized about the nominal vehicle's trim (not an equilibrium)."""
    veh = batch[0][0]
    lin = hj.linearize(veh, parker_trim)
    nv = ref.NumpyVehicle.from_hsvjax(veh)
    A, B, _, _ = nv.jacobians(np.asarray(lin.x0), np.asarray(lin.u0))
    sx = typical(lin.state_names)
    assert_matrix_close(lin.A, A, sx, sx, msg="A")
    assert_matrix_close(lin.B, B, sx, np.array([0.1, 0.01]), msg="B")
