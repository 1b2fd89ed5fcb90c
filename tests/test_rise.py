"""C5/S5: Wilcox et al. 2010's thermoelastic plant and RISE-type tracking law.

Oracles: scipy's PchipInterpolator for the frequency interpolation, the paper's eq. 46 written out in
numpy, the law's closed-loop identity (eqs. 25-28) evaluated in numpy on the design model, finite
differences for the gain gradient. Short horizons; compiled pieces are module-scoped.
"""

import dataclasses

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.interpolate
from jax.flatten_util import ravel_pytree

import hsvjax as hj
from hsvjax import thermoelastic as te
from hsvjax._simulate import closed_loop_rhs, plant_at
from hsvjax.controllers import RISE, RISEGains, RISEState, Sign, Tanh
from hsvjax.references import Reference

# Wilcox et al. 2010 Table 1 (values used as rad/s), profiles 900/500 ... 500/100 F.
TABLE_MEANS = np.array([700.0, 600.0, 500.0, 400.0, 300.0])
TABLE = np.array(
    [
        [23.0, 23.0, 23.9, 24.3, 24.7],
        [49.9, 50.9, 51.8, 52.6, 53.5],
        [98.9, 101.0, 102.7, 104.4, 106.2],
    ]
)
EPS = np.array([1e-2, 1e-5, 1e-4])  # tanh widths of the smooth variant (units of r)


def _eq46_mean(t):
    nose = 675.0 - 225.0 * np.cos(np.pi * t / 10.0)
    tail = 450.0 - 350.0 * np.cos(np.pi * t / 3.0)
    tail = np.where(tail < nose, tail, nose)
    return 0.5 * (nose + tail)


def _scipy_freqs(T):
    order = np.argsort(TABLE_MEANS)
    f = scipy.interpolate.PchipInterpolator(TABLE_MEANS[order], TABLE[:, order], axis=1)
    return f(np.clip(T, 300.0, 700.0))


# ------------------------------------------------------------------------ thermoelastic plant
def test_frequencies_match_scipy_pchip_and_clamp():
    T = np.concatenate([np.linspace(250.0, 750.0, 101), TABLE_MEANS])
    ours = np.stack([np.asarray(te.mode_frequencies(x)) for x in T], axis=1)
    np.testing.assert_allclose(ours, _scipy_freqs(T), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(te.mode_frequencies(100.0)), TABLE[:, -1])
    np.testing.assert_allclose(np.asarray(te.mode_frequencies(900.0)), TABLE[:, 0])
    # differentiable in the temperature, derivative as scipy's inside the range and zero outside
    d = jax.jacfwd(te.mode_frequencies)(450.0)
    order = np.argsort(TABLE_MEANS)
    ds = scipy.interpolate.PchipInterpolator(
        TABLE_MEANS[order], TABLE[:, order], axis=1
    ).derivative()(450.0)
    np.testing.assert_allclose(np.asarray(d), ds, rtol=1e-10)
    np.testing.assert_allclose(np.asarray(jax.jacfwd(te.mode_frequencies)(800.0)), 0.0)


def test_schedule_follows_eq46(three):
    scen = hj.scenarios.get("thermal_tracking")
    ts = np.linspace(0.0, 35.0, 36)
    got = np.stack([np.asarray(plant_at(scen, three, t).omega) for t in ts], axis=1)
    np.testing.assert_allclose(got, _scipy_freqs(_eq46_mean(ts)), rtol=1e-12)
    # the preset's frequencies are the reference (500 F mean) profile's
    np.testing.assert_allclose(np.asarray(three.omega), TABLE[:, 2])
    # a perturbed vehicle keeps its perturbation (ratio form)
    v2 = eqx.tree_at(lambda v: v.omega, three, three.omega * 1.1)
    np.testing.assert_allclose(
        np.asarray(plant_at(scen, v2, 4.0).omega), 1.1 * got[:, 4], rtol=1e-12
    )
    with pytest.raises(ValueError, match="modes"):
        te.ThermalSchedule()(0.0, hj.presets.parker2007())


