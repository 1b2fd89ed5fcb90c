"""The process settings of an hsvjax program, each an explicit call made at program start
(``import hsvjax`` changes nothing in the process): float64 (:func:`enable_x64`), JAX's persistent
compilation cache (:func:`enable_compilation_cache`), and the XLA settings: XLA's CPU scheduler without its concurrency optimisation
(:func:`prefer_sequential_scheduler`, for any hsvjax program), compile-bound work
(:func:`prefer_compile_speed`), small programs run one at a time (:func:`prefer_single_thread`) and
solver loops compiled into one native function each (:func:`prefer_native_loops`).

The measurements behind each choice are in ``benchmarks/README.md`` ("XLA settings")."""

from __future__ import annotations

import importlib.metadata
import os
import warnings

import jax

FLAG = "--xla_cpu_use_fusion_emitters=false"
# XLA's CPU scheduler, by default, orders a program for concurrency, and its runtime then runs
# independent kernels on the thread pool. For the solver loops here (hundreds of tiny kernels per
# step) the hand-offs between threads cost far more than they save.
SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
# XLA's CPU compiler turns a while loop whose body touches fewer bytes than this threshold (and
# calls no custom call, e.g. LAPACK) into one native function: the loop runs without the
# runtime's per-kernel dispatch. XLA's default is 1024 bytes, which no solver loop here is under.
# 10^6 bytes takes the solver loops of a single simulation and of small ensembles (a few
# vehicles, a forward-mode gradient with a few tangents), and leaves large vmapped batches to the
# runtime, whose kernels vectorise them better (see prefer_native_loops).
SMALL_LOOP_BYTES = 1_000_000
SMALL_LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold"
SMALL_LOOP_FLAG = f"--xla_backend_extra_options={SMALL_LOOP_OPTION}={SMALL_LOOP_BYTES}"
# XLA's CPU client sizes its thread pools from these environment variables, in this order (else
# from the core count), when the backend starts; NPROC is the older name.
THREADS_ENV = "PJRT_NPROC"
_THREADS_VARS = ("PJRT_NPROC", "NPROC")
_TESTED = ((0, 10),)  # jaxlib (major, minor) versions the flags were measured on


def _jaxlib_version() -> tuple[int, ...] | None:
    try:
        v = importlib.metadata.version("jaxlib")
    except importlib.metadata.PackageNotFoundError:
        return None
    try:
        return tuple(int(p) for p in v.split(".")[:2])
    except ValueError:
        return None


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # a JAX without that function: assume not started
        return False


def prefer_compile_speed(environ=None, version=None) -> bool:
    """Make XLA's CPU compiler generate fused kernels with its classic LLVM IR emitters instead of
    the newer MLIR fusion emitters (``--xla_cpu_use_fusion_emitters=false`` in ``XLA_FLAGS``).

    When it pays: short, compile-bound work — the test suite, a notebook, one loop transfer or a
    few gradient steps. The programs here are hundreds of small fusions inside solver loops, and
    the newer emitters spend most of the compile time building an MLIR pipeline per fusion; the
    classic ones compile such programs markedly faster and run a single simulation as fast.
    When it does not: vmapped ensembles and sweeps, which run slower with it (the newer emitters
    vectorise the batch better), so the benchmarks do not use it (``benchmarks/compile_flags.py``
    measures both).

    Call it at program start, before JAX's first computation (XLA reads ``XLA_FLAGS`` once); it
    warns and does nothing if the backend has already started. It does nothing when ``XLA_FLAGS``
    already sets the option (your choice stands) and on jaxlib versions other than the one it was
    measured on (0.10), since XLA aborts on a flag it does not know. Subprocesses started later
    (notebook kernels, Dask workers) inherit it. Returns whether the flag was added.

    ``environ`` (default ``os.environ``) and ``version`` (jaxlib ``(major, minor)``, default the
    installed one) are for tests.
    """
    return _add_flag_or_warn(FLAG, "prefer_compile_speed", environ, version)


