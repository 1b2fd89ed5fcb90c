"""Classical and disk margins, modal damping: against python-control and finite differences."""

import control
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hsvjax as hj

s = control.tf("s")
W = np.logspace(-2, 2, 3000)


def _lin(sys, names=None):
    return hj.Linearization.from_control(sys, state_names=names)


def flexible_loop(k=1.2, wf=2.0, zf=0.02, c=0.3):
    """Rigid 1/(s(s+1)) with a lightly damped mode at wf near crossover, lead-lag k(s+0.5)/(s+5)."""
    P = 1 / (s * (s + 1)) * (1 + c * wf**2 / (s**2 + 2 * zf * wf * s + wf**2))
    return P * k * (s + 0.5) / (s + 5)


LOOPS = {
    "flexible_near_crossover": flexible_loop(),
    "third_order": 2.0 / ((s + 1) * (s + 2) * (s + 0.5)),
    "integrator_delay_pade": 0.8 * (1 - 0.1 * s) / (s * (1 + 0.1 * s) * (0.5 * s + 1)),
    "two_crossovers": 20 * (s + 0.2) / (s * (s + 2) * (s**2 + 0.4 * s + 4)),
}


@pytest.mark.parametrize("name", sorted(LOOPS))
def test_stability_margins_match_python_control(name):
    Lc = LOOPS[name]
    m = hj.stability_margins(_lin(Lc), W)
    gm, pm, sm, wpc, wgc, wms = control.stability_margins(Lc)
    np.testing.assert_allclose(m.gain_margin, gm, rtol=1e-6)
    np.testing.assert_allclose(m.phase_margin, pm, rtol=1e-6)
    np.testing.assert_allclose(m.stability_margin, sm, rtol=1e-6)
    if np.isfinite(gm):
        np.testing.assert_allclose(m.w_pc, wpc, rtol=1e-6)
    np.testing.assert_allclose(m.w_gc, wgc, rtol=1e-6)
    np.testing.assert_allclose(m.w_ms, wms, rtol=1e-4)
    # delay margin: at the gain crossover, the delay rotates the phase onto -180 deg
    Lw = complex(Lc(1j * float(m.w_gc)))
    rotated = np.angle(Lw * np.exp(-1j * float(m.w_gc) * float(m.delay_margin)), deg=True)
    np.testing.assert_allclose(abs(abs(rotated) - 180.0), 0.0, atol=1e-6)


# Torture loops (issue 31): open-loop unstable loops whose phase crossing is at w = 0 (L(0) real
# and negative, no integrator), type 0-3 loops, loops with several phase or gain crossings.
TORTURE = {
    "unstable_first_order": 3 / (s - 1),
    "unstable_lead": 2 * (s + 3) / ((s - 1) * (s + 2)),
    "unstable_flexible": 3 * (s + 1) / ((s - 1) * (s**2 + 0.4 * s + 4)),
    "unstable_two_poles": 10 * (s + 2) ** 2 / ((s - 1) * (s - 0.5) * (s + 8)),
    "type0_cubic": 10 / (s + 1) ** 3,
    "type0_nonminimum_phase": 0.01 * (10 - s) / ((2 + s) * (1 + s)),
    "type0_lag_resonances": 8.75
    * (4 * s**2 + 0.4 * s + 1)
    / ((100 * s + 1) * (s**2 + 0.22 * s + 1) * (s**2 / 100 + 0.008 * s + 1)),
    "type1": 200 / (s * (s + 1) * (s + 20)),
    "type2_no_phase_crossing": 4 * (s + 0.5) / (s**2 * (s + 5)),
    "type2_phase_crossing": 10 * (s + 0.5) / (s**2 * (s + 2) * (s + 10)),
    "type3_conditionally_stable": 2 * (s + 0.2) ** 3 / (s**3 * (s + 5) * (s + 10)),
    "three_phase_crossings": 100 * (s + 1) ** 2 / ((s + 0.1) ** 3 * (s + 10) ** 2),
    "two_phase_two_gain_crossings": 5
    * (s**2 + 0.4 * s + 1)
    / (s * (s**2 + 0.04 * s + 0.16) * (s + 2)),
}
W_TORTURE = np.logspace(-3, 3, 4000)


