"""Exact Jacobian linearization at a trim point by forward-mode automatic differentiation."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from ._dynamics import AbstractSaturation, Inputs, NoClip, dynamics, state_names, typical_scale
from ._dynamics import outputs as outputs_fn
from ._trim import TrimPoint
from ._vehicle import Vehicle

# Input names: the airframe inputs act directly; a "_c" suffix routes the channel through its
# actuator (second-order for Phi, first-order lag for the surfaces), adding the actuator states.
INPUT_NAMES = ("Phi", "delta_e", "delta_c", "Phi_c", "delta_e_c", "delta_c_c")
_CHANNEL = dict(
    Phi="Phi",
    delta_e="delta_e",
    delta_c="delta_c",
    Phi_c="Phi",
    delta_e_c="delta_e",
    delta_c_c="delta_c",
)


class Linearization(eqx.Module):
    """A linear model ``dx = A x + B u, y = C x + D u`` about a trim point, with named states,
    inputs and outputs (units as the plant: ft, ft/s, rad, rad/s). ``x0``/``u0`` hold the trim.

    ``state_scales``, ``input_scales``, ``output_scales``: typical magnitudes of each state, input
    and output, used to balance the model (e.g. by :func:`hsvjax.poles_zeros`); ``None`` (the
    default) takes them from the library's table by name (``hsvjax.typical_scale``). Give your
    own for models with names the table does not know."""

    A: jax.Array
    B: jax.Array
    C: jax.Array
    D: jax.Array
    state_names: tuple = eqx.field(static=True)
    input_names: tuple = eqx.field(static=True)
    output_names: tuple = eqx.field(static=True)
    x0: jax.Array
    u0: jax.Array
    state_scales: jax.Array | None = None
    input_scales: jax.Array | None = None
    output_scales: jax.Array | None = None

    @classmethod
    def from_control(cls, sys, *, state_names=None) -> Linearization:
        """A Linearization of a python-control system (``StateSpace``, or anything ``control.ss``
        converts), with its state, input and output labels (``state_names`` to rename the states)
        and a zero trim. The inverse of :meth:`to_control`."""
        try:
            import control
        except ImportError as err:  # pragma: no cover - depends on the environment
            raise ImportError("from_control() needs python-control: pip install control") from err
        sys = control.ss(sys)
        names = tuple(sys.state_labels) if state_names is None else tuple(state_names)
        if len(names) != sys.nstates:
            raise ValueError(
                f"from_control: {len(names)} state names for a system of {sys.nstates} states."
            )
        return cls(
            A=jnp.asarray(sys.A, dtype=float),
            B=jnp.asarray(sys.B, dtype=float),
            C=jnp.asarray(sys.C, dtype=float),
            D=jnp.asarray(sys.D, dtype=float),
            state_names=names,
            input_names=tuple(sys.input_labels),
            output_names=tuple(sys.output_labels),
            x0=jnp.zeros(sys.nstates),
            u0=jnp.zeros(sys.ninputs),
        )

    def to_control(self):
        """A ``control.StateSpace`` with the same names (needs python-control). For a batch
        (``A`` of shape ``(..., n, n)``, e.g. from ``jax.vmap(hj.linearize)``) a list of them,
        nested as the batch dimensions are."""
        try:
            import control
        except ImportError as err:  # pragma: no cover - depends on the environment
            raise ImportError("to_control() needs python-control: pip install control") from err
        import numpy as np

        A, B, C, D = (np.asarray(m) for m in (self.A, self.B, self.C, self.D))

        def one(idx):
            return control.ss(
                A[idx],
                B[idx],
                C[idx],
                D[idx],
                states=list(self.state_names),
                inputs=list(self.input_names),
                outputs=list(self.output_names),
            )

        def nest(prefix, shape):
            if not shape:
                return one(prefix)
            return [nest(prefix + (i,), shape[1:]) for i in range(shape[0])]

        return nest((), A.shape[:-2])

    def save(self, path, *, extra: dict | None = None) -> None:
        """Write ``A``, ``B``, ``C``, ``D``, the trim ``x0``/``u0`` and the state, input and output
        names to a MATLAB ``.mat`` file (``scipy.io.savemat``; the names as cell arrays of texts)
        or a numpy ``.npz``, by the file's suffix. :meth:`load` reads either back. A batch is
        written with its leading dimensions. ``extra``: more arrays to store beside them (e.g. the
        poles and zeros), by name; :meth:`load` ignores them."""
        import pathlib

        import numpy as np

        path = pathlib.Path(path)
        data = dict(
            A=np.asarray(self.A),
            B=np.asarray(self.B),
            C=np.asarray(self.C),
            D=np.asarray(self.D),
            x0=np.asarray(self.x0),
            u0=np.asarray(self.u0),
        )
        clash = set(extra or {}) & (set(data) | {"state_names", "input_names", "output_names"})
        if clash:
            raise ValueError(f"Linearization.save: extra may not replace {sorted(clash)}.")
        data.update({k: np.asarray(v) for k, v in (extra or {}).items()})
        names = dict(
            state_names=list(self.state_names),
            input_names=list(self.input_names),
            output_names=list(self.output_names),
        )
        suffix = path.suffix.lower()
        if suffix == ".mat":
            import scipy.io

            cells = {k: np.array(v, dtype=object) for k, v in names.items()}
            scipy.io.savemat(path, {**data, **cells}, do_compression=True)
        elif suffix == ".npz":
            np.savez(path, **data, **{k: np.array(v) for k, v in names.items()})
        else:
            raise ValueError(
                f"Linearization.save: {path} must end in .mat (MATLAB) or .npz (numpy)."
            )

    @classmethod
    def load(cls, path) -> Linearization:
        """Read a file written by :meth:`save` (``.mat`` or ``.npz``)."""
        import pathlib

        import numpy as np

        path = pathlib.Path(path)
        suffix = path.suffix.lower()
        if suffix == ".mat":
            import scipy.io

            raw = scipy.io.loadmat(path)
            names = {
                k: tuple(str(np.ravel(x)[0]) if np.size(x) else "" for x in np.ravel(raw[k]))
                for k in ("state_names", "input_names", "output_names")
            }
        elif suffix == ".npz":
            with np.load(path) as f:
                raw = {k: f[k] for k in f.files}
            names = {
                k: tuple(str(x) for x in raw[k])
                for k in ("state_names", "input_names", "output_names")
            }
        else:
            raise ValueError(
                f"Linearization.load: {path} must end in .mat (MATLAB) or .npz (numpy)."
            )
        missing = [k for k in ("A", "B", "C", "D", "x0", "u0", "state_names") if k not in raw]
        if missing:
            raise ValueError(
                f"Linearization.load: {path} lacks {missing}; write it with Linearization.save."
            )

        def arr(k, ndim):
            a = np.asarray(raw[k], dtype=float)
            if suffix == ".mat" and ndim == 1:  # savemat stores vectors as 1 x n rows
                a = a.reshape(a.shape[:-2] + (-1,)) if a.ndim >= 2 else a
            return jnp.asarray(a)

        return cls(
            A=arr("A", 2),
            B=arr("B", 2),
            C=arr("C", 2),
            D=arr("D", 2),
            state_names=names["state_names"],
            input_names=names["input_names"],
            output_names=names["output_names"],
            x0=arr("x0", 1),
            u0=arr("u0", 1),
        )

    def scales(self):
        """``(state, input, output)`` typical magnitudes: the fields where given, else the
        library's table (:func:`hsvjax.typical_scale`) by name."""

        def pick(given, names):
            if given is not None:
                return jnp.asarray(given)
            return jnp.array([typical_scale(_CHANNEL.get(n, n)) for n in names])

        return (
            pick(self.state_scales, self.state_names),
            pick(self.input_scales, self.input_names),
            pick(self.output_scales, self.output_names),
        )


