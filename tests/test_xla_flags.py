"""hj.prefer_compile_speed (hsvjax/_xla_flags.py): the XLA flag is added only on the jaxlib it was
measured on, never over the user's own choice, and too late it warns instead of pretending."""

import os
import pathlib

import jax
import pytest

import hsvjax as hj
from hsvjax import _xla_flags as xf


def test_flag_is_added_on_the_measured_jaxlib_only():
    env = {}
    assert hj.prefer_compile_speed(env, (0, 10))
    assert env["XLA_FLAGS"] == xf.FLAG
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    assert hj.prefer_compile_speed(env, (0, 10))
    assert env["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2 " + xf.FLAG
    for version in ((0, 4), (0, 9), (0, 11), (1, 0)):  # XLA aborts on a flag it does not know
        env = {}
        assert not hj.prefer_compile_speed(env, version)
        assert "XLA_FLAGS" not in env


def test_user_choice_is_kept():
    env = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}
    assert not hj.prefer_compile_speed(env, (0, 10))
    assert env["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=true"


def test_too_late_warns_and_leaves_the_environment(monkeypatch):
    jax.block_until_ready(jax.numpy.zeros(1) + 1)  # the backend has started by now
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    with pytest.warns(UserWarning, match="already started"):
        assert not hj.prefer_compile_speed(version=(0, 10))
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=1"


def test_the_suite_runs_with_it():
    # tests/conftest.py calls hj.prefer_compile_speed() before the first computation
    if xf._jaxlib_version() in xf._TESTED:
        assert xf.FLAG in os.environ.get("XLA_FLAGS", "")


def test_import_defaults_add_their_flags_where_measured():
    both = [xf.SCHEDULER_FLAG, xf.SMALL_LOOP_FLAG]
    env = {}
    assert xf.apply_defaults(env, (0, 10)) == both
    assert env["XLA_FLAGS"] == " ".join(both)
    assert xf.apply_defaults(env, (0, 10)) == []  # once only
    assert env["XLA_FLAGS"] == " ".join(both)
    for version in ((0, 4), (0, 11), (1, 0)):
        env = {}
        assert xf.apply_defaults(env, version) == [] and "XLA_FLAGS" not in env
    env = {"XLA_FLAGS": "--xla_cpu_enable_concurrency_optimized_scheduler=true"}
    assert xf.apply_defaults(env, (0, 10)) == [xf.SMALL_LOOP_FLAG]
    assert env["XLA_FLAGS"] == (
        "--xla_cpu_enable_concurrency_optimized_scheduler=true " + xf.SMALL_LOOP_FLAG
    )
    # XLA keeps one map of backend options: the user's own map stands, not merged with ours
    user = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1024"
    env = {"XLA_FLAGS": user}
    assert xf.apply_defaults(env, (0, 10)) == [xf.SCHEDULER_FLAG]
    assert env["XLA_FLAGS"] == user + " " + xf.SCHEDULER_FLAG
    env = {"HSVJAX_XLA_DEFAULTS": "0"}
    assert xf.apply_defaults(env, (0, 10)) == [] and "XLA_FLAGS" not in env
    # both settings together: each keeps to its own option
    env = {}
    xf.apply_defaults(env, (0, 10))
    assert hj.prefer_compile_speed(env, (0, 10))
    assert env["XLA_FLAGS"] == " ".join(both + [xf.FLAG])


def test_the_suite_runs_with_the_import_defaults():
    # conftest imports hsvjax before the first computation; CI's environment sets no XLA_FLAGS
    flags = os.environ.get("XLA_FLAGS", "")
    if xf._jaxlib_version() in xf._TESTED and os.environ.get("HSVJAX_XLA_DEFAULTS") != "0":
        # added here, or by the process this one inherited its environment from (xdist's
        # controller): either way the options are set
        assert "xla_cpu_enable_concurrency_optimized_scheduler" in flags
        assert xf.SMALL_LOOP_FLAG in flags
        assert set(xf.APPLIED) <= {xf.SCHEDULER_FLAG, xf.SMALL_LOOP_FLAG}


def _compiled_text(n_bytes):
    """XLA's compiled program of a while loop whose carry is ``n_bytes`` of float64."""
    x = jax.numpy.zeros(n_bytes // 8)
    loop = lambda x: jax.lax.fori_loop(0, 50, lambda i, x: jax.numpy.sin(x) + i, x)
    return jax.jit(loop).lower(x).compile().as_text()


def test_small_loops_compile_to_one_function_and_large_ones_do_not():
    # the threshold reaches XLA (an option it did not know would abort, or be ignored): a loop
    # whose body touches about 10 kB is one native function, one touching about 16 MB is left to
    # the runtime
    if xf._jaxlib_version() not in xf._TESTED or xf.SMALL_LOOP_FLAG not in os.environ.get(
        "XLA_FLAGS", ""
    ):
        pytest.skip("hsvjax's XLA defaults are not in effect here")
    assert 'xla_cpu_small_call="true"' in _compiled_text(5_000)
    assert 'xla_cpu_small_call="true"' not in _compiled_text(8_000_000)


def test_single_thread_sets_the_pool_size_where_measured():
    env = {}
    assert hj.prefer_single_thread(env, (0, 10))
    assert env == {xf.THREADS_ENV: "1"}
    for version in ((0, 4), (0, 11), (1, 0)):
        env = {}
        assert not hj.prefer_single_thread(env, version) and env == {}
    for user in ({"PJRT_NPROC": "2"}, {"NPROC": "4"}):  # the user sized the pool: kept
        env = dict(user)
        assert not hj.prefer_single_thread(env, (0, 10))
        assert env == user


def test_single_thread_too_late_warns(monkeypatch):
    jax.block_until_ready(jax.numpy.zeros(1) + 1)  # the backend has started by now
    monkeypatch.delenv("PJRT_NPROC", raising=False)
    monkeypatch.delenv("NPROC", raising=False)
    with pytest.warns(UserWarning, match="already started"):
        assert not hj.prefer_single_thread(version=(0, 10))
    assert "PJRT_NPROC" not in os.environ


def test_the_suite_runs_single_threaded():
    # tests/conftest.py calls hj.prefer_single_thread() before the first computation, unless the
    # environment sized XLA's pool itself
    if xf._jaxlib_version() not in xf._TESTED:
        return
    want = os.environ.get("PJRT_NPROC") or os.environ.get("NPROC")
    assert want
    jax.block_until_ready(jax.numpy.zeros(1) + 1)
    # XLA's intra-op pool, as Linux names its threads (only where /proc lists them)
    tasks = pathlib.Path("/proc/self/task")
    if tasks.is_dir():
        names = []
        for t in tasks.iterdir():
            try:
                names.append((t / "comm").read_text().strip())
            except OSError:  # a thread that ended meanwhile
                pass
        pool = sum(n.endswith("XLAEigen") for n in names)
        assert pool == int(want), names