def _n_unstable(Lc, k):
    """Closed-loop poles of ``u = -k y`` around the loop ``Lc`` in the right half-plane."""
    A, B, C, D = (np.asarray(M) for M in control.ssdata(control.ss(Lc)))
    Acl = A - k * B @ C / (1.0 + k * D[0, 0])
    return int(np.sum(np.linalg.eigvals(Acl).real > 0))


@pytest.mark.parametrize("name", sorted(TORTURE))
def test_torture_margins_match_python_control(name):
    Lc = TORTURE[name]
    m = hj.stability_margins(_lin(Lc), W_TORTURE)
    gm, pm, sm, wpc, wgc, wms = control.stability_margins(Lc)
    for got, want, what in [
        (m.gain_margin, gm, "gain_margin"),
        (m.phase_margin, pm, "phase_margin"),
        (m.stability_margin, sm, "stability_margin"),
        (m.w_pc, wpc, "w_pc"),
        (m.w_gc, wgc, "w_gc"),
    ]:
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-12, err_msg=what)
    np.testing.assert_allclose(m.w_ms, wms, rtol=1e-4, err_msg="w_ms")
    if np.isfinite(gm):
        # independent of python-control: the gain margin is where closed-loop poles cross
        g = float(m.gain_margin)
        assert _n_unstable(Lc, g * (1 - 1e-4)) != _n_unstable(Lc, g * (1 + 1e-4))


def _scaled(lin, k):
    """``lin`` with its loop gain multiplied by ``k``."""
    return eqx.tree_at(lambda x: (x.C, x.D), lin, (k * lin.C, k * lin.D))


def test_gain_margin_at_zero_frequency_under_jit_vmap_and_grad():
    """The w = 0 crossing of an open-loop unstable loop: found for each member of a batch, under
    jit, with the exact derivative of 1 / |L(0)| = (s - 1)(s + 2) / (6 k (s + 3)) at s = 0."""
    ks = jnp.array([0.5, 1.0, 2.0])
    base = _lin(2 * (s + 3) / ((s - 1) * (s + 2)))
    batch = jax.vmap(lambda k: _scaled(base, k))(ks)
    m = jax.jit(hj.stability_margins)(batch, jnp.asarray(W_TORTURE))
    np.testing.assert_allclose(m.gain_margin, 1.0 / (3.0 * ks), rtol=1e-12)
    np.testing.assert_array_equal(m.w_pc, 0.0)
    g = jax.grad(lambda k: hj.stability_margins(_scaled(base, k), W_TORTURE).gain_margin)
    np.testing.assert_allclose(g(2.0), -1.0 / (3.0 * 2.0**2), rtol=1e-9)


def test_gain_margin_at_infinite_frequency_with_negative_feedthrough():
    """L = -0.5 (s + 0.5) / (s + 1): the Nyquist plot runs from L(0) = -0.25 to L(inf) = D = -0.5,
    both on the negative real axis. The gain 2 = 1 / |D| makes 1 + k D = 0 (the closed-loop pole
    leaves through infinity), so the gain margin is 2 at w = inf; python-control only looks at
    finite frequencies and reports 4 (at w = 0)."""
    Lc = -0.5 * (s + 0.5) / (s + 1)
    m = hj.stability_margins(_lin(Lc), W_TORTURE)
    assert float(m.gain_margin) == pytest.approx(2.0, rel=1e-12) and np.isinf(m.w_pc)
    assert _n_unstable(Lc, 2.0 * (1 - 1e-4)) == 0 and _n_unstable(Lc, 2.0 * (1 + 1e-4)) == 1
    assert control.stability_margins(Lc)[0] == pytest.approx(4.0)
    # a positive feedthrough is no crossing; a static negative gain -0.5 has the gain margin 2
    m = hj.stability_margins(_lin(0.5 * (s + 2) / (s + 1)), W_TORTURE)
    assert np.isinf(m.gain_margin) and np.isnan(m.w_pc)
    static = _lin(control.ss([], [], [], [[-0.5]]))
    assert float(hj.stability_margins(static, W_TORTURE).gain_margin) == pytest.approx(2.0)


