"""Batch uncertainty sweeps: N closed-loop runs over sampled vehicles, chunked, resumable, on disk.

``hj.sweep(veh, ctrl, scenario, model, n=3000, key=key, path="runs/fpa_step_new_2pct")`` draws sample
``i`` of the uncertainty model from ``(key, i)`` only, flies the controller on the perturbed plant
through the scenario, and writes the results to the folder ``path``:

* ``manifest.json`` — what the sweep is (n, key data, chunk size, scenario, controller, vehicle,
  model, outputs, solver options, fingerprints of every number involved; of the controller its
  arrays, its static structure and the source of its classes; a fingerprint of hsvjax's code and
  the hsvjax/JAX/diffrax versions) and ``fingerprint``, a hash of all of it. A call on an existing
  folder whose manifest differs — also when only the code or a version changed — is refused with
  a ``ValueError`` naming the differences (``overwrite=True`` discards the old results).
* ``nominal.npz`` — the nominal run (every input at its nominal value), for the ±5/10/20 % bands.
* ``chunk_00000.npz``, ... — one file per chunk of ``chunk_size`` samples: ``index`` (sample
  numbers), ``params`` (``(m, k)``, columns ``param_names``), ``result`` (:class:`hsvjax.SimResult`
  code, 0 = successful), ``t_end`` (s), ``num_steps``, ``final_<var>`` (value at the end of the
  scenario; NaN where the run stopped early; :class:`SweepResult` sets it to NaN for every failed
  run, e.g. a failed trim) and ``traj_<var>`` (``(m, n_save)`` on the common grid ``ts``).
  Every chunk also carries the sweep's ``fingerprint`` and ``identity`` (the manifest's identity
  entries as JSON), so a file copied in from another sweep is recognised: a sweep renames it
  ``<name>.foreign-<time>`` (kept) and computes it again; :func:`load_sweep` refuses the folder
  with a ``ValueError`` naming the file and what differs.
  Each file is written to a temporary file (:mod:`tempfile`, ``O_EXCL``, in the folder) and
  renamed (``os.replace``), so a killed sweep leaves only whole chunks; a restart skips them and
  gives the same numbers as an uninterrupted run.
  A chunk that cannot be read back (truncated copy, full disk, wrong shapes, not a regular file)
  is renamed ``<name>.damaged-<time>`` (kept) and computed again; :func:`load_sweep` leaves it out
  with a warning (``damaged``).
* ``.lock`` — held (``fcntl.flock``) while a sweep writes the folder: a second sweep on the same
  folder is refused with a ``RuntimeError`` naming the writer; a lock whose process no longer runs
  is taken over, by one process only.
  A folder of another format (``format`` in the manifest) or with a damaged manifest (unparsable,
  nested too deeply, counts that do not add up, not a regular file) is refused with a
  ``ValueError`` naming the file and left as it is. Only regular files are opened (a FIFO or a
  symbolic link in place of a file is refused or set aside, never waited on or written through),
  and the work of reading a folder is bounded by the files in it, whatever the manifest says.

Every file is plain ``numpy.savez`` / JSON: ``np.load(path / "chunk_00000.npz")`` reads it without
hsvjax. Units of the saved variables: angles in degrees, V in ft/s, h in ft, Q in deg/s, Mach and Φ
dimensionless (also listed in the manifest's ``units``).

Where chunks run: in this process by default, one chunk per CPU core at a time (``threads``; each
chunk is one vmapped, compiled call, run from its own Python thread, so the cores work together;
``benchmarks/sweep_scale.py`` measures the rate); on a ``dask.distributed`` cluster
when ``client=`` is given — every remaining chunk becomes one task that recomputes its samples from
``(key, chunk)`` and returns arrays, and this process writes the files as tasks finish. Worker
processes switch JAX to float64 inside the task. The threads already keep the cores of one machine
busy; Dask is the route to several machines.
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import pathlib
import pickle
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._config import pool_size as _xla_pool_size
from ._dynamics import AbstractSaturation, HardClip, _saturation_key, as_saturation
from ._simulate import simulate_ensemble
from ._sweep_store import (
    _CHUNK_NAME,
    _VARS,
    DEFAULT_TRAJECTORIES,
    VARIABLES,
    SweepResult,
    _chunk_identity,
    _chunk_path,
    _compatible,
    _FolderLock,
    _key_data,
    _leftover_temporaries,
    _load_manifest,
    _manifest,
    _package_code_fingerprint,
    _present_chunks,
    _read_chunk,
    _set_aside,
    _suppress_oserror,
    _versions,
    _write_atomic,
)
from .uncertainty.samplers import AbstractSampler, MonteCarlo

# Saved variables: name -> (function of a Simulation, unit).


# ---- the computation of one chunk (pure; runs in this process or in a Dask worker) ---------------


@eqx.filter_jit
def _sample_rows_mc(model, key_data, indices):
    return model.sample_batch(jax.random.wrap_key_data(key_data), indices)


def _sample_rows(model, key_data, indices, n, sampler):
    """Rows ``indices`` of the sweep's table (those ``>= n`` pad the last chunk: any row)."""
    if sampler is None or isinstance(sampler, MonteCarlo):
        return _sample_rows_mc(model, key_data, indices)
    key = jax.random.wrap_key_data(jnp.asarray(key_data, dtype=jnp.uint32))
    return model.sample_batch(key, jnp.minimum(indices, n - 1), n=n, sampler=sampler)


