"""The Monte Carlo robustness study (``hsvjax sweep``, ``tuning/sweep.py``) of the hierarchical
controllers on the flight-path-angle step: the set-up of the robustness thesis' Chapter 5, 2 % and
20 % cases. The flags are :mod:`hsvjax_cli.sweep`'s; :func:`main` takes the parser and the checked
arguments.

Controllers (designed once, on the nominal vehicle):

* ``new``: the "new" law with the thesis' gains K = (0.025, 0.46, 3.8, 5.31) and α* from the nominal
  design (what a controller built once knows);
* ``newown``: the same law with α* from the run's own trim (``Hierarchical.new(..., own_trim=True)``);
* ``original``: the "original" law with K2 = 0.2 and the other gains the thesis': with its K2 = 0.46
  (and already with 0.3) the original law departs on the nominal plant within 2 s (it asks for
  ≈ 80° of elevator), so it is run with the largest K2 of 0.1, 0.2, 0.3, ... that flies the γ step.

With ``--gains`` every case flies the file's gains instead (the others the thesis').
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import jax

import hsvjax as hj

ORIGINAL_K2 = 0.2

# The thesis' Chapter 5 numbers, to set beside ours (form, not digits: its vehicle is not ours).
THESIS = {
    "gamma_final": {
        "original-2%": "1.05 ± 0.07",
        "new-2%": "1.00 ± 0.02",
        "original-20%": "0.99 ± 0.17",
        "new-20%": "0.97 ± 0.08",
    },
    "mach_final": {
        "original-2%": "9.90 ± 0.011",
        "new-2%": "9.96 ± 0.020",
        "original-20%": "9.88 ± 0.059",
        "new-20%": "9.90 ± 0.078",
    },
    "bands": {
        "original-2%": "47 / 89 / 100",
        "new-2%": "99 / 100 / 100",
        "original-20%": "35 / 61 / 83",
        "new-20%": "72 / 90 / 97",
    },
}


def _thesis(table, case):
    return THESIS[table].get(case.replace("newown", "new"), "")


def controllers(veh, gains: dict | None = None):
    """The three laws designed on ``veh``; ``gains`` (some of K1..K4) replaces the thesis' in all."""
    G = hj.controllers.HierarchicalGains
    if gains is not None:
        g = G(**gains)  # the gains not given are the thesis'
        return {
            "new": hj.controllers.Hierarchical.new(veh, gains=g),
            "newown": hj.controllers.Hierarchical.new(veh, gains=g, own_trim=True),
            "original": hj.controllers.Hierarchical.original(veh, gains=g),
        }
    return {
        "new": hj.controllers.Hierarchical.new(veh, gains=G.thesis()),
        "newown": hj.controllers.Hierarchical.new(veh, gains=G.thesis(), own_trim=True),
        "original": hj.controllers.Hierarchical.original(veh, gains=G(K2=ORIGINAL_K2)),
    }


def report(outs: dict, ad: dict | None = None) -> str:
    L = []
    for var, label in (
        ("gamma_final", "Final flight-path angle (deg)"),
        ("mach_final", "Final Mach"),
    ):
        L += [
            f"\n### {label}: statistics (thesis Tables 5.2/5.5)\n",
            "| case | runs used (failed) | nominal | mean | std | 95 % CI | thesis mean ± std |",
            "|---|---|---|---|---|---|---|",
        ]
        for case, out in outs.items():
            s = hj.stats.summary(out, var)
            L.append(
                f"| {case} | {s.n} ({s.n_failed}) | {out.nominal_value(var):.4f} | {s.mean:.4f} | "
                f"{s.std:.4f} | {s.ci[0]:.4f} – {s.ci[1]:.4f} | {_thesis(var, case)} |"
            )
    L += [
        "\n### Share of final γ within ±5/10/20 % of the nominal run (thesis Table 5.3)\n",
        "| case | ±5 % | ±10 % | ±20 % | (failed runs counted as outside) | thesis |",
        "|---|---|---|---|---|---|",
    ]
    for case, out in outs.items():
        b = hj.stats.within_bands(out, "gamma_final")
        L.append(
            f"| {case} | {100 * b.share[0]:.0f} % | {100 * b.share[1]:.0f} % | {100 * b.share[2]:.0f} % | "
            + " / ".join(f"{100 * x:.0f} %" for x in b.share_all)
            + f" | {_thesis('bands', case)} |"
        )
    for var in ("gamma_final", "mach_final"):
        L.append(
            f"\n### Significant regression coefficients of {var} (95 % CI; thesis Tables 5.4/5.6)\n"
        )
        for case, out in outs.items():
            try:
                r = hj.stats.regression(out, var)
            except ValueError as err:  # fewer usable runs than inputs (a small --n)
                L.append(f"{case}: no regression ({err})")
                continue
            L += [f"{case} (R² = {r.r2:.3f}, n = {r.n}):", "```", r.table(), "```"]
            if ad is not None and case in ad:
                L += [
                    "regression vs AD at the nominal vehicle:",
                    "```",
                    hj.stats.compare(r, ad[case][var]),
                    "```",
                ]
    L.append("\n### Departures (the thesis reports almost none)\n")
    for case, out in outs.items():
        L.append(
            f"- {case}: {out.n_failed} of {out.n_done} ({100 * out.n_failed / max(out.n_done, 1):.1f} %) "
            f"failed {out.failures()}"
        )
    return "\n".join(L)


