"""C3: Sun et al.'s robust adaptive backstepping with input saturation, scenario S3 (seed 002)."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hsvjax as hj
from hsvjax.controllers import (
    AdaptiveBackstepping,
    AdaptiveBacksteppingGains,
    LinearFilter,
    NoAuxiliary,
    TanhFilter,
)
from hsvjax.controllers._backstepping_model import design_rates
from hsvjax.controllers.adaptive_backstepping import (
    GAIN_BOUNDS,
    BacksteppingState,
    terms_along,
    with_gains,
)
from hsvjax.references import AltitudeProfile, Prefilter

# Sun et al. Section 4 (seed 002), as printed.
SEED = {
    "k_V": 2.0,
    "k_h": 1e-4,
    "k_gamma": 2.0,
    "k_alpha": 2.0,
    "k_q": 5.0,
    "k_sigma_Phi": 1.2,
    "k_sigma_de": 1.2,
    "eps_V": 0.5,
    "c_V": 1.01,
    "c_gamma": 1.01,
    "c_alpha": 1.01,
    "c_q": 1.01,
    "xi_gamma": 0.5,
    "l_gamma": 0.1,
    "eps_gamma": 1e-4,
    "eps_alpha": 1e-3,
    "eps_q": 1e-3,
    "a_V": 0.05,
    "a_gamma": 0.1,
    "tau_gamma": 0.05,
}


@pytest.fixture(scope="module")
def design():
    return hj.scenarios.altitude_profile_vehicle()


@pytest.fixture(scope="module")
def ctrl(design):
    return AdaptiveBackstepping.sun(design)


@pytest.fixture(scope="module")
def s3_trim(design):
    return hj.trim(design, hj.scenarios.get("altitude_profile").condition)


def test_scenario_data(design, three):
    sc = hj.scenarios.get("altitude_profile")
    assert sc.duration == 1200.0 and sc.preset == "three_mode" and sc.actuators
    np.testing.assert_allclose(design.k_ec, -three.CL_de / three.CL_dc, rtol=1e-14)
    assert (float(design.Phi_min), float(design.Phi_max)) == (0.1, 1.2)
    assert (float(design.de_min), float(design.de_max)) == (-0.2618, 0.2618)
    # the ganged canard cancels the elevator lift exactly
    np.testing.assert_allclose(design.CL_de + design.k_ec * design.CL_dc, 0.0, atol=1e-15)
    for name, p in (("altitude_profile_aero10", 0.1), ("altitude_profile_aero20", 0.2)):
        plant = hj.scenarios.get(name).apply_limits(three)
        for f in hj.scenarios.AERO_FIELDS:
            np.testing.assert_allclose(getattr(plant, f), (1 + p) * getattr(three, f), rtol=1e-14)
        np.testing.assert_allclose(plant.CL_de, three.CL_de)
        np.testing.assert_allclose(plant.k_ec, design.k_ec)
    for name, p in (("altitude_profile_gang10", 0.1), ("altitude_profile_gang20", 0.2)):
        plant = hj.scenarios.get(name).apply_limits(three)
        np.testing.assert_allclose(plant.k_ec, (1 + p) * design.k_ec, rtol=1e-14)
        np.testing.assert_allclose(plant.CM_alpha, three.CM_alpha)


def test_scenario_keeps_what_the_user_perturbed(design, three):
    """Issue 33: the scenario no longer writes nominal values over the vehicle it flies. A vehicle
    with its own gang gain keeps it; the uncertainty cases multiply the flown vehicle's values; an
    already ganged vehicle (the design vehicle) is not ganged twice."""
    sc = hj.scenarios.get("altitude_profile")
    k1 = 1.2 * design.k_ec
    mine = eqx.tree_at(lambda v: (v.k_ec, v.CM_alpha), three, (k1, 1.1 * three.CM_alpha))
    plant = sc.apply_limits(mine)
    np.testing.assert_allclose(plant.k_ec, k1, rtol=1e-14)
    np.testing.assert_allclose(plant.CM_alpha, 1.1 * three.CM_alpha, rtol=1e-14)
    np.testing.assert_allclose(sc.apply_limits(design).k_ec, design.k_ec, rtol=1e-14)
    aero = hj.scenarios.get("altitude_profile_aero10").apply_limits(mine)
    np.testing.assert_allclose(aero.CM_alpha, 1.1 * 1.1 * three.CM_alpha, rtol=1e-14)
    np.testing.assert_allclose(aero.k_ec, k1, rtol=1e-14)
    gang = hj.scenarios.get("altitude_profile_gang10").apply_limits(mine)
    np.testing.assert_allclose(gang.k_ec, 1.1 * k1, rtol=1e-14)
    # batched vehicles: each keeps its own
    ks = jnp.array([0.0, k1])
    both = jax.vmap(lambda k: eqx.tree_at(lambda v: v.k_ec, three, k))(ks)
    np.testing.assert_allclose(sc.apply_limits(both).k_ec, [design.k_ec, k1], rtol=1e-14)
    # plant changes that are not actuator limits are refused in limits=
    with pytest.raises(ValueError, match="not actuator limits.*plant_factors"):
        dataclasses.replace(sc, limits=sc.limits + (("k_ec", 0.5),))
    with pytest.raises(ValueError, match="not a Vehicle field"):
        dataclasses.replace(sc, plant_factors=(("CM_alfa", 1.1),))


def test_a_perturbed_gang_gain_changes_the_run(ctrl, design, three):
    """The effect reaches the closed loop: the same controller on a plant whose gang gain is 20 %
    off flies another trajectory (the design model's cancellation of the elevator lift is lost)."""
    sc = hj.scenarios.altitude_profile(three, duration=3.0, n_save=31)
    mine = eqx.tree_at(lambda v: v.k_ec, design, 1.2 * design.k_ec)
    a = hj.simulate(design, ctrl, sc, max_steps=4000)
    b = hj.simulate(mine, ctrl, sc, max_steps=4000)
    assert bool(a.ok) and bool(b.ok)
    dq = np.max(np.abs(np.asarray(a.x.Q) - np.asarray(b.x.Q)))
    assert dq > 1e-6, dq


def test_profile_eq74():
    """k1 of eq. 74: the printed breakpoints, continuous with a continuous slope; the rate is the
    derivative of the value (finite differences); +5000 ft held between 550 and 650 s."""
    ref = AltitudeProfile()
    k1 = lambda t: AltitudeProfile.k1(t)[0]
    for tb in (100.0, 150.0, 500.0, 550.0, 650.0, 700.0, 1050.0, 1100.0):
        np.testing.assert_allclose(k1(tb - 1e-9), k1(tb + 1e-9), atol=1e-10)
        np.testing.assert_allclose(
            AltitudeProfile.k1(tb - 1e-9)[1], AltitudeProfile.k1(tb + 1e-9)[1], atol=1e-9
        )
    ts = np.linspace(0.5, 1199.5, 400)
    fd = (np.asarray(jax.vmap(k1)(ts + 1e-4)) - np.asarray(jax.vmap(k1)(ts - 1e-4))) / 2e-4
    np.testing.assert_allclose(jax.vmap(lambda t: AltitudeProfile.k1(t)[1])(ts), fd, atol=1e-8)
    np.testing.assert_allclose(ref(600.0).h, 90_000.0)
    np.testing.assert_allclose([ref(50.0).h, ref(1150.0).h], 85_000.0)
    np.testing.assert_allclose(ref(300.0).gamma, np.arcsin(12.5 / 7846.4), rtol=1e-12)
    np.testing.assert_allclose(ref(300.0).V, 7846.4)


def test_design_model_is_the_rigid_plant(three):
    """With the perturbations the design model leaves out switched off in the plant (flexible
    coupling, surface lift and drag, eta = 0), the design model's rates are the plant's (and
    h' = V gamma is the small-angle form of V sin gamma)."""
    veh = hj.scenarios.altitude_profile_vehicle(three)
    zero = jnp.zeros(())
    veh = eqx.tree_at(
        lambda v: (v.nu, v.CL_de, v.CL_dc, v.CD_de, v.CD_de2, v.CD_dc2),
        veh,
        (jnp.zeros(3), zero, zero, zero, zero, zero),
    )
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = hj.State(
            h=jnp.asarray(85_000 + 3000 * rng.normal()),
            V=jnp.asarray(7846.4 + 200 * rng.normal()),
            alpha=jnp.asarray(0.03 + 0.02 * rng.normal()),
            theta=jnp.asarray(0.03 + 0.02 * rng.normal()),
            Q=jnp.asarray(0.02 * rng.normal()),
            eta=jnp.zeros(3),
            eta_dot=jnp.zeros(3),
        )
        Phi, de = rng.uniform(0.1, 1.2), rng.uniform(-0.26, 0.26)
        dx = hj.dynamics(0.0, x, hj.Inputs(jnp.asarray(Phi), jnp.asarray(de)), veh)
        hd, Vd, gd, ad, qd = design_rates(veh, x.h, x.V, x.alpha, x.gamma, x.Q, Phi, de)
        np.testing.assert_allclose(
            [Vd, gd, ad, qd], [dx.V, dx.theta - dx.alpha, dx.alpha, dx.Q], rtol=1e-12, atol=1e-15
        )
        np.testing.assert_allclose(hd, x.V * x.gamma, rtol=1e-14)


def _random_point(tp, rng, big=False):
    """A measurement and a controller state near (or, with ``big``, far from) the trim."""
    x = tp.x
    s = 10.0 if big else 1.0
    y = hj.State(
        h=x.h + 50 * s * rng.normal(),
        V=x.V + 5 * s * rng.normal(),
        alpha=x.alpha + 0.003 * s * rng.normal(),
        theta=x.theta + 0.003 * s * rng.normal(),
        Q=jnp.asarray(0.003 * s * rng.normal()),
        eta=x.eta,
        eta_dot=x.eta_dot,
    )
    r = lambda sc: jnp.asarray(sc * rng.normal())
    xc = BacksteppingState(
        h_ref=jnp.stack([x.h + 40 * s * rng.normal(), jnp.asarray(10 * rng.normal())]),
        V_ref=jnp.stack([x.V + 4 * s * rng.normal(), jnp.asarray(rng.normal())]),
        sigma_Phi=r(s),
        lam_V=jnp.abs(r(1.0)),
        gamma_f=x.gamma + r(0.002 * s),
        alpha_f=x.alpha + r(0.003 * s),
        q_f=r(0.003 * s),
        lam_gamma=jnp.abs(r(1e-3)),
        lam_alpha=jnp.abs(r(1e-3)),
        lam_q=jnp.abs(r(1e-3)),
        sigma_de=r(0.01 * s),
    )
    return y, xc


@pytest.mark.parametrize("big", [False, True], ids=["near trim", "saturating"])
def test_error_dynamics_on_design_model(ctrl, s3_trim, big):
    """On its own design model (ideal saturating actuators, no uncertainty) the closed-loop errors
    obey the derived identities to rounding: each virtual control cancels what it should."""
    rng = np.random.default_rng(11 if big else 7)
    K = ctrl.gains
    r = hj.scenarios.get("altitude_profile").reference(0.0)
    n_sat = 0
    for _ in range(8):
        y, xc = _random_point(s3_trim, rng, big)
        tm = ctrl.terms(y, xc)
        dxc = ctrl.state_derivative(tm, xc, r)
        hd, Vd, gd, ad, qd = design_rates(
            ctrl.design, y.h, y.V, y.alpha, y.gamma, y.Q, tm.Phi_sat, tm.delta_e_sat
        )
        n_sat += int(abs(float(tm.dPhi)) > 0) + int(abs(float(tm.d_delta_e)) > 0)
        V, g, m = y.V, y.gamma, tm.model
        checks = [
            (Vd - dxc.V_ref[0], -K.k_V * (tm.z_V - xc.sigma_Phi) - tm.rho_V + m.g_V * tm.dPhi, 1.0),
            (hd - dxc.h_ref[0], -K.k_h * tm.z_h + V * tm.z_gamma + V * tm.e_gamma, 10.0),
            (
                gd - dxc.gamma_f,
                -K.k_gamma * tm.z_gamma
                - V / K.V_n**2 * tm.z_h
                - tm.rho_gamma
                + m.g_gamma * tm.z_alpha
                + m.g_gamma * tm.e_alpha,
                1e-3,
            ),
            (
                ad - dxc.alpha_f,
                -K.k_alpha * tm.z_alpha - m.g_gamma * tm.z_gamma - tm.rho_alpha + tm.z_q + tm.e_q,
                1e-3,
            ),
            (
                qd - dxc.q_f,
                -K.k_q * (tm.z_q - xc.sigma_de) - tm.rho_q - tm.z_alpha + m.g_q * tm.d_delta_e,
                1e-2,
            ),
        ]
        # the auxiliary systems absorb the saturation excess: z - sigma evolves without it
        checks += [
            (
                Vd - dxc.V_ref[0] - dxc.sigma_Phi,
                -K.k_V * (tm.z_V - xc.sigma_Phi) - tm.rho_V + K.k_sigma_Phi * xc.sigma_Phi,
                1.0,
            ),
            (
                qd - dxc.q_f - dxc.sigma_de,
                -K.k_q * (tm.z_q - xc.sigma_de)
                - tm.rho_q
                - tm.z_alpha
                + K.k_sigma_de * xc.sigma_de,
                1e-2,
            ),
        ]
        for got, want, scale in checks:
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-11 * scale)
        # the virtual controls as written in eqs. 31, 41, 50 (independent transcription)
        np.testing.assert_allclose(tm.gamma_d, (-K.k_h * tm.z_h + tm.hdot_d) / V, rtol=1e-13)
        np.testing.assert_allclose(tm.z_gamma, g - xc.gamma_f)
        np.testing.assert_allclose(tm.e_alpha, xc.alpha_f - tm.alpha_d)
    if big:
        assert n_sat >= 4  # the saturation terms were exercised