def test_engine_uses_time_varying_plant_and_disturbance(three):
    """The closed-loop vector field sees omega(t) and adds the disturbance (eq. 47)."""
    scen = hj.scenarios.get("thermal_tracking")
    tp = hj.trim(three, scen.condition, delta_c=0.0)
    ctrl = hj.controllers.OpenLoop()
    x = tp.state()
    x = eqx.tree_at(lambda s: (s.eta, s.eta_dot), x, (x.eta + 0.3, jnp.array([0.5, -0.2, 0.1])))
    xc = ctrl.init(tp, scen.reference(0.0))
    rhs = closed_loop_rhs(three, ctrl, scen, "hard")
    bare = dataclasses.replace(scen, plant_schedule=None, disturbance=None)
    rhs_bare = closed_loop_rhs(three, ctrl, bare, "hard")
    for t in (1.0, 7.5):
        dx, _ = rhs(t, (x, xc))
        dx0, _ = rhs_bare(t, (x, xc))
        w, w0, z = _scipy_freqs(_eq46_mean(t)), TABLE[:, 2], 0.02
        f = np.asarray(scen.disturbance.values(t))
        expect = (
            np.asarray(dx0.eta_dot)
            - (w**2 - w0**2) * np.asarray(x.eta)
            - 2 * z * (w - w0) * np.asarray(x.eta_dot)
            + f[3:]
        )
        np.testing.assert_allclose(np.asarray(dx.eta_dot), expect, rtol=1e-10, atol=1e-8)
        np.testing.assert_allclose(
            [dx.V - dx0.V, dx.alpha - dx0.alpha, dx.Q - dx0.Q], f[:3], rtol=1e-10, atol=1e-14
        )
        np.testing.assert_allclose([dx.h - dx0.h, dx.theta - dx0.theta], 0.0, atol=1e-9)
    # bounded by the amplitudes, non-vanishing
    vals = np.stack([np.asarray(scen.disturbance.values(t)) for t in np.linspace(0, 35, 351)])
    amp = np.asarray(scen.disturbance.amplitudes)
    assert np.all(np.abs(vals) <= amp + 1e-15)
    assert np.all(np.max(np.abs(vals), axis=0) > 0.5 * amp)


def test_no_schedule_means_same_plant(three):
    scen = hj.scenarios.get("fpa_step")
    assert scen.plant_schedule is None and scen.disturbance is None
    assert plant_at(scen, three, 3.0) is three


# ------------------------------------------------------------------------ the law on its own model
@pytest.fixture(scope="module")
def design(three):
    scen = hj.scenarios.get("thermal_tracking")
    tp = hj.trim(three, scen.condition, delta_c=0.0)
    ctrl, d = RISE.design(three, tp, return_design=True)
    return three, scen, tp, ctrl, d


def _own_model_field(ctrl, d, tp, f, *, altitude_feedback=True):
    """The law flown on its own design model dx = A x + B0 u + f (deviations from the trim).
    ``altitude_feedback=False`` zeroes A's h column (h integrates V gamma; with a non-zero gamma it
    grows and turns a constant disturbance into a ramp)."""
    x0_flat, unravel = ravel_pytree(tp.x)
    A, B0 = d.A, d.B0
    if not altitude_feedback:
        A = A.at[:, d.state_names.index("h")].set(0.0)
    ref = Reference(V=tp.x.V, gamma=tp.x.gamma, h=tp.x.h, mach=jnp.asarray(7.5))

    def parts(z):
        dx, xc = z
        cmd, dxc = ctrl.step(0.0, unravel(x0_flat + dx), xc, ref)
        u = jnp.stack([cmd.delta_e, cmd.delta_c, cmd.Phi]) - ctrl.u_trim
        return u, dxc

    def field(t, z, args=None):
        u, dxc = parts(z)
        return A @ z[0] + B0 @ u + f, dxc

    return field, parts, A, B0