def prefer_single_thread(environ=None, version=None) -> bool:
    """Run every XLA program of this process on one thread: set ``PJRT_NPROC=1``, the size of
    XLA's CPU thread pools.

    Why. XLA's CPU runtime runs independent kernels of a program on its thread pool whenever
    some buffer of the program exceeds 512 bytes (a threshold compiled into XLA, with no flag).
    hsvjax's programs are solver loops of hundreds of tiny kernels per step: the hand-offs between
    threads cost more than the parallel work saves, so the tuning objective and its gradient run
    faster on one thread, and a large vmapped ensemble gains little from a second thread for
    twice the CPU time (results are identical; ``benchmarks/gradient_cost.py`` and
    ``benchmarks/ensemble_throughput.py --single-thread`` measure it).

    When it does not pay: :func:`hsvjax.sweep` runs chunks from several Python threads to use
    the cores, and with a one-thread pool those chunks run one after the other
    (``benchmarks/sweep_scale.py``; after this call ``hj.sweep`` defaults to one chunk thread).
    Other programs of yours in the process run single-threaded as well (a large matrix product,
    say). So it is for gradient tuning, analyses and other work that runs one
    small program at a time: the main job (``tuning/optimize_gains.py``),
    ``benchmarks/gradient_cost.py`` and the test suite call it; the library does not by default.

    Call it at program start, before JAX's first computation (the pool is sized when the backend
    starts); it warns and does nothing if the backend has already started. It does nothing when
    ``PJRT_NPROC`` or ``NPROC`` is set already (your choice stands) and on jaxlib versions other
    than the one it was measured on (0.10). Subprocesses started later (notebook kernels, Dask
    workers, pytest-xdist workers) inherit it. Returns whether it was set; ``environ`` and
    ``version`` are for tests, as for :func:`prefer_compile_speed`.
    """
    environ = os.environ if environ is None else environ
    version = _jaxlib_version() if version is None else tuple(version)
    if any(k in environ for k in _THREADS_VARS) or version not in _TESTED:
        return False
    if environ is os.environ and _backend_started():
        warnings.warn(
            "prefer_single_thread: JAX's backend has already started, so its thread pools are "
            "sized already; call it at program start, before the first computation.",
            stacklevel=2,
        )
        return False
    environ[THREADS_ENV] = "1"
    return True


def prefer_native_loops(environ=None, version=None) -> bool:
    """Compile each small solver loop into one native function: add :data:`SMALL_LOOP_FLAG`
    (``--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000``) to
    ``XLA_FLAGS``.

    Why. XLA's CPU runtime dispatches every kernel of a loop body separately, and one solver step
    is hundreds of small kernels, so the dispatch, not the arithmetic, sets the cost of a small
    simulation. XLA can instead compile a while loop whose body touches fewer bytes than a
    threshold, and calls no custom call (LAPACK), into one native function. Its own threshold,
    1024 bytes, takes none of hsvjax's solver loops; 10^6 bytes takes those of one simulation and
    of a few vehicles (several times faster, and their gradients too), and leaves large vmapped
    batches to the runtime, whose kernels vectorise them better (a much higher threshold slows
    them down). ``benchmarks/gradient_cost.py`` measures it.

    Why it is not the default. The native loops round some operations differently in the last
    bits from XLA's ordinary kernels (a cost agreed to 2e-10), and a program can mix both: a loop
    that holds a LAPACK call or a vmapped scatter is not converted. Everything that runs a
    computation once is fine. What breaks is recomputation that must repeat the first pass bit
    for bit: diffrax's ``RecursiveCheckpointAdjoint`` with fewer checkpoints than solver steps
    (its default) recomputes the forward pass from checkpoints in the backward pass, and when the
    recomputed steps round differently the adaptive solver can accept a different step. Then the
    gradient is wrong (its forward pass took one step more in the evaluation than in the gradient
    program). Forward mode (``tu.Forward``, ``diffrax.ForwardMode``) and reverse mode with at
    least as many checkpoints as steps (``tu.Reverse(checkpoints=N)``; ``tu.Auto`` sizes them so)
    recompute nothing and give the same gradients as without the flag (to rounding). Under this
    flag :class:`hsvjax.tuning.Auto` should be given
    ``max_forward=hsvjax.tuning.NATIVE_MAX_FORWARD`` (see there why). So call it for tuning through
    :mod:`hsvjax.tuning` and for simulations and sweeps; do not combine it with your own
    ``jax.grad`` through ``hj.simulate`` on diffrax's default checkpoints.

    Call it at program start, before JAX's first computation; it warns and does nothing if the
    backend has already started. It does nothing when ``XLA_FLAGS`` already sets
    ``--xla_backend_extra_options`` (XLA keeps one map of those: add
    ``xla_cpu_small_while_loop_byte_threshold`` to yours) and on jaxlib versions other than the
    one it was measured on (0.10). The main job (``tuning/optimize_gains.py``) calls it. Returns
    whether the flag was added; ``environ`` and ``version`` are for tests.
    """
    return _add_flag_or_warn(SMALL_LOOP_FLAG, "prefer_native_loops", environ, version)


