"""An opt-in XLA setting for compile-bound work: :func:`prefer_compile_speed`."""

from __future__ import annotations

import importlib.metadata
import os
import warnings

FLAG = "--xla_cpu_use_fusion_emitters=false"
_TESTED = ((0, 10),)  # jaxlib (major, minor) versions the flag was measured on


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
    the newer emitters spend most of the compile time building an MLIR pipeline per fusion.
    Measured on 2 cores, jaxlib 0.10.2, idle machine, back to back: a loop-transfer + disk-margin
    program compiled in 6–8 s instead of 10–11 s; the reverse-mode gradient of Parker et al.'s
    feedback-linearizing controller in 31 s instead of 40 s; a single simulation ran as fast.
    When it does not: vmapped ensembles and sweeps. A 128-member ensemble of the climb ran
    1.36–1.6× slower with it (the newer emitters vectorise the batch better), so the library does
    not set it by default and the benchmarks do not use it.

    Call it at program start, before JAX's first computation (XLA reads ``XLA_FLAGS`` once); it
    warns and does nothing if the backend has already started. It does nothing when ``XLA_FLAGS``
    already sets the option (your choice stands) and on jaxlib versions other than the one it was
    measured on (0.10), since XLA aborts on a flag it does not know. Subprocesses started later
    (notebook kernels, Dask workers) inherit it. Returns whether the flag was added.

    ``environ`` (default ``os.environ``) and ``version`` (jaxlib ``(major, minor)``, default the
    installed one) are for tests.
    """
    environ = os.environ if environ is None else environ
    version = _jaxlib_version() if version is None else tuple(version)
    if "xla_cpu_use_fusion_emitters" in environ.get("XLA_FLAGS", ""):
        return False  # the user chose
    if version not in _TESTED:
        return False
    if environ is os.environ and _backend_started():
        warnings.warn(
            "prefer_compile_speed: JAX's backend has already started, so XLA_FLAGS is not read "
            "again; call it at program start, before the first computation.",
            stacklevel=2,
        )
        return False
    environ["XLA_FLAGS"] = (environ.get("XLA_FLAGS", "") + " " + FLAG).strip()
    return True
