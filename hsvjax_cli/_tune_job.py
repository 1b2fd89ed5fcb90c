"""The main job (``hsvjax tune``, ``tuning/optimize_gains.py``): tune a controller's gains by
gradient on a closed-loop simulation cost (or the robustness thesis' Lyapunov criterion), robustly
over a Monte Carlo ensemble of perturbed vehicles.

Writes to ``--out``: ``gains.json`` (the tuned gains), ``report.json`` (before and after),
``history.csv`` (cost, gradient norm, gains, wall time per iteration), ``convergence.png`` and
``before_after.png`` (time histories of the scenario on the nominal vehicle with hard saturation,
before and after). The folder is created and locked before tuning (a second job on the same
``--out`` is refused; an unwritable one fails at once). The files are written as one set: each to a
temporary file, renamed into place together, then ``done.json`` (``"status": "complete"``, or
``"interrupted"``) lists them; a folder without ``done.json`` holds no finished set.
``checkpoint.npz`` holds the tuner's state after every iteration (``--resume`` goes on from it).
Ctrl-C during tuning stops it and writes the best gains so far as a set marked ``interrupted``
(exit status 130).

The flags are :mod:`hsvjax_cli.tune`'s; :func:`main` takes the parser and the checked arguments.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import errno
import fcntl
import json
import math
import os
import shutil
import signal
import stat
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

import hsvjax as hj
from hsvjax import tuning as tu

from .tune import CHECKPOINT

#: the main job's --controller names -> hsvjax.tuning's controller families
FAMILY = dict(
    new="hierarchical_new",
    original="hierarchical_original",
    feedback_linearization="feedback_linearization",
    backstepping="backstepping",
    output_feedback="output_feedback",
)


def build(args, veh):
    """(controller, gain space, scenario) for the command line."""
    bounds = None
    if args.controller in ("new", "original"):
        bounds = tu.HIERARCHICAL_RANGES if args.objective == "lyapunov" else tu.HIERARCHICAL_WIDE
    ctrl, space, scenario = tu.controller_family(
        FAMILY[args.controller], veh, bounds=bounds, scenario=args.scenario
    )
    if args.duration is not None:
        scenario = scenario.with_duration(
            args.duration,
            n_save=max(
                2, int(round(args.duration / scenario.duration * (scenario.n_save - 1))) + 1
            ),
        )
    return ctrl, space, scenario


def objective(args, veh, scenario, key):
    """(training objective, held-out objective or None)."""
    if args.objective == "lyapunov":
        grid = tu.condition_grid(veh, n=3)
        return tu.lyapunov_objective(veh, grid), None
    cost = tu.SimulationCost(scenario)
    if args.objective == "nominal" or args.ensemble <= 1:
        return tu.Nominal(cost, veh), None
    model = hj.uncertainty.scale_model(rel=args.rel)  # m, Iyy, CM_alpha, CL_alpha, CL_de, CD_0
    train = model.sample_vehicles(veh, jax.random.fold_in(key, 1), args.ensemble)
    held = model.sample_vehicles(veh, jax.random.fold_in(key, 2), max(2 * args.ensemble, 8))
    risk = tu.CVaR(args.beta) if args.objective == "cvar" else tu.Mean()
    # Train with smooth saturation (useful gradients); validate on the plant the user flies: hard
    # saturation, so the held-out cost is free of smooth-saturation artefacts.
    hard = tu.SimulationCost(scenario, saturation="hard")
    return tu.Ensemble(cost, train, risk=risk), tu.Ensemble(hard, held, risk=risk)


def summary_numbers(res: hj.Simulation, scenario):
    v = np.asarray(res.valid)
    out = dict(result=hj.SimResult[res.result] or "successful", t_end=float(res.t_end))
    if scenario.name.startswith("fpa_step"):
        out.update(
            gamma_end_deg=float(np.degrees(np.asarray(res.gamma)[v][-1])),
            alpha_peak_deg=float(np.degrees(np.asarray(res.x.alpha)[v].max())),
            de_peak_deg=float(np.degrees(np.abs(np.asarray(res.u.delta_e)[v]).max())),
            Phi_min=float(np.asarray(res.u.Phi)[v].min()),
            Phi_max=float(np.asarray(res.u.Phi)[v].max()),
        )
    else:
        out.update(
            V_err_max=float(np.abs(np.asarray(res.x.V - res.ref.V)[v]).max()),
            gamma_err_max_deg=float(
                np.degrees(np.abs(np.asarray(res.gamma - res.ref.gamma)[v]).max())
            ),
        )
    return out


def print_flight_path_response(veh, scenario, before, after, report):
    """dgamma_dot/dalpha at the start trim and the flight-path time constant 1/(K2 dgamma_dot/dalpha)
    before and after (how fast this vehicle can turn its flight path, and what K2 asks of it)."""
    tp = hj.trim(veh, scenario.condition)
    zg = float(hj.flight_path_response(veh, tp).dgamma_dot_dalpha)
    tau = {
        lab: float(hj.flight_path_response(veh, tp, float(g["K2"])).time_constant)
        for lab, g in (("before", before), ("after", after))
    }
    print(
        f"  dgamma_dot/dalpha at the start trim: {zg:.4f} 1/s; flight-path time constant "
        f"1/(K2 dgamma_dot/dalpha): {tau['before']:.1f} s before, {tau['after']:.1f} s after"
    )
    g0, g1 = report["nominal_before"]["gamma_end_deg"], report["nominal_after"]["gamma_end_deg"]
    print(
        f"  gamma at {scenario.duration:g} s (1 deg commanded): {g0:.3f} deg before, {g1:.3f} deg after"
    )
    report.update(dgamma_dot_dalpha=zg, gamma_time_constant_s=tau)


def plot_before_after(before, after, scenario, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        (
            "γ (deg)",
            lambda r: np.degrees(np.asarray(r.gamma)),
            lambda r: np.degrees(np.asarray(r.ref.gamma)),
        ),
        ("Mach", lambda r: np.asarray(r.mach), lambda r: np.asarray(r.ref.mach)),
        ("V (ft/s)", lambda r: np.asarray(r.x.V), lambda r: np.asarray(r.ref.V)),
        ("α (deg)", lambda r: np.degrees(np.asarray(r.x.alpha)), None),
        ("δe actual (deg)", lambda r: np.degrees(np.asarray(r.u.delta_e)), None),
        ("Φ actual", lambda r: np.asarray(r.u.Phi), None),
    ]
    if scenario.name == "fpa_step":
        panels.pop(2)
        panels.insert(3, ("Q (deg/s)", lambda r: np.degrees(np.asarray(r.x.Q)), None))
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True)
    for (name, f, fr), ax in zip(panels, axes.flat):
        for r, lab, c in ((before, "before", "C3"), (after, "after", "C0")):
            v = np.asarray(r.valid)
            ax.plot(np.asarray(r.ts), np.where(v, f(r), np.nan), color=c, label=lab)
        if fr is not None:
            ax.plot(np.asarray(after.ts), fr(after), "k--", lw=0.8, label="reference")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"{scenario.name}: nominal vehicle, hard saturation, before and after tuning")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_convergence(result, path, n_starts=0):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    h = result.history
    ax.plot(np.arange(len(h.cost)), h.cost, ".", color="0.6", label="cost per evaluation")
    ax.plot(np.arange(len(h.cost)), h.best_cost, "-", color="C0", label="best so far")
    if n_starts:
        ax.axvline(n_starts - 0.5, color="0.3", ls=":", label="random starts | gradient steps")
    ax.set_xlabel("evaluation")
    ax.set_ylabel("cost")
    ax.set_yscale("log" if min(h.cost) > 0 else "linear")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


#: the files of one finished set (before_after.png only with a simulation objective)
SET_FILES = (
    "gains.json",
    "history.csv",
    "report.json",
    "convergence.png",
    "before_after.png",
)
MARKER = "done.json"


class OutputFolder:
    """``--out``, created and locked for this job (``fcntl.flock``: released by the kernel when the
    process ends, so no stale lock is ever left); files go to a staging folder inside it and are
    renamed into place as one set by :meth:`commit`."""

    def __init__(self, path):
        self.path = os.path.abspath(path)
        os.makedirs(self.path, exist_ok=True)
        flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | os.O_NONBLOCK
        self._fd = os.open(os.path.join(self.path, ".lock"), flags, 0o644)
        if not stat.S_ISREG(os.fstat(self._fd).st_mode):
            os.close(self._fd)
            raise OSError(errno.EINVAL, f"{self.path}/.lock is not a regular file")
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            holder = _holder(os.pread(self._fd, 4096, 0))
            os.close(self._fd)
            if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise BlockingIOError(
                    f"--out {path} is being written by another job ({holder}); wait "
                    "for it to finish or choose another --out."
                ) from None
            raise
        os.ftruncate(self._fd, 0)
        os.pwrite(
            self._fd,
            json.dumps(dict(pid=os.getpid(), host=os.uname().nodename, since=_now())).encode(),
            0,
        )
        # a staging folder left by an earlier job that was killed is ours to remove (we hold the lock)
        for name in os.listdir(self.path):
            if name.startswith(".staging-"):
                shutil.rmtree(os.path.join(self.path, name), ignore_errors=True)
        self.staging = os.path.join(self.path, f".staging-{os.getpid()}")
        os.makedirs(self.staging)

    def file(self, name):
        """Where to write ``name`` before :meth:`commit`."""
        return os.path.join(self.staging, name)

    def commit(self, status, extra=None):
        """Rename the staged files into ``--out`` and write the marker last, with SIGINT held
        back meanwhile (a Ctrl-C then takes effect after the set is whole). Files of an earlier
        set that this one does not have are removed, so a folder never mixes two runs."""
        held = []
        old = signal.signal(signal.SIGINT, lambda *a: held.append(a))
        try:
            names = sorted(os.listdir(self.staging))
            with contextlib.suppress(FileNotFoundError):
                os.unlink(os.path.join(self.path, MARKER))
            for name in SET_FILES:
                if name not in names:
                    with contextlib.suppress(FileNotFoundError):
                        os.unlink(os.path.join(self.path, name))
            for name in names:
                os.replace(os.path.join(self.staging, name), os.path.join(self.path, name))
            marker = dict(status=status, files=names, written=_now(), **(extra or {}))
            tmp = os.path.join(self.staging, MARKER)
            with open(tmp, "w") as f:
                json.dump(marker, f, indent=2)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, os.path.join(self.path, MARKER))
            os.rmdir(self.staging)
        finally:
            signal.signal(signal.SIGINT, old)
        if held:
            raise KeyboardInterrupt
        return names

    def close(self):
        shutil.rmtree(self.staging, ignore_errors=True)
        os.close(self._fd)


def _holder(raw: bytes) -> str:
    try:
        h = json.loads(raw.decode())
        return f"process {h['pid']} on {h['host']}, since {h['since']}"
    except (ValueError, KeyError, TypeError):
        return "a process that left no details"


def _now():
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def _write_json(path, data):
    with open(path, "w") as f:
        json.dump(data, f, indent=2)


def configure(args):
    """The process settings, before the first computation (XLA reads its flags once)."""
    hj.prefer_sequential_scheduler()
    if not args.xla_default_emitters and args.ensemble <= 32:
        hj.prefer_compile_speed()
    if not args.xla_threads:
        hj.prefer_single_thread()
    if not args.no_native_loops:
        hj.prefer_native_loops()
    hj.enable_x64()


def vehicle(p, args):
    """``(vehicle, its label)``: ``--vehicle``'s file, else the controller's preset; a file
    ``hj.load_vehicle`` refuses is ``p.error``."""
    if args.vehicle is None:
        preset = "parker2007" if args.controller == "feedback_linearization" else "three_mode"
        return hj.presets.get(preset), preset
    try:
        return hj.load_vehicle(args.vehicle), args.vehicle
    except (OSError, ValueError, TypeError) as err:
        p.error(f"--vehicle {args.vehicle}: {' '.join(str(err).split())}")


def main(p: argparse.ArgumentParser, args: argparse.Namespace, *, cache_dir=None) -> int:
    """Run the job for the checked arguments ``args`` of ``p`` (:func:`hsvjax_cli.tune.parse_args`).

    Refused before anything is written (``p.error``, exit status 2): ``--resume`` without a
    checkpoint, an unwritable ``--out``, a ``--vehicle`` file ``hj.load_vehicle`` refuses and
    ``--gains`` names the controller does not have. ``cache_dir``: JAX's compilation cache
    (default ``$JAX_COMPILATION_CACHE_DIR`` or ``.jax_cache`` in the working directory). Returns
    the exit status: 0, 1 (another job holds ``--out``) or 130 (interrupted).
    """
    if args.resume and not os.path.isfile(os.path.join(args.out, CHECKPOINT)):
        p.error(f"--resume: there is no {CHECKPOINT} in --out {args.out} to go on from.")
    built = None
    if args.vehicle is not None or args.start_gains is not None:
        configure(args)
        veh, label = vehicle(p, args)
        built = (veh, label, *build(args, veh))
        if args.start_gains is not None:
            ctrl, space, scenario = built[2:]
            try:
                space = space.with_initial(args.start_gains)
            except ValueError as err:
                p.error(f"--gains {args.gains}: {' '.join(str(err).split())}")
            built = (veh, label, ctrl, space, scenario)
    try:
        out = OutputFolder(args.out)
    except BlockingIOError as err:
        print(f"{p.prog}: {err}", file=sys.stderr)
        return 1
    except OSError as err:
        p.error(f"--out {args.out}: cannot write there ({err.strerror or err}).")
    try:
        return run(args, out, cache_dir=cache_dir, built=built)
    finally:
        out.close()


def run(args, out, *, cache_dir=None, built=None):
    if built is None:
        configure(args)
        veh, preset = vehicle(None, args)
        ctrl, space, scenario = build(args, veh)
    else:
        veh, preset, ctrl, space, scenario = built
    hj.enable_compilation_cache(cache_dir)

    key = jax.random.key(args.seed)
    obj, held = objective(args, veh, scenario, key)
    problem = tu.Problem(space, ctrl, obj)
    print(
        f"Tuning {args.controller} on {scenario.name} ({scenario.duration:g} s, {preset}); objective "
        f"{args.objective}"
        + (f" over {args.ensemble} vehicles (±{100 * args.rel:g} %)" if held is not None else "")
        + f"; free gains {', '.join(space.free)}; {args.method}, {args.steps} steps"
        + (" (resumed)" if args.resume else "")
        + ".",
        flush=True,
    )

    t0 = time.perf_counter()
    optimizer = tu.default_optimizer(args.lr) if args.method == "adam" else optax.lbfgs()
    # Auto's forward-mode limit follows the native-loops setting chosen above (see tu.Auto)
    max_forward = tu.RUNTIME_MAX_FORWARD if args.no_native_loops else tu.NATIVE_MAX_FORWARD
    gradient = dict(
        auto=tu.Auto(max_forward=max_forward), forward=tu.Forward(), reverse=tu.Auto(max_forward=0)
    )[args.gradient]
    res = tu.optimize(
        problem,
        optimizer,
        steps=args.steps,
        patience=args.patience,
        key=key,
        starts=args.starts,
        progress=not args.no_progress,
        gradient=gradient,
        checkpoint=os.path.join(out.path, CHECKPOINT),
        resume=args.resume,
        interruptible=True,
    )
    wall = time.perf_counter() - t0
    interrupted = res.stopped == "interrupted"
    before = {k: np.asarray(v) for k, v in space.initial.items()}
    n_iter = len(res.history.evals)
    if interrupted and not res.history.cost:
        print(
            f"\ninterrupted before the first evaluation: nothing to save; {args.out} is left as "
            "it was.",
            flush=True,
        )
        return 130
    if interrupted:
        print(
            f"\ninterrupted after {n_iter} iterations: writing the best gains so far "
            f"(cost {res.cost:.5g}) to {args.out}",
            flush=True,
        )
    else:
        print(
            f"\ncost {res.initial_gains_cost:.5g} (starting gains) -> {res.cost:.5g} (tuned) in "
            f"{len(res.history.cost)} evaluations, {wall:.0f} s (stopped: {res.stopped})"
        )
    fmt = lambda g: ", ".join(
        f"{k}={np.array2string(np.asarray(v), precision=4)}" for k, v in g.items()
    )
    print("  before:", fmt(before))
    print("  after: ", fmt(res.gains))
    finite = lambda x: float(x) if math.isfinite(float(x)) else None
    report = dict(
        controller=args.controller,
        scenario=scenario.name,
        duration=scenario.duration,
        objective=args.objective,
        ensemble=args.ensemble,
        rel=args.rel,
        beta=args.beta,
        seed=args.seed,
        method=args.method,
        steps=args.steps,
        starts=args.starts,
        iterations=n_iter,
        stopped=res.stopped,
        interrupted=interrupted,
        resumed=args.resume,
        # the cost of gains_before (with --starts the gradient steps may start elsewhere: that
        # cost is cost_start)
        cost_before=finite(res.initial_gains_cost),
        cost_start=finite(res.initial_cost),
        cost_after=finite(res.cost),
        wall_s=wall,
        gains_before={k: v.tolist() for k, v in before.items()},
        gains_after={k: np.asarray(v).tolist() for k, v in res.gains.items()},
    )
    if args.vehicle is not None:
        report["vehicle_file"] = args.vehicle
    if args.gains is not None:
        report["start_gains_file"] = args.gains
    sims = None
    if interrupted:
        report["skipped"] = "held-out and before/after evaluations (interrupted)"
    else:
        try:
            sims = evaluate_before_after(
                args, veh, ctrl, space, scenario, obj, held, before, res, report
            )
        except KeyboardInterrupt:
            interrupted = True
            report.update(
                interrupted=True,
                skipped="part of the held-out and before/after evaluations (interrupted)",
            )
            print("\ninterrupted during the evaluations: writing what is done", flush=True)
            sims = None
    # the set: every file to the staging folder, then renamed into place together
    # a self-describing gains file: hj.tuning.load_gains rebuilds the tuned controller from it
    res.save(
        out.staging,
        space,
        family=FAMILY[args.controller],
        vehicle=veh,
        scenario=scenario,
        key=args.seed,
    )
    _write_json(out.file("report.json"), report)
    try:
        if res.history.cost:
            plot_convergence(res, out.file("convergence.png"), args.starts)
        if sims is not None:
            plot_before_after(sims["before"], sims["after"], scenario, out.file("before_after.png"))
    except KeyboardInterrupt:  # the plots are the set's least part: keep the numbers
        interrupted = True
        for name in ("convergence.png", "before_after.png"):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(out.file(name))
    status = "interrupted" if interrupted else "complete"
    try:
        names = out.commit(status, dict(stopped=res.stopped, iterations=n_iter))
    except KeyboardInterrupt:  # held back while committing: the set is whole
        names, interrupted = sorted(SET_FILES), True
    print(f"\nwrote {args.out}/{', '.join(names)} and {MARKER} ({status})")
    if interrupted:
        print(f"  interrupted: the best gains so far are in {args.out}/gains.json", flush=True)
        return 130
    return 0


def evaluate_before_after(args, veh, ctrl, space, scenario, obj, held, before, res, report):
    """Held-out costs, the Lyapunov criterion or the nominal simulations before and after (the
    report's numbers); returns the two simulations (None for the Lyapunov objective)."""
    if held is not None:
        hp = tu.Problem(space, ctrl, held)
        hb, ha = tu.evaluate(hp, before), tu.evaluate(hp, res.gains)
        n_held = held.vehicles.m.shape[0]
        print(
            f"  held-out ensemble ({n_held} vehicles, hard saturation): cost {hb:.5g} -> {ha:.5g}"
        )
        report.update(heldout_before=hb, heldout_after=ha)
        for lab, g in (("before", before), ("after", res.gains)):
            c = space.apply_fn(ctrl, {k: jnp.asarray(v) for k, v in g.items()})
            ens = hj.simulate_ensemble(held.vehicles, c, scenario)  # hard saturation
            ok = np.asarray(ens.ok)
            report[f"heldout_departed_{lab}"] = int((~ok).sum())
            print(
                f"    {lab}: {int((~ok).sum())} of {n_held} held-out vehicles depart (hard saturation)"
            )
    if args.objective == "lyapunov":
        for lab, g in (("before", before), ("after", res.gains)):
            c = obj.report(space.apply_fn(ctrl, {k: jnp.asarray(v) for k, v in g.items()}))
            print(
                f"  criterion {lab}: mean V' = {float(c.mean):.4g}, violations {int(c.violations)} "
                f"(V'>=0 {int(c.n_vdot)}, |de|>20 deg {int(c.n_delta_e)}, alpha_r>10 deg {int(c.n_alpha_r)})"
            )
        return None
    sims = {}
    for lab, g in (("before", before), ("after", res.gains)):
        c = space.apply_fn(ctrl, {k: jnp.asarray(v) for k, v in g.items()})
        sims[lab] = hj.simulate(veh, c, scenario)  # hard saturation, nominal vehicle
        n = summary_numbers(sims[lab], scenario)
        report[f"nominal_{lab}"] = n
        print(
            f"  nominal vehicle, hard saturation, {lab}: "
            + ", ".join(
                f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in n.items()
            )
        )
    if args.controller == "new":
        print_flight_path_response(veh, scenario, before, res.gains, report)
    return sims