def native_loops_active(environ=None) -> bool:
    """Whether ``XLA_FLAGS`` raises XLA's small-loop threshold (as :func:`prefer_native_loops`
    does), read from the environment of this process."""
    environ = os.environ if environ is None else environ
    return SMALL_LOOP_OPTION in environ.get("XLA_FLAGS", "")


def pool_size(environ=None) -> int | None:
    """The size XLA's CPU client gives its thread pools when ``PJRT_NPROC`` or ``NPROC`` sets it
    (as :func:`prefer_single_thread` does), read as XLA reads them; None: one thread per core."""
    environ = os.environ if environ is None else environ
    for name in _THREADS_VARS:
        try:
            return int(environ[name])
        except (KeyError, ValueError):
            continue
    return None


def _add_flag(flag, environ=None, version=None) -> bool | None:
    """Append ``flag`` to ``XLA_FLAGS``: True if added, False if the user set that option already
    or the jaxlib is not one it was measured on, None if JAX's backend has already started."""
    environ = os.environ if environ is None else environ
    version = _jaxlib_version() if version is None else tuple(version)
    option = flag.lstrip("-").split("=")[0]
    if option in environ.get("XLA_FLAGS", ""):
        return False  # the user chose
    if version not in _TESTED:
        return False
    if environ is os.environ and _backend_started():
        return None
    environ["XLA_FLAGS"] = (environ.get("XLA_FLAGS", "") + " " + flag).strip()
    return True


def _add_flag_or_warn(flag, caller, environ=None, version=None) -> bool:
    """:func:`_add_flag` for the ``prefer_*`` functions: warns (naming ``caller``) and returns False
    when JAX's backend has already started."""
    added = _add_flag(flag, environ, version)
    if added is None:
        warnings.warn(
            f"{caller}: JAX's backend has already started, so XLA_FLAGS is not read again; call "
            "it at program start, before the first computation.",
            stacklevel=3,
        )
        return False
    return added


def prefer_sequential_scheduler(environ=None, version=None) -> bool:
    """Order each XLA program for one thread: add :data:`SCHEDULER_FLAG`
    (``--xla_cpu_enable_concurrency_optimized_scheduler=false``) to ``XLA_FLAGS``.

    Why. XLA's CPU scheduler, by default, orders a program for concurrency, and its runtime then
    runs independent kernels on the thread pool. hsvjax's solver loops are hundreds of tiny kernels
    per step, and the hand-offs between threads cost far more than they save: a single simulation
    or a tuning objective runs markedly faster, and with far less CPU time, without it. Large
    vmapped batches are about even. Results are identical. ``benchmarks/ensemble_throughput.py``
    and ``benchmarks/linearize_batch.py`` measure it (``HSVJAX_XLA_DEFAULTS=0`` makes the benchmark
    scripts skip this call).
    :func:`prefer_native_loops` is faster still for small programs, with a caveat (see there).

    This is the setting to call in any program that runs hsvjax's simulations; the scripts, the
    notebooks and the test suite call it. Earlier versions applied it at ``import hsvjax``; the
    library no longer changes the process at import.

    Call it at program start, before JAX's first computation (XLA reads ``XLA_FLAGS`` once); it
    warns and does nothing if the backend has already started. It does nothing when ``XLA_FLAGS``
    already sets the option (set ``--xla_cpu_enable_concurrency_optimized_scheduler=true`` to keep
    XLA's default) and on jaxlib versions other than the one it was measured on (0.10), since XLA
    aborts on a flag it does not know. Subprocesses started later (notebook kernels, Dask workers)
    inherit it. Returns whether the flag was added; ``environ`` and ``version`` are for tests, as
    for :func:`prefer_compile_speed`.
    """
    return _add_flag_or_warn(SCHEDULER_FLAG, "prefer_sequential_scheduler", environ, version)


def _require_x64():
    if not jax.config.jax_enable_x64:
        raise RuntimeError(
            "hsvjax needs float64 (altitude ~1e5 ft beside angles ~1e-3 rad). Call "
            "hsvjax.enable_x64() or jax.config.update('jax_enable_x64', True) at the start of "
            "your program, before creating any arrays."
        )


def enable_compilation_cache(path=None, min_compile_time: float = 1.0):
    """Use JAX's persistent compilation cache (``path``, default ``$JAX_COMPILATION_CACHE_DIR`` or
    ``.jax_cache`` in the working directory), so repeated runs of a script skip recompilation."""
    path = path or os.environ.get("JAX_COMPILATION_CACHE_DIR", ".jax_cache")
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time))


def enable_x64() -> None:
    """Switch JAX to float64. Call once at program start, before any array is created."""
    jax.config.update("jax_enable_x64", True)
