"""Sweep folders (issue 31): nothing mixed, nothing hangs, nothing written through a link.

* identity: every chunk carries the sweep's fingerprint; a chunk of another sweep is set aside and
  computed again by ``sweep`` and refused by ``load_sweep``; resuming after the controller's
  arrays or code (same class name), hsvjax's code or a version changed is refused unless
  ``overwrite=True``;
* hardening: counts read from disk are bounded by the files present (a huge ``n_chunks`` loads in
  seconds), a FIFO in place of a chunk, the manifest or the lock never blocks, a symbolic link
  is never written through, parse errors (deep nesting too) are ``ValueError``s naming the file,
  and a stale lock is taken over by one process only.

Kept small: 8 samples of a 0.3 s climb, chunks of 4, a one-gain controller. Calls that could hang
run in a watched thread (``_finishes``): a hang fails the test instead of blocking the suite.
"""

import json
import os
import pathlib
import shutil
import subprocess
import sys
import textwrap
import threading
import warnings

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

import hsvjax as hj
from hsvjax.controllers.base import Controller

N, CHUNK = 8, 4
ROOT = pathlib.Path(__file__).resolve().parent.parent


class Hold(Controller):
    """Trim inputs plus a pitch-rate feedback ``k * Q``."""

    k: jax.Array

    @property
    def measures(self):
        return ("Q",)

    def init(self, tp, ref0):
        return jnp.stack([tp.u.Phi, tp.u.delta_e])

    def step(self, t, y, xc, r):
        u = xc + self.k * y.Q
        return hj.Inputs(Phi=u[0], delta_e=u[1]), jnp.zeros_like(xc)


# The "same" controller after an edit of its code: same module, class name, fields and arrays.
HOLD_EDITED = textwrap.dedent("""
    class Hold(Controller):
        k: jax.Array

        @property
        def measures(self):
            return ("Q",)

        def init(self, tp, ref0):
            return jnp.stack([tp.u.Phi, tp.u.delta_e])

        def step(self, t, y, xc, r):
            u = xc - self.k * y.Q  # the sign changed
            return hj.Inputs(Phi=u[0], delta_e=u[1]), jnp.zeros_like(xc)
""")


def _edited_hold():
    ns = {"__name__": Hold.__module__, "Controller": Controller, "jax": jax, "jnp": jnp, "hj": hj}
    exec(compile(HOLD_EDITED, "<edited controller>", "exec"), ns)
    cls = ns["Hold"]
    assert (cls.__module__, cls.__qualname__) == (Hold.__module__, Hold.__qualname__)
    return cls


@pytest.fixture(scope="module")
def setup(parker):
    U = hj.uncertainty
    model = U.Model(
        [
            U.Param("m", U.Normal(1.0, 0.02, 4.0), ("m",), "scale", None, "mass"),
            U.Param("zeta", U.Normal(1.0, 0.1, 4.0), ("zeta",), "scale", None, "damping"),
        ],
        name="small",
    )
    sc = hj.scenarios.get("parker_climb").with_duration(0.3, n_save=4)
    return parker, Hold(k=jnp.array([0.0, -0.1])), sc, model, jax.random.key(3)


def _sweep(setup, path, *, ctrl=None, key=None, **kw):
    veh, ctrl0, sc, model, key0 = setup
    return hj.sweep(
        veh,
        ctrl0 if ctrl is None else ctrl,
        sc,
        model,
        n=N,
        key=key0 if key is None else key,
        path=path,
        chunk_size=CHUNK,
        max_steps=400,
        progress=False,
        **kw,
    )


@pytest.fixture(scope="module")
def swept(setup, tmp_path_factory):
    return _sweep(setup, tmp_path_factory.mktemp("integrity") / "a")


@pytest.fixture(scope="module")
def other(setup, tmp_path_factory):
    """The same sweep with another key."""
    return _sweep(setup, tmp_path_factory.mktemp("integrity") / "b", key=jax.random.key(4))


def _copy(res, tmp_path, name="copy"):
    dst = tmp_path / name
    shutil.copytree(res.path, dst)
    return dst


