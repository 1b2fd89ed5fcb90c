"""Issues 13 and 31: batch pipelines under ``jit(vmap)`` must never hang (trim + linearize + zeros;
trim + Riccati + frequency responses).

jaxlib 0.10 splits a large batched LAPACK call into chunks on XLA's CPU thread pool and blocks the
calling pool thread; two such calls at once on a 2-core machine deadlocked about half the runs of
this pattern (see ``hsvjax/_linalg.py``). The pattern runs in fresh subprocesses, watched: a run
that neither prints nor uses CPU time for 30 s is a hang (a hang cannot be caught in-process; a slow
run on a loaded machine is not one). Numbers: the per-member LAPACK calls must give bit-identical
zeros to the batched calls they replace.
"""

import os
import pathlib
import re
import subprocess
import sys
import tempfile
import textwrap
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hsvjax as hj
import hsvjax._zeros as zeros_module

ROOT = pathlib.Path(__file__).resolve().parent.parent

# The reproducer of the issue (1000 members; with 400 the old code did not hang in 6 runs), with
# more calls per run, as the hang could come at any call, and without the persistent compilation
# cache (with it the old code hung in 1 run of 6 instead of 2 of 5 without it).
SCRIPT = textwrap.dedent("""
    import sys, numpy as np, jax, jax.numpy as jnp, equinox as eqx
    jax.config.update("jax_enable_x64", True)
    import hsvjax as hj
    base = hj.presets.parker2007()
    cond = hj.FlightCondition(h=85_000.0, V=7702.0808, gamma=0.0)
    scales = jnp.asarray(1 + 0.03 * np.random.default_rng(7).standard_normal((int(sys.argv[1]), 2)))

    def one(s):
        veh = eqx.tree_at(lambda v: (v.CL_alpha, v.CM_alpha), base,
                          (base.CL_alpha * s[0], base.CM_alpha * s[1]))
        lin = hj.linearize(veh, hj.trim(veh, cond), inputs=("Phi", "delta_e"), outputs=("V", "gamma"))
        return hj.poles_zeros(lin).zeros

    f = jax.jit(jax.vmap(one))
    for i in range(int(sys.argv[2])):
        z = jax.block_until_ready(f(scales))
        print("call", i, flush=True)
    print("calls done", int(np.sum(np.isfinite(z))), flush=True)
""")

N_RUNS, N_MEMBERS, N_CALLS = 2, 1000, 32
# A deadlocked process prints nothing and uses no CPU; a slow one (a loaded machine) still does.
STALL_S, HARD_LIMIT_S = 30.0, 300.0


def _cpu_seconds(pid):
    try:
        fields = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _run_watched(cmd, env):
    """(returncode, stdout) of ``cmd``; None when it hangs: no output and no CPU time for STALL_S."""
    with tempfile.TemporaryFile("w+") as log:
        proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, text=True)
        t0 = last_change = time.monotonic()
        last = (0, _cpu_seconds(proc.pid))
        try:
            while proc.poll() is None:
                time.sleep(1.0)
                now = (os.fstat(log.fileno()).st_size, _cpu_seconds(proc.pid))
                if now != last:
                    last, last_change = now, time.monotonic()
                if time.monotonic() - last_change > STALL_S or time.monotonic() - t0 > HARD_LIMIT_S:
                    return None
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
        log.seek(0)
        return proc.returncode, log.read()


@pytest.mark.slow
def test_batch_pipeline_does_not_hang(tmp_path):
    script = tmp_path / "pipeline.py"
    script.write_text(SCRIPT)
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    for run in range(N_RUNS):
        out = _run_watched([sys.executable, str(script), str(N_MEMBERS), str(N_CALLS)], env)
        if out is None:
            pytest.fail(
                f"run {run + 1} of the batch trim/linearize/zeros pipeline hung (no output and "
                f"no CPU time for {STALL_S:.0f} s); see hsvjax/_linalg.py"
            )
        rc, text = out
        assert rc == 0, text[-2000:]
        # 7 finite zeros per member (MODEL.md section 4), after every call.
        assert text.splitlines()[-1] == f"calls done {7 * N_MEMBERS}", text[-2000:]


