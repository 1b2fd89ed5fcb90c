"""Continuous robust (RISE-type) exponential tracking of a reference model, Wilcox et al. 2010.

Outputs ``y = C x = (V, alpha, Q)``, inputs ``u = (delta_e, delta_c, Phi)`` (the canard is an
independent input). With the tracking error ``e = y - y_m`` of the reference model's output and the
filtered error ``r = e' + alpha e``, the law is (their eqs. 25, 26)::

    u   = -k_gamma (C B0)^-1 [ (k_s + I) e(t) - (k_s + I) e(0) + nu(t) ]
    nu' = k_u ||u|| sgn(r) + (k_s + I) alpha e + k_beta sgn(r)

``nu`` is the implicit learning term: the integral of the sgn terms, so ``u`` is continuous while
``nu'`` is not. ``k_s, k_u, k_beta, k_gamma`` are diagonal (stored as 3-vectors, ``k_gamma`` weights
the *inputs*), ``alpha`` is a scalar. ``B0`` is the input matrix of :func:`hsvjax.linearize` at the
design trim (inputs ``delta_e, delta_c, Phi`` acting directly on the airframe).

Reconstructed from the surrounding analysis (the extracted text of eq. 25 is unreadable in its
signs and brackets): the leading minus sign and the placement ``k_gamma (C B0)^-1``. Both follow
from their eq. 28, ``Omega = C B k_gamma (C B0)^-1``, and from eq. 27/36, where the closed loop
contains ``-Omega (k_s + I) r - Omega (k_u ||u|| + k_beta) sgn(r)`` with ``Omega`` diagonally
dominant and positive: differentiating the law gives exactly
``C B0 u' = -Omega [(k_s + I) r + (k_u ||u|| + k_beta) sgn(r)]`` on the design model (B = B0).

Implementation choices (not in the paper, written down here):

* ``u`` is the *deviation* from the design trim inputs (at t = 0 the law gives u = 0, so it cannot
  be the absolute deflection): the commands are ``u_trim + u``, and ``||u||`` is the Euclidean norm
  of the deviation (rad, rad, fuel ratio).
* ``e'`` is not measured: it comes from a first-order "dirty derivative" of ``e`` with time
  constant ``tau`` (``w' = (e - w)/tau``, ``e' ~ (e - w)/tau``), so the controller measures only
  ``V, alpha, Q``. It enters only through ``sgn(r)``.
* The reference model ``x_m' = A_m x_m + B_m delta`` is built from the linearization at the design
  trim with the altitude state removed (altitude only enters through the dynamic pressure, a weak
  path, and is left free, as the paper does): ``A_m = A - B K`` with ``K`` the LQR gain for
  Bryson weights (:data:`hsvjax.controllers.lqr.BRYSON_STATE`), and ``B_m = B N`` with ``N``
  normalizing the steady-state gain from the command ``delta = (V - V0, gamma - gamma0, 0)`` (from
  the scenario's reference ``r.V``, ``r.gamma``) to the steady (V, gamma, alpha). So y_m holds alpha
  at its trim value in steady state and the pitch-rate manoeuvres come from the flight-path
  commands. ``y_m = y_trim + C_m x_m``, ``y_m' = C_m x_m'``.

One class, :class:`RISE`, with its switching function as a strategy object, as diffrax takes its
solver: ``RISE(..., switching=Sign())`` (the paper's sgn, the default) or ``switching=Tanh(eps)``
(``tanh(r / eps)``, for gradient-based tuning; ``eps`` per channel in the units of r). Integrating the sgn law: ``nu'`` jumps
where a component of r changes sign, so an error-controlled step-size controller shrinks its step at
each crossing; see the notebook ``notebooks/thermoelastic_rise.ipynb`` for the step counts of a PID
controller with a minimum step and for the comparison with a fixed small step.

See docs/references.md (Wilcox et al. 2010).
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import _linalg
from .._dynamics import Inputs, State
from .._linearize import linearize
from .base import Controller
from .lqr import BRYSON_INPUT, BRYSON_STATE, bryson_weights, lqi_gains

#: State order of Wilcox et al. 2010's linear model (their eq. 9): V, alpha, Q, h, theta, then each
#: mode's deflection and rate.
WILCOX2010_STATES = (
    "V", "alpha", "Q", "h", "theta", "eta1", "eta_dot1", "eta2", "eta_dot2", "eta3", "eta_dot3"
)  # fmt: skip

#: Wilcox et al. 2010's printed nominal input matrix ``B0`` (their eq. 50), (11, 3): rows in
#: :data:`WILCOX2010_STATES`, columns delta_e, delta_c, Phi. Reconstructed from the extracted text,
#: which prints its transpose as one run of 33 numbers: the zero rows (h, theta and the modal
#: deflections) fix the row order, and the run "-31625:72" is read as the last entry of the
#: elevator column, -3162, followed by the first of the canard column, 5.72.
WILCOX2010_B0 = np.array(
    [
        [-32.69, 5.72, 42.84],
        [-0.017, -0.0111, -0.0016],
        [-9.07, 9.39, 0.0527],
        [0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0],
        [2367.0, 3189.0, 42.13],
        [0.0, 0.0, 0.0],
        [-1132.0, 2519.0, 92.12],
        [0.0, 0.0, 0.0],
        [-3162.0, 2067.0, -80.0],
    ]
)


def printed_b0(state_names) -> np.ndarray:
    """:data:`WILCOX2010_B0` with its rows in the order ``state_names`` (e.g. a linearization's
    ``state_names``: ``('h', 'V', 'alpha', 'theta', 'Q', 'eta1', ...)``); (n, 3)."""
    missing = [s for s in WILCOX2010_STATES if s not in state_names]
    if missing or len(state_names) != len(WILCOX2010_STATES):
        raise ValueError(
            f"printed_b0: the printed B0 has the states {WILCOX2010_STATES}; got {tuple(state_names)}."
        )
    return WILCOX2010_B0[[WILCOX2010_STATES.index(s) for s in state_names]]


#: Input order of the law (the paper's): elevator, canard, fuel equivalence ratio.
INPUTS = ("delta_e", "delta_c", "Phi")
#: Output order: velocity (ft/s), angle of attack (rad), pitch rate (rad/s).
OUTPUTS = ("V", "alpha", "Q")


class RISEGains(eqx.Module):
    """Gains of the law (module docstring): ``alpha`` (1/s, scalar) and the diagonals ``k_s``,
    ``k_u``, ``k_beta`` (over the outputs V, alpha, Q) and ``k_gamma`` (over the inputs delta_e,
    delta_c, Phi). Array fields: vmappable and differentiable. :meth:`wilcox2010` gives Wilcox et al. 2010
    eq. 48."""

    alpha: jax.Array
    k_s: jax.Array
    k_u: jax.Array
    k_beta: jax.Array
    k_gamma: jax.Array

    def __check_init__(self):
        if jnp.ndim(self.alpha) > jnp.ndim(self.k_s) - 1:
            raise ValueError(
                f"RISEGains.alpha is a scalar (per batch member); got shape {jnp.shape(self.alpha)}."
            )
        for name in ("k_s", "k_u", "k_beta", "k_gamma"):
            if jnp.shape(getattr(self, name))[-1:] != (3,):
                raise ValueError(
                    f"RISEGains.{name} needs 3 diagonal entries; got shape "
                    f"{jnp.shape(getattr(self, name))}."
                )

    @classmethod
    def wilcox2010(cls) -> RISEGains:
        """Wilcox et al. 2010 eq. 48: alpha = 10, k_s = (5, 1, 300), k_u = (0.01, 0.001, 0.01),
        k_beta = (0.1, 0.01, 0.1), k_gamma = (1, 0.5, 1)."""
        return cls(
            alpha=jnp.asarray(10.0),
            k_s=jnp.array([5.0, 1.0, 300.0]),
            k_u=jnp.array([0.01, 0.001, 0.01]),
            k_beta=jnp.array([0.1, 0.01, 0.1]),
            k_gamma=jnp.array([1.0, 0.5, 1.0]),
        )


class RISEState(eqx.Module):
    """Controller state: reference-model state ``xm`` (deviation from trim, the design model's
    states without h), learning term ``nu`` (3,), dirty-derivative filter ``w`` (3,) and the
    initial error ``e0`` (3,, constant)."""

    xm: jax.Array
    nu: jax.Array
    w: jax.Array
    e0: jax.Array


class RISEDesign(eqx.Module):
    """Design data: the linearization's ``A`` (11, 11) and ``B0`` (11, 3) (states in
    ``state_names``, inputs delta_e, delta_c, Phi), the reference model ``Am`` (n, n), ``Bm`` (n, 3),
    ``Cm`` (3, n) over the states ``model_states`` (h removed), the LQR gain ``K`` of the reference
    model and ``CB0`` = C B0 (3, 3)."""

    A: jax.Array
    B0: jax.Array
    Am: jax.Array
    Bm: jax.Array
    Cm: jax.Array
    K: jax.Array
    CB0: jax.Array
    state_names: tuple = eqx.field(static=True)
    model_states: tuple = eqx.field(static=True)

    @property
    def reference_poles(self):
        """Eigenvalues of ``Am`` (numpy)."""
        return np.linalg.eigvals(np.asarray(self.Am))


class AbstractSwitch(eqx.Module):
    """The switching function of :class:`RISE`, applied to each component of ``r``: :class:`Sign`
    or :class:`Tanh` (subclass it with ``__call__`` for another)."""

    @abc.abstractmethod
    def __call__(self, r):
        """The switching function of ``r`` (3,)."""


class Sign(AbstractSwitch):
    """``sgn(r)``: Wilcox et al. 2010's law as printed (its vector field jumps where a component of
    r changes sign; no useful derivative for tuning)."""

    def __call__(self, r):
        return jnp.sign(r)


class Tanh(AbstractSwitch):
    """``tanh(r / eps)``: a smooth vector field for gradient-based tuning. ``eps`` (3,) is in the
    units of r (ft/s^2, rad/s, rad/s^2); as eps -> 0 it approaches :class:`Sign`."""

    eps: jax.Array

    def __init__(self, eps):
        self.eps = jnp.broadcast_to(jnp.asarray(eps, dtype=float), (3,))

    def __check_init__(self):
        try:
            e = np.asarray(self.eps)
        except (
            jax.errors.TracerArrayConversionError,
            jax.errors.ConcretizationTypeError,
            TypeError,
        ):
            e = None  # traced (inside jit/vmap): checked where it was built
        if e is not None and np.any(e <= 0):
            raise ValueError(f"Tanh: eps must be positive (units of r); got {e}.")

    def __call__(self, r):
        return jnp.tanh(r / self.eps)


class RISE(Controller):
    """The law of Wilcox et al. 2010 (module docstring). Build with :meth:`design`. Array fields:
    ``gains`` (:class:`RISEGains`), the reference model ``Am``, ``Bm``, ``Cm``, ``CB0_inv`` =
    (C B0)^-1, ``y_trim`` (V, alpha, Q), ``u_trim`` (delta_e, delta_c, Phi), ``command_trim`` (V0,
    gamma0) and ``tau`` (s, the time constant of the dirty derivative of e); ``switching`` the
    switching function (:class:`Sign`, the default, or :class:`Tanh`)."""

    gains: RISEGains
    Am: jax.Array
    Bm: jax.Array
    Cm: jax.Array
    CB0_inv: jax.Array
    y_trim: jax.Array
    u_trim: jax.Array
    command_trim: jax.Array
    tau: jax.Array
    switching: AbstractSwitch = Sign()

    def __check_init__(self):
        _check(self)
        if not isinstance(self.switching, AbstractSwitch):
            raise TypeError(
                f"RISE: switching must be hsvjax.controllers.Sign() or Tanh(eps), got "
                f"{self.switching!r}."
            )

    def switch(self, r):
        """The switching function applied to each component of r."""
        return self.switching(r)

    @classmethod
    def design(
        cls,
        veh,
        tp,
        *,
        gains: RISEGains | None = None,
        tau: float = 0.01,
        switching: AbstractSwitch | None = None,
        Q=None,
        R=None,
        B0=None,
        return_design: bool = False,
    ):
        """The controller for ``veh`` at the trim point ``tp`` (see :func:`design`; ``B0=
        "wilcox2010"`` puts the paper's printed input matrix in the law); ``gains`` default
        :meth:`RISEGains.wilcox2010` (Wilcox et al. 2010 eq. 48); ``switching`` default
        :class:`Sign`."""
        arrays, d = design(veh, tp, Q=Q, R=R, B0=B0)
        ctrl = cls(
            gains=RISEGains.wilcox2010() if gains is None else gains,
            tau=jnp.asarray(tau, dtype=float),
            switching=Sign() if switching is None else switching,
            **arrays,
        )
        return (ctrl, d) if return_design else ctrl

    def smooth(self, eps) -> RISE:
        """This controller with ``Tanh(eps)`` in place of its switching function (same gains and
        design): the variant for gradient-based tuning."""
        return eqx.tree_at(lambda c: c.switching, self, Tanh(eps))

    # ------------------------------------------------------------------ pieces of the law
    def command(self, r):
        """Reference-model input ``delta = (V - V0, gamma - gamma0, 0)`` from the reference."""
        return jnp.stack(
            [
                jnp.asarray(r.V, dtype=float) - self.command_trim[0],
                jnp.asarray(r.gamma, dtype=float) - self.command_trim[1],
                jnp.zeros(()),
            ]
        )

    def errors(self, y: State, xc: RISEState):
        """``(e, r_hat)``: the tracking error and the filtered error with the dirty derivative."""
        yv = jnp.stack([y.V, y.alpha, y.Q])
        e = yv - (self.y_trim + self.Cm @ xc.xm)
        r_hat = (e - xc.w) / self.tau + self.gains.alpha * e
        return e, r_hat

    def control(self, e, xc: RISEState):
        """Input deviation ``u = -k_gamma (C B0)^-1 [(k_s + 1)(e - e0) + nu]`` (eq. 25)."""
        g = self.gains
        return -g.k_gamma * (self.CB0_inv @ ((g.k_s + 1.0) * (e - xc.e0) + xc.nu))

    def nu_dot(self, e, r_hat, u):
        """``k_u ||u|| S(r) + (k_s + 1) alpha e + k_beta S(r)`` (eq. 26, S the switching function)."""
        g = self.gains
        s = self.switch(r_hat)
        return g.k_u * jnp.sqrt(jnp.sum(u**2)) * s + (g.k_s + 1.0) * g.alpha * e + g.k_beta * s

    # ------------------------------------------------------------------ the interface
    @property
    def measures(self):
        return OUTPUTS

    def init(self, tp, ref0):
        n = jnp.shape(self.Am)[-1]
        y0 = jnp.stack([tp.x.V, tp.x.alpha, tp.x.Q])
        e0 = y0 - self.y_trim
        return RISEState(xm=jnp.zeros(n), nu=jnp.zeros(3), w=e0, e0=e0)

    def state_scale(self, xc):
        sy = jnp.array([BRYSON_STATE["V"], BRYSON_STATE["alpha"], BRYSON_STATE["Q"]])
        xm_scale = jnp.ones_like(xc.xm)
        return RISEState(xm=xm_scale, nu=sy * (self.gains.k_s + 1.0), w=sy, e0=sy)

    def step(self, t, y: State, xc: RISEState, r):
        e, r_hat = self.errors(y, xc)
        u = self.control(e, xc)
        dxc = RISEState(
            xm=self.Am @ xc.xm + self.Bm @ self.command(r),
            nu=self.nu_dot(e, r_hat, u),
            w=(e - xc.w) / self.tau,
            e0=jnp.zeros_like(xc.e0),
        )
        cmd = self.u_trim + u
        return Inputs(Phi=cmd[2], delta_e=cmd[0], delta_c=cmd[1]), dxc


def design(veh, tp, *, Q=None, R=None, B0=None):
    """Linearize ``veh`` at the trim point ``tp`` (inputs delta_e, delta_c, Phi acting directly,
    outputs V, alpha, Q) and build the reference model (module docstring).

    Arguments:
        veh: the design vehicle; tp: its trim with an independent canard
            (``hj.trim(veh, condition, delta_c=0.0)``).
        Q: LQR state weights of the reference model over the states without h (vector or matrix);
            default Bryson (:data:`hsvjax.controllers.lqr.BRYSON_STATE`).
        R: LQR input weights over (delta_e, delta_c, Phi); default Bryson.
        B0: the nominal input matrix of the control law's ``(C B0)^-1``: None (default) the
            linearization's; ``"wilcox2010"`` the paper's printed one (:data:`WILCOX2010_B0`); or
            an (11, 3) array in the linearization's state order. The reference model always uses
            the linearization's.

    Returns ``(arrays, RISEDesign)``: the controller's array fields as a dict and the design data.
    Raises ``ValueError`` when the trim has no independent canard.
    """
    if tp.u.delta_c is None:
        raise ValueError(
            "RISE needs the canard as an independent input: trim with "
            "hj.trim(veh, condition, delta_c=0.0)."
        )
    arrays, d = _design(veh, tp, Q, R)
    if B0 is None:
        return arrays, d
    if isinstance(B0, str):
        if B0 != "wilcox2010":
            raise ValueError(f"RISE design: B0 must be None, 'wilcox2010' or an array; got {B0!r}.")
        B0 = printed_b0(d.state_names)
    B0 = jnp.asarray(B0, dtype=float)
    if B0.shape != d.B0.shape:
        raise ValueError(
            f"RISE design: B0 must be {d.B0.shape} (states {d.state_names} x inputs {INPUTS}); "
            f"got {B0.shape}."
        )
    CB0 = B0[np.array([d.state_names.index(s) for s in OUTPUTS])]  # C selects V, alpha, Q
    arrays = dict(arrays, CB0_inv=_linalg.inv(CB0))
    return arrays, eqx.tree_at(lambda x: (x.B0, x.CB0), d, (B0, CB0))


@eqx.filter_jit
def _design(veh, tp, Q, R):
    lin = linearize(veh, tp, inputs=INPUTS, outputs=OUTPUTS)
    names = lin.state_names
    keep = [i for i, s in enumerate(names) if s != "h"]
    idx = np.asarray(keep)
    model_states = tuple(names[i] for i in keep)
    A = lin.A[idx[:, None], idx[None, :]]
    B = lin.B[idx, :]
    Cm = lin.C[:, idx]
    n = len(keep)
    Qm = bryson_weights(model_states) if Q is None else jnp.asarray(Q, dtype=float)
    Rm = bryson_weights(INPUTS) if R is None else jnp.asarray(R, dtype=float)
    Qm = jnp.diag(Qm) if Qm.ndim == 1 else Qm
    Rm = jnp.diag(Rm) if Rm.ndim == 1 else Rm
    sx = jnp.array([BRYSON_STATE[s.rstrip("0123456789")] for s in model_states])
    su = jnp.array([BRYSON_INPUT[s] for s in INPUTS])
    K, _, _ = lqi_gains(A, B, jnp.zeros((0, n)), Qm, Rm, jnp.zeros((0, 0)), x_scale=sx, u_scale=su)
    Am = A - B @ K
    # Steady outputs (V, gamma, alpha) of the reference model: unity gain from the command.
    iV, ia, ith = model_states.index("V"), model_states.index("alpha"), model_states.index("theta")
    Cs = (
        jnp.zeros((3, n))
        .at[0, iV]
        .set(1.0)
        .at[1, ith]
        .set(1.0)
        .at[1, ia]
        .set(-1.0)
        .at[2, ia]
        .set(1.0)
    )
    G = Cs @ _linalg.solve(-Am, B)
    Bm = B @ _linalg.inv(G)
    CB0 = lin.C @ lin.B
    arrays = dict(
        Am=Am,
        Bm=Bm,
        Cm=Cm,
        CB0_inv=_linalg.inv(CB0),
        y_trim=jnp.stack([tp.x.V, tp.x.alpha, tp.x.Q]),
        u_trim=lin.u0,
        command_trim=jnp.stack([tp.x.V, tp.x.gamma]),
    )
    return arrays, RISEDesign(
        A=lin.A,
        B0=lin.B,
        Am=Am,
        Bm=Bm,
        Cm=Cm,
        K=K,
        CB0=CB0,
        state_names=names,
        model_states=model_states,
    )


def _check(ctrl):
    n = jnp.shape(ctrl.Am)[-1]
    shapes = dict(
        Am=(n, n), Bm=(n, 3), Cm=(3, n), CB0_inv=(3, 3), y_trim=(3,), u_trim=(3,), command_trim=(2,)
    )
    for name, shape in shapes.items():
        got = jnp.shape(getattr(ctrl, name))
        if got[len(got) - len(shape) :] != shape:
            raise ValueError(
                f"{type(ctrl).__name__}.{name} has shape {got}; expected (..., {shape}). "
                "Build the controller with .design(veh, tp)."
            )


class _SmoothRISE:
    """Deprecated: ``RISE(..., switching=Tanh(eps))``; kept for one release."""

    @staticmethod
    def design(veh, tp, *, eps, **kwargs):
        return RISE.design(veh, tp, switching=Tanh(eps), **kwargs)

    @staticmethod
    def from_rise(ctrl: RISE, eps) -> RISE:
        return ctrl.smooth(eps)


def __getattr__(name):
    # deprecated spellings, kept for one release
    if name == "SmoothRISE":
        import warnings

        warnings.warn(
            "hsvjax.controllers.SmoothRISE is deprecated: use RISE.design(..., "
            "switching=hsvjax.controllers.Tanh(eps)) or rise.smooth(eps).",
            DeprecationWarning,
            stacklevel=2,
        )
        return _SmoothRISE
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
