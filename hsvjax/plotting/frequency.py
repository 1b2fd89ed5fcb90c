"""Frequency-domain plots in the ``ax=`` style: Bode, Nyquist, Nichols, sigma, margins, root locus.

Every function draws on the Axes it is given (``ax=``, or ``axes=`` for the two panels of a Bode
plot) or makes a new figure with ``matplotlib.pyplot`` when ``None``; nothing selects a backend
or changes ``rcParams``. Systems are :class:`hsvjax.Linearization` s (one or a batch: a batch is
drawn as faint curves); ``io=(output, input)`` picks the channel of a MIMO model. Frequencies in
rad/s, magnitudes in dB, phases in degrees.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._frequency import _as_linear, frequency_response, singular_values
from .._linearize import Linearization
from .._margins import stability_margins

__all__ = [
    "annotate_margins",
    "bode_plot",
    "nichols_plot",
    "nyquist_plot",
    "root_locus",
    "sigma_plot",
]


def _new_axes(n=1, figsize=(6.0, 4.5), sharex=False):
    import matplotlib.pyplot as plt

    _, axes = plt.subplots(n, 1, figsize=figsize, sharex=sharex, squeeze=False)
    return list(axes[:, 0])


def _channel(sys, omega, io):
    H = np.asarray(frequency_response(sys, omega).response)
    i, j = io
    if not (0 <= i < H.shape[-2] and 0 <= j < H.shape[-1]):
        raise ValueError(
            f"io={io} is outside the model's {H.shape[-2]} outputs x {H.shape[-1]} inputs."
        )
    h = H[..., i, j]
    return h.reshape((-1, h.shape[-1]))  # (members, n_w)


def _style(n, alpha):
    return (0.25 if n > 1 else 1.0) if alpha is None else alpha


def _phase_deg(h):
    """Unwrapped phase in degrees, shifted by a multiple of 360 so that it starts in (-270, 90]
    (a loop that starts on the negative real axis starts at -180, next to the -180 line the
    margins are read from)."""
    ph = np.degrees(np.unwrap(np.angle(h)))
    return ph - 360.0 * np.ceil((ph[0] - 90.0) / 360.0)


def bode_plot(
    sys,
    omega,
    *,
    axes=None,
    io=(0, 0),
    label=None,
    color=None,
    alpha=None,
    margins: bool = False,
    title=None,
):
    """Bode plot (magnitude in dB and phase in degrees against log frequency) of channel ``io``.

    Arguments:
        sys: a Linearization (one or a batch).
        omega: frequencies (rad/s).
        axes: two Axes ``(magnitude, phase)``; a new figure when ``None``.
        margins: mark the gain and phase margins (:func:`annotate_margins`; one SISO loop only).
        label, color, alpha, title: line label, colour, opacity, figure title.

    Returns the two Axes.
    """
    h = _channel(sys, omega, io)
    if axes is None:
        axes = _new_axes(2, figsize=(6.5, 5.5), sharex=True)
    ax_m, ax_p = axes
    a = _style(h.shape[0], alpha)
    w = np.asarray(omega)
    for k, hk in enumerate(h):
        (ln,) = ax_m.semilogx(
            w, 20 * np.log10(np.abs(hk)), color=color, alpha=a, label=label if k == 0 else None
        )
        color = ln.get_color()
        ax_p.semilogx(w, _phase_deg(hk), color=color, alpha=a)
    ax_m.axhline(0.0, color="0.6", linewidth=0.7)
    ax_m.set_ylabel("magnitude (dB)")
    ax_p.set_ylabel("phase (deg)")
    ax_p.set_xlabel("ω (rad/s)")
    for ax in (ax_m, ax_p):
        ax.grid(True, which="both", linewidth=0.3)
    if margins:
        annotate_margins((ax_m, ax_p), sys, omega, io=io)
    if label is not None:
        ax_m.legend(fontsize="small")
    if title is not None:
        ax_m.set_title(title)
    return ax_m, ax_p


def annotate_margins(axes, sys, omega, *, io=(0, 0), color="C3"):
    """Mark the gain margin (at the phase crossover) and the phase margin (at the gain
    crossover) of a SISO loop on Bode axes ``(magnitude, phase)``, with a text box of the
    gain, phase and delay margins. A MIMO loop is taken at ``io`` with the other loops open
    (use :func:`hsvjax.loop_at_a_time` first for loop-at-a-time margins). Returns the
    :class:`hsvjax.Margins`."""
    A, B, C, D = _as_linear(sys, "annotate_margins")
    if A.ndim != 2:
        raise ValueError("annotate_margins: one model, not a batch.")
    i, j = io
    siso = Linearization(
        A=A,
        B=B[:, [j]],
        C=C[[i], :],
        D=D[[i], :][:, [j]],
        state_names=tuple(sys.state_names),
        input_names=("u",),
        output_names=("y",),
        x0=sys.x0,
        u0=jnp.zeros(1),
        state_scales=getattr(sys, "state_scales", None),
    )
    m = stability_margins(siso, omega)
    ax_m, ax_p = axes
    gm_db, pm = float(m.gain_margin_db), float(m.phase_margin)
    if np.isfinite(float(m.w_pc)):
        w = float(m.w_pc)
        ax_m.vlines(w, -gm_db, 0.0, color=color, linewidth=1.5)
        ax_p.axvline(w, color=color, linestyle=":", linewidth=0.8)
    if np.isfinite(float(m.w_gc)):
        w = float(m.w_gc)
        ph = _phase_deg(_channel(siso, np.asarray(omega), (0, 0))[0])
        ref = -180.0 + 360.0 * np.round((np.interp(w, np.asarray(omega), ph) - pm + 180.0) / 360.0)
        ax_p.vlines(w, ref, ref + pm, color=color, linewidth=1.5)
        ax_p.axhline(ref, color="0.6", linewidth=0.7)
        ax_m.axvline(w, color=color, linestyle=":", linewidth=0.8)
    text = (
        f"GM {gm_db:.2f} dB at {float(m.w_pc):.3g} rad/s\nPM {pm:.1f}° at "
        f"{float(m.w_gc):.3g} rad/s\ndelay margin {float(m.delay_margin):.3g} s"
    )
    ax_m.text(
        0.02,
        0.04,
        text,
        transform=ax_m.transAxes,
        fontsize="x-small",
        color=color,
        bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "0.8"},
    )
    return m


def nyquist_plot(
    sys,
    omega,
    *,
    ax=None,
    io=(0, 0),
    label=None,
    color=None,
    alpha=None,
    mirror: bool = True,
    unit_circle: bool = True,
    zoom=None,
    title=None,
):
    """Nyquist plot of channel ``io`` (the mirror image for negative frequencies dashed), with
    the critical point -1 and the unit circle. ``zoom``: ``(xmin, xmax, ymin, ymax)``.
    Returns the Axes."""
    h = _channel(sys, omega, io)
    if ax is None:
        ax = _new_axes(1, figsize=(5.5, 5.0))[0]
    a = _style(h.shape[0], alpha)
    for k, hk in enumerate(h):
        (ln,) = ax.plot(hk.real, hk.imag, color=color, alpha=a, label=label if k == 0 else None)
        color = ln.get_color()
        if mirror:
            ax.plot(hk.real, -hk.imag, color=color, alpha=a, linestyle="--", linewidth=0.8)
    ax.plot([-1.0], [0.0], marker="+", color="C3", markersize=12, markeredgewidth=2)
    if unit_circle:
        t = np.linspace(0, 2 * np.pi, 361)
        ax.plot(np.cos(t), np.sin(t), color="0.7", linewidth=0.6)
    ax.axhline(0.0, color="0.8", linewidth=0.6)
    ax.axvline(0.0, color="0.8", linewidth=0.6)
    ax.set_xlabel("Re L(jω)")
    ax.set_ylabel("Im L(jω)")
    if zoom is not None:
        ax.set_xlim(zoom[0], zoom[1])
        ax.set_ylim(zoom[2], zoom[3])
    if label is not None:
        ax.legend(fontsize="small")
    if title is not None:
        ax.set_title(title)
    return ax


def nichols_plot(sys, omega, *, ax=None, io=(0, 0), label=None, color=None, alpha=None, title=None):
    """Nichols chart of channel ``io``: open-loop gain (dB) against phase (deg, unwrapped), with
    the critical point (-180°, 0 dB). Returns the Axes."""
    h = _channel(sys, omega, io)
    if ax is None:
        ax = _new_axes(1)[0]
    a = _style(h.shape[0], alpha)
    for k, hk in enumerate(h):
        ph = _phase_deg(hk)
        (ln,) = ax.plot(
            ph, 20 * np.log10(np.abs(hk)), color=color, alpha=a, label=label if k == 0 else None
        )
        color = ln.get_color()
    ax.plot([-180.0], [0.0], marker="+", color="C3", markersize=12, markeredgewidth=2)
    ax.set_xlabel("phase (deg)")
    ax.set_ylabel("gain (dB)")
    ax.grid(True, linewidth=0.3)
    if label is not None:
        ax.legend(fontsize="small")
    if title is not None:
        ax.set_title(title)
    return ax


def sigma_plot(sys, omega, *, ax=None, label=None, color=None, alpha=None, title=None):
    """Singular values of ``H(jω)`` in dB against log frequency (all of them; the largest solid,
    the others thinner). Returns the Axes."""
    sv = np.asarray(singular_values(sys, omega))
    sv = sv.reshape((-1,) + sv.shape[-2:])
    if ax is None:
        ax = _new_axes(1)[0]
    a = _style(sv.shape[0], alpha)
    w = np.asarray(omega)
    for k, s in enumerate(sv):
        for r in range(s.shape[-1]):
            (ln,) = ax.semilogx(
                w,
                20 * np.log10(s[:, r]),
                color=color,
                alpha=a,
                linewidth=1.4 if r == 0 else 0.8,
                label=label if (k == 0 and r == 0) else None,
            )
            color = ln.get_color()
    ax.set_xlabel("ω (rad/s)")
    ax.set_ylabel("singular values (dB)")
    ax.grid(True, which="both", linewidth=0.3)
    if label is not None:
        ax.legend(fontsize="small")
    if title is not None:
        ax.set_title(title)
    return ax


def _closed_poles(loop, gains):
    """Closed-loop poles of the SISO loop ``k L`` (negative feedback) over a gain grid."""
    A, B, C, D = (jnp.asarray(x) for x in (loop.A, loop.B, loop.C, loop.D))
    if B.shape[-1] != 1 or C.shape[-2] != 1 or A.ndim != 2:
        raise ValueError(
            "root_locus: one SISO loop (1 x 1, unbatched); use "
            "hsvjax.loop_at_a_time for a channel of a MIMO loop."
        )

    def one(k):
        return jnp.linalg.eigvals(A - k * B @ C / (1.0 + k * D[0, 0]))

    return jax.jit(jax.vmap(one))(jnp.asarray(gains, dtype=float))


def root_locus(loop, gains, *, ax=None, cmap="viridis", zoom=None, title=None, colorbar=True):
    """Root locus over a scalar gain: the closed-loop poles of ``k L`` for every ``k`` in
    ``gains`` (one vmapped eigenvalue call), coloured by ``log10 k``, with the open-loop poles
    (×). ``loop`` is a SISO :class:`hsvjax.Linearization` (negative-feedback convention; ``k = 1``
    is the loop as designed) or a function ``k -> state matrix`` (e.g. a closed loop with one
    gain scaled). Returns ``(ax, poles)`` with ``poles`` of shape ``(len(gains), n)``."""
    gains = np.asarray(gains, dtype=float)
    if gains.ndim != 1 or np.any(gains < 0):
        raise ValueError("root_locus: gains must be a 1-D array of non-negative numbers.")
    if callable(loop) and not hasattr(loop, "A"):
        poles = jax.jit(jax.vmap(lambda k: jnp.linalg.eigvals(jnp.asarray(loop(k)))))(
            jnp.asarray(gains)
        )
        open_poles = None
    else:
        poles = _closed_poles(loop, gains)
        open_poles = np.linalg.eigvals(np.asarray(loop.A))
    poles = np.asarray(poles)
    if ax is None:
        ax = _new_axes(1)[0]
    kk = np.repeat(gains[:, None], poles.shape[1], axis=1)
    cval = np.log10(np.maximum(kk, 1e-300))
    sc = ax.scatter(poles.real.ravel(), poles.imag.ravel(), c=cval.ravel(), s=4, cmap=cmap)
    if open_poles is not None:
        ax.plot(open_poles.real, open_poles.imag, "x", color="k", markersize=8, label="open loop")
    i1 = np.argmin(np.abs(gains - 1.0))
    ax.plot(
        poles[i1].real,
        poles[i1].imag,
        "o",
        markerfacecolor="none",
        color="C3",
        label=f"k = {gains[i1]:.3g}",
    )
    ax.axvline(0.0, color="0.3", linewidth=0.8)
    ax.axhline(0.0, color="0.8", linewidth=0.6)
    ax.set_xlabel("Re (rad/s)")
    ax.set_ylabel("Im (rad/s)")
    if zoom is not None:
        ax.set_xlim(zoom[0], zoom[1])
        ax.set_ylim(zoom[2], zoom[3])
    if colorbar:
        ax.figure.colorbar(sc, ax=ax, label="log10 k")
    ax.legend(fontsize="small")
    if title is not None:
        ax.set_title(title)
    return ax, poles