# Issue 31: trim's Newton solve, the Riccati solver and the frequency responses (complex solves,
# singular values) in one program, so that their LAPACK calls can run at the same time: LQR on the
# rigid states (10 x 10 Hamiltonian), singular values at 32 frequencies, per member.
SCRIPT_31 = textwrap.dedent("""
    import sys, numpy as np, jax, jax.numpy as jnp, equinox as eqx
    jax.config.update("jax_enable_x64", True)
    if len(sys.argv) > 3:
        jax.config.update("jax_compilation_cache_dir", sys.argv[3])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    import hsvjax as hj
    base = hj.presets.parker2007()
    cond = hj.FlightCondition(h=85_000.0, V=7702.0808, gamma=0.0)
    scales = jnp.asarray(1 + 0.03 * np.random.default_rng(7).standard_normal((int(sys.argv[1]), 2)))
    w = jnp.logspace(-2, 2, 32)

    def one(s):
        veh = eqx.tree_at(lambda v: (v.CL_alpha, v.CM_alpha), base,
                          (base.CL_alpha * s[0], base.CM_alpha * s[1]))
        lin = hj.linearize(veh, hj.trim(veh, cond, throw=False), outputs=("V", "gamma"))
        K, _ = hj.lqr(lin.A[:5, :5], lin.B[:5], jnp.eye(5), jnp.eye(2))
        sv = hj.singular_values(lin, w)
        return jnp.sum(jnp.abs(K)), sv[:, 0]

    f = jax.jit(jax.vmap(one))
    for i in range(int(sys.argv[2])):
        k, sv = jax.block_until_ready(f(scales))
        print("call", i, flush=True)
    print("calls done", int(np.sum(np.isfinite(k))), int(np.sum(np.isfinite(sv))), flush=True)
""")
N_RUNS_31, N_MEMBERS_31, N_CALLS_31 = 20, 1000, 6


@pytest.mark.slow
def test_trim_riccati_frequency_pipeline_does_not_hang(tmp_path):
    """20 consecutive fresh processes of trim + LQR + singular values under ``jit(vmap)`` over
    1000 vehicles, none of which may hang. Compiled once: the later runs load the program from a
    private persistent cache (the hang is in running the program, not compiling it)."""
    script = tmp_path / "pipeline31.py"
    script.write_text(SCRIPT_31)
    cache = tmp_path / "cache"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    args = [sys.executable, str(script), str(N_MEMBERS_31), str(N_CALLS_31), str(cache)]
    for run in range(N_RUNS_31):
        out = _run_watched(args, env)
        if out is None:
            pytest.fail(
                f"run {run + 1} of {N_RUNS_31} of the batch trim/Riccati/frequency pipeline hung "
                f"(no output and no CPU time for {STALL_S:.0f} s); see hsvjax/_linalg.py"
            )
        rc, text = out
        assert rc == 0, text[-2000:]
        assert text.splitlines()[-1] == f"calls done {N_MEMBERS_31} {32 * N_MEMBERS_31}", text[
            -2000:
        ]


_LAPACK_CALL = re.compile(r"custom_call @(lapack_\w+)\((.*?)\) .*?: \(([^)]*)\)")


def _batched_lapack_calls(fn, *args):
    """The LAPACK custom calls of ``jax.jit(fn)``'s lowered program whose first operand has more
    than two axes (a batched call, which jaxlib may split onto the thread pool and block on)."""
    text = jax.jit(fn).lower(*args).as_text()
    calls = _LAPACK_CALL.findall(text)
    batched = []
    for name, _, types in calls:
        first = re.match(r"tensor<((?:\d+x)*)", types.strip())
        dims = first.group(1).split("x")[:-1] if first else []
        if len(dims) > 2:
            batched.append(f"{name} on {types.strip()}")
    return sorted(set(batched))