def test_filters():
    """Tanh filter with l = 0 is the classical filter; for a ramp x_d = r t the classical filter
    lags by r tau, the tanh filter by less (it pulls harder at the same error)."""
    e = jnp.linspace(-3.0, 3.0, 13)
    np.testing.assert_allclose(
        TanhFilter().rate(e, 0.05, 0.0, 0.5), LinearFilter().rate(e, 0.05, 0.1, 0.5)
    )
    rate, tau = 0.3, 0.05
    for l, xi in ((0.1, 0.5), (5.0, 0.5)):
        # steady lag e* solves -e/tau - l tanh(xi l e) = rate (filter state moves with the ramp)
        es = np.linspace(-0.05, 0.0, 200001)
        res = -es / tau - l * np.tanh(xi * l * es) - rate
        e_tanh = es[np.argmin(np.abs(res))]
        assert abs(e_tanh) < rate * tau
    # and the bound behind eq. 45: |x| - x tanh(x / eps) <= 0.2785 eps
    x = np.linspace(-5, 5, 100001)
    assert np.max(np.abs(x) - x * np.tanh(x / 0.7)) <= 0.2785 * 0.7


def test_gains_and_errors(ctrl):
    g = AdaptiveBacksteppingGains.sun()
    for k, v in SEED.items():
        assert float(getattr(g, k)) == v
    with pytest.raises(ValueError, match="c_q"):
        AdaptiveBacksteppingGains(c_q=0.9)
    with pytest.raises(ValueError, match="k_q"):
        AdaptiveBacksteppingGains(k_q=-1.0)
    with pytest.raises(ValueError, match="unknown gain"):
        AdaptiveBacksteppingGains(k_x=1.0)
    with pytest.raises(TypeError, match="DerivativeFilter"):
        AdaptiveBackstepping.sun(ctrl.design, filter="tanh")
    space = hj.tuning.GainSpace(ctrl.gains.as_dict(), GAIN_BOUNDS, with_gains)
    c2 = space.controller(ctrl, space.params({"k_q": 7.0}))
    np.testing.assert_allclose(c2.gains.k_q, 7.0, rtol=1e-12)
    np.testing.assert_allclose(c2.gains.k_V, 2.0, rtol=1e-12)


