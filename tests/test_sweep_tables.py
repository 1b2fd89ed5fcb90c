"""SweepResult.to_xarray / to_dataframe (issue 34): the same numbers as the sweep folder, bit for
bit, with named dimensions, coordinates, flags of failed runs and the manifest's attributes, and
a NetCDF / parquet round trip where an engine is installed.

Kept small: 8 samples of a 0.3 s climb saved at 4 points, chunks of 4, a one-gain controller and
an input model so wide that some draws are non-physical (negative mass or damping: flagged
``nonphysical_vehicle``)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hsvjax as hj
from hsvjax._sweep_store import VARIABLES
from hsvjax.controllers.base import Controller

N, CHUNK = 8, 4
CODE = {name: i for i, name in enumerate(hj.SimResult._name_to_item)}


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


@pytest.fixture(scope="module")
def swept(parker, tmp_path_factory):
    U = hj.uncertainty
    model = U.Model(
        [
            U.Param("m", U.Normal(1.0, 0.8, 4.0), ("m",), "scale", None, "mass, far too wide"),
            U.Param("zeta", U.Normal(1.0, 2.0, 4.0), ("zeta",), "scale", None, "damping"),
        ],
        name="nonphysical",
    )
    sc = hj.scenarios.get("parker_climb").with_duration(0.3, n_save=4)
    return hj.sweep(
        parker,
        Hold(k=jnp.array([0.0, -0.1])),
        sc,
        model,
        n=N,
        key=jax.random.key(5),
        path=tmp_path_factory.mktemp("tables") / "sweep",
        chunk_size=CHUNK,
        max_steps=200,
        trajectories=("gamma", "V", "alpha"),
        progress=False,
    )


def _bitwise(a, b):
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape
    assert a.tobytes() == b.tobytes()


def test_the_sweep_has_failed_and_successful_members(swept):
    assert swept.complete and 0 < swept.n_failed < N
    assert set(swept.failures()) == {"nonphysical_vehicle"}


def test_to_xarray_round_trip(swept):
    pytest.importorskip("xarray")
    ds = swept.to_xarray()
    assert dict(ds.sizes) == {"sample": N, "time": 4}
    _bitwise(ds["sample"].values, swept.index)
    _bitwise(ds["time"].values, swept.ts)
    assert ds["time"].attrs["units"] == "s"
    for j, name in enumerate(swept.param_names):
        assert ds[name].dims == ("sample",)
        _bitwise(ds[name].values, swept.params[:, j])
    assert set(swept.final) == set(VARIABLES)
    for v in VARIABLES:
        assert ds[v + "_final"].dims == ("sample",)
        _bitwise(ds[v + "_final"].values, swept.final[v])
        assert ds[v + "_final"].attrs["units"] == swept.manifest["units"][v]
    assert sorted(swept.traj) == ["V", "alpha", "gamma"]
    for v, a in swept.traj.items():
        assert ds[v].dims == ("sample", "time")
        _bitwise(ds[v].values, a)
    for k in ("t_end", "num_steps", "ok"):
        _bitwise(ds[k].values, getattr(swept, k))
    _bitwise(ds["result_code"].values, swept.result)
    names = [swept.result_names[c] for c in swept.result]
    assert list(ds["result"].values) == names
    # failed members: flagged, their finals NaN
    bad = ds.sel(sample=~ds["ok"])
    assert bad.sizes["sample"] == swept.n_failed
    assert set(bad["result"].values) == {"nonphysical_vehicle"}
    assert np.all(np.isnan(bad["V_final"].values))
    assert ds.where(ds["ok"], drop=True).sizes["sample"] == swept.n_ok
    # the nominal run
    _bitwise(ds["nominal_gamma"].values, swept.nominal["traj"]["gamma"])
    assert ds["nominal_gamma"].dims == ("time",)
    assert float(ds["nominal_V_final"]) == swept.nominal["final"]["V"]
    assert str(ds["nominal_result"].values) == "successful"
    assert "nominal_gamma" not in swept.to_xarray(nominal=False)
    # attributes: the manifest
    m = swept.manifest
    a = ds.attrs
    assert a["fingerprint"] == m["fingerprint"] and a["n"] == N and a["chunk_size"] == CHUNK
    assert json.loads(a["key_data"]) == m["key_data"] and a["key_impl"] == m["key_impl"]
    assert a["scenario"] == "parker_climb" and a["scenario_duration"] == 0.3
    assert a["model"] == "nonphysical" and a["controller"] == "Hold"
    assert a["version_jax"] == jax.__version__ and a["version_hsvjax"] == m["versions"]["hsvjax"]
    assert json.loads(a["manifest"]) == m
    # shared with the SweepResult, never written through
    with pytest.raises(ValueError, match="read-only"):
        ds["gamma"].values[0, 0] = 1.0


def test_to_dataframe_round_trip(swept):
    pd = pytest.importorskip("pandas")
    df = swept.to_dataframe()
    assert len(df) == N and df.index.name == "sample"
    _bitwise(df.index.values, swept.index)
    expected = (
        list(swept.param_names)
        + [v + "_final" for v in swept.final]
        + ["t_end", "num_steps", "result", "ok"]
    )
    assert list(df.columns) == expected
    for j, name in enumerate(swept.param_names):
        _bitwise(df[name].to_numpy(), swept.params[:, j])
    for v, a in swept.final.items():
        _bitwise(df[v + "_final"].to_numpy(), a)
    for k in ("t_end", "num_steps", "ok"):
        _bitwise(df[k].to_numpy(), getattr(swept, k))
    assert isinstance(df["result"].dtype, pd.CategoricalDtype)
    assert list(df["result"].cat.categories) == list(swept.result_names)
    _bitwise(df["result"].cat.codes.to_numpy().astype(np.int64), swept.result)
    assert (df.loc[~df["ok"], "result"] == "nonphysical_vehicle").all()
    assert (df.loc[df["ok"], "result"] == "successful").all()
    assert df["ok"].sum() == swept.n_ok
    assert df.attrs["fingerprint"] == swept.manifest["fingerprint"]
    # the DataFrame owns its numbers: editing it leaves the SweepResult as it was
    before = swept.params.copy()
    df.iloc[:, 0] = -1.0
    _bitwise(swept.params, before)


def test_names_that_hide_an_output_are_refused(swept, monkeypatch):
    pytest.importorskip("pandas")
    pytest.importorskip("xarray")
    monkeypatch.setattr(swept, "param_names", ("m", "ok"))
    with pytest.raises(ValueError, match="ok"):
        swept.to_dataframe()
    with pytest.raises(ValueError, match="ok"):
        swept.to_xarray()


def test_netcdf_round_trip(swept, tmp_path):
    xr = pytest.importorskip("xarray")
    engines = [e for e in ("h5netcdf", "netcdf4") if _has(e)]
    if not engines:
        pytest.skip("no NetCDF engine (h5netcdf or netCDF4) installed")
    ds = swept.to_xarray()
    file = tmp_path / "sweep.nc"
    ds.to_netcdf(file, engine=engines[0])
    with xr.open_dataset(file, engine=engines[0]) as back:
        back = back.load()
    for name, v in ds.variables.items():
        assert back[name].dims == v.dims
        if v.dtype.kind in "fiub":
            _bitwise(back[name].values, v.values)
        else:
            assert [str(x) for x in np.ravel(back[name].values)] == [
                str(x) for x in np.ravel(v.values)
            ]
    assert back.attrs == ds.attrs


def test_parquet_round_trip(swept, tmp_path):
    pd = pytest.importorskip("pandas")
    pytest.importorskip("pyarrow")
    df = swept.to_dataframe()
    file = tmp_path / "sweep.parquet"
    df.to_parquet(file)
    back = pd.read_parquet(file)
    pd.testing.assert_frame_equal(back, df, check_exact=True)
    for c in df.columns:
        if df[c].dtype.kind == "f":
            _bitwise(back[c].to_numpy(), df[c].to_numpy())


def _has(engine):
    """Whether xarray can write NetCDF-4 with ``engine`` (h5netcdf needs h5py as well)."""
    import importlib.util

    mods = {"h5netcdf": ("h5netcdf", "h5py"), "netcdf4": ("netCDF4",)}[engine]
    return all(importlib.util.find_spec(m) is not None for m in mods)


def test_without_the_extra_the_error_names_it(swept, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "xarray", None)  # import xarray raises ImportError
    monkeypatch.setitem(sys.modules, "pandas", None)
    with pytest.raises(ImportError, match=r"hsvjax\[tables\]"):
        swept.to_xarray()
    with pytest.raises(ImportError, match=r"hsvjax\[tables\]"):
        swept.to_dataframe()