def _parse_inputs(inputs):
    bad = [n for n in inputs if n not in INPUT_NAMES]
    if bad or not inputs:
        raise ValueError(
            f"Unknown linearization input(s) {bad or inputs}; choose from {INPUT_NAMES}. "
            "A '_c' suffix takes the channel through its actuator."
        )
    base = [_CHANNEL[n] for n in inputs]
    if len(set(base)) != len(base):
        raise ValueError(f"Inputs {inputs} name the same channel twice.")
    cfg = dict(
        phi_actuator="Phi_c" in inputs,
        surface_actuators="delta_e_c" in inputs,
        canard_actuator="delta_c_c" in inputs,
    )
    if "delta_c" in inputs and cfg["surface_actuators"]:
        raise ValueError(
            "Use delta_c_c together with delta_e_c (both surfaces through their lags), "
            "or delta_c with delta_e."
        )
    if "delta_c_c" in inputs and not cfg["surface_actuators"] and "delta_e" in inputs:
        raise ValueError(
            "Use delta_e_c together with delta_c_c (both surfaces through their lags)."
        )
    return base, cfg


@eqx.filter_jit
def linearize(
    veh: Vehicle,
    tp: TrimPoint,
    *,
    inputs=("Phi", "delta_e"),
    outputs=("V", "gamma"),
    saturation: AbstractSaturation | str = NoClip(),
) -> Linearization:
    """Jacobian linearization of the plant about the trim point ``tp``.

    Arguments:
        veh: the vehicle (the one trimmed, or a perturbed one to linearize off-design).
        tp: a :class:`TrimPoint` from :func:`trim`.
        inputs: input channels: ``Phi``, ``delta_e``, ``delta_c`` act directly on the airframe;
            ``Phi_c``, ``delta_e_c``, ``delta_c_c`` are commands through the actuators (their
            states are then part of the model). Channels not listed are held at trim. With a
            non-zero ``veh.k_ec`` the elevator drives the ganged canard too.
        outputs: any of V, gamma, h, alpha, theta, Q, Mach, qbar, eta<i>, eta_dot<i>.
        saturation: passed to :func:`dynamics` for the actuator commands (default
            ``hj.NoClip()``: the linear model of the unsaturated plant).

    Returns a :class:`Linearization` (A, B, C, D by forward-mode autodiff; vmappable).
    """
    base, cfg = _parse_inputs(tuple(inputs))
    x0 = tp.state(**cfg)
    u_trim = tp.u
    if "delta_c" in base and u_trim.delta_c is None:
        u_trim = Inputs(u_trim.Phi, u_trim.delta_e, jnp.zeros_like(u_trim.delta_e))
    if cfg["canard_actuator"] and u_trim.delta_c is None:
        u_trim = Inputs(u_trim.Phi, u_trim.delta_e, jnp.zeros_like(u_trim.delta_e))
    x0_flat, unravel = ravel_pytree(x0)
    u0 = jnp.stack([getattr(u_trim, b) for b in base])

    def make_u(du):
        vals = {k: getattr(u_trim, k) for k in ("Phi", "delta_e", "delta_c")}
        for i, b in enumerate(base):
            vals[b] = vals[b] + du[i]
        return Inputs(**vals)

    def f(xf, du):
        dx = dynamics(0.0, unravel(xf), make_u(du), veh, saturation=saturation)
        return ravel_pytree(dx)[0]

    def g(xf, du):
        return outputs_fn(veh, unravel(xf), make_u(du), tuple(outputs))

    du0 = jnp.zeros(len(base))
    A, B = jax.jacfwd(f, argnums=(0, 1))(x0_flat, du0)
    C, D = jax.jacfwd(g, argnums=(0, 1))(x0_flat, du0)
    return Linearization(
        A=A,
        B=B,
        C=C,
        D=D,
        state_names=state_names(x0),
        input_names=tuple(inputs),
        output_names=tuple(outputs),
        x0=x0_flat,
        u0=u0,
    )