def _same(a, b):
    np.testing.assert_array_equal(a.index, b.index)
    np.testing.assert_array_equal(a.params, b.params)
    np.testing.assert_array_equal(a.result, b.result)
    for k in a.final:
        np.testing.assert_array_equal(a.final[k], b.final[k])


def _finishes(fn, timeout=60.0):
    """``fn()``'s result, run in a daemon thread; fails the test when it has not returned after
    ``timeout`` s (a hang), and re-raises what it raised."""
    out = {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as err:  # noqa: BLE001 - handed back to the test
            out["error"] = err

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout)
    if t.is_alive():
        pytest.fail(f"the call did not return within {timeout:.0f} s (it hangs)")
    if "error" in out:
        raise out["error"]
    return out["value"]


# ---- identity -------------------------------------------------------------------------------------


def test_every_chunk_carries_the_sweep_identity(swept):
    m = json.loads((swept.path / "manifest.json").read_text())
    assert m["format"] == "hsvjax-sweep/2" and len(m["fingerprint"]) == 32
    assert set(m["versions"]) == {"hsvjax", "jax", "diffrax", "python"}
    assert m["versions"]["jax"] == jax.__version__
    assert {"arrays", "structure", "code"} <= set(m["controller"])
    assert set(m["code"]) == {"hsvjax"}
    for name in ("chunk_00000.npz", "chunk_00001.npz", "nominal.npz"):
        with np.load(swept.path / name) as z:
            assert str(z["fingerprint"]) == m["fingerprint"]
            ident = json.loads(str(z["identity"]))
        assert ident["key_data"] == m["key_data"] and ident["n"] == N
        for k in ("model", "scenario", "options", "controller", "versions", "code"):
            assert ident[k] == m[k], k


def test_a_chunk_of_another_sweep_is_set_aside_and_recomputed(swept, other, setup, tmp_path):
    path = _copy(swept, tmp_path)
    shutil.copy(other.path / "chunk_00001.npz", path / "chunk_00001.npz")
    with pytest.raises(
        ValueError, match=r"chunk_00001\.npz belongs to another sweep(.|\n)*key_data"
    ):
        hj.load_sweep(path)
    with pytest.warns(UserWarning, match=r"chunk_00001\.npz was written by another sweep"):
        redone = _sweep(setup, path)
    assert redone.complete
    _same(redone, swept)
    kept = [p.name for p in path.iterdir() if p.name.startswith("chunk_00001.npz.foreign-")]
    assert len(kept) == 1  # kept, not deleted
    # the nominal run of another sweep too
    shutil.copy(other.path / "nominal.npz", path / "nominal.npz")
    with pytest.raises(ValueError, match=r"nominal\.npz belongs to another sweep"):
        hj.load_sweep(path)
    with pytest.warns(UserWarning, match=r"nominal\.npz was written by another sweep"):
        assert _sweep(setup, path).nominal is not None


def test_a_chunk_without_identity_is_not_used(swept, setup, tmp_path):
    """A chunk of the previous format (no fingerprint) is not taken for one of this sweep."""
    path = _copy(swept, tmp_path)
    with np.load(path / "chunk_00000.npz") as z:
        d = {k: z[k] for k in z.files if k not in ("fingerprint", "identity")}
    np.savez(path / "chunk_00000.npz", **d)
    with pytest.warns(UserWarning, match="damaged"):
        part = hj.load_sweep(path)
    assert part.damaged == ["chunk_00000.npz"]
    with pytest.warns(UserWarning, match=r"chunk_00000\.npz was damaged: no fingerprint"):
        _same(_sweep(setup, path), swept)


def test_a_chunk_with_wrong_shapes_or_samples_is_damaged(swept, setup, tmp_path):
    """A chunk that carries this sweep's fingerprint but not its shapes, or the samples of another
    chunk, is left out (load_sweep) or set aside and recomputed (sweep)."""
    path = _copy(swept, tmp_path)
    with np.load(path / "chunk_00000.npz") as z:
        d = {k: z[k] for k in z.files}
    np.savez(path / "chunk_00000.npz", **(d | {"traj_gamma": d["traj_gamma"][:, :2]}))
    np.savez(path / "chunk_00001.npz", **d)  # samples 0..3 in the place of 4..7
    with pytest.warns(UserWarning, match="2 damaged chunk"):
        assert hj.load_sweep(path).n_done == 0
    with pytest.warns(UserWarning) as record:
        _same(_sweep(setup, path), swept)
    text = " ".join(str(w.message) for w in record)
    assert "wrong shape of traj_gamma" in text and "sample numbers of another chunk" in text


