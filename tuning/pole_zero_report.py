"""Trim the default vehicle, print the trim and its pole/zero table, and save the pole/zero map.

    python tuning/pole_zero_report.py [--preset parker2007|three_mode] [--out out/]

This is the README's main job until the gain-tuning script lands. Output: the trim, a table of
poles and transmission zeros for (Phi, delta_e) -> (V, gamma), and ``out/pole_zero_<preset>.png``.
"""

from __future__ import annotations

import argparse
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import hsvjax as hj  # noqa: E402
from hsvjax import plotting  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="parker2007", choices=hj.presets.NAMES)
    p.add_argument("--h", type=float, default=85_000.0, help="altitude, ft")
    p.add_argument("--V", type=float, default=7702.0808, help="airspeed, ft/s")
    p.add_argument("--out", default="out", help="output folder")
    args = p.parse_args(argv)
    hj.prefer_sequential_scheduler()  # before the first computation

    t0 = time.perf_counter()
    veh = hj.presets.get(args.preset)
    tp = hj.trim(veh, hj.FlightCondition(h=args.h, V=args.V))
    print(f"Trim of {args.preset}:\n{tp.summary()}\n")
    rows = []
    for inputs in (("Phi", "delta_e"), ("Phi_c", "delta_e_c")):
        lin = hj.linearize(veh, tp, inputs=inputs, outputs=("V", "gamma"))
        pz = hj.poles_zeros(lin)
        rows.append((inputs, lin, pz))
        print(
            f"Inputs {inputs} -> outputs (V, gamma): {lin.A.shape[0]} states "
            f"({', '.join(lin.state_names)})"
        )
        poles = np.sort_complex(np.asarray(pz.poles))
        zeros = pz.finite_zeros()
        print(f"  {'poles':>28}   {'transmission zeros':>28}")
        for i in range(max(len(poles), len(zeros))):
            pc = f"{poles[i].real:+12.5f} {poles[i].imag:+12.5f}j" if i < len(poles) else ""
            zc = f"{zeros[i].real:+12.5f} {zeros[i].imag:+12.5f}j" if i < len(zeros) else ""
            print(f"  {pc:>28}   {zc:>28}")
        nmp = zeros[zeros.real > 1e-6]
        print(f"  non-minimum-phase zeros: {', '.join(f'{z.real:.4f}' for z in nmp) or 'none'}\n")

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    _, _, pz = rows[0]
    plotting.pzmap(pz, ax=axes[0], title=f"{args.preset}: (Phi, delta_e) -> (V, gamma)")
    plotting.pzmap(
        pz, ax=axes[1], zoom=(-4.5, 4.5, -1.0, 1.0), title="zoom: rigid-body poles and zeros"
    )
    fig.tight_layout()
    path = out / f"pole_zero_{args.preset}.png"
    fig.savefig(path, dpi=120)
    print(f"Saved the pole/zero map to {path} ({time.perf_counter() - t0:.1f} s in all).")


if __name__ == "__main__":
    main()