def test_no_batched_lapack_call_in_trim_riccati_frequency(parker, nominal_condition):
    """Under ``jit(vmap)`` every LAPACK call of trim (Newton steps and implicit derivative), the
    Riccati solver and the frequency toolbox takes one matrix: read from the lowered program,
    so it holds whatever the machine (a hang needs a loaded pool; this check does not)."""
    # the pattern finds a batched call where there is one (the lowered text's format)
    assert _batched_lapack_calls(jnp.linalg.inv, jnp.ones((3, 4, 4)) + jnp.eye(4))
    scales = jnp.asarray(1 + 0.03 * np.random.default_rng(5).standard_normal((4, 2)))
    w = jnp.logspace(-2, 2, 8)

    def vehicle(s):
        return eqx.tree_at(
            lambda v: (v.CL_alpha, v.CM_alpha),
            parker,
            (parker.CL_alpha * s[0], parker.CM_alpha * s[1]),
        )

    def lin_of(s):
        veh = vehicle(s)
        return hj.linearize(veh, hj.trim(veh, nominal_condition, throw=False))

    qbar_cond = hj.FlightCondition(mach=8.0, qbar=2000.0)
    programs = {
        "trim": lambda s: hj.trim(vehicle(s), nominal_condition, throw=False).x.alpha,
        "trim (altitude solved)": lambda s: hj.trim(vehicle(s), qbar_cond, throw=False).x.h,
        "trim gradient": jax.grad(
            lambda s: hj.trim(vehicle(s), nominal_condition, throw=False).x.alpha
        ),
        "lqr": lambda s: hj.lqr(lin_of(s).A[:5, :5], lin_of(s).B[:5], jnp.eye(5), jnp.eye(2)),
        "lqr gradient": jax.grad(
            lambda s: jnp.sum(
                hj.lqr(lin_of(s).A[:5, :5], lin_of(s).B[:5], jnp.eye(5), jnp.eye(2))[0]
            )
        ),
        "frequency_response": lambda s: hj.frequency_response(lin_of(s), w).response,
        "singular_values": lambda s: hj.singular_values(lin_of(s), w),
        "feedback, loop_at_a_time": lambda s: hj.feedback(hj.loop_at_a_time(lin_of(s), 0)).A,
        "stability_margins": lambda s: (
            hj.stability_margins(hj.loop_at_a_time(lin_of(s), 0), w).gain_margin
        ),
    }
    bad = {
        name: calls
        for name, f in programs.items()
        if (calls := _batched_lapack_calls(jax.vmap(f), scales))
    }
    assert not bad, f"batched LAPACK calls under jit(vmap): {bad}; use hsvjax/_linalg.py"
    # arrays with leading axes (no vmap around) reach LAPACK one matrix at a time too
    batch = jax.vmap(lin_of)(scales)
    assert not _batched_lapack_calls(lambda b: hj.singular_values(b, w), batch)
    assert not _batched_lapack_calls(lambda b: hj.feedback(b).A, batch)


def test_per_member_lu_gives_the_same_trim_as_lineax(parker, nominal_condition):
    """Trim's Newton solve with hsvjax._linalg.LU gives bit-identical trims and gradients to
    lineax's LU (the solver it replaces), under jit(vmap), for a given and a solved altitude."""
    import lineax as lx

    import hsvjax._trim as trim_module

    scales = jnp.asarray(1 + 0.03 * np.random.default_rng(3).standard_normal((6,)))

    def f(s, cond):
        veh = eqx.tree_at(lambda v: v.CL_alpha, parker, parker.CL_alpha * s)
        tp = trim_module._trim_core.__wrapped__(veh, cond, None, 1e-12, 1e-12, 64)
        return tp.x.alpha, tp.u.Phi, tp.u.delta_e, tp.x.eta, tp.x.h

    conds = (nominal_condition, hj.FlightCondition(mach=8.0, qbar=2000.0))
    g = lambda s, cond: jax.grad(lambda s: f(s, cond)[0] + f(s, cond)[4] * 1e-5)(s)
    run = lambda: [
        jax.jit(jax.vmap(fn, in_axes=(0, None)))(scales, c) for c in conds for fn in (f, g)
    ]
    new = run()
    saved = trim_module._linalg
    trim_module._linalg = type("Plain", (), {"LU": lx.LU})
    try:
        old = run()
    finally:
        trim_module._linalg = saved
    for a, b in zip(jax.tree_util.tree_leaves(new), jax.tree_util.tree_leaves(old)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_per_member_lapack_gives_the_same_zeros_as_batched(parker, nominal_condition):
    """The workaround changes where LAPACK runs, not what it computes: bit-identical poles and
    zeros against the plain batched ``jnp.linalg`` calls (traced separately)."""
    scales = jnp.asarray(1 + 0.03 * np.random.default_rng(3).standard_normal((6, 2)))

    def pz(s):
        veh = eqx.tree_at(
            lambda v: (v.CL_alpha, v.CM_alpha),
            parker,
            (parker.CL_alpha * s[0], parker.CM_alpha * s[1]),
        )
        lin = hj.linearize(veh, hj.trim(veh, nominal_condition), outputs=("V", "gamma", "h"))
        A, B, C, D = zeros_module._balanced(lin)
        return (zeros_module._linalg.eigvals(lin.A),) + zeros_module._zeros_one(
            A, B, C, D, 1e-6, 1e-7
        )

    new = jax.jit(jax.vmap(pz))(scales)
    plain = type(
        "Plain",
        (),
        {
            "solve": staticmethod(jnp.linalg.solve),
            "eigvals": staticmethod(jnp.linalg.eigvals),
            "svdvals": staticmethod(lambda a: jnp.linalg.svd(a, compute_uv=False)),
        },
    )
    saved = zeros_module._linalg
    zeros_module._linalg = plain
    try:
        old = jax.jit(jax.vmap(lambda s: pz(s)))(scales)
    finally:
        zeros_module._linalg = saved
    for a, b in zip(new, old):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(np.sum(np.asarray(new[2]))) > 0


def test_per_member_lapack_derivatives_match_finite_differences():
    """The hand-written derivatives of the per-member solve and eigenvalues (forward and reverse)."""
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.standard_normal((5, 5)) + 5 * np.eye(5))
    b = jnp.asarray(rng.standard_normal((5, 2)))
    da = jnp.asarray(rng.standard_normal((5, 5)))
    from hsvjax import _linalg

    f = lambda t: (_linalg.solve(a + t * da, b), _linalg.eigvals(a + t * da))
    h = 1e-6
    fd = [(p - m) / (2 * h) for p, m in zip(f(h), f(-h))]
    _, tangent = jax.jvp(f, (0.0,), (1.0,))
    for got, want in zip(tangent, fd):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-7)
    # Reverse mode under vmap (the transposed products, no LAPACK call of their own).
    g = jax.vmap(jax.grad(lambda t: jnp.sum(jnp.real(f(t)[1]) ** 2) + jnp.sum(f(t)[0])))(
        jnp.zeros(3)
    )
    want = np.sum(
        [np.sum(np.real(fp) * 2 * np.real(v)) for fp, v in [(fd[1], f(0.0)[1])]]
    ) + np.sum(fd[0])
    np.testing.assert_allclose(np.asarray(g), want, rtol=1e-6)


