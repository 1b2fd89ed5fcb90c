"""hj.sweep: chunked files, resume after an interruption, refused restarts, per-sample flags, Dask.

Kept small for CI: a 1 s piece of S2 saved at 11 points, 10 samples in chunks of 4 (one compiled
chunk program shared by every test through the module fixture; the Dask workers load it from the
persistent compilation cache when conftest's is configured)."""

import json
from contextlib import nullcontext

import jax
import numpy as np
import pytest

import hsvjax as hj
from hsvjax import _sweep

N, CHUNK = 10, 4


@pytest.fixture(scope="module")
def setup(three):
    sc = hj.scenarios.get("fpa_step").with_duration(1.0, n_save=11)
    ctrl = hj.controllers.Hierarchical.new(three, gains=hj.controllers.HierarchicalGains.thesis())
    # the 20 % case: with this key some members depart within 1 s (exercises the flags)
    return three, ctrl, sc, hj.uncertainty.table_5_1("20%"), jax.random.key(1)


@pytest.fixture(scope="module")
def full(setup, tmp_path_factory):
    veh, ctrl, sc, model, key = setup
    path = tmp_path_factory.mktemp("sweep") / "full"
    return hj.sweep(veh, ctrl, sc, model, n=N, key=key, path=path, chunk_size=CHUNK, progress=False)


def _assert_same(a, b):
    np.testing.assert_array_equal(a.index, b.index)
    np.testing.assert_array_equal(a.params, b.params)
    np.testing.assert_array_equal(a.result, b.result)
    for k in a.final:
        np.testing.assert_array_equal(a.final[k], b.final[k])
    for k in a.traj:
        np.testing.assert_array_equal(a.traj[k], b.traj[k])


def test_files_are_plain_npz_and_json(full):
    assert full.complete and full.n_done == N
    files = sorted(p.name for p in full.path.iterdir())
    assert files == [
        "chunk_00000.npz",
        "chunk_00001.npz",
        "chunk_00002.npz",
        "manifest.json",
        "nominal.npz",
    ]
    d = np.load(full.path / "chunk_00002.npz")  # the last, partial chunk: samples 8, 9
    np.testing.assert_array_equal(d["index"], [8, 9])
    assert d["params"].shape == (2, 19) and d["traj_gamma"].shape == (2, 11)
    m = json.loads((full.path / "manifest.json").read_text())
    # each chunk carries the sweep it belongs to (tests/test_sweep_integrity.py)
    assert str(d["fingerprint"]) == m["fingerprint"] and json.loads(str(d["identity"]))["n"] == N
    assert (
        m["n"] == N
        and m["chunk_size"] == CHUNK
        and m["param_names"][:2] == ["T_struct", "fuel_fraction"]
    )
    # the parameters are the model's draws for (key, i)
    _, _, _, model, key = None, None, None, hj.uncertainty.table_5_1("20%"), jax.random.key(1)
    np.testing.assert_array_equal(full.params, np.asarray(model.sample_batch(key, np.arange(N))))
    np.testing.assert_array_equal(full.nominal["params"], np.asarray(model.nominal()))
    assert full.nominal["result"] == 0
    np.testing.assert_allclose(full.nominal["traj"]["gamma"][0], 0.0, atol=1e-9)  # trimmed level


def test_flags_failed_runs_counted_not_averaged(full):
    assert 0 < full.n_failed < N, "the 20 % case with this key has departures within 1 s"
    bad = ~full.ok
    assert np.all(np.isnan(full["gamma_final"][bad])) and np.all(
        np.isfinite(full["gamma_final"][full.ok])
    )
    dep = full.result == hj.SimResult._name_to_item["departed"]._value
    assert np.all(full.t_end[dep] < 1.0) and np.all(full.t_end[full.ok] == 1.0)
    assert np.all(np.isnan(full.traj["gamma"][dep, -1]))  # NaN after the departure
    assert sum(full.failures().values()) == full.n_failed
    s = hj.stats.summary(full, "gamma_final")
    assert s.n == full.n_ok and s.n_failed == full.n_failed and s.n_total == N
    np.testing.assert_allclose(s.mean, np.mean(full.values("gamma_final")), rtol=1e-14)


def test_resume_after_interruption_equals_uninterrupted(setup, full, tmp_path):
    veh, ctrl, sc, model, key = setup
    path = tmp_path / "resumed"
    part = hj.sweep(
        veh,
        ctrl,
        sc,
        model,
        n=N,
        key=key,
        path=path,
        chunk_size=CHUNK,
        max_chunks=1,
        progress=False,
    )
    assert part.n_done == CHUNK and not part.complete
    # a write killed half-way leaves a temporary file; a lost chunk is recomputed
    (path / ".chunk_00001.npz.tmp-12345").write_bytes(b"partial")
    part = hj.sweep(
        veh,
        ctrl,
        sc,
        model,
        n=N,
        key=key,
        path=path,
        chunk_size=CHUNK,
        max_chunks=1,
        progress=False,
    )
    assert part.n_done == 2 * CHUNK
    (path / "chunk_00000.npz").unlink()
    done = hj.sweep(veh, ctrl, sc, model, n=N, key=key, path=path, chunk_size=CHUNK, progress=False)
    assert done.complete and not list(path.glob(".*tmp*"))
    _assert_same(done, full)
    _assert_same(hj.load_sweep(path), full)