def _simulate_rows(veh, ctrl, scenario, model, values, opts, traj):
    # The model's inputs only (its name and distributions do not enter the compiled program).
    return _simulate_inputs(veh, ctrl, scenario, model.inputs, values, opts, traj)


@eqx.filter_jit
def _simulate_inputs(veh, ctrl, scenario, inputs, values, opts, traj):
    from .uncertainty import apply_inputs

    vb = jax.vmap(lambda v: apply_inputs(inputs, veh, v))(values)
    kw = dict(opts)
    batch_size = kw.pop("batch_size")
    res = simulate_ensemble(vb, ctrl, scenario, batch_size=batch_size, **kw)
    out = {"result": res.result._value, "t_end": res.t_end, "num_steps": res.num_steps}
    for name, (fn, _) in _VARS.items():
        series = fn(res)
        out["final_" + name] = series[:, -1]
        if name in traj:
            out["traj_" + name] = series
    return out


def _compute_chunk(veh, ctrl, scenario, model, key_data, n, chunk_size, sampler, chunk, opts, traj):
    """Samples ``chunk * chunk_size ...`` (the last chunk is padded with indices >= n, computed and
    dropped, so every chunk has the same shape and reuses one compiled program)."""
    start = chunk * chunk_size
    m = min(chunk_size, n - start)
    indices = jnp.arange(start, start + chunk_size)
    values = _sample_rows(model, jnp.asarray(key_data, dtype=jnp.uint32), indices, n, sampler)
    out = _simulate_rows(veh, ctrl, scenario, model, values, opts, traj)
    out = {k: np.asarray(v)[:m] for k, v in out.items()}
    out["index"] = np.arange(start, start + m)
    out["params"] = np.asarray(values)[:m]
    return out


def _numpy_tree(tree):
    return jax.tree_util.tree_map(lambda x: np.asarray(x) if eqx.is_array(x) else x, tree)


