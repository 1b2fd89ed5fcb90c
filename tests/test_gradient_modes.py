"""Gradient modes of hj.tuning (forward and reverse agree with each other and with central finite
differences; mode selection and bad input) and no retracing on equal inputs: the main entry points (simulate, a tuning gradient, a tuning step)
called again with freshly built but equal arguments — and with other values of the numbers that
are arrays (tolerances, gains) — trace nothing new. Counted with JAX's own monitoring events (every
trace of a jitted function reports a ``jaxpr_trace_duration`` event), so a weak type, a Python
scalar baked in as a constant or an unhashable static argument would show up here as a new trace."""

import contextlib

import jax
import optax
import pytest
from jax._src import dispatch  # the event name only

import hsvjax as hj
from hsvjax import tuning as tu
from hsvjax.controllers import Hierarchical

_EVENT = getattr(dispatch, "JAXPR_TRACE_EVENT", "/jax/core/compile/jaxpr_trace_duration")


@contextlib.contextmanager
def count_traces():
    """Counts the traces of jitted functions inside the block (``box[0]``; their names in ``box[1]``)."""
    box = [0, []]

    def listener(event, duration, **kwargs):
        if event == _EVENT:
            box[0] += 1
            box[1].append(kwargs.get("fun_name", "?"))

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield box
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


def _s2(duration=0.5):
    veh = hj.presets.get("three_mode")
    scenario = hj.scenarios.get("fpa_step").with_duration(duration, n_save=6)
    return veh, scenario, Hierarchical.new(veh)


@pytest.fixture(scope="module")
def warm_simulate():
    veh, scenario, ctrl = _s2()
    # Another test in this worker may already have compiled this very call; start from empty
    # in-memory caches so the counter is known to see a first trace.
    jax.clear_caches()
    with count_traces() as n:
        jax.block_until_ready(hj.simulate(veh, ctrl, scenario, rtol=1e-7))
    return n[0]


def test_simulate_does_not_retrace(warm_simulate):
    assert warm_simulate > 0  # the counter sees the first compile
    veh, scenario, ctrl = _s2()  # fresh, equal objects
    with count_traces() as n:
        jax.block_until_ready(hj.simulate(veh, ctrl, scenario, rtol=1e-7))
        jax.block_until_ready(hj.simulate(veh, ctrl, scenario, rtol=3e-7, atol=2e-7, max_step=0.05))
    assert n[0] == 0, n[1]


def _problem():
    veh, scenario, ctrl = _s2()
    space = tu.hierarchical_space(ctrl, bounds=tu.HIERARCHICAL_WIDE)
    return tu.Problem(space, ctrl, tu.Nominal(tu.SimulationCost(scenario), veh))


MODES = {"forward": tu.Forward(), "reverse": tu.Reverse(checkpoints=64)}


@pytest.fixture(scope="module")
def gradients():
    """value_and_grad in both modes at the initial gains (each compiled once)."""
    prob = _problem()
    return {name: tu.value_and_grad(prob, gradient=mode) for name, mode in MODES.items()}


@pytest.mark.parametrize("name", list(MODES))
def test_tuning_gradient_does_not_retrace(name, gradients):
    prob = _problem()
    params = prob.space.params({"K2": 0.3})
    with count_traces() as n:
        jax.block_until_ready(tu.value_and_grad(prob, params, gradient=MODES[name]))
    assert n[0] == 0, n[1]


def test_forward_equals_reverse_and_finite_differences(gradients):
    (vf, gf), (vr, gr) = gradients["forward"], gradients["reverse"]
    assert float(vf) == pytest.approx(float(vr), rel=1e-12)
    prob = _problem()
    p0 = prob.space.params()
    loss = jax.jit(lambda p: prob.loss(p))
    for k in prob.space.free:
        assert float(gf[k]) == pytest.approx(float(gr[k]), rel=1e-6, abs=1e-10)
        h = 1e-4
        up = {**p0, k: p0[k] + h}
        dn = {**p0, k: p0[k] - h}
        fd = (float(loss(up)) - float(loss(dn))) / (2 * h)
        assert float(gf[k]) == pytest.approx(fd, rel=2e-3, abs=1e-7), k