def test_threads_give_the_same_numbers(setup, full, tmp_path):
    """Chunks run from several threads at once (the default: one per core) or one after another
    give bit-identical files; a bad thread count is refused."""
    veh, ctrl, sc, model, key = setup
    kw = dict(n=N, key=key, chunk_size=CHUNK, progress=False)
    for threads in (1, 3):
        # the suite runs on a one-thread XLA pool (tests/conftest.py): more chunk threads warn
        one_pool = threads > 1 and _sweep._xla_pool_size() == 1
        with pytest.warns(UserWarning, match="one at a time") if one_pool else nullcontext():
            out = hj.sweep(
                veh, ctrl, sc, model, path=tmp_path / f"t{threads}", threads=threads, **kw
            )
        assert out.complete
        _assert_same(out, full)
    with pytest.raises(ValueError, match="threads"):
        hj.sweep(veh, ctrl, sc, model, path=tmp_path / "bad", threads=0, **kw)


def test_changed_settings_are_refused(setup, full):
    veh, ctrl, sc, model, key = setup
    kw = dict(path=full.path, chunk_size=CHUNK, progress=False)
    with pytest.raises(ValueError, match="cannot be resumed"):
        hj.sweep(veh, ctrl, sc, model, n=N + 2, key=key, **kw)
    with pytest.raises(ValueError, match="key_data"):
        hj.sweep(veh, ctrl, sc, model, n=N, key=jax.random.key(2), **kw)
    with pytest.raises(ValueError, match="model"):
        hj.sweep(veh, ctrl, sc, hj.uncertainty.table_5_1("2%"), n=N, key=key, **kw)
    with pytest.raises(ValueError, match="chunk_size"):
        hj.sweep(veh, ctrl, sc, model, n=N, key=key, path=full.path, chunk_size=5, progress=False)
    with pytest.raises(ValueError, match="trajectory"):
        hj.sweep(veh, ctrl, sc, model, n=N, key=key, trajectories=("nope",), **kw)
    # an identical call just loads the finished folder
    again = hj.sweep(veh, ctrl, sc, model, n=N, key=key, **kw)
    _assert_same(again, full)


@pytest.mark.slow
def test_dask_cluster_equals_in_process(setup, full, tmp_path):
    distributed = pytest.importorskip("distributed")
    veh, ctrl, sc, model, key = setup
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cl:
        with distributed.Client(cl) as client:
            out = hj.sweep(
                veh,
                ctrl,
                sc,
                model,
                n=N,
                key=key,
                path=tmp_path / "dask",
                chunk_size=CHUNK,
                client=client,
                progress=False,
            )
    assert out.complete
    _assert_same(out, full)


def test_a_dask_worker_with_other_software_refuses_its_chunk():
    from hsvjax._sweep_store import _package_code_fingerprint, _versions

    versions = dict(_versions(), jax="0.0.1")
    with pytest.raises(RuntimeError, match=r"jax .* \(worker\) vs 0.0.1 \(client\)"):
        _sweep._dask_task(b"", 0, None, (versions, _package_code_fingerprint()))
    with pytest.raises(RuntimeError, match="hsvjax's source differs"):
        _sweep._dask_task(b"", 0, None, (_versions(), "0" * 64))


def test_default_threads_follow_the_xla_pool(monkeypatch):
    """One chunk thread per core, but one when XLA's pool has a single thread (the chunks would
    queue for it); PJRT_NPROC wins over NPROC, as in XLA."""
    monkeypatch.delenv("PJRT_NPROC", raising=False)
    monkeypatch.delenv("NPROC", raising=False)
    assert _sweep._xla_pool_size() is None
    assert _sweep._default_threads() == _sweep._cores()
    monkeypatch.setenv("NPROC", "1")
    assert _sweep._default_threads() == 1
    monkeypatch.setenv("PJRT_NPROC", "2")
    assert _sweep._xla_pool_size() == 2
    assert _sweep._default_threads() == _sweep._cores()
    monkeypatch.setenv("PJRT_NPROC", "1")
    assert _sweep._default_threads() == 1
    with pytest.warns(UserWarning, match="one at a time"):
        assert _sweep._checked_threads(2) == 2


def test_a_sobol_sweep_draws_its_rows_from_key_i_and_n_and_records_the_sampler(
    setup, full, tmp_path
):
    veh, ctrl, sc, model, key = setup
    sob = hj.uncertainty.Sobol()
    kw = dict(n=N, key=key, chunk_size=CHUNK, progress=False)
    res = hj.sweep(veh, ctrl, sc, model, path=tmp_path / "sobol", sampler=sob, **kw)
    assert res.complete and res.n_done == N
    table = np.asarray(model.sample_batch(key, np.arange(N), n=N, sampler=sob))
    np.testing.assert_array_equal(res.params, table)
    assert not np.array_equal(res.params, full.params)  # another table than Monte Carlo's
    m = json.loads((res.path / "manifest.json").read_text())
    assert m["sampler"] == {"type": "Sobol", "scramble": True}
    assert "sampler" not in json.loads((full.path / "manifest.json").read_text())
    # resuming the folder with another sampler is another sweep
    with pytest.raises(ValueError, match="different sweep"):
        hj.sweep(veh, ctrl, sc, model, path=tmp_path / "sobol", **kw)
    with pytest.raises(TypeError, match="sampler must be"):
        hj.sweep(veh, ctrl, sc, model, path=tmp_path / "x", sampler="sobol", **kw)