def test_law_matches_eq25_and_closed_loop_identity(design):
    """u = -k_gamma (C B0)^-1 [(k_s + 1)(e - e0) + nu] and, on the design model,
    C B0 u' = -Omega [(k_s + 1) r + (k_u |u| + k_beta) sgn(r_hat)], Omega = C B0 k_gamma (C B0)^-1."""
    _, _, tp, ctrl, d = design
    f = jnp.zeros(11)
    field, parts, _, B0 = _own_model_field(ctrl, d, tp, f)
    rng = np.random.default_rng(3)
    g = ctrl.gains
    C = np.zeros((3, 11))
    names = d.state_names
    for i, n in enumerate(("V", "alpha", "Q")):
        C[i, names.index(n)] = 1.0
    CB0 = C @ np.asarray(B0)
    Om = CB0 @ np.diag(np.asarray(g.k_gamma)) @ np.linalg.inv(CB0)
    ks1 = np.asarray(g.k_s) + 1.0
    for _ in range(3):
        dx = jnp.asarray(
            rng.normal(size=11) * np.array([0, 1, 1e-3, 1e-3, 1e-3, 0.1, 0.1, 0.1, 1, 1, 1])
        )
        xc = RISEState(
            xm=jnp.zeros(10),
            nu=jnp.asarray(rng.normal(size=3) * [1, 1e-3, 1e-2]),
            w=jnp.asarray(rng.normal(size=3) * [0.1, 1e-4, 1e-4]),
            e0=jnp.asarray(rng.normal(size=3) * [0.1, 1e-4, 1e-4]),
        )
        z = (dx, xc)
        u, _ = parts(z)
        e = C @ np.asarray(dx)
        u_eq25 = -np.asarray(g.k_gamma) * (
            np.linalg.inv(CB0) @ (ks1 * (e - np.asarray(xc.e0)) + np.asarray(xc.nu))
        )
        np.testing.assert_allclose(np.asarray(u), u_eq25, rtol=1e-9, atol=1e-14)
        zdot = field(0.0, z)
        _, u_dot = jax.jvp(lambda zz: parts(zz)[0], (z,), (zdot,))
        e_dot = C @ np.asarray(zdot[0])
        r = e_dot + float(g.alpha) * e
        r_hat = (e - np.asarray(xc.w)) / float(ctrl.tau) + float(g.alpha) * e
        rhs = -Om @ (
            ks1 * r
            + (np.asarray(g.k_u) * np.linalg.norm(u) + np.asarray(g.k_beta)) * np.sign(r_hat)
        )
        np.testing.assert_allclose(CB0 @ np.asarray(u_dot), rhs, rtol=1e-8, atol=1e-10)


def test_tracking_error_vanishes_on_own_model_with_constant_disturbance(design):
    """RISE rejects a constant additive disturbance on its design model: e -> 0."""
    _, _, tp, ctrl, d = design
    f = jnp.zeros(11).at[1].set(0.5).at[2].set(np.radians(0.05)).at[4].set(np.radians(0.5))
    field, _, _, _ = _own_model_field(ctrl, d, tp, f, altitude_feedback=False)
    xc0 = ctrl.init(tp, None)
    xc0 = eqx.tree_at(lambda s: (s.e0, s.w), xc0, (jnp.zeros(3), jnp.zeros(3)))
    ts = jnp.linspace(0.0, 4.0, 41)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        diffrax.Tsit5(),
        0.0,
        4.0,
        1e-3,
        (jnp.zeros(11), xc0),
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.ConstantStepSize(),
        max_steps=5000,
    )
    names = d.state_names
    idx = [names.index(n) for n in ("V", "alpha", "Q")]
    e = np.asarray(sol.ys[0])[:, idx]
    peak = np.max(np.abs(e), axis=0)
    assert np.all(peak > 0)
    # The sgn term, integrated with a fixed step, chatters: the learning term's balance
    # (k_s + 1) alpha e = -k_beta <sgn(r)> leaves at most k_beta / ((k_s + 1) alpha) of error.
    g = ctrl.gains
    band = np.asarray(g.k_beta / ((g.k_s + 1.0) * g.alpha))
    np.testing.assert_array_less(np.abs(e[-1]), 2e-3 * peak + band)
    np.testing.assert_array_less(np.abs(e[-1]), 0.05 * peak)