def test_resuming_across_a_controller_change_is_refused(swept, setup, tmp_path):
    path = _copy(swept, tmp_path)
    (path / "chunk_00001.npz").unlink()  # an unfinished sweep
    before = sorted(p.name for p in path.iterdir())
    # other gains
    with pytest.raises(ValueError, match=r"cannot be resumed(.|\n)*controller\.arrays"):
        _sweep(setup, path, ctrl=Hold(k=jnp.array([0.0, -0.2])))
    # other code, same class name and arrays: the runs would mix two control laws
    changed = _edited_hold()(k=jnp.array([0.0, -0.1]))
    assert type(changed).__name__ == type(setup[1]).__name__
    with pytest.raises(ValueError, match=r"controller\.code(.|\n)*code that computes the runs"):
        _sweep(setup, path, ctrl=changed)
    assert sorted(p.name for p in path.iterdir()) == before  # nothing touched
    out = _sweep(setup, path, ctrl=changed, overwrite=True)
    assert (
        out.complete and out.manifest["controller"]["code"] != swept.manifest["controller"]["code"]
    )
    assert out.manifest["controller"]["arrays"] == swept.manifest["controller"]["arrays"]


def test_resuming_across_a_version_or_hsvjax_code_change_is_refused(swept, setup, tmp_path):
    path = _copy(swept, tmp_path)
    m = json.loads((path / "manifest.json").read_text())
    for edit, match in [
        ({"versions": m["versions"] | {"jax": "0.0.1"}}, r"versions\.jax: 0\.0\.1 \(on disk\)"),
        ({"code": {"hsvjax": "0" * 16}}, r"code\.hsvjax"),
    ]:
        (path / "manifest.json").write_text(json.dumps(m | edit))
        with pytest.raises(ValueError, match=match):
            _sweep(setup, path)
    assert _sweep(setup, path, overwrite=True).complete


# ---- hardening --------------------------------------------------------------------------------------


