"""Argument types, the help formatter and the names the command line offers, without importing JAX
or hsvjax (``hsvjax --help`` answers at once). ``tests/test_cli.py`` checks the name lists against
the library's."""

from __future__ import annotations

import argparse
import json
import math
import os

#: ``hj.scenarios.NAMES``
SCENARIOS = (
    "parker_climb",
    "fpa_step",
    "fpa_step_60s",
    "altitude_profile",
    "altitude_profile_aero10",
    "altitude_profile_aero20",
    "altitude_profile_gang10",
    "altitude_profile_gang20",
    "thermal_tracking",
    "climb_output_feedback",
    "climb_output_feedback_uncertain",
)
#: ``hj.presets.NAMES``
PRESETS = ("parker2007", "three_mode")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults shown after each option's help, except ``None`` and ``False`` (an option left out:
    its help says what that means); descriptions keep their line breaks."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


def integer(minimum):
    """An argparse type: an integer of at least ``minimum``."""

    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"{v} must be at least {minimum}")
        return v

    return parse


def number(lo, hi, lo_open=True, hi_open=True):
    """An argparse type: a finite number in the interval (lo, hi), ends closed where asked."""

    def parse(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        low = v <= lo if lo_open else v < lo
        high = v >= hi if hi_open else v > hi
        if not math.isfinite(v) or low or high:
            rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
            raise argparse.ArgumentTypeError(f"{text} is not a finite number in {rng}")
        return v

    return parse


def check_vehicle_file(p: argparse.ArgumentParser, path: str | None) -> None:
    """``--vehicle``: a readable file (its contents are checked by ``hj.load_vehicle``)."""
    if path is not None and not (os.path.isfile(path) and os.access(path, os.R_OK)):
        p.error(f"--vehicle {path}: no such readable file (a vehicle .toml or .json).")


def read_gains_file(p: argparse.ArgumentParser, path: str | None) -> dict | None:
    """``--gains``: the ``gains`` table of a gains.json (the main job's, or ``save_gains``'), each
    gain a finite number or a list of them; ``None`` without the flag."""
    if path is None:
        return None
    try:
        with open(path) as f:
            data = json.load(f)
    except OSError as err:
        p.error(f"--gains {path}: cannot read it ({err.strerror or err}).")
    except ValueError as err:
        p.error(f"--gains {path}: not JSON ({err}).")
    gains = data.get("gains") if isinstance(data, dict) else None
    if not isinstance(gains, dict) or not gains:
        p.error(f"--gains {path}: no 'gains' table (write it with hsvjax tune).")

    def finite(v):
        if isinstance(v, list):
            return bool(v) and all(finite(x) for x in v)
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    bad = sorted(k for k, v in gains.items() if not finite(v))
    if bad:
        p.error(f"--gains {path}: {', '.join(bad)} not finite numbers.")
    return gains


def check_out_file(p: argparse.ArgumentParser, path: str | None, suffixes: tuple) -> None:
    """``--out FILE``: one of ``suffixes``, in a folder that exists and can be written."""
    if path is None:
        return
    if not path.endswith(suffixes):
        p.error(f"--out {path}: the file must end in {' or '.join(suffixes)}.")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder) or not os.access(folder, os.W_OK):
        p.error(f"--out {path}: the folder {folder} does not exist or cannot be written.")
    if os.path.isdir(path):
        p.error(f"--out {path} is a folder; give a file name.")


def write_atomic(path: str, write) -> None:
    """``write(tmp_path)``, then rename into ``path`` (no half-written file is ever left)."""
    base, ext = os.path.splitext(path)
    tmp = f"{base}.tmp-{os.getpid()}{ext}"
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
