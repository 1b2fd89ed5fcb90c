"""Helpers the benchmark scripts share: target marks, machine load, peak memory, the XLA scheduler
setting and the ``--single-thread`` option."""

import os
import resource
import sys


def mark(ok: bool) -> str:
    """How a measurement compares with its target."""
    return "meets target" if ok else "MISSES target"


def load() -> str:
    """The machine's load average (other jobs on the cores inflate wall times)."""
    try:
        return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return ""


def maxrss_mib() -> float:
    """Peak resident memory of this process (MiB; ``ru_maxrss`` is KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def maxrss_gb() -> tuple[float, float]:
    """Peak resident memory (GiB) of this process and of its finished children (e.g. Dask workers)."""
    self_ = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return self_ / 2**20, kids / 2**20


SINGLE_THREAD_HELP = (
    "call hj.prefer_single_thread() first: one XLA thread (default: XLA's thread pool)"
)


def sequential_scheduler() -> None:
    """``hj.prefer_sequential_scheduler()``, as hsvjax's programs are meant to run, unless the
    environment sets ``HSVJAX_XLA_DEFAULTS=0`` (to time XLA's own scheduler against it); call it
    before the script's first computation (XLA reads its flags once)."""
    if os.environ.get("HSVJAX_XLA_DEFAULTS") != "0":
        import hsvjax as hj

        hj.prefer_sequential_scheduler()


def single_thread_from_argv() -> None:
    """``hj.prefer_single_thread()`` when the command line has ``--single-thread``; call it at
    import, before the script's first computation (XLA sizes its pool when the backend starts)."""
    if "--single-thread" in sys.argv[1:]:
        import hsvjax as hj

        hj.prefer_single_thread()


def report_pool(single_thread: bool) -> None:
    """Print XLA's pool setting, and say so when ``--single-thread`` did not take effect."""
    if single_thread and os.environ.get("PJRT_NPROC") != "1":
        print("prefer_single_thread() did not apply (PJRT_NPROC or NPROC set, or another jaxlib)")
    print(f"XLA thread pool: PJRT_NPROC={os.environ.get('PJRT_NPROC', 'unset')}")