class FlightPathResponse(eqx.Module):
    """How fast a vehicle turns its flight path at a trim point (see :func:`flight_path_response`).

    ``dgamma_dot_dalpha``: ∂γ̇/∂α at the trim (1/s; the flight-path rate per radian of extra angle of
    attack, everything else frozen). ``time_constant``: the flight-path time constant 1/(K2 ∂γ̇/∂α)
    (s) of a law that sets α = α* − K2 (γ − γ_r) and holds it (``inf`` without ``K2``)."""

    dgamma_dot_dalpha: jax.Array
    time_constant: jax.Array


def flight_path_response(veh: Vehicle, tp, K2=None) -> FlightPathResponse:
    """∂γ̇/∂α of ``veh`` at the trim point ``tp`` (from the exact linearization) and the flight-path
    time constant that a gain ``K2`` (1/1, rad of α per rad of γ error) gives it. With the
    hierarchical laws (:class:`hsvjax.controllers.Hierarchical`) the angle of attack follows α_r quickly, so after the
    fast transient γ approaches its reference like a first-order lag with this time constant."""
    lin = linearize(veh, tp, inputs=("Phi", "delta_e"), outputs=("gamma",))
    i = lin.state_names.index("alpha")
    zg = (lin.C @ lin.A)[0, i]  # d(gamma_dot)/d(alpha)
    tau = jnp.inf if K2 is None else 1.0 / (jnp.asarray(K2) * zg)
    return FlightPathResponse(dgamma_dot_dalpha=zg, time_constant=jnp.asarray(tau))