def test_a_huge_chunk_count_is_bounded_by_the_files_present(swept, tmp_path):
    path = _copy(swept, tmp_path)
    m = json.loads((path / "manifest.json").read_text())
    # n_chunks is not trusted: the readers use ceil(n / chunk_size) and the files present
    (path / "manifest.json").write_text(json.dumps(m | {"n_chunks": 10**9}))
    res = _finishes(lambda: hj.load_sweep(path), 30)
    assert res.n_done == N and res.complete
    # a billion samples announced, eight on disk: the manifest no longer matches its fingerprint
    (path / "manifest.json").write_text(json.dumps(m | {"n": 10**9, "n_chunks": 10**9 // 4}))
    with pytest.raises(ValueError, match="does not match its entries"):
        _finishes(lambda: hj.load_sweep(path), 30)
    # the same with a matching fingerprint: eight samples of a billion loaded
    from hsvjax._sweep_store import _identity, _sweep_fingerprint

    big = m | {"n": 10**9}
    big["fingerprint"] = _sweep_fingerprint(_identity(big))
    (path / "manifest.json").write_text(json.dumps(big))
    with pytest.raises(ValueError, match=r"chunk_00000\.npz belongs to another sweep(.|\n)*n: 8"):
        _finishes(lambda: hj.load_sweep(path), 30)
    for bad, match in [
        ({"n_chunks": 0}, "'n_chunks' must be a positive integer"),
        ({"n": -3}, "'n' must be a positive integer"),
        ({"chunk_size": True}, "'chunk_size' must be a positive integer"),
        ({"scenario": m["scenario"] | {"n_save": 10**12}}, "n_save"),
        ({"scenario": m["scenario"] | {"duration": "1"}}, "duration"),
        ({"trajectories": ["gamma", 3]}, "trajectories"),
    ]:
        (path / "manifest.json").write_text(json.dumps(m | bad))
        with pytest.raises(ValueError, match=r"manifest\.json is damaged(.|\n)*" + match):
            _finishes(lambda: hj.load_sweep(path), 30)


def test_parse_errors_name_the_file(swept, setup, tmp_path):
    path = _copy(swept, tmp_path)
    for text in ("[" * 100_000 + "]" * 100_000, '{"format": ', b"\xff\xfe{}", "[1, 2]"):
        raw = text.encode() if isinstance(text, str) else text
        (path / "manifest.json").write_bytes(raw)
        match = r"manifest\.json is damaged" if text != "[1, 2]" else "format 'list'"
        with pytest.raises(ValueError, match=match):
            hj.load_sweep(path)
        with pytest.raises(ValueError, match=match):
            _sweep(setup, path)
    (path / "manifest.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ValueError, match="nested too deeply"):
        hj.load_sweep(path)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="FIFOs are POSIX")
def test_a_fifo_in_place_of_a_file_never_blocks(swept, setup, tmp_path):
    path = _copy(swept, tmp_path)
    # a chunk: left out when loading, set aside (kept) and recomputed by a sweep
    (path / "chunk_00001.npz").unlink()
    os.mkfifo(path / "chunk_00001.npz")
    with pytest.warns(UserWarning, match="damaged"):
        part = _finishes(lambda: hj.load_sweep(path), 30)
    assert part.damaged == ["chunk_00001.npz"]
    with pytest.warns(UserWarning, match=r"chunk_00001\.npz was damaged: .* is a FIFO"):
        _same(_finishes(lambda: _sweep(setup, path), 300), swept)
    # the nominal file: the same
    (path / "nominal.npz").unlink()
    os.mkfifo(path / "nominal.npz")
    assert _finishes(lambda: hj.load_sweep(path), 30).nominal is None
    with pytest.warns(UserWarning, match=r"nominal\.npz was damaged"):
        assert _finishes(lambda: _sweep(setup, path), 300).nominal is not None
    # the lock: refused, naming it
    os.mkfifo(path / ".lock")
    with pytest.raises(ValueError, match=r"\.lock is a FIFO, not a lock file"):
        _finishes(lambda: _sweep(setup, path), 30)
    (path / ".lock").unlink()
    # the manifest: refused, naming it
    (path / "manifest.json").unlink()
    os.mkfifo(path / "manifest.json")
    for call in (lambda: hj.load_sweep(path), lambda: _sweep(setup, path)):
        with pytest.raises(ValueError, match=r"manifest\.json is damaged \(is a FIFO\)"):
            _finishes(call, 30)


def test_symbolic_links_are_never_written_through(swept, setup, tmp_path, monkeypatch):
    path = _copy(swept, tmp_path)
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    # the predictable temporary names of earlier versions, and the files themselves
    for name in (
        f".manifest.json.tmp-{os.getpid()}",
        f".chunk_00001.npz.tmp-{os.getpid()}",
        f".nominal.npz.tmp-{os.getpid()}",
    ):
        os.symlink(victim, path / name)
    (path / "chunk_00001.npz").unlink()
    (path / "nominal.npz").unlink()
    os.symlink(victim, path / "nominal.npz")
    with pytest.warns(UserWarning, match=r"nominal\.npz was damaged: .* is a symbolic link"):
        out = _sweep(setup, path)
    assert out.complete and victim.read_text() == "precious"
    assert not (path / "chunk_00001.npz").is_symlink() and not (path / "nominal.npz").is_symlink()
    # a manifest that is a link: refused (reading through it is refused too)
    (path / "manifest.json").rename(path / "real_manifest.json")
    os.symlink(path / "real_manifest.json", path / "manifest.json")
    with pytest.raises(ValueError, match=r"manifest\.json is damaged \(is a symbolic link\)"):
        hj.load_sweep(path)
    # with overwrite=True the link is replaced by a file, its target left alone
    os.unlink(path / "manifest.json")
    os.symlink(victim, path / "manifest.json")
    assert _sweep(setup, path, overwrite=True).complete
    assert victim.read_text() == "precious" and not (path / "manifest.json").is_symlink()
    # temporary files come from tempfile in the folder (O_EXCL, an unpredictable name)
    import tempfile

    made = []
    real = tempfile.mkstemp
    monkeypatch.setattr(
        tempfile, "mkstemp", lambda **kw: made.append(kw) or real(**kw), raising=True
    )
    from hsvjax import _sweep_store

    _sweep_store._write_atomic(path / "x.bin", lambda f: f.write(b"1"))
    assert made and pathlib.Path(made[0]["dir"]) == path
    assert (path / "x.bin").read_bytes() == b"1" and oct((path / "x.bin").stat().st_mode)[
        -3:
    ] == "644"


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(10**20), 10**20) | st.floats() | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)


@settings(
    max_examples=80,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(data=st.data())
def test_any_manifest_edit_loads_or_is_refused_naming_the_file(swept, tmp_path, data):
    """A manifest with any entry replaced by any JSON value (or deleted) loads or raises a
    ValueError that names the file (or the folder): never another exception, never a hang."""
    path = tmp_path / "fuzz"
    if not path.exists():
        shutil.copytree(swept.path, path)
    m = json.loads((swept.path / "manifest.json").read_text())
    key = data.draw(st.sampled_from(sorted(m)))
    sub = data.draw(st.sampled_from([None] + (sorted(m[key]) if isinstance(m[key], dict) else [])))
    edited = json.loads(json.dumps(m))
    value = data.draw(_JSON | st.just("<delete>"))
    target = edited if sub is None else edited[key]
    name = key if sub is None else sub
    if value == "<delete>":
        del target[name]
    else:
        target[name] = value
    (path / "manifest.json").write_text(json.dumps(edited))

    def load():
        with warnings.catch_warnings():  # damaged chunks (e.g. other param_names) warn
            warnings.simplefilter("ignore")
            return hj.load_sweep(path)

    try:
        res = _finishes(load, 30)
    except ValueError as err:
        assert str(path) in str(err)
    else:
        assert res.n_done <= N and repr(res)


LOCK_SCRIPT = textwrap.dedent("""
    import sys, time, warnings, pathlib
    from hsvjax._sweep_store import _FolderLock
    path, go = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
    print("ready", flush=True)
    while not go.exists():
        time.sleep(0.0005)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with _FolderLock(path):
                print("took", flush=True)
                time.sleep(2.0)
    except RuntimeError:
        print("refused", flush=True)
""")


@pytest.mark.slow
def test_a_stale_lock_is_taken_over_by_one_process_only(tmp_path):
    """Two processes find the lock of a process that no longer runs and try to take it over at
    the same moment (both wait for a signal file after importing): one takes it, one is refused."""
    script = tmp_path / "lock.py"
    script.write_text(LOCK_SCRIPT)
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    for attempt in range(1):  # each attempt starts two Pythons that import hsvjax
        folder, go = tmp_path / f"f{attempt}", tmp_path / f"go{attempt}"
        folder.mkdir()
        (folder / ".lock").write_text(
            json.dumps({"pid": dead.pid, "host": os.uname().nodename, "since": "then"})
        )
        procs = [
            subprocess.Popen(
                [sys.executable, str(script), str(folder), str(go)],
                env=env,
                stdout=subprocess.PIPE,
                text=True,
            )
            for _ in range(2)
        ]
        try:
            assert [p.stdout.readline().strip() for p in procs] == ["ready", "ready"]
            go.touch()
            outs = sorted(p.communicate(timeout=120)[0].strip() for p in procs)
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
        assert outs == ["refused", "took"], outs
        assert not (folder / ".lock").exists()


def test_a_lock_that_is_a_link_is_refused(tmp_path):
    from hsvjax._sweep_store import _FolderLock

    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    os.symlink(victim, tmp_path / ".lock")
    with pytest.raises(ValueError, match=r"\.lock is a symbolic link, not a lock file"):
        _FolderLock(tmp_path).__enter__()
    assert victim.read_text() == "precious"