def test_bad_inputs(design, three):
    _, scen, _, ctrl, _ = design
    tp_ganged = hj.trim(three, scen.condition)
    with pytest.raises(ValueError, match="independent input"):
        RISE.design(three, tp_ganged)
    with pytest.raises(ValueError, match="Tanh: eps must be positive"):
        ctrl.smooth(eps=[1e-2, 0.0, 1e-4])
    with pytest.raises(TypeError, match=r"Sign\(\) or Tanh"):
        dataclasses.replace(ctrl, switching="tanh")
    # the deprecated spelling builds the same controller, and says what to use
    with pytest.warns(DeprecationWarning, match="switching=hsvjax.controllers.Tanh"):
        old = hj.controllers.SmoothRISE.from_rise(ctrl, EPS)
    assert eqx.tree_equal(old, ctrl.smooth(EPS))
    assert isinstance(ctrl.switching, Sign) and isinstance(old.switching, Tanh)
    with pytest.raises(ValueError, match="3 diagonal entries"):
        RISEGains(
            alpha=jnp.asarray(1.0),
            k_s=jnp.ones(2),
            k_u=jnp.ones(3),
            k_beta=jnp.ones(3),
            k_gamma=jnp.ones(3),
        )
    with pytest.raises(ValueError, match="6 entries"):
        te.BoundedDisturbance(amplitudes=jnp.ones(3))


