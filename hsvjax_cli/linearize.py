"""``hsvjax linearize`` and ``hsvjax zeros``: the state-space model, its poles and transmission
zeros at a trim point, printed and exported (``--out file.mat|file.npz``). No heavy import until
the command runs."""

from __future__ import annotations

import argparse
import re

from . import trim
from ._args import check_out_file, write_atomic

#: ``hsvjax._linearize.INPUT_NAMES``
INPUTS = ("Phi", "delta_e", "delta_c", "Phi_c", "delta_e_c", "delta_c_c")
#: ``hj.OUTPUT_NAMES`` (``eta<i>``, ``eta_dot<i>``: the i-th flexible mode, from 1)
OUTPUTS = ("V", "gamma", "h", "alpha", "theta", "Q", "Mach", "qbar", "eta<i>", "eta_dot<i>")
_OUTPUT = re.compile(r"(V|gamma|h|alpha|theta|Q|Mach|qbar|eta\d+|eta_dot\d+)")

_CONDITION = """\
At the trim of --preset or --vehicle at a condition: two of --altitude (ft), --speed (ft/s), --mach,
--qbar (psf), and --gamma (deg); without one, 85,000 ft at 7,702.0808 ft/s. The model is in the
plant's units (ft, ft/s, rad, rad/s; Phi dimensionless), deviations from the trim."""


class _Command:
    def __init__(self, name: str, help: str, description: str, with_zeros: bool):
        self.name, self.HELP, self.DESCRIPTION, self.with_zeros = (
            name,
            help,
            description,
            with_zeros,
        )

    def add_arguments(self, p: argparse.ArgumentParser) -> None:
        trim.add_condition_arguments(p)
        p.add_argument(
            "--inputs",
            nargs="+",
            choices=INPUTS,
            default=["Phi", "delta_e"],
            metavar="INPUT",
            help=f"input channels, of {', '.join(INPUTS)} (a _c suffix: the command through its "
            "actuator, whose states join the model)",
        )
        p.add_argument(
            "--outputs",
            nargs="+",
            default=["V", "gamma"],
            metavar="OUTPUT",
            help=f"outputs, of {', '.join(OUTPUTS)}",
        )
        p.add_argument(
            "--out",
            metavar="FILE",
            default=None,
            help="export A, B, C, D, the state/input/output names, the trim (x0, u0)"
            + (", poles and zeros" if self.with_zeros else "")
            + " to FILE.mat (MATLAB, scipy.io.savemat) or FILE.npz (numpy.savez)",
        )

    def check(self, p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
        trim.check_condition(p, args)
        bad = [o for o in args.outputs if not _OUTPUT.fullmatch(o)]
        if bad:
            p.error(
                f"--outputs: invalid choice: {', '.join(map(repr, bad))} (choose from "
                f"{', '.join(OUTPUTS)})"
            )
        if len(set(args.inputs)) != len(args.inputs):
            p.error("--inputs: a channel is named twice.")
        check_out_file(p, args.out, (".mat", ".npz"))

    def run(self, p: argparse.ArgumentParser, args: argparse.Namespace) -> int:
        hj, veh, tp = trim.trim_point(p, args)
        import numpy as np

        try:
            lin = hj.linearize(veh, tp, inputs=tuple(args.inputs), outputs=tuple(args.outputs))
        except ValueError as err:  # e.g. eta3 of a two-mode vehicle, or mixed actuator inputs
            p.error(" ".join(str(err).split()))
        pz = hj.poles_zeros(lin)
        print(f"Trim of {trim.vehicle_label(args)}:\n{tp.summary()}\n")
        n = lin.A.shape[0]
        print(
            f"Inputs ({', '.join(lin.input_names)}) -> outputs ({', '.join(lin.output_names)}): "
            f"{n} states ({', '.join(lin.state_names)})"
        )
        poles = np.sort_complex(np.asarray(pz.poles))
        zeros = pz.finite_zeros()
        if not self.with_zeros:
            with np.printoptions(precision=5, linewidth=120, suppress=False):
                for name in ("A", "B", "C", "D"):
                    print(f"\n{name} =\n{np.asarray(getattr(lin, name))}")
            print("\npoles: " + ", ".join(_complex(z) for z in poles))
        else:
            print(f"  {'poles':>28}   {'transmission zeros':>28}")
            for i in range(max(len(poles), len(zeros))):
                pc = _complex(poles[i]) if i < len(poles) else ""
                zc = _complex(zeros[i]) if i < len(zeros) else ""
                print(f"  {pc:>28}   {zc:>28}")
            nmp = zeros[zeros.real > 1e-6]
            print("  non-minimum-phase zeros: " + (", ".join(_complex(z) for z in nmp) or "none"))
        if args.out is not None:
            extra = dict(poles=poles, zeros=zeros) if self.with_zeros else dict(poles=poles)
            write_atomic(args.out, lambda f: lin.save(f, extra=extra))
            print(f"\nwrote {args.out}")
        return 0


def _complex(z) -> str:
    return f"{z.real:+12.5f} {z.imag:+12.5f}j"


LINEARIZE = _Command(
    "linearize",
    "print the state-space model (A, B, C, D) at a trim point; export it",
    "The Jacobian linearization dx = A x + B u, y = C x + D u of the plant at a trim point, with "
    "its poles.\n" + _CONDITION,
    with_zeros=False,
)
ZEROS = _Command(
    "zeros",
    "print the poles and transmission zeros at a trim point; export the model",
    "The poles (eigenvalues of A) and transmission zeros of the linearized plant at a trim point "
    "(1/s), and the non-minimum-phase zeros.\n" + _CONDITION,
    with_zeros=True,
)