def _dask_task(payload: bytes, chunk: int, cache_dir, expect=None):
    """A Dask task: float64 first, then unpickle the (numpy) inputs and compute one chunk.
    ``expect``: the client's ``(versions, code fingerprint)``; a worker whose own differ refuses,
    naming them (its chunks would not be the sweep the manifest describes)."""
    if expect is not None:
        versions, code = expect
        mine = _versions()
        diffs = [
            f"{k} {mine.get(k)} (worker) vs {v} (client)"
            for k, v in versions.items()
            if mine.get(k) != v
        ]
        if _package_code_fingerprint() != code:
            diffs.append("hsvjax's source differs from the client's")
        if diffs:
            import socket

            raise RuntimeError(
                f"sweep: the Dask worker on {socket.gethostname()} runs other software than the "
                "client: " + "; ".join(diffs) + ". Install the client's versions on every worker."
            )
    jax.config.update("jax_enable_x64", True)
    if cache_dir:
        jax.config.update("jax_compilation_cache_dir", cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    veh, ctrl, scenario, model, key_data, n, chunk_size, sampler, opts, traj = pickle.loads(payload)
    to_jax = lambda t: jax.tree_util.tree_map(
        lambda x: jnp.asarray(x) if isinstance(x, np.ndarray) else x, t
    )
    veh, ctrl, scenario, model = to_jax((veh, ctrl, scenario, model))
    return _compute_chunk(
        veh, ctrl, scenario, model, key_data, n, chunk_size, sampler, chunk, opts, traj
    )


# ---- the driver ---------------------------------------------------------------------------------


def sweep(
    veh,
    ctrl,
    scenario,
    model,
    *,
    n: int,
    key,
    path,
    sampler: AbstractSampler | None = None,
    chunk_size: int = 256,
    batch_size: int | None = None,
    client=None,
    threads: int | None = None,
    trajectories=DEFAULT_TRAJECTORIES,
    saturation: AbstractSaturation | str = HardClip(),
    rtol: float = 1e-7,
    atol: float = 1e-7,
    max_steps: int = 100_000,
    max_chunks: int | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> SweepResult:
    """Run ``n`` closed-loop simulations of ``ctrl`` on ``model``-perturbed copies of ``veh``
    through ``scenario``, writing the results to the folder ``path`` (see the module docstring).

    Arguments:
        veh: the nominal plant (:class:`hsvjax.Vehicle`); the controller keeps its own design data.
        ctrl: a controller, e.g. ``hj.controllers.Hierarchical.new(veh)``.
        scenario: a :class:`hsvjax.scenarios.Scenario` (e.g. ``hj.scenarios.get("fpa_step")``).
        model: an :class:`hsvjax.uncertainty.Model` (e.g. ``hj.uncertainty.table_5_1("2%")``).
        sampler: how the sample table is drawn (:mod:`hsvjax.uncertainty.samplers`): default
            ``MonteCarlo()``; ``Sobol()`` or ``LatinHypercube()`` for quasi-random rows (row ``i``
            from ``(key, i, n)``; the manifest records the sampler).
        n: number of samples. key: a ``jax.random.key`` (or raw uint32 key data); sample ``i`` is
            drawn from ``(key, i)`` alone (Monte Carlo; ``(key, i, n)`` for a quasi-random
            ``sampler``).
        path: the results folder (created). An existing folder is resumed when its manifest
            matches, else refused (``ValueError``), also when only the code changed (the
            controller's classes, hsvjax, the JAX or diffrax version); ``overwrite=True`` deletes
            its chunks first.
        chunk_size: samples per chunk (the unit of work, of memory and of a file). Memory is bounded
            by one chunk (a few hundred kB per sample) whatever ``n`` is.
        batch_size: members vmapped together inside a chunk (default ``min(chunk_size, 256)``).
        client: a ``dask.distributed.Client``; chunks then run as tasks on its workers.
        threads: without a client, how many chunks run at once in this process, each from its own
            thread (the compiled chunk program releases the GIL, so each keeps a core busy). Default
            None: one per CPU core available to the process, or 1 when XLA's thread pool has one
            thread (:func:`hsvjax.prefer_single_thread`: the chunks would queue for it; more
            threads then warn). 1 runs them one after another. The numbers do not depend on it;
            memory grows by one chunk per thread.
        trajectories: variables saved on the time grid (of ``VARIABLES``); final values of all
            variables are always saved.
        saturation, rtol, atol, max_steps: passed to :func:`hsvjax.simulate`.
        max_chunks: compute at most this many new chunks in this call, then return (a deliberate
            interruption; call again to go on).
        progress: show a tqdm bar (runs/s and ETA).

    Returns a :class:`SweepResult` of everything in the folder. Failed runs are kept, flagged
    (``result`` != 0, finals NaN) and counted; statistics (:mod:`hsvjax.stats`) exclude them.
    """
    if threads is not None and (
        isinstance(threads, bool) or int(threads) != threads or threads < 1
    ):
        raise ValueError(f"sweep: threads must be a positive integer or None, got {threads!r}.")
    if n < 1 or chunk_size < 1:
        raise ValueError(
            f"sweep: n and chunk_size must be >= 1 (got n={n}, chunk_size={chunk_size})."
        )
    traj = tuple(trajectories)
    bad = [v for v in traj if v not in _VARS]
    if bad:
        raise ValueError(f"sweep: unknown trajectory variables {bad}; choose from {VARIABLES}.")
    model.check(veh)  # an input past the end of the vehicle's arrays: refused before any work
    model.check_sampler(sampler)  # before any work
    batch_size = int(batch_size or min(chunk_size, 256))
    opts = dict(
        batch_size=batch_size,
        saturation=_saturation_key(as_saturation(saturation, "sweep")),
        rtol=float(rtol),
        atol=float(atol),
        max_steps=int(max_steps),
    )
    key_data, key_impl = _key_data(key)
    # Canonical float64/int arrays (no weak types), exactly as a Dask worker rebuilds them, so both
    # compile the same program (and a worker can load it from the persistent compilation cache).
    veh, ctrl, scenario, model = jax.tree_util.tree_map(
        lambda x: jnp.asarray(np.asarray(x)) if eqx.is_array(x) else x, (veh, ctrl, scenario, model)
    )
    path = pathlib.Path(path)
    path.mkdir(parents=True, exist_ok=True)
    manifest = _manifest(
        veh, ctrl, scenario, model, key_data, key_impl, n, chunk_size, opts, traj, sampler
    )
    with _FolderLock(path):
        _run_sweep(
            path,
            manifest,
            (veh, ctrl, scenario, model, key_data, n, chunk_size, sampler),
            opts,
            traj,
            client,
            max_chunks,
            progress,
            overwrite,
            _default_threads() if threads is None else _checked_threads(int(threads)),
        )
    return SweepResult(path)


def _default_threads() -> int:
    """One chunk thread per core, or 1 when XLA's pool has one thread: the chunks would only
    queue for it (``benchmarks/sweep_scale.py`` compares the two)."""
    return 1 if _xla_pool_size() == 1 else _cores()


def _checked_threads(threads: int) -> int:
    if threads > 1 and _xla_pool_size() == 1:
        warnings.warn(
            f"sweep: threads={threads}, but XLA's CPU thread pool has one thread (PJRT_NPROC or "
            "NPROC is 1, e.g. from hj.prefer_single_thread()), so the chunks run one at a time. "
            "To use the cores, leave PJRT_NPROC unset in this process, or pass a Dask client.",
            stacklevel=3,
        )
    return threads


def _cores() -> int:
    """CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _run_local(compute, todo, threads, done):
    """``compute(c)`` for every chunk ``c`` of ``todo``, ``threads`` at a time, calling
    ``done(c, out)`` in this thread as each finishes. The first chunk runs alone, so that the
    chunk program is compiled once, not once per thread."""
    if threads <= 1 or len(todo) <= 1:
        for c in todo:
            done(c, compute(c))
        return
    done(todo[0], compute(todo[0]))
    ex = concurrent.futures.ThreadPoolExecutor(min(threads, len(todo) - 1))
    try:
        futures = {ex.submit(compute, c): c for c in todo[1:]}
        for fut in concurrent.futures.as_completed(futures):
            done(futures[fut], fut.result())
    finally:
        # an error (or an interrupt) stops the chunks not yet started; running ones finish
        ex.shutdown(wait=True, cancel_futures=True)


def _run_sweep(path, manifest, args, opts, traj, client, max_chunks, progress, overwrite, threads):
    """The body of :func:`sweep`, run while holding the folder's lock."""
    veh, ctrl, scenario, model, key_data, n, chunk_size, sampler = args
    mpath = path / "manifest.json"
    n_chunks = manifest["n_chunks"]
    if overwrite and os.path.lexists(mpath):
        for entry in os.scandir(path):
            if _CHUNK_NAME.fullmatch(entry.name) or entry.name in ("nominal.npz", "manifest.json"):
                with _suppress_oserror():
                    os.unlink(entry.path)
    if os.path.lexists(mpath):
        old = _load_manifest(path, own_fingerprint=False)  # the differences are named below
        diffs = _compatible(old, manifest)
        if diffs:
            code = [d for d in diffs if d.startswith(("code.", "versions.", "controller.code"))]
            raise ValueError(
                f"sweep: {path} already holds a different sweep, so it cannot be resumed "
                "with these settings:\n  "
                + "\n  ".join(diffs)
                + (
                    "\nThe code that computes the runs changed (controller classes, hsvjax or "
                    "its JAX/diffrax versions): the new runs would not be comparable with the "
                    "old ones."
                    if code
                    else ""
                )
                + "\nUse another path, or overwrite=True to discard the old results."
            )
        if old != manifest:  # result codes appended by a newer hsvjax: record them
            _write_atomic(mpath, lambda f: f.write(json.dumps(manifest, indent=1).encode()))
    else:
        _write_atomic(mpath, lambda f: f.write(json.dumps(manifest, indent=1).encode()))
    for p in _leftover_temporaries(path):  # of killed writes (the lock excludes live writers)
        with _suppress_oserror():
            p.unlink()
    ident = _chunk_identity(manifest)

    def save(c, out):
        _write_atomic(_chunk_path(path, c), lambda f: np.savez(f, **out, **ident))

    def check(file, rows, first=None):
        """Set a damaged or foreign file aside (kept); True when it can be used."""
        got = _read_chunk(file, rows, manifest, first)
        if got.foreign:
            _set_aside(
                file,
                "written by another sweep (" + "; ".join(got.foreign[:3]) + ")",
                "foreign",
            )
        elif got.data is None:
            _set_aside(file, f"damaged: {got.damaged}")
        return got.data is not None

    nom = path / "nominal.npz"
    if not (os.path.lexists(nom) and check(nom, 1)):
        values = jnp.broadcast_to(model.nominal(), (chunk_size, len(model)))
        out = _simulate_rows(veh, ctrl, scenario, model, values, opts, traj)
        out = {k: np.asarray(v)[:1] for k, v in out.items()}
        out["params"] = np.asarray(values)[:1]
        _write_atomic(nom, lambda f: np.savez(f, **out, **ident))

    rows = lambda c: min(chunk_size, n - c * chunk_size)
    # a damaged chunk (truncated copy, disk full) or one of another sweep is kept aside and redone
    present = {
        c
        for c, file in _present_chunks(path, n_chunks).items()
        if check(file, rows(c), c * chunk_size)
    }
    missing = [c for c in range(n_chunks) if c not in present]
    todo = missing if max_chunks is None else missing[: max(0, int(max_chunks))]
    done = n - sum(rows(c) for c in missing)
    bar = None
    if progress and todo:
        from tqdm.auto import tqdm

        bar = tqdm(total=n, initial=done, unit="run", desc=f"sweep {path.name}", smoothing=0.1)
    try:
        if client is None:

            def done(c, out):
                save(c, out)
                if bar is not None:
                    bar.update(len(out["index"]))

            _run_local(lambda c: _compute_chunk(*args, c, opts, traj), todo, threads, done)
        else:
            from distributed import as_completed

            payload = pickle.dumps(
                _numpy_tree((veh, ctrl, scenario, model))
                + (key_data, n, chunk_size, sampler, opts, traj)
            )
            cache_dir = jax.config.jax_compilation_cache_dir
            expect = (manifest["versions"], manifest["code"]["hsvjax"])
            payload_f = client.scatter(payload, broadcast=True)
            futures = {
                client.submit(_dask_task, payload_f, c, cache_dir, expect, pure=False): c
                for c in todo
            }
            for fut in as_completed(futures):
                c = futures[fut]
                out = fut.result()
                save(c, out)
                if bar is not None:
                    bar.update(len(out["index"]))
                fut.release()
    finally:
        if bar is not None:
            bar.close()