def test_jit_vmap_consistency(ctrl, s3_trim):
    """step: eager == jit; vmap over a batch of gains == one by one."""
    rng = np.random.default_rng(5)
    y, xc = _random_point(s3_trim, rng)
    r = hj.scenarios.get("altitude_profile").reference(0.0)
    eager = ctrl.step(0.0, y, xc, r)
    jitted = eqx.filter_jit(lambda c, y, xc: c.step(0.0, y, xc, r))(ctrl, y, xc)
    for a, b in zip(jax.tree_util.tree_leaves(eager), jax.tree_util.tree_leaves(jitted)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
    kq = jnp.array([3.0, 5.0, 8.0])
    kg = jnp.array([1.0, 2.0, 4.0])
    batched = jax.vmap(
        lambda a, b: with_gains(ctrl, {"k_q": a, "k_gamma": b}).step(0.0, y, xc, r)[0]
    )(kq, kg)
    for i in range(3):
        one = with_gains(ctrl, {"k_q": kq[i], "k_gamma": kg[i]}).step(0.0, y, xc, r)[0]
        np.testing.assert_allclose(batched.delta_e[i], one.delta_e, rtol=1e-12)
        np.testing.assert_allclose(batched.Phi[i], one.Phi, rtol=1e-12)


# ---------------------------------------------------------------------------- closed loop, short


def _saturating_case(three):
    """A 40 s S3 case with the fuel loop saturated: a +60 ft/s speed step through a faster
    prefilter (0.5 rad/s) with Phi capped at 0.2 (trim 0.125)."""
    sc = hj.scenarios.altitude_profile(three, duration=40.0, n_save=161, V_step=60.0)
    lim = dict(sc.limits)
    lim["Phi_max"] = 0.2
    sc = dataclasses.replace(sc, limits=tuple(lim.items()))
    return sc, sc.apply_limits(three)


@pytest.fixture(scope="module")
def saturating_runs(three):
    sc, dv = _saturating_case(three)
    pf = Prefilter(jnp.asarray(0.5), jnp.asarray(0.95))
    out = {}
    for name, kw in (
        ("tanh", {}),
        ("no aux", {"auxiliary": NoAuxiliary()}),
        ("classical", {"filter": LinearFilter()}),
    ):
        c = AdaptiveBackstepping.sun(dv, prefilter=pf, **kw)
        out[name] = (c, hj.simulate(three, c, sc, max_steps=50_000))
    return sc, dv, out


def _errors(res):
    xc = res.xc
    return np.asarray(res.x.V - xc.V_ref[:, 0]), np.asarray(res.x.h - xc.h_ref[:, 0])


def test_saturating_case_runs(saturating_runs):
    _sc, dv, runs = saturating_runs
    for name, (_, res) in runs.items():
        assert bool(res.ok), name
        # the command is clipped at the limit; the second-order fuel actuator (zeta = 0.7) may
        # overshoot the clipped command by a few per cent of the step
        assert float(np.max(res.u.Phi)) <= 1.02 * float(dv.Phi_max)
        assert int(res.num_steps) < 20_000
    share = np.mean(np.asarray(runs["tanh"][1].u_cmd.Phi) > float(dv.Phi_max))
    assert share > 0.2  # the fuel loop is saturated a good part of the run
    eV, eh = _errors(runs["tanh"][1])
    assert np.max(np.abs(eV)) > 20.0 and abs(eV[-1]) < 2.0  # saturated lag, then recovery
    assert np.max(np.abs(eh)) < 50.0


def test_auxiliary_system_effect(saturating_runs):
    """With the fuel ratio saturated, switching the auxiliary system off lets the command wind up
    far past the limit (the law then ignores the saturation); with it, sigma takes up the error
    the saturation leaves and the command stays near the limit. The tracking errors are the same
    either way here: the law has no integrator, and the adaptive bound (the one state that winds
    up, eq. 73) is driven by z_V, not by z_V - sigma."""
    _sc, dv, runs = saturating_runs
    over = lambda r: np.asarray(r.u_cmd.Phi) - float(dv.Phi_max)
    on, off = runs["tanh"][1], runs["no aux"][1]
    assert np.max(over(off)) > 2.0 * np.max(over(on))
    assert float(np.min(on.xc.sigma_Phi)) < -10.0
    assert np.all(np.asarray(off.xc.sigma_Phi) == 0.0)
    (eV_on, _), (eV_off, _) = _errors(on), _errors(off)
    np.testing.assert_allclose(np.max(np.abs(eV_on)), np.max(np.abs(eV_off)), rtol=1e-2)


def test_tanh_filter_errors_smaller_than_classical(saturating_runs):
    """Sun et al. Fig. 5: the tanh filter's estimation errors are below the classical filter's
    (by a fraction of a per cent with the printed l = 0.1, xi = 0.5: the tanh term adds
    xi l^2 = 0.005 1/s to 1/tau = 20 1/s)."""
    _, _, runs = saturating_runs
    ta = terms_along(*runs["tanh"])
    cl = terms_along(*runs["classical"])
    for f in ("e_gamma", "e_alpha", "e_q"):
        a, b = np.abs(np.asarray(getattr(ta, f))), np.abs(np.asarray(getattr(cl, f)))
        assert np.max(a) < np.max(b), f
        assert np.max(a) > 0.99 * np.max(b), f  # ... and only just


def test_gain_gradient_matches_finite_differences(three):
    """d(cost)/d(gains) through the closed-loop simulation (reverse mode) against central finite
    differences, on a 3 s S3 case (the initial transient of the design-model mismatch)."""
    sc = hj.scenarios.altitude_profile(three, duration=3.0, n_save=31)
    dv = sc.apply_limits(three)
    base = AdaptiveBackstepping.sun(dv)

    def cost(p):
        c = with_gains(base, {"k_gamma": p[0], "k_q": p[1]})
        res = hj.simulate(three, c, sc, rtol=1e-10, atol=1e-10, max_steps=4000)
        eh = res.x.h - res.xc.h_ref[:, 0]
        return jnp.mean(eh**2) + 1e4 * jnp.mean(res.x.Q**2)

    p0 = jnp.array([2.0, 5.0])
    g = eqx.filter_jit(jax.grad(cost))(p0)
    f = eqx.filter_jit(cost)
    for i, h in ((0, 1e-3), (1, 1e-3)):
        e = jnp.zeros(2).at[i].set(h)
        fd = (f(p0 + e) - f(p0 - e)) / (2 * h)
        np.testing.assert_allclose(g[i], fd, rtol=2e-4)
    assert np.all(np.asarray(g) != 0.0)
