"""The XLA settings (hsvjax/_config.py): ``import hsvjax`` changes nothing in the process; each
``prefer_*`` flag is added only on the jaxlib it was measured on, never over the user's own choice,
and too late it warns instead of pretending."""

import os
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest

import hsvjax as hj
from hsvjax import _config as xf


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


_IMPORT_CHILD = """
import json, os, sys
before = dict(os.environ)
import hsvjax
import hsvjax.tuning, hsvjax.controllers, hsvjax.plotting
after = dict(os.environ)
changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))
print(json.dumps(changed))
"""


@pytest.mark.slow
def test_import_leaves_the_environment_unchanged():
    # in a fresh process: importing hsvjax (and its subpackages) sets, changes and removes no
    # environment variable (XLA_FLAGS above all); the settings are explicit prefer_* calls
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "PJRT_NPROC", "NPROC")}
    run = subprocess.run(
        [sys.executable, "-c", _IMPORT_CHILD], env=env, capture_output=True, text=True, timeout=600
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.split("\n")[-2] == "[]"


def test_sequential_scheduler_where_measured_and_never_over_the_users_choice():
    env = {}
    assert hj.prefer_sequential_scheduler(env, (0, 10))
    assert env["XLA_FLAGS"] == xf.SCHEDULER_FLAG
    assert not hj.prefer_sequential_scheduler(env, (0, 10))  # once only
    assert env["XLA_FLAGS"] == xf.SCHEDULER_FLAG
    for version in ((0, 4), (0, 11), (1, 0)):
        env = {}
        assert not hj.prefer_sequential_scheduler(env, version) and "XLA_FLAGS" not in env
    env = {"XLA_FLAGS": "--xla_cpu_enable_concurrency_optimized_scheduler=true"}
    assert not hj.prefer_sequential_scheduler(env, (0, 10))
    assert env["XLA_FLAGS"] == "--xla_cpu_enable_concurrency_optimized_scheduler=true"
    # both settings together: each keeps to its own option
    env = {}
    hj.prefer_sequential_scheduler(env, (0, 10))
    assert hj.prefer_compile_speed(env, (0, 10))
    assert env["XLA_FLAGS"] == xf.SCHEDULER_FLAG + " " + xf.FLAG


def test_sequential_scheduler_too_late_warns(monkeypatch):
    jax.block_until_ready(jax.numpy.zeros(1) + 1)
    monkeypatch.setenv("XLA_FLAGS", "")
    with pytest.warns(UserWarning, match="already started"):
        assert not hj.prefer_sequential_scheduler(version=(0, 10))
    assert os.environ["XLA_FLAGS"] == ""


def test_the_suite_runs_with_the_sequential_scheduler():
    # tests/conftest.py calls hj.prefer_sequential_scheduler() before the first computation
    if xf._jaxlib_version() in xf._TESTED:
        # added here, or by the process this one inherited its environment from (xdist's
        # controller): either way the option is set
        assert "xla_cpu_enable_concurrency_optimized_scheduler" in os.environ.get("XLA_FLAGS", "")


def test_native_loops_flag_where_measured_and_never_over_the_users_map():
    env = {}
    assert hj.prefer_native_loops(env, (0, 10)) and xf.native_loops_active(env)
    assert env["XLA_FLAGS"] == xf.SMALL_LOOP_FLAG
    assert not hj.prefer_native_loops(env, (0, 10))  # once only
    for version in ((0, 4), (0, 11), (1, 0)):
        env = {}
        assert not hj.prefer_native_loops(env, version) and "XLA_FLAGS" not in env
    # XLA keeps one map of backend options: the user's own map stands, not merged with ours
    user = "--xla_backend_extra_options=xla_cpu_enable_fast_min_max=1"
    env = {"XLA_FLAGS": user}
    assert not hj.prefer_native_loops(env, (0, 10)) and env["XLA_FLAGS"] == user
    assert not xf.native_loops_active(env)
    # the suite itself runs without it (a test differentiates through diffrax's default
    # checkpoints, which the native loops can break; see prefer_native_loops)
    assert not xf.native_loops_active()


def test_native_loops_too_late_warns(monkeypatch):
    jax.block_until_ready(jax.numpy.zeros(1) + 1)
    monkeypatch.setenv("XLA_FLAGS", "")
    with pytest.warns(UserWarning, match="already started"):
        assert not hj.prefer_native_loops(version=(0, 10))
    assert os.environ["XLA_FLAGS"] == ""


_NATIVE_CHILD = """
import sys
import hsvjax as hj
native = sys.argv[1] == "1"
if native:
    assert hj.prefer_native_loops()
hj.enable_x64()
import jax, jax.numpy as jnp
def text(n_bytes):
    x = jnp.zeros(n_bytes // 8)
    loop = lambda x: jax.lax.fori_loop(0, 50, lambda i, x: jnp.sin(x) + i, x)
    return jax.jit(loop).lower(x).compile().as_text()
small = 'xla_cpu_small_call="true"'
print(int(small in text(5_000)), int(small in text(8_000_000)))
veh = hj.presets.three_mode()
sc = hj.scenarios.get("fpa_step", veh).with_duration(1.0, n_save=11)
ctrl = hj.controllers.Hierarchical.new(veh)
res = hj.simulate(veh, ctrl, sc)
print(repr(float(res.x.gamma[-1])), int(res.num_steps))
from hsvjax import tuning as tu
space = tu.hierarchical_space(ctrl, bounds=tu.HIERARCHICAL_WIDE)
problem = tu.Problem(space, ctrl, tu.Nominal(tu.SimulationCost(sc), veh))
value, grad = tu.value_and_grad(problem, gradient=tu.Forward())
print(repr(float(value)), *[repr(float(grad[k])) for k in ("K1", "K2", "K3", "K4")])
"""


@pytest.mark.slow
@pytest.mark.skipif(xf._jaxlib_version() not in xf._TESTED, reason="measured on jaxlib 0.10")
def test_native_loops_reach_xla_and_simulate_the_same():
    # in child processes (XLA reads its flags once): with the flag a loop touching about 10 kB
    # compiles to one native function and one touching about 16 MB does not; without it
    # neither does; a short simulation ends at the same gamma to rounding, in as many steps; and
    # a forward-mode tuning gradient (what the main job runs under native loops) is the same
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = {}
    for native in ("1", "0"):
        run = subprocess.run(
            [sys.executable, "-c", _NATIVE_CHILD, native],
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert run.returncode == 0, run.stderr[-3000:]
        out[native] = run.stdout.split()
    assert out["1"][:2] == ["1", "0"] and out["0"][:2] == ["0", "0"]
    g1, g0 = float(out["1"][2]), float(out["0"][2])
    assert abs(g1 - g0) <= 1e-9 * abs(g0) and abs(g0) > 1e-4
    assert out["1"][3] == out["0"][3]
    v1, v0 = np.array(out["1"][4:], dtype=float), np.array(out["0"][4:], dtype=float)
    assert np.all(np.isfinite(v0)) and np.any(np.abs(v0[1:]) > 1e-6)
    np.testing.assert_allclose(v1, v0, rtol=1e-8, atol=1e-12)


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


def test_reverse_on_default_checkpoints_warns_under_native_loops(monkeypatch):
    from hsvjax import tuning as tu

    # prepare only swaps the adjoint of the SimulationCosts inside (nothing is simulated here)
    problem = {"cost": tu.SimulationCost(hj.scenarios.get("fpa_step"))}
    monkeypatch.setenv("XLA_FLAGS", xf.SMALL_LOOP_FLAG)
    with pytest.warns(UserWarning, match="checkpoints"):
        tu.Reverse().prepare(problem)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tu.Reverse(checkpoints=500).prepare(problem)  # sized: nothing recomputed, no warning
        tu.Reverse().prepare({"no simulation": 1.0})
        monkeypatch.setenv("XLA_FLAGS", "")
        tu.Reverse().prepare(problem)


def test_auto_takes_its_forward_limit_from_its_argument_only(monkeypatch):
    from hsvjax import tuning as tu

    assert tu.RUNTIME_MAX_FORWARD == 16 and tu.NATIVE_MAX_FORWARD == 4
    for flags in ("", xf.SMALL_LOOP_FLAG):  # the process's XLA flags change nothing
        monkeypatch.setenv("XLA_FLAGS", flags)
        assert tu.Auto().forward_limit() == tu.RUNTIME_MAX_FORWARD
        assert isinstance(tu.Auto().resolve(10), tu.Forward)
        native = tu.Auto(max_forward=tu.NATIVE_MAX_FORWARD)  # as the main job under native loops
        assert isinstance(native.resolve(4), tu.Forward)
        assert isinstance(native.resolve(10), tu.Reverse)
    with pytest.raises(ValueError, match="max_forward"):
        tu.Auto(max_forward=-1)