def test_per_member_lapack_derivatives_of_lstsq_singular_values_lu():
    """The derivative rules of the per-member least squares, singular values, inverse (leading
    axes), transposable solve and lineax LU against central differences, forward and reverse."""
    import lineax as lx

    from hsvjax import _linalg

    rng = np.random.default_rng(1)
    tall = jnp.asarray(rng.standard_normal((6, 3)))
    wide = jnp.asarray(rng.standard_normal((3, 5)))
    cplx = jnp.asarray(rng.standard_normal((2, 4, 3)) + 1j * rng.standard_normal((2, 4, 3)))
    sq = jnp.asarray(rng.standard_normal((2, 4, 4)) + 4 * np.eye(4))
    b6, b3, b4 = (jnp.asarray(rng.standard_normal(k)) for k in (6, 3, 4))

    def lu_solve(a, b):
        op = lx.MatrixLinearOperator(a)
        return lx.linear_solve(op, b, _linalg.LU()).value

    fns = {
        "lstsq (tall)": lambda t: _linalg.lstsq(tall + t * tall**2, b6 + t),
        "lstsq (wide: minimum norm)": lambda t: _linalg.lstsq(wide + t * wide**2, b3 - t),
        "singular_values": lambda t: _linalg.singular_values(cplx + t * cplx**2),
        "inv": lambda t: _linalg.inv(sq + t * sq**2),
        "linear_solve": lambda t: _linalg.linear_solve(sq[0] + t * sq[0] ** 2, b4 + t),
        "LU (lineax)": lambda t: lu_solve(sq[1] + t * sq[1] ** 2, b4 - t),
    }
    h = 1e-6
    for name, f in fns.items():
        fd = (f(h) - f(-h)) / (2 * h)
        _, fwd = jax.jvp(f, (0.0,), (1.0,))
        np.testing.assert_allclose(fwd, fd, rtol=1e-6, atol=1e-8, err_msg=name)
        rev = jax.grad(lambda t: jnp.sum(jnp.real(f(t)) ** 2))(0.0)
        want = np.sum(2 * np.real(np.asarray(f(0.0))) * np.real(np.asarray(fd)))
        np.testing.assert_allclose(rev, want, rtol=1e-6, err_msg=name)
    # the same values as the plain calls
    np.testing.assert_array_equal(_linalg.lstsq(tall, b6), jnp.linalg.lstsq(tall, b6)[0])
    np.testing.assert_array_equal(
        _linalg.singular_values(cplx), jnp.linalg.svd(cplx, compute_uv=False)
    )
    np.testing.assert_array_equal(
        lu_solve(sq[0], b4), lx.linear_solve(lx.MatrixLinearOperator(sq[0]), b4, lx.LU()).value
    )
