"""``hsvjax trim``: trim the vehicle at a flight condition; the condition flags shared with
``linearize`` and ``zeros``. No heavy import until :func:`run`."""

from __future__ import annotations

import argparse
import json
import math
import sys

from ._args import (
    PRESETS,
    check_out_file,
    check_vehicle_file,
    number,
    write_atomic,
)

#: the trim condition when none is given: 85,000 ft at 7,702.0808 ft/s (Mach 7.85; the README's example)
DEFAULT_CONDITION = dict(altitude=85_000.0, speed=7702.0808)
#: the pairs ``hj.FlightCondition`` takes (the other is solved for)
PAIRS = (
    ("altitude", "speed"),
    ("altitude", "mach"),
    ("altitude", "qbar"),
    ("mach", "qbar"),
    ("speed", "qbar"),
)
H_MAX = 282_000.0  # ft, about the top of the 1976 standard atmosphere's tables

HELP = "trim the vehicle at a flight condition and print the trim point"
DESCRIPTION = """\
Trim the airframe in steady flight at a condition: two of --altitude (ft), --speed (ft/s), --mach,
--qbar (psf) (altitude with one of the others, or Mach and qbar, or speed and qbar: the rest is
solved for), and the flight-path angle --gamma (deg). Without a condition: 85,000 ft at
7,702.0808 ft/s (Mach 7.85). Prints the trim point; --out FILE.json writes it (angles in deg)."""


def add_condition_arguments(p: argparse.ArgumentParser) -> None:
    """The vehicle and the flight condition."""
    v = p.add_mutually_exclusive_group()
    v.add_argument("--preset", choices=PRESETS, default="parker2007", help="vehicle preset")
    v.add_argument(
        "--vehicle",
        metavar="FILE",
        default=None,
        help="vehicle file (.toml/.json, hj.load_vehicle) instead of a preset",
    )
    p.add_argument(
        "--altitude", type=number(0.0, H_MAX, lo_open=False), default=None, help="altitude h (ft)"
    )
    p.add_argument("--speed", type=number(0.0, math.inf), default=None, help="airspeed V (ft/s)")
    p.add_argument(
        "--mach",
        type=number(4.0, 16.0, lo_open=False, hi_open=False),
        default=None,
        help="Mach number (the curve fits' envelope: 4 to 16)",
    )
    p.add_argument(
        "--qbar",
        type=number(100.0, 10_000.0, lo_open=False, hi_open=False),
        default=None,
        help="dynamic pressure (psf; the curve fits' envelope: 100 to 10,000)",
    )
    p.add_argument(
        "--gamma",
        type=number(-90.0, 90.0),
        default=0.0,
        help="flight-path angle (deg, positive climbs)",
    )


def check_condition(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    check_vehicle_file(p, args.vehicle)
    given = tuple(k for k in ("altitude", "speed", "mach", "qbar") if getattr(args, k) is not None)
    if not given:
        for k, v in DEFAULT_CONDITION.items():
            setattr(args, k, v)
    elif given not in PAIRS:
        p.error(
            f"the condition got {', '.join('--' + g for g in given)}: give two of --altitude, "
            "--speed, --mach, --qbar (" + "; ".join(" and ".join(pair) for pair in PAIRS) + ")."
        )


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_condition_arguments(p)
    p.add_argument("--out", metavar="FILE.json", default=None, help="write the trim point (JSON)")


def check(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    check_condition(p, args)
    check_out_file(p, args.out, (".json",))


def setup():
    """Import hsvjax and set the process up (float64; XLA's sequential CPU scheduler)."""
    import hsvjax as hj

    hj.prefer_sequential_scheduler()  # before the first computation
    hj.enable_x64()
    return hj


def _one_line(err: Exception) -> str:
    return " ".join(str(err).split())


def trim_point(p: argparse.ArgumentParser, args: argparse.Namespace):
    """``(hj, vehicle, trim point)``, or ``p.error`` for a vehicle file or condition hsvjax
    refuses; a trim that fails is reported on stderr and is ``SystemExit(1)``."""
    hj = setup()
    import numpy as np

    if args.vehicle is not None:
        try:
            veh = hj.load_vehicle(args.vehicle)
        except (OSError, ValueError, TypeError) as err:
            p.error(f"--vehicle {args.vehicle}: {_one_line(err)}")
    else:
        veh = hj.presets.get(args.preset)
    try:
        cond = hj.FlightCondition(
            h=args.altitude,
            V=args.speed,
            mach=args.mach,
            qbar=args.qbar,
            gamma=math.radians(args.gamma),
        )
    except (ValueError, TypeError) as err:
        p.error(f"the condition: {_one_line(err)}")
    tp = hj.trim(veh, cond, throw=False)
    if not bool(np.asarray(tp.converged)):
        print(tp.summary(), file=sys.stderr)
        print(
            f"{p.prog}: the trim failed: {hj.TrimResult[tp.result]} (nothing written)",
            file=sys.stderr,
        )
        raise SystemExit(1)
    return hj, veh, tp


def vehicle_label(args) -> str:
    return args.vehicle if args.vehicle is not None else args.preset


def trim_dict(hj, veh, tp, args) -> dict:
    """The trim point as JSON-ready numbers (ft, ft/s, psf, deg, deg/s)."""
    import numpy as np

    x, u = tp.x, tp.u
    deg = lambda a: float(np.degrees(np.asarray(a)))
    return dict(
        vehicle=vehicle_label(args),
        condition={k: getattr(args, k) for k in ("altitude", "speed", "mach", "qbar", "gamma")},
        units=dict(
            h="ft",
            V="ft/s",
            qbar="psf",
            alpha="deg",
            theta="deg",
            gamma="deg",
            Q="deg/s",
            delta_e="deg",
            delta_c="deg",
            Phi="",
            eta="",
            eta_dot="1/s",
        ),  # fmt: skip
        state=dict(
            h=float(x.h),
            V=float(x.V),
            mach=float(hj.atmosphere.mach(x.h, x.V)),
            qbar=float(hj.atmosphere.dynamic_pressure(x.h, x.V, veh.rho0, veh.h0, veh.hs)),
            alpha=deg(x.alpha),
            theta=deg(x.theta),
            gamma=deg(x.theta - x.alpha),
            Q=deg(x.Q),
            eta=np.ravel(np.asarray(x.eta)).tolist(),
            eta_dot=np.ravel(np.asarray(x.eta_dot)).tolist(),
        ),
        inputs=dict(
            Phi=float(u.Phi),
            delta_e=deg(u.delta_e),
            delta_c=None if u.delta_c is None else deg(u.delta_c),
        ),
        result=hj.TrimResult[tp.result] or "successful",
        residual=float(tp.residual),
    )


def run(p: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    hj, veh, tp = trim_point(p, args)
    print(f"Trim of {vehicle_label(args)}:")
    print(tp.summary())
    if args.out is not None:
        data = trim_dict(hj, veh, tp, args)

        def write(path):
            with open(path, "w") as f:
                json.dump(data, f, indent=2)
                f.write("\n")

        write_atomic(args.out, write)
        print(f"wrote {args.out}")
    return 0
