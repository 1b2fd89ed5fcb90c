"""``hsvjax report``: print the summary of a results folder that ``hsvjax tune`` or
``hsvjax sweep`` wrote, from its JSON files (no JAX, no hsvjax import)."""

from __future__ import annotations

import argparse
import json
import math
import os
import re

HELP = "print the summary of a results folder written by tune or sweep"
DESCRIPTION = """\
Print the summary of a results folder from its JSON files: a tune folder's done.json, report.json
and gains.json (costs, gains before and after, the nominal and held-out checks), a sweep folder's
summary.json and each case's manifest.json (runs, final gamma in deg and Mach statistics,
failures). --json prints the files themselves as one JSON object."""

TUNE_FILES = ("done.json", "report.json", "gains.json")
SWEEP_FILES = ("summary.json",)
_CHUNK = re.compile(r"chunk_\d{5,9}\.npz")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("folder", metavar="FOLDER", help="the --out folder of a tune or sweep run")
    p.add_argument("--json", action="store_true", help="print the JSON files as one object")


def _read(path):
    with open(path) as f:
        return json.load(f)


def _load(p: argparse.ArgumentParser, folder: str) -> dict:
    """``{relative path: parsed JSON}`` of the files report knows; ``p.error`` for none or a file
    that does not parse."""
    if not os.path.isdir(folder):
        p.error(f"{folder}: no such folder.")
    names = [n for n in (*TUNE_FILES, *SWEEP_FILES) if os.path.isfile(os.path.join(folder, n))]
    for entry in sorted(os.listdir(folder)):
        m = os.path.join(entry, "manifest.json")
        if os.path.isfile(os.path.join(folder, m)):
            names.append(m)
    if not names:
        p.error(
            f"{folder} holds no results: none of {', '.join(TUNE_FILES + SWEEP_FILES)} nor a "
            "sweep case's manifest.json (the --out of hsvjax tune or sweep)."
        )
    files = {}
    for n in names:
        try:
            files[n] = _read(os.path.join(folder, n))
        except (OSError, ValueError) as err:
            p.error(f"{os.path.join(folder, n)}: cannot read it as JSON ({err}).")
    return files


def check(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    args.files = _load(p, args.folder)


def _num(v, fmt=".5g") -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, (int, float)):
        return format(v, fmt) if math.isfinite(v) else str(v)
    if isinstance(v, list):
        return "[" + ", ".join(_num(x, fmt) for x in v) + "]"
    return str(v)


def _gains(g: dict) -> str:
    return ", ".join(f"{k}={_num(v, '.4g')}" for k, v in g.items())


def _tune(files: dict, out: list) -> None:
    done, rep, gains = (files.get(n) for n in TUNE_FILES)
    if done is None:
        out.append("status: no done.json (no finished set in this folder)")
    else:
        out.append(
            f"status: {done.get('status')} (written {done.get('written')}); files: "
            + ", ".join(done.get("files", []))
        )
    if rep is not None:
        head = f"{rep.get('controller')} on {rep.get('scenario')} ({_num(rep.get('duration'))} s)"
        obj = rep.get("objective")
        if obj in ("mean", "cvar"):
            obj += f" over {rep.get('ensemble')} vehicles (±{_num(100 * rep.get('rel', 0))} %)"
            if rep.get("objective") == "cvar":
                obj += f", beta {_num(rep.get('beta'))}"
        out.append(f"tuned: {head}; objective {obj}")
        out.append(
            f"  {rep.get('method')}, {rep.get('iterations')} of {rep.get('steps')} iterations, "
            f"{rep.get('starts')} random starts, seed {rep.get('seed')}; stopped: "
            f"{rep.get('stopped')}" + (" (resumed)" if rep.get("resumed") else "")
        )
        for k in ("vehicle_file", "start_gains_file"):
            if k in rep:
                out.append(f"  {k.replace('_', ' ')}: {rep[k]}")
        out.append(
            f"  cost {_num(rep.get('cost_before'))} (starting gains) -> "
            f"{_num(rep.get('cost_after'))} (tuned)"
        )
        out.append(f"  before: {_gains(rep.get('gains_before', {}))}")
        out.append(f"  after:  {_gains(rep.get('gains_after', {}))}")
        if "heldout_before" in rep:
            out.append(
                f"  held-out ensemble (hard saturation): cost {_num(rep['heldout_before'])} -> "
                f"{_num(rep.get('heldout_after'))}; departed "
                f"{rep.get('heldout_departed_before')} -> {rep.get('heldout_departed_after')}"
            )
        for lab in ("before", "after"):
            n = rep.get(f"nominal_{lab}")
            if n:
                out.append(
                    f"  nominal vehicle, hard saturation, {lab}: "
                    + ", ".join(f"{k} {_num(v, '.4g')}" for k, v in n.items())
                )
        if "skipped" in rep:
            out.append(f"  skipped: {rep['skipped']}")
    if gains is not None and rep is None:
        out.append(
            f"gains ({gains.get('method')}, cost {_num(gains.get('cost'))}, stopped "
            f"{gains.get('stopped')}): {_gains(gains.get('gains', {}))}"
        )


def _sweep(folder: str, files: dict, out: list) -> None:
    s = files.get("summary.json")
    if s is not None:
        gains = s.get("gains")
        out.append(
            f"sweep: {s.get('n')} runs per case, seed {s.get('seed')}, vehicle {s.get('vehicle')}, "
            f"gains {_gains(gains) if isinstance(gains, dict) else gains}"
        )
        out.append(
            f"  {'case':<14} {'runs (failed)':>14} {'final gamma (deg): nominal, mean ± std':>40}"
            f" {'final Mach: nominal, mean ± std':>34}"
        )
        for case, c in s.get("cases", {}).items():
            g, m = c.get("gamma_final", {}), c.get("mach_final", {})
            runs = f"{c.get('n_done')} ({c.get('n_failed')})"
            stat = lambda d: (
                f"{_num(d.get('nominal'), '.4f')}, {_num(d.get('mean'), '.4f')} ± "
                f"{_num(d.get('std'), '.4f')}"
            )
            out.append(f"  {case:<14} {runs:>14} {stat(g):>40} {stat(m):>34}")
            if c.get("failures"):
                out.append(f"  {'':<14} failures: {c['failures']}")
    for name, m in files.items():
        if not name.endswith("manifest.json") or not isinstance(m, dict):
            continue
        case = os.path.dirname(name)
        chunks = sum(bool(_CHUNK.fullmatch(e)) for e in os.listdir(os.path.join(folder, case)))
        sc = m.get("scenario", {})
        out.append(
            f"case {case}: n {m.get('n')}, {chunks} of {m.get('n_chunks')} chunks on disk, "
            f"scenario {sc.get('name')} ({_num(sc.get('duration'))} s), vehicle "
            f"{m.get('vehicle', {}).get('name')}, parameters {', '.join(m.get('param_names', []))}"
        )


def run(p: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    files = args.files
    if args.json:
        print(json.dumps(files, indent=2))
        return 0
    out = [f"{os.path.abspath(args.folder)}:"]
    if any(n in files for n in TUNE_FILES):
        _tune(files, out)
    if "summary.json" in files or any(n.endswith("manifest.json") for n in files):
        _sweep(args.folder, files, out)
    print("\n".join(out))
    return 0