def test_mode_selection_and_bad_input():
    assert isinstance(tu.Auto().resolve(4), tu.Forward)
    assert isinstance(tu.Auto().resolve(40), tu.Reverse)
    # the 10 LQR weights of the feedback-linearizing climb problem: forward is the cheaper mode
    assert isinstance(tu.Auto().resolve(10), tu.Forward)
    assert isinstance(tu.Auto(max_forward=3).resolve(4), tu.Reverse)
    assert isinstance(tu.Auto().resolve(4, line_search=True), tu.Reverse)
    with pytest.raises(ValueError, match="line-search"):
        tu.Forward().resolve(4, line_search=True)
    with pytest.raises(ValueError, match="checkpoints"):
        tu.Reverse(checkpoints=0)
    with pytest.raises(TypeError, match="gradient must be"):
        tu.value_and_grad(_problem(), gradient="forward")


def test_optimize_step_does_not_retrace():
    opt = optax.adam(0.05)
    tu.optimize(_problem(), opt, steps=2, progress=False, gradient=tu.Forward())
    with count_traces() as n:
        res = tu.optimize(_problem(), opt, steps=2, progress=False, gradient=tu.Forward())
    assert isinstance(res.gradient, tu.Forward)
    # Small eager helpers may trace (jax.eval_shape of the optimiser's init, which tells a line
    # search apart); the compiled step and the simulation must not.
    heavy = [
        name for name in n[1] if "step" in name or "simulate" in name or "value_and_grad" in name
    ]
    assert heavy == [], n[1]


def test_checkpoints_for_counts_the_steps():
    prob = _problem()
    veh, scenario, ctrl = _s2()
    res = tu.SimulationCost(scenario).simulate(ctrl, veh)
    n = tu.checkpoints_for(prob, margin=1.0)
    assert n == int(res.num_steps) + 16
    with pytest.raises(ValueError, match="no SimulationCost"):
        tu.checkpoints_for(tu.Problem(prob.space, ctrl, lambda c, k=None: 0.0))


def test_auto_sizes_reverse_checkpoints():
    """Auto's reverse mode stores the run's steps (checkpoints_for) instead of diffrax's default;
    problems without a simulation keep the default. (The resolution only: the gradient itself does
    not depend on the checkpoint count, and its compile is the expensive part.)"""
    from hsvjax.tuning.gradients import _sized, _with_fallback

    prob = _problem()
    n = tu.checkpoints_for(prob)
    mode = _with_fallback(
        prob, tu.Auto(max_forward=0), prob.space.params(), False, lambda a, s, m: m
    )[1]
    assert isinstance(mode, tu.Reverse) and mode.checkpoints == n
    fixed = _with_fallback(
        prob, tu.Auto(max_forward=0, checkpoints=None), prob.space.params(), False, lambda *a: 0
    )[1]
    assert fixed.checkpoints is None
    assert isinstance(
        _with_fallback(prob, tu.Auto(), prob.space.params(), False, lambda *a: 0)[1], tu.Forward
    )
    plain = tu.Problem(prob.space, prob.ctrl, lambda c, k=None: 0.0)
    assert _sized(tu.Auto(), tu.Reverse(), plain, None, None).checkpoints is None
    with pytest.raises(ValueError, match="'auto'"):
        tu.Auto(checkpoints="many")


def test_gradient_cost_ratio():
    """The alternating-timing ratio of a cheap problem whose gradient costs about as much as its
    value: positive and finite, mode resolution as in tuning; bad input."""
    import jax.numpy as jnp

    prob = _problem()
    quad = tu.Problem(
        prob.space, prob.ctrl, lambda c, k=None: jnp.sum(c.gains.K1**2 + c.gains.K2**2)
    )
    t_eval, ratio = tu.gradient_cost_ratio(quad, pairs=5)
    assert t_eval > 0 and 0 < ratio < 1e3
    with pytest.raises(ValueError, match="pairs"):
        tu.gradient_cost_ratio(quad, pairs=0)
