"""LQR/LQI: LQR / LQI state feedback on the exact linearization at a trim point.

The design follows python-control's ``lqr(sys, Q, R, integral_action=C_t)``: the linear model
``dx = A x + B u`` (deviations from trim) is augmented with integrators ``dz = C_t x`` of the
tracking error of the outputs ``tracked``, and the CARE of the augmented system is solved for
``u = -[K, K_i] [x; z]``. The solve is :func:`hsvjax.lqr` (JAX, implicit-differentiation JVP),
so the gains are differentiable with respect to the weights *and* the plant parameters (through
:func:`hsvjax.trim` and :func:`hsvjax.linearize`). The control law flown on the plant is

    u = u_trim - K (x - x_trim) - K_i z,        dz/dt = y - r,

with ``x`` the measured plant state (rigid states, flexible states ``eta``/``eta_dot`` and the
actuator states of the simulation plant), ``y`` the tracked outputs and ``r`` the scenario's
reference (``r.V``, ``r.gamma``, ``r.h``). ``K`` acts on deviations in plant units (ft/s, rad,
rad/s, the fuel ratio), ``K_i`` on the error integrals (ft/s s = ft for V, rad s for gamma, ft s
for h); ``u`` is the actuator command (fuel ratio, rad).

Altitude: ``h`` is a state of the plant whose open-loop pole is (numerically) at zero -- it only
integrates ``V sin(gamma)`` and enters the forces through the dynamic pressure, a weak path. A
weight-free ``h`` is detectable only through that weak path (the CARE is then nearly singular
and the gains lean on the dynamic-pressure sensitivities), so by default ``h`` is *removed from
the design model and from the feedback* (its row and column of the
linearization are dropped; the controller does not measure it). The closed loop then leaves the
altitude free to follow the commanded flight-path angle, which is what tracking (V, gamma) means.
On the full linear model (h included) this loop has one eigenvalue exactly at zero -- the
conserved combination ``h - V0 int(gamma - gamma_ref)``, not a drifting mode -- and the other
poles close to the design poles. The integrators absorb the change of dynamic pressure as
the vehicle climbs only up to a type-1 loop's lag (a sustained 1 deg climb at Mach 10 loses a
large share of qbar a minute; see the tests and the γ-step notebook for the numbers). Track ``h``
(``tracked=("V", "h")``) or pass ``exclude=()`` with a weight on ``h`` to feed altitude back.

Default weights (Bryson's rule, ``1 / max_deviation^2`` with the magnitudes in
:data:`BRYSON_STATE`, :data:`BRYSON_INTEGRAL`, :data:`BRYSON_INPUT`): V 10 ft/s, alpha and theta
1 deg, Q 2 deg/s, eta_i 1 (mode units), eta_dot_i 10/s, Phi 0.2, Phi_dot 2/s, delta_e 5 deg;
integrals of the V error 20 ft, of the gamma error 1 deg s; commands Phi_c 0.2, delta_e_c 5 deg.
They give a slowest closed-loop pair at about -0.13 +- 0.13j rad/s (three_mode at the fpa_step
trim) and -0.17 +- 0.16j (parker2007 at 85,000 ft, qbar 2000 psf). The gamma integral weight
sets the speed: in ``fpa_step`` (1 deg step at Mach 10, elevator limited to 20 deg with a
14.6 deg trim) the default peaks at 18.8 deg of elevator, while a 0.5 deg s magnitude saturates
it and the vehicle departs -- a fixed-point LQI at Mach 10 is slow (the 1 deg step takes tens of
seconds to settle) because the climb needs a large normal acceleration.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._dynamics import STATE_FIELDS, Inputs, State
from .._linearize import Linearization, linearize
from .._riccati import lqr
from .base import Controller

_DEG = math.pi / 180.0

#: Bryson magnitudes (largest acceptable deviation from trim) of the plant states, plant units.
BRYSON_STATE = dict(
    h=1000.0,
    V=10.0,
    alpha=1.0 * _DEG,
    theta=1.0 * _DEG,
    Q=2.0 * _DEG,
    eta=1.0,
    eta_dot=10.0,
    Phi=0.2,
    Phi_dot=2.0,
    delta_e=5.0 * _DEG,
    delta_c=5.0 * _DEG,
)
#: Bryson magnitudes of the error integrals: V in ft (ft/s s), gamma in rad s, h in ft s.
BRYSON_INTEGRAL = dict(V=20.0, gamma=1.0 * _DEG, h=2000.0)
#: Bryson magnitudes of the commands (fuel ratio, rad). "_c" suffixes are stripped.
BRYSON_INPUT = dict(Phi=0.2, delta_e=5.0 * _DEG, delta_c=5.0 * _DEG)

TRACKABLE = ("V", "gamma", "h")
_FIELD_ORDER = STATE_FIELDS


def _field_of(name: str) -> str:
    """The State field an entry of ``Linearization.state_names`` belongs to."""
    for prefix in ("eta_dot", "eta"):
        if name.startswith(prefix) and name[len(prefix) :].isdigit():
            return prefix
    return name


def _input_base(name: str) -> str:
    """Airframe channel of a linearization input: ``Phi_c`` -> ``Phi``, ``delta_c`` -> ``delta_c``."""
    return name[:-2] if name in ("Phi_c", "delta_e_c", "delta_c_c") else name


def _magnitude(name: str, table: dict) -> float:
    key = _field_of(_input_base(name))
    if key not in table:
        raise ValueError(f"No default Bryson magnitude for {name!r}; pass the weights explicitly.")
    return table[key]


def bryson_weights(names, table=None) -> jax.Array:
    """Diagonal Bryson weights ``1 / m_i^2`` for the named states, inputs or integrals.

    Arguments:
        names: state names (``Linearization.state_names``), input names (``"Phi_c"``...) or
            tracked outputs (for the integrals; pass ``BRYSON_INTEGRAL`` as ``table``).
        table: name -> largest acceptable deviation (plant units); default :data:`BRYSON_STATE`
            merged with :data:`BRYSON_INPUT`.

    Returns the weights as a 1-D array.
    """
    table = {**BRYSON_INPUT, **BRYSON_STATE} if table is None else table
    return jnp.array([1.0 / _magnitude(n, table) ** 2 for n in names])


def _as_weight(W, n: int, what: str) -> jax.Array:
    W = jnp.asarray(W, dtype=float)
    if W.ndim == 0:
        W = jnp.full((n,), W)
    if W.ndim == 1:
        if W.shape[0] != n:
            raise ValueError(f"{what} has {W.shape[0]} diagonal entries; the design needs {n}.")
        return jnp.diag(W)
    if W.shape != (n, n):
        raise ValueError(
            f"{what} has shape {W.shape}; the design needs ({n}, {n}) or a vector of {n}."
        )
    return W


def lqi_gains(A, B, C, Q, R, Qi, *, x_scale=None, u_scale=None):
    """LQR gains with integral action, python-control's ``lqr(ss(A, B, ...), blkdiag(Q, Qi), R,
    integral_action=C)`` convention: for ``dx = A x + B u``, ``dz = C x``, minimise
    ``int x'Q x + z'Qi z + u'R u`` with ``u = -K x - K_i z``.

    Arguments:
        A (n, n), B (n, m), C (p, n): the plant and the integrated outputs (``p = 0``: plain LQR).
        Q (n, n), R (m, m), Qi (p, p): weights (matrices; symmetric, R positive definite).
        x_scale, u_scale: optional typical magnitudes of the states (n,) and inputs (m,). The CARE
            is then solved in the balanced coordinates ``x / x_scale``, ``u / u_scale`` (an exact
            change of variables that only improves the conditioning); the integrals are scaled
            by ``C x_scale``'s row norms.

    Returns ``(K, K_i, P)``: K (m, n), K_i (m, p) and the Riccati solution P (n + p, n + p) of the
    augmented system, all in the original (unscaled) coordinates. Differentiable (JVP/VJP) in every
    argument through :func:`hsvjax.care`.
    """
    A, B, C, Q, R, Qi = (jnp.asarray(M, dtype=float) for M in (A, B, C, Q, R, Qi))
    n, m = B.shape
    p = C.shape[0]
    if (
        A.shape != (n, n)
        or C.shape[-1] != n
        or R.shape != (m, m)
        or Q.shape != (n, n)
        or Qi.shape != (p, p)
    ):
        raise ValueError(
            f"lqi_gains: inconsistent shapes A {A.shape}, B {B.shape}, C {C.shape}, "
            f"Q {Q.shape}, R {R.shape}, Qi {Qi.shape}."
        )
    Aa = jnp.block([[A, jnp.zeros((n, p))], [C, jnp.zeros((p, p))]])
    Ba = jnp.concatenate([B, jnp.zeros((p, m))], axis=0)
    Qa = jnp.block([[Q, jnp.zeros((n, p))], [jnp.zeros((p, n)), Qi]])
    if x_scale is None and u_scale is None:
        Ka, Pa = lqr(Aa, Ba, Qa, R)
        return Ka[:, :n], Ka[:, n:], Pa
    sx = jnp.ones(n) if x_scale is None else jnp.asarray(x_scale, dtype=float)
    su = jnp.ones(m) if u_scale is None else jnp.asarray(u_scale, dtype=float)
    sz = jnp.sqrt(jnp.sum((C * sx) ** 2, axis=1)) if p else jnp.zeros(0)
    sz = jnp.where(sz > 0, sz, 1.0)
    sa = jnp.concatenate([sx, sz])
    # x = Sa xs, u = Su us:  dxs = Sa^-1 Aa Sa xs + Sa^-1 Ba Su us;  weights Sa Qa Sa, Su R Su.
    As = Aa * sa[None, :] / sa[:, None]
    Bs = Ba * su[None, :] / sa[:, None]
    Qs = Qa * sa[:, None] * sa[None, :]
    Rs = R * su[:, None] * su[None, :]
    Ks, Ps = lqr(As, Bs, Qs, Rs)
    Ka = Ks * su[:, None] / sa[None, :]
    Pa = Ps / (sa[:, None] * sa[None, :])
    return Ka[:, :n], Ka[:, n:], Pa


class LQIDesign(eqx.Module):
    """The design data of an :class:`LQI` controller, for analysis: the reduced design model
    ``A`` (n, n), ``B`` (n, m), ``C`` (p, n) (tracked outputs), the weights, the Riccati solution
    ``P`` of the augmented system and the closed-loop matrix ``A_cl`` of the augmented system
    (``[A - B K, -B K_i; C, 0]``; ``[A - B K]`` without integral action)."""

    A: jax.Array
    B: jax.Array
    C: jax.Array
    Q: jax.Array
    R: jax.Array
    Qi: jax.Array
    P: jax.Array
    A_cl: jax.Array
    state_names: tuple = eqx.field(static=True)

    @property
    def poles(self):
        """Closed-loop poles of the design model (numpy; not differentiable)."""
        return np.linalg.eigvals(np.asarray(self.A_cl))


class LQI(Controller):
    """LQR with integral action on the linearization at a trim point (see the module docstring).

    Build it with :meth:`design` (from a vehicle and trim point) or :meth:`from_linearization`.
    Array fields (vmappable, differentiable): ``K`` (m, n) on ``x - x_trim``, ``K_i`` (m, p) on the
    error integrals, ``x_trim`` (n,), ``u_trim`` (m,) of the design inputs and ``u_hold`` (trim
    Phi, delta_e, used for a channel that is not a design input). Static: the feedback state
    names, the input names, the tracked outputs and ``integral``. Controller state: the error
    integrals ``z`` (p,) (empty without integral action).
    """

    K: jax.Array
    K_i: jax.Array
    x_trim: jax.Array
    u_trim: jax.Array
    u_hold: jax.Array
    state_names: tuple = eqx.field(static=True)
    input_names: tuple = eqx.field(static=True)
    tracked: tuple = eqx.field(static=True)
    integral: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        n, m = len(self.state_names), len(self.input_names)
        if jnp.shape(self.K)[-2:] != (m, n):
            raise ValueError(f"LQI: K has shape {jnp.shape(self.K)}, expected (..., {m}, {n}).")
        p = len(self.tracked) if self.integral else 0
        if jnp.shape(self.K_i)[-2:] != (m, p):
            raise ValueError(f"LQI: K_i has shape {jnp.shape(self.K_i)}, expected (..., {m}, {p}).")

    # ----------------------------------------------------------------------------- construction
    @classmethod
    def design(
        cls,
        veh,
        tp,
        *,
        Q=None,
        R=None,
        Qi=None,
        tracked=("V", "gamma"),
        inputs=("Phi_c", "delta_e_c"),
        integral: bool = True,
        exclude=None,
        return_design: bool = False,
    ):
        """Linearize ``veh`` at the trim point ``tp`` and design the LQI (LQR if ``integral`` is
        False) gains.

        Arguments:
            veh: the *design* vehicle (nominal coefficients; the limits do not matter).
            tp: a :class:`hsvjax.TrimPoint` of ``veh`` (e.g. the scenario's initial trim).
            Q: state weights, a vector (diagonal) or matrix over the feedback states (the
                linearization's states minus ``exclude``; see ``design(...)[1].state_names`` with
                ``return_design=True``). Units 1/(plant unit)^2. Default: Bryson (module notes).
            R: command weights over ``inputs`` (1/unit^2). Default: Bryson.
            Qi: error-integral weights over ``tracked`` (1/(ft)^2 for V, 1/(rad s)^2 for gamma).
                Default: Bryson. Ignored without integral action.
            tracked: outputs whose error is integrated, from ``("V", "gamma", "h")``.
            inputs: linearization inputs; ``"Phi_c", "delta_e_c"`` (default) command the actuators
                of a scenario with ``actuators=True``, ``"Phi", "delta_e"`` act directly (plants
                without actuator states). Add ``"delta_c_c"`` for an independent canard.
            integral: integral action (LQI) or plain LQR (regulation to the trim; ``r`` unused).
            exclude: states left out of the design model and the feedback; default ``("h",)``
                unless ``h`` is tracked (module notes).
            return_design: also return the :class:`LQIDesign` (model, P, closed-loop matrix).

        Returns an :class:`LQI` (and its :class:`LQIDesign` if ``return_design``). Raises
        ``ValueError`` for unknown tracked outputs or badly shaped weights.
        """
        lin = linearize(veh, tp, inputs=tuple(inputs), outputs=tuple(tracked))
        return cls.from_linearization(
            lin,
            tp,
            Q=Q,
            R=R,
            Qi=Qi,
            integral=integral,
            exclude=exclude,
            return_design=return_design,
        )

    @classmethod
    def from_linearization(
        cls,
        lin: Linearization,
        tp,
        *,
        Q=None,
        R=None,
        Qi=None,
        integral: bool = True,
        exclude=None,
        return_design: bool = False,
    ):
        """As :meth:`design`, from a :class:`hsvjax.Linearization` whose outputs are the tracked
        outputs (``tp`` supplies the trim inputs of channels that are not design inputs)."""
        tracked = tuple(lin.output_names)
        bad = [t for t in tracked if t not in TRACKABLE]
        if bad or len(set(tracked)) != len(tracked):
            raise ValueError(f"LQI tracks outputs from {TRACKABLE} (each once); got {tracked}.")
        if exclude is None:
            exclude = () if "h" in tracked else ("h",)
        exclude = tuple(exclude)
        unknown = [e for e in exclude if _field_of(e) not in _FIELD_ORDER]
        if unknown:
            raise ValueError(f"exclude names unknown state(s) {unknown}.")
        if "h" in tracked and "h" in exclude:
            raise ValueError("h is tracked, so it must stay in the feedback; drop it from exclude.")
        keep = [
            i
            for i, s in enumerate(lin.state_names)
            if s not in exclude and _field_of(s) not in exclude
        ]
        names = tuple(lin.state_names[i] for i in keep)
        kept_fields = {_field_of(s) for s in names}
        partial = [
            f
            for f in ("eta", "eta_dot")
            if f in kept_fields
            and any(_field_of(s) == f and s not in names for s in lin.state_names)
        ]
        if partial:
            raise ValueError(f"exclude drops only some entries of {partial}; exclude whole fields.")
        if Q is None:
            Q = bryson_weights(names)
        if R is None:
            R = bryson_weights(lin.input_names)
        if Qi is None:
            Qi = bryson_weights(tracked, BRYSON_INTEGRAL)
        u_hold = jnp.stack([tp.u.Phi, tp.u.delta_e], axis=-1)
        ctrl, design = _design_core(cls, lin, u_hold, Q, R, Qi, tuple(keep), integral)
        return (ctrl, design) if return_design else ctrl

    # ---------------------------------------------------------------------------- the interface
    @property
    def measures(self):
        fields = {_field_of(s) for s in self.state_names}
        if self.integral:
            fields |= {"h"} if "h" in self.tracked else set()
            fields |= {"alpha", "theta"} if "gamma" in self.tracked else set()
            fields |= {"V"} if "V" in self.tracked else set()
        return tuple(f for f in _FIELD_ORDER if f in fields)

    def _feedback_state(self, y: State):
        fields = []
        for f in _FIELD_ORDER:
            if any(_field_of(s) == f for s in self.state_names):
                fields.append(jnp.atleast_1d(getattr(y, f)))
        return jnp.concatenate(fields)

    def _tracked_outputs(self, y: State, r):
        get = dict(V=lambda o: o.V, gamma=lambda o: o.gamma, h=lambda o: o.h)
        return (
            jnp.stack([get[t](y) for t in self.tracked]),
            jnp.stack([jnp.asarray(get[t](r), dtype=float) for t in self.tracked]),
        )

    def init(self, tp, ref0):
        return jnp.zeros(len(self.tracked) if self.integral else 0)

    def state_scale(self, xc):
        return (
            jnp.array([BRYSON_INTEGRAL[t] for t in self.tracked]) if self.integral else jnp.ones(0)
        )

    def step(self, t, y: State, xc, r):
        dx = self._feedback_state(y) - self.x_trim
        u = self.u_trim - self.K @ dx
        if self.integral:
            u = u - self.K_i @ xc
            yt, rt = self._tracked_outputs(y, r)
            xc_dot = yt - rt
        else:
            xc_dot = jnp.zeros(0)
        vals = dict(Phi=self.u_hold[0], delta_e=self.u_hold[1], delta_c=None)
        for i, name in enumerate(self.input_names):
            vals[_input_base(name)] = u[i]
        return Inputs(**vals), xc_dot


@eqx.filter_jit
def _design_core(cls, lin, u_hold, Q, R, Qi, keep, integral):
    """Reduce the linearization to the states ``keep``, augment and solve (one compiled call)."""
    idx = np.asarray(keep)
    names = tuple(lin.state_names[i] for i in keep)
    tracked = tuple(lin.output_names)
    A = lin.A[..., idx[:, None], idx[None, :]]
    B = lin.B[..., idx, :]
    C = lin.C[..., :, idx]
    n, m, p = len(names), B.shape[-1], C.shape[-2]
    Qm = _as_weight(Q, n, "Q")
    Rm = _as_weight(R, m, "R")
    if integral:
        Qim, Cz = _as_weight(Qi, p, "Qi"), C
    else:
        Qim, Cz = jnp.zeros((0, 0)), jnp.zeros((0, n))
    sx = jnp.array([_magnitude(s, BRYSON_STATE) for s in names])
    su = jnp.array([_magnitude(s, BRYSON_INPUT) for s in lin.input_names])
    K, K_i, P = lqi_gains(A, B, Cz, Qm, Rm, Qim, x_scale=sx, u_scale=su)
    ctrl = cls(
        K=K,
        K_i=K_i,
        x_trim=lin.x0[..., idx],
        u_trim=lin.u0,
        u_hold=u_hold,
        state_names=names,
        input_names=tuple(lin.input_names),
        tracked=tracked,
        integral=integral,
    )
    pz = Cz.shape[0]
    Aa = jnp.block([[A, jnp.zeros((n, pz))], [Cz, jnp.zeros((pz, pz))]])
    Ba = jnp.concatenate([B, jnp.zeros((pz, m))], axis=0)
    A_cl = Aa - Ba @ jnp.concatenate([K, K_i], axis=1)
    return ctrl, LQIDesign(A=A, B=B, C=C, Q=Qm, R=Rm, Qi=Qim, P=P, A_cl=A_cl, state_names=names)
