"""Shared test set-up: float64, fixed keys, session-scoped vehicles and trims (compiled once)."""

import os
import pathlib

import jax

jax.config.update("jax_enable_x64", True)
_cache = pathlib.Path(__file__).resolve().parent.parent / ".jax_cache"
jax.config.update("jax_compilation_cache_dir", os.environ.get("HSVJAX_JAX_CACHE", str(_cache)))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

import pytest  # noqa: E402

import hsvjax as hj  # noqa: E402

# Before the first computation (XLA reads its flags once), the settings hsvjax's programs run
# with; the notebook kernels and child processes started by the tests inherit them through
# XLA_FLAGS. XLA's CPU scheduler without its concurrency optimisation
# (hj.prefer_sequential_scheduler), as the scripts and notebooks use it.
hj.prefer_sequential_scheduler()
# The suite is compile-bound: XLA's classic CPU kernel emitters compile these programs faster
# (hj.prefer_compile_speed explains the trade-off: vmapped ensembles run slower with them, so the
# benchmarks keep XLA's).
hj.prefer_compile_speed()
# Each test runs small programs one at a time, and pytest-xdist already puts one worker on each
# core: XLA's own thread pool would only add hand-offs between threads (hj.prefer_single_thread).
hj.prefer_single_thread()

NOMINAL = dict(h=85_000.0, V=7702.0808)


@pytest.fixture(scope="session")
def key():
    return jax.random.key(20261214)


@pytest.fixture(scope="session")
def parker():
    return hj.presets.parker2007()


@pytest.fixture(scope="session")
def three():
    return hj.presets.three_mode()


@pytest.fixture(scope="session")
def nominal_condition():
    return hj.FlightCondition(**NOMINAL)


@pytest.fixture(scope="session")
def parker_trim(parker, nominal_condition):
    return hj.trim(parker, nominal_condition)


@pytest.fixture(scope="session")
def three_trim(three, nominal_condition):
    return hj.trim(three, nominal_condition)


#: Notebooks by their time in the suite, slowest first (CI, 2 cores); others run after these.
SLOW_NOTEBOOKS = (
    "frequency_domain",
    "gain_scheduling",
    "parker_climb",
    "thermoelastic_rise",
    "fpa_step",
    "adaptive_backstepping",
    "output_feedback",
    "uncertainty",
    "zero_maps",
)


def _notebook_rank(item):
    for i, name in enumerate(SLOW_NOTEBOOKS):
        if f"[{name}.ipynb]" in item.nodeid:
            return i
    return len(SLOW_NOTEBOOKS)


def pytest_collection_modifyitems(config, items):
    """With pytest-xdist's ``--dist loadgroup``: keep each test file on one worker (its module
    fixtures compile once) but give every notebook its own group, so the notebooks, the slowest
    tests, spread over the workers. The notebooks go first, slowest first, and pyproject's
    ``--no-loadscope-reorder`` keeps that order (xdist would otherwise put the groups with the
    most tests first, and the one-test notebook groups last, leaving one worker idle at the end
    while the other runs the last notebooks)."""
    is_notebook = lambda item: item.nodeid.split("::")[0].endswith("test_notebooks.py")
    # a stable sort: the other tests keep their order
    items.sort(key=lambda item: (not is_notebook(item), _notebook_rank(item)))
    for item in items:
        group = item.nodeid if is_notebook(item) else item.nodeid.split("::")[0]
        item.add_marker(pytest.mark.xdist_group(group))