@pytest.mark.parametrize("skew", [0.0, 1.0, -1.0, 0.5])
def test_disk_margins_match_python_control(skew):
    Lc = LOOPS["flexible_near_crossover"]
    w = np.logspace(-2, 2, 1000)
    dm = hj.disk_margins(_lin(Lc), w, skew=skew, refine=False)
    ref = control.disk_margins(Lc, w, skew=skew)
    np.testing.assert_allclose([dm.disk_margin, dm.gain_margin_db, dm.phase_margin], ref, rtol=1e-9)
    fine = hj.disk_margins(_lin(Lc), w, skew=skew)
    ref_fine = control.disk_margins(Lc, np.logspace(np.log10(1.9), np.log10(2.1), 20001), skew=skew)
    assert fine.disk_margin <= dm.disk_margin + 1e-15
    np.testing.assert_allclose(fine.disk_margin, ref_fine[0], rtol=1e-6)
    sm = hj.smooth_disk_margin(_lin(Lc), w, skew=skew, temperature=1e-3)
    assert dm.disk_margin - 1e-3 * np.log(len(w)) - 1e-12 <= sm <= dm.disk_margin + 1e-12


def test_loop_at_a_time_margins_mimo():
    A = np.array(
        [
            [0.0, 1.0, 0.0, 0.0, 0.0],
            [-0.5, -0.8, 0.3, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0, 0.0],
            [0.0, 0.2, -4.0, -0.08, 0.0],
            [1.0, 0.0, 0.0, 0.0, -3.0],
        ]
    )
    B = np.array([[0.0, 0.0], [1.0, 0.2], [0.0, 0.0], [0.5, 1.0], [0.0, 1.0]])
    C = np.array([[1.0, 0.0, 0.4, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0]])
    P = control.ss(A, B, C, np.zeros((2, 2)))
    K = control.ss([], [], [], [[1.5, -0.3], [0.0, 2.0]])
    Lc = control.ss(P * K)
    L = _lin(Lc)
    w = np.logspace(-2, 2, 2001)
    dms = hj.loop_disk_margins(L, w, refine=False)
    ms = hj.loop_margins(L, w)
    for i in range(2):
        others = [[0.0, 0.0], [0.0, 0.0]]
        others[1 - i][1 - i] = 1.0
        Li = control.feedback(Lc, control.ss([], [], [], others))[i, i]
        np.testing.assert_allclose(
            [dms.disk_margin[i], dms.gain_margin_db[i], dms.phase_margin[i]],
            control.disk_margins(Li, w),
            rtol=1e-9,
        )
        gm, pm, sm, *_ = control.stability_margins(Li)
        np.testing.assert_allclose(
            [ms.gain_margin[i], ms.phase_margin[i], ms.stability_margin[i]], [gm, pm, sm], rtol=1e-6
        )
    with pytest.raises(ValueError, match="SISO"):
        hj.disk_margins(L, w)


def test_batched_margins_equal_members():
    loops = [flexible_loop(k) for k in (0.8, 1.0, 1.2)]
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[_lin(L) for L in loops])
    mb = hj.stability_margins(batch, W)
    db = hj.disk_margins(batch, W)
    for i, Lc in enumerate(loops):
        mi = hj.stability_margins(_lin(Lc), W)
        np.testing.assert_allclose(mb.phase_margin[i], mi.phase_margin, rtol=1e-12)
        np.testing.assert_allclose(
            db.disk_margin[i], hj.disk_margins(_lin(Lc), W).disk_margin, rtol=1e-12
        )


def test_modal_damping_matches_damp():
    Lc = LOOPS["flexible_near_crossover"]
    T = hj.feedback(_lin(Lc))
    modes = hj.modal_damping(T)
    wn, zeta, poles = control.damp(control.feedback(control.ss(Lc), 1), doprint=False)
    order = np.lexsort((np.imag(poles), wn))
    np.testing.assert_allclose(modes.wn, wn[order], rtol=1e-9)
    np.testing.assert_allclose(modes.zeta, zeta[order], rtol=1e-7, atol=1e-12)


def _flex_loop(zf):
    """A loop with named flexible states: rigid pitch (theta, Q), one mode (eta1, eta_dot1)."""
    A = jnp.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [-1.0, -0.6, 0.5, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, 0.3, -9.0, -2 * zf * 3.0],
        ]
    )
    B = jnp.array([[0.0], [1.0], [0.0], [0.4]])
    C = jnp.array([[1.5, 0.8, 0.2, 0.0]])
    return hj.Linearization(
        A=A,
        B=B,
        C=C,
        D=jnp.zeros((1, 1)),
        state_names=("theta", "Q", "eta1", "eta_dot1"),
        input_names=("u",),
        output_names=("u",),
        x0=jnp.zeros(4),
        u0=jnp.zeros(1),
    )