def summary(outs: dict, args) -> dict:
    """The numbers of report.md that ``hsvjax report`` prints: per case the runs done and failed
    and the final γ (deg) and Mach statistics."""
    cases = {}
    for case, out in outs.items():
        c = dict(n_done=int(out.n_done), n_failed=int(out.n_failed), failures=out.failures())
        for var in ("gamma_final", "mach_final"):
            s = hj.stats.summary(out, var)
            c[var] = dict(
                nominal=float(out.nominal_value(var)),
                mean=float(s.mean),
                std=float(s.std),
                ci95=[float(s.ci[0]), float(s.ci[1])],
                n=int(s.n),
            )
        cases[case] = c
    return dict(
        kind="sweep",
        n=args.n,
        seed=args.seed,
        vehicle=args.vehicle or "three_mode",
        gains=getattr(args, "flown_gains", None) or "thesis",
        units=dict(gamma_final="deg", mach_final=""),
        cases=cases,
    )


def _write_json(path, data):
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
    tmp.replace(path)


def main(p: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """Run the cases of ``args`` (checked by :func:`hsvjax_cli.sweep.check`); returns 0. A
    ``--vehicle`` file ``hj.load_vehicle`` refuses is ``p.error`` before anything is written."""
    hj.prefer_sequential_scheduler()  # before the first computation
    hj.enable_x64()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if args.vehicle is None:
        veh = hj.presets.three_mode()
    else:
        try:
            veh = hj.load_vehicle(args.vehicle)
        except (OSError, ValueError, TypeError) as err:
            p.error(f"--vehicle {args.vehicle}: {' '.join(str(err).split())}")
    sc = hj.scenarios.get("fpa_step")
    ctrls = controllers(veh, getattr(args, "flown_gains", None))
    root = pathlib.Path(args.out)
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        p.error(f"--out {args.out}: cannot write there ({err.strerror or err}).")
    client = None
    if args.dask_workers:
        from distributed import Client, LocalCluster

        client = Client(
            LocalCluster(n_workers=args.dask_workers, threads_per_worker=1, processes=True)
        )
    outs, ad = {}, {}
    for case in args.cases:
        name, level = case.split("-")
        t0 = time.perf_counter()
        out = hj.sweep(
            veh,
            ctrls[name],
            sc,
            hj.uncertainty.table_5_1(level),
            n=args.n,
            key=jax.random.key(args.seed),
            path=root / case,
            chunk_size=args.chunk_size,
            client=client,
        )
        print(f"{case}: {out} in {time.perf_counter() - t0:.0f} s")
        outs[case] = out
        if args.ad:
            t0 = time.perf_counter()
            ad[case] = hj.stats.ad_sensitivities(
                veh, ctrls[name], sc, hj.uncertainty.table_5_1(level)
            )
            print(f"  AD sensitivities in {time.perf_counter() - t0:.0f} s")
    text = report(outs, ad if args.ad else None)
    print(text)
    (root / "report.md").write_text(text + "\n")
    _write_json(root / "summary.json", summary(outs, args))
    for var in ("gamma", "mach"):
        fig, axes = plt.subplots(
            1, len(outs), figsize=(4 * len(outs), 3.2), sharey=True, squeeze=False
        )
        for ax, (case, out) in zip(axes[0], outs.items()):
            hj.plotting.fan(out, var, ax=ax, title=case)
        fig.tight_layout()
        fig.savefig(root / f"fan_{var}.png", dpi=120)
        fig, ax = plt.subplots(figsize=(6, 3.5))
        for case, out in outs.items():
            hj.plotting.histogram(out, var + "_final", ax=ax, label=case)
        fig.tight_layout()
        fig.savefig(root / f"hist_{var}.png", dpi=120)
    print(f"report and figures in {root}/")
    if client is not None:
        client.close()
    return 0