def test_printed_b0_option(design, three):
    """Issue 33: the paper's printed B0 as an option of the design, in our state order; the law
    then inverts its (V, alpha, Q) rows; the linearization's B0 stays the default (and its C B0 is
    those rows of B0, which is what the printed option relies on)."""
    from hsvjax.controllers import WILCOX2010_B0, printed_b0

    _, _, tp, ctrl, d = design
    names = d.state_names
    rows = [names.index(n) for n in ("V", "alpha", "Q")]
    np.testing.assert_allclose(d.CB0, np.asarray(d.B0)[rows], rtol=1e-14, atol=1e-14)
    P = printed_b0(names)
    assert P.shape == (11, 3)
    # the printed entries, where our state order puts them
    np.testing.assert_allclose(P[names.index("V")], [-32.69, 5.72, 42.84])
    np.testing.assert_allclose(P[names.index("Q")], [-9.07, 9.39, 0.0527])
    np.testing.assert_allclose(P[names.index("eta_dot3")], [-3162.0, 2067.0, -80.0])
    np.testing.assert_allclose(P[names.index("h")], 0.0)
    np.testing.assert_allclose(np.sort(P.ravel()), np.sort(WILCOX2010_B0.ravel()))
    c2, d2 = RISE.design(three, tp, B0="wilcox2010", return_design=True)
    np.testing.assert_allclose(c2.CB0_inv @ P[rows], np.eye(3), atol=1e-9)
    np.testing.assert_allclose(d2.B0, P)
    # the reference model is the linearization's either way
    np.testing.assert_allclose(c2.Am, ctrl.Am, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(c2.Bm, ctrl.Bm, rtol=1e-13, atol=1e-13)
    # the thrust-to-pitch entry is where the two differ most (docs/papers.md)
    ratio = float(d.B0[names.index("Q"), 2]) / float(P[names.index("Q"), 2])
    assert 10.0 < ratio < 12.0, ratio
    with pytest.raises(ValueError, match="'wilcox2010' or an array"):
        RISE.design(three, tp, B0="paper")
    with pytest.raises(ValueError, match=r"must be \(11, 3\)"):
        RISE.design(three, tp, B0=np.zeros((3, 3)))


# ------------------------------------------------------------------------ S5: jit, vmap, gradients
SHORT = 0.3
DT = 2e-3


@pytest.fixture(scope="module")
def short_case(design):
    three, scen, _, ctrl, _ = design
    s = scen.with_duration(SHORT, 16)
    smooth = ctrl.smooth(EPS)
    kw = dict(stepsize_controller=diffrax.ConstantStepSize(), max_step=DT, max_steps=400)
    return three, s, ctrl, smooth, kw


def test_sgn_and_tanh_agree_on_short_s5(short_case):
    three, s, ctrl, smooth, kw = short_case
    res_sgn = hj.simulate(three, ctrl, s, **kw)
    res_tanh = hj.simulate(three, smooth, s, **kw)
    assert bool(res_sgn.ok) and bool(res_tanh.ok)
    for name in ("V", "alpha", "Q"):
        a, b = np.asarray(getattr(res_sgn.x, name)), np.asarray(getattr(res_tanh.x, name))
        scale = {"V": 1e-2, "alpha": 1e-5, "Q": 1e-4}[name]
        np.testing.assert_allclose(a, b, atol=scale)


def _cost(three, s, kw):
    def cost(ctrl):
        res = hj.simulate(three, ctrl, s, **kw)
        ym = ctrl.y_trim + res.xc.xm @ ctrl.Cm.T
        e = jnp.stack([res.x.V, res.x.alpha, res.x.Q], axis=-1) - ym
        w = jnp.array([1.0, 1e4, 1e3])
        return jnp.sum((e * w) ** 2)

    return cost


def test_vmap_over_gains_matches_single_runs(short_case):
    three, s, _, smooth, kw = short_case
    kb = jnp.array([[0.1, 0.01, 0.1], [0.3, 0.05, 0.2]])
    batch = jax.vmap(lambda k: eqx.tree_at(lambda c: c.gains.k_beta, smooth, k))(kb)
    res = hj.simulate_ensemble(three, batch, s, controller_batched=True, batch_size=2, **kw)
    for i in range(2):
        one = hj.simulate(three, eqx.tree_at(lambda c: c.gains.k_beta, smooth, kb[i]), s, **kw)
        np.testing.assert_allclose(
            np.asarray(res.x.alpha[i]), np.asarray(one.x.alpha), rtol=1e-10, atol=1e-14
        )
        np.testing.assert_allclose(np.asarray(res.x.V[i]), np.asarray(one.x.V), rtol=1e-12)


def test_tanh_gain_gradient_matches_finite_differences(short_case):
    three, s, _, smooth, kw = short_case
    space = hj.tuning.rise_space(smooth)
    cost = _cost(three, s, kw)
    loss = eqx.filter_jit(lambda p: cost(space.controller(smooth, p)))
    p0 = space.params()
    g = jax.grad(loss)(p0)
    h = 1e-4

    def shifted(name, i, step):
        v = p0[name] + step if i is None else p0[name].at[i].add(step)
        return float(loss({**p0, name: v}))

    for name, i in (("k_s", 2), ("k_beta", 0), ("alpha", None)):
        fd = (shifted(name, i, h) - shifted(name, i, -h)) / (2 * h)
        gi = float(g[name] if i is None else g[name][i])
        np.testing.assert_allclose(gi, fd, rtol=2e-4, atol=1e-9 * abs(float(loss(p0))))


def test_thermal_tracking_holds_the_inputs_within_the_vehicles_limits(short_case, design):
    """Wilcox et al.'s run has no actuator states; its inputs are held within the vehicle's limits
    (Scenario.input_limits): with a fuel-ratio ceiling just above trim, the command passes it and
    the airframe's Φ stays at it, while without the limits the airframe takes the command."""
    three, s, ctrl, _, kw = short_case
    tp = design[2]
    ceiling = float(tp.u.Phi) + 0.002
    low = eqx.tree_at(lambda v: v.Phi_max, three, jnp.asarray(ceiling))
    assert s.input_limits and not s.actuators
    held = hj.simulate(low, ctrl, s, **kw)
    free = hj.simulate(low, ctrl, dataclasses.replace(s, input_limits=False), **kw)
    v = np.asarray(held.valid)
    cmd, act = np.asarray(held.u_cmd.Phi)[v], np.asarray(held.u.Phi)[v]
    assert cmd.max() > ceiling + 1e-4  # the law asks for more than the ceiling
    assert act.max() <= ceiling + 1e-12 and np.all(act >= float(three.Phi_min) - 1e-12)
    np.testing.assert_array_equal(act, np.clip(cmd, float(three.Phi_min), ceiling))
    assert np.asarray(free.u.Phi)[np.asarray(free.valid)].max() > ceiling + 1e-4
    for name, field in (("delta_e", "de"), ("delta_c", "dc")):
        a = np.asarray(getattr(held.u, name))[v]
        lo, hi = float(getattr(three, f"{field}_min")), float(getattr(three, f"{field}_max"))
        assert np.all((a >= lo - 1e-12) & (a <= hi + 1e-12))