def test_flexible_mode_damping_picks_the_flexible_pair():
    T = hj.feedback(_flex_loop(0.02))
    fm = hj.flexible_mode_damping(T)
    ev = np.linalg.eigvals(np.asarray(T.A))
    upper = ev[ev.imag > 0]
    flex = upper[np.argmin(np.abs(np.abs(upper) - 3.0))]
    np.testing.assert_allclose(fm.poles[0], flex, rtol=1e-9)
    np.testing.assert_allclose(fm.zeta[0], -flex.real / abs(flex), rtol=1e-9)
    with pytest.raises(ValueError, match="flexible"):
        hj.flexible_mode_damping(_lin(LOOPS["third_order"]))


def _fd(f, x, h=1e-6):
    return (f(x + h) - f(x - h)) / (2 * h)


def test_margin_gradients_match_finite_differences():
    base = control.ss(flexible_loop())
    A0, B0, C0, D0 = (jnp.asarray(M) for M in (base.A, base.B, base.C, base.D))

    def loop(k):
        return hj.Linearization(
            A=A0,
            B=B0,
            C=k * C0,
            D=k * D0,
            state_names=tuple(f"x{i}" for i in range(5)),
            input_names=("u",),
            output_names=("u",),
            x0=jnp.zeros(5),
            u0=jnp.zeros(1),
        )

    w = jnp.asarray(W)
    fns = {
        "gain_margin": lambda k: hj.stability_margins(loop(k), w).gain_margin,
        "phase_margin": lambda k: hj.stability_margins(loop(k), w).phase_margin,
        "stability_margin": lambda k: hj.stability_margins(loop(k), w).stability_margin,
        "delay_margin": lambda k: hj.stability_margins(loop(k), w).delay_margin,
        "disk_margin": lambda k: hj.disk_margins(loop(k), w).disk_margin,
        "disk_phase": lambda k: hj.disk_margins(loop(k), w).phase_margin,
        "smooth_disk": lambda k: hj.smooth_disk_margin(loop(k), w, temperature=0.01),
        "flex_zeta": lambda k: hj.flexible_mode_damping(hj.feedback(_flex_loop(0.02 * k))).zeta[0],
    }
    for name, f in fns.items():
        g = jax.grad(f)(0.9)
        fd = _fd(f, 0.9, 1e-5)
        np.testing.assert_allclose(g, fd, rtol=2e-4, err_msg=name)


def test_default_grid_needs_concrete_matrices():
    L = _lin(LOOPS["third_order"])
    m = hj.stability_margins(L)
    assert np.isfinite(m.gain_margin)
    with pytest.raises(ValueError, match="omega"):
        jax.jit(lambda lin: hj.stability_margins(lin).phase_margin)(L)


# ------------------------------------------------------------------ the vehicle


@pytest.fixture(scope="module")
def vehicle_loops(parker):
    scen = hj.scenarios.get("parker_climb", parker)
    c1 = hj.controllers.FeedbackLinearization.parker2007(parker, integral=True)
    tp = hj.trim(parker, scen.condition)
    lqi = hj.controllers.LQI.design(parker, tp)
    return {"C1": hj.loop_transfer(parker, c1, scen), "C6": hj.loop_transfer(parker, lqi, scen)}


@pytest.mark.parametrize("name", ["C1", "C6"])
def test_vehicle_loop_margins_match_python_control(vehicle_loops, name):
    L = vehicle_loops[name]
    w = np.logspace(-3, 3, 3000)
    ms = hj.loop_margins(L, w)
    dms = hj.loop_disk_margins(L, w, refine=False)
    for i in range(2):
        Li = hj.loop_at_a_time(L, i).to_control()
        gm, pm, sm, *_ = control.stability_margins(Li)
        np.testing.assert_allclose(
            [ms.gain_margin[i], ms.phase_margin[i], ms.stability_margin[i]], [gm, pm, sm], rtol=1e-5
        )
        np.testing.assert_allclose(
            [dms.disk_margin[i], dms.gain_margin_db[i], dms.phase_margin[i]],
            control.disk_margins(Li, w),
            rtol=1e-7,
        )
