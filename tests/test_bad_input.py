"""Issues 13 and 31: bad input tried systematically across the public API. Every case gets a clear error
(``ValueError`` naming what to change, or the documented exception) or a per-member flag — never a
silent NaN in a statistic, lost files or a hang.

Compiled work is kept small and shared: one trim batch, one 4-member ensemble of 3 solver steps,
one 8-run sweep (0.3 s of the climb) whose folder every sweep test copies, and a one-gain tuner.
"""

import json
import math
import os
import shutil
import subprocess
import sys
import warnings

import equinox as eqx
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

import hsvjax as hj
from hsvjax.controllers.base import Controller

FAST = settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
CODE = {name: item._value for name, item in hj.SimResult._name_to_item.items()}
TRIM_CODE = {name: item._value for name, item in hj.TrimResult._name_to_item.items()}


# ---- vehicle files ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def parker_dict(parker):
    return hj.vehicle_to_dict(parker)


def _load(tmp_path, data, suffix=".json"):
    p = tmp_path / f"veh{suffix}"
    p.write_text(json.dumps(data) if suffix == ".json" and not isinstance(data, str) else data)
    return hj.load_vehicle(p)


SCALARS = [f.name for f in hj.FIELDS if f.kind == "scalar"]
ARRAYS = [f.name for f in hj.FIELDS if f.kind != "scalar"]
BAD_NUMBERS = [float("nan"), float("inf"), -float("inf")]
BAD_TYPES = ["abc", True, None, {"nested": 1.0}]


@FAST
@given(field=st.sampled_from([f.name for f in hj.FIELDS]), bad=st.sampled_from(BAD_NUMBERS))
def test_vehicle_file_with_a_non_finite_number_names_the_field(parker_dict, tmp_path, field, bad):
    data = json.loads(json.dumps(parker_dict))
    v = data[field]["value"]
    data[field]["value"] = [bad] + v[1:] if isinstance(v, list) else bad
    with pytest.raises(ValueError, match=f"field '{field}'.*(NaN|infinite)"):
        hj.vehicle_from_dict(data)


@FAST
@given(field=st.sampled_from([f.name for f in hj.FIELDS]), bad=st.sampled_from(BAD_TYPES))
def test_vehicle_file_with_a_wrong_type_names_the_field(parker_dict, field, bad):
    data = json.loads(json.dumps(parker_dict))
    data[field]["value"] = bad
    with pytest.raises(ValueError, match=f"field '{field}'"):
        hj.vehicle_from_dict(data)


@FAST
@given(
    field=st.sampled_from(ARRAYS),
    extra=st.integers(min_value=1, max_value=3),
    shorten=st.booleans(),
)
def test_vehicle_file_with_wrong_array_lengths_names_the_field(parker_dict, field, extra, shorten):
    data = json.loads(json.dumps(parker_dict))
    v = data[field]["value"]
    data[field]["value"] = v[:-1] if shorten and len(v) > 1 else v + [0.0] * extra
    with pytest.raises(ValueError, match=f"'{field}'|'omega'"):
        hj.vehicle_from_dict(data)


@pytest.mark.parametrize("field", ["m", "CL_alpha", "qbar_ref"])
def test_vehicle_file_with_a_list_for_a_number(parker_dict, field):
    data = json.loads(json.dumps(parker_dict))
    data[field]["value"] = [1.0, 2.0]
    with pytest.raises(ValueError, match=f"field '{field}': expected one number"):
        hj.vehicle_from_dict(data)


def test_vehicle_file_missing_unknown_and_meta_fields(parker_dict, tmp_path):
    data = json.loads(json.dumps(parker_dict))
    del data["Iyy"]
    with pytest.raises(ValueError, match=r"missing field\(s\) \['Iyy'\].*base"):
        hj.vehicle_from_dict(data)
    data = json.loads(json.dumps(parker_dict)) | {"I_yy": 1.0}
    with pytest.raises(ValueError, match=r"Unknown vehicle field\(s\) \['I_yy'\]"):
        hj.vehicle_from_dict(data)
    data = json.loads(json.dumps(parker_dict)) | {"mode_forces_scale_with_qbar": "no"}
    with pytest.raises(ValueError, match="'mode_forces_scale_with_qbar' must be a bool"):
        hj.vehicle_from_dict(data)
    # a user file overriding one number on top of a preset still works
    veh = _load(tmp_path, {"base": "parker2007", "m": 100.0})
    assert float(veh.m) == 100.0 and float(veh.Iyy) == float(hj.presets.parker2007().Iyy)


@pytest.mark.parametrize(
    "suffix,text",
    [
        (".json", '{"base": "parker2007", "m": 1.0'),
        (".json", "[1, 2, 3]"),
        (".toml", 'base = "parker2007"\nm = = 3'),
        (".toml", "m = nan\nbase = 'parker2007'"),
    ],
)
def test_vehicle_file_that_does_not_parse(tmp_path, suffix, text):
    with pytest.raises(ValueError, match=r"Vehicle (file|field)"):
        _load(tmp_path, text, suffix)


def test_tree_at_edits_skip_the_constructor_and_are_flagged(parker):
    assert bool(parker.is_physical())
    for where, value in [
        (lambda v: v.m, -1.0),
        (lambda v: v.zeta, -parker.zeta),
        (lambda v: v.omega, parker.omega.at[0].set(jnp.nan)),
        (lambda v: v.de_min, 1.0),
    ]:
        bad = eqx.tree_at(where, parker, jnp.asarray(value))
        assert not bool(bad.is_physical())
    batch = jax.vmap(lambda s: eqx.tree_at(lambda v: v.m, parker, parker.m * s))(
        jnp.array([1.0, -0.5, 2.0])
    )
    np.testing.assert_array_equal(np.asarray(batch.is_physical()), [True, False, True])


# ---- flight conditions and trims ----------------------------------------------------------------


@FAST
@given(
    h=st.one_of(
        st.floats(max_value=-1e-6, allow_nan=False, allow_infinity=True),
        st.floats(min_value=2.83e5, allow_nan=False),
        st.just(float("nan")),
    )
)
def test_condition_outside_the_atmosphere_is_refused(h):
    with pytest.raises(ValueError, match="h = .* is not an altitude"):
        hj.FlightCondition(h=h, V=7702.0)


@FAST
@given(
    name=st.sampled_from(["V", "mach", "qbar"]),
    value=st.one_of(
        st.floats(max_value=0.0, allow_nan=False), st.just(float("nan")), st.just(float("inf"))
    ),
)
def test_condition_with_a_non_positive_or_nan_speed_is_refused(name, value):
    kw = {"h": 85_000.0, name: value}
    with pytest.raises(ValueError, match=f"{name} = "):
        hj.FlightCondition(**kw)


def test_mach_qbar_pair_outside_the_atmosphere_is_flagged(parker):
    # Mach 8 at 1e6 psf would need air denser than at sea level: no altitude in the model.
    cond = hj.FlightCondition(
        mach=jnp.array([8.0, 8.0]), qbar=jnp.array([2000.0, 1.0e6]), gamma=jnp.zeros(2)
    )
    tp = jax.vmap(lambda c: hj.trim(parker, c, throw=False))(cond)
    assert int(tp.result._value[1]) == TRIM_CODE["altitude_not_found"]
    assert int(tp.result._value[0]) == TRIM_CODE["successful"]
    with pytest.raises(ValueError, match="no altitude inside the atmosphere"):
        hj.trim(parker, hj.FlightCondition(mach=8.0, qbar=1.0e6))


@pytest.fixture(scope="module")
def trim_batch(parker):
    # member 1 needs an elevator far beyond its limits (a nose-heavy CM_0), member 2 has no thrust
    cm0 = parker.CM_0 * jnp.array([1.0, 40.0, 1.0])
    beta = parker.beta * jnp.array([1.0, 1.0, 0.0])[:, None]
    return jax.vmap(lambda a, b: eqx.tree_at(lambda v: (v.CM_0, v.beta), parker, (a, b)))(cm0, beta)


def test_trim_that_cannot_be_found_is_flagged_per_member_under_vmap(
    parker, trim_batch, nominal_condition
):
    tp = jax.jit(jax.vmap(lambda v: hj.trim(v, nominal_condition, throw=False)))(trim_batch)
    codes = np.asarray(tp.result._value)
    assert codes[0] == TRIM_CODE["successful"] and codes[1] != 0 and codes[2] != 0
    one = hj.trim(parker, nominal_condition)  # the good member is untouched by the bad ones
    np.testing.assert_allclose(float(tp.x.alpha[0]), float(one.x.alpha), rtol=1e-10)
    with pytest.raises(
        Exception, match="trim"
    ):  # throw=True under jit(vmap): equinox runtime error
        jax.block_until_ready(
            jax.jit(jax.vmap(lambda v: hj.trim(v, nominal_condition)))(trim_batch)
        )
    member = jax.tree_util.tree_map(lambda a: a[1] if eqx.is_array(a) else a, trim_batch)
    with pytest.raises(ValueError, match=r"Trim failed: .*\(limit: "):
        hj.trim(member, nominal_condition)


# ---- simulations: max_steps, NaN gains, non-physical plants --------------------------------------


class _Gain(Controller):
    """Trim inputs plus a pitch-rate feedback ``k * Q`` (zero at trim, NaN when ``k`` is)."""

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
def climb():
    return hj.scenarios.get("parker_climb").with_duration(0.3, n_save=4)


@pytest.fixture(scope="module")
def ensemble(parker, climb):
    k = jnp.array([[0.0, -0.1], [jnp.nan, -0.1], [0.0, -0.1], [0.0, -0.1], [jnp.inf, -0.1]])
    m = parker.m * jnp.array([1.0, 1.0, -1.0, 1.0, 1.0])
    zeta = parker.zeta * jnp.array([1.0, 1.0, 1.0, -1.0, 1.0])[:, None]
    vehicles = jax.vmap(lambda a, b: eqx.tree_at(lambda v: (v.m, v.zeta), parker, (a, b)))(m, zeta)
    return hj.simulate_ensemble(
        vehicles, _Gain(k=k), climb, controller_batched=True, max_steps=3, batch_size=4
    )


def test_ensemble_flags_max_steps_nan_gains_nonphysical_plants_and_infinite_gains(ensemble):
    assert [int(c) for c in ensemble.result._value] == [
        CODE["max_steps_reached"],
        CODE["nan_gains"],
        CODE["nonphysical_vehicle"],
        CODE["nonphysical_vehicle"],
        CODE["non_finite_start"],
    ]
    # and by name, member by member
    assert list(ensemble.status) == [
        "max_steps_reached",
        "nan_gains",
        "nonphysical_vehicle",
        "nonphysical_vehicle",
        "non_finite_start",
    ]
    # the infinite gain's run ends at its start: one valid sample, NaN after it
    assert float(ensemble.t_end[4]) == 0.0
    assert np.asarray(ensemble.valid[4]).tolist() == [True, False, False, False]
    assert np.all(np.isnan(np.asarray(ensemble.x.V[4])[1:]))


def test_run_stopped_by_max_steps_has_nan_after_its_end(ensemble, climb):
    t_end = float(ensemble.t_end[0])
    assert 0.0 < t_end < climb.duration and int(ensemble.num_steps[0]) == 3
    valid = np.asarray(ensemble.valid[0])
    np.testing.assert_array_equal(valid, np.asarray(ensemble.ts[0]) <= t_end + 1e-9)
    assert np.all(np.isnan(np.asarray(ensemble.x.V[0])[~valid]))
    assert np.all(np.isfinite(np.asarray(ensemble.x.V[0])[valid]))


def test_eager_nan_gains_raise_naming_the_gain(parker, climb):
    with pytest.raises(ValueError, match=r"_Gain\.k contains NaN"):
        hj.simulate(parker, _Gain(k=jnp.array([0.0, jnp.nan])), climb)


def test_standard_controllers_carry_no_nan(parker, three):
    for ctrl in (
        hj.controllers.Hierarchical.new(three, gains=hj.controllers.HierarchicalGains.thesis()),
        hj.controllers.FeedbackLinearization.parker2007(parker),
    ):
        for leaf in jax.tree_util.tree_leaves(ctrl):
            if eqx.is_inexact_array(leaf):
                assert not np.any(np.isnan(np.asarray(leaf)))


# ---- sweeps: non-physical draws, damaged, foreign and busy folders -------------------------------

N_SWEEP, CHUNK = 8, 4


@pytest.fixture(scope="module")
def sweep_setup(parker, climb):
    U = hj.uncertainty
    model = U.Model(
        [
            U.Param("m", U.Normal(1.0, 0.8, 4.0), ("m",), "scale", None, "mass, far too wide"),
            U.Param("zeta", U.Normal(1.0, 2.0, 4.0), ("zeta",), "scale", None, "damping"),
        ],
        name="nonphysical",
    )
    return parker, _Gain(k=jnp.array([0.0, -0.1])), climb, model, jax.random.key(5)


def _sweep(setup, path, **kw):
    veh, ctrl, sc, model, key = setup
    return hj.sweep(
        veh,
        ctrl,
        sc,
        model,
        n=N_SWEEP,
        key=key,
        path=path,
        chunk_size=CHUNK,
        max_steps=200,
        progress=False,
        **kw,
    )


@pytest.fixture(scope="module")
def swept(sweep_setup, tmp_path_factory):
    return _sweep(sweep_setup, tmp_path_factory.mktemp("bad") / "sweep")


def _copy(swept, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(swept.path, dst)
    return dst


def _files(path):
    return {p.name: p.read_bytes() for p in sorted(path.iterdir())}


def test_nonphysical_draws_are_flagged_and_left_out_of_statistics(swept):
    p = swept.params
    nonphys = (p[:, 0] <= 0) | (p[:, 1] < 0)
    assert 0 < nonphys.sum() < N_SWEEP, "this key draws some negative masses or damping"
    np.testing.assert_array_equal(swept.result == CODE["nonphysical_vehicle"], nonphys)
    assert swept.failures().get("nonphysical_vehicle") == int(nonphys.sum())
    assert np.all(np.isnan(swept["V_final"][nonphys]))
    s = hj.stats.summary(swept, "V_final")
    assert s.n + s.n_failed == N_SWEEP and s.n <= int((~nonphys).sum()) and math.isfinite(s.mean)


def test_truncated_chunk_is_set_aside_and_recomputed(swept, sweep_setup, tmp_path):
    path = _copy(swept, tmp_path)
    chunk = path / "chunk_00001.npz"
    chunk.write_bytes(chunk.read_bytes()[: chunk.stat().st_size // 2])
    with pytest.warns(UserWarning, match="damaged chunk"):
        part = hj.load_sweep(path)
    assert (
        part.damaged == ["chunk_00001.npz"] and part.n_done == N_SWEEP - CHUNK and not part.complete
    )
    with pytest.warns(UserWarning, match="unreadable or truncated"):
        redone = _sweep(sweep_setup, path)
    assert redone.complete and not redone.damaged
    np.testing.assert_array_equal(redone.result, swept.result)
    np.testing.assert_array_equal(redone.final["V"], swept.final["V"])
    kept = [p.name for p in path.iterdir() if p.name.startswith("chunk_00001.npz.damaged-")]
    assert len(kept) == 1  # the damaged file is kept, not deleted


def test_damaged_or_foreign_manifest_is_refused_and_nothing_is_deleted(
    swept, sweep_setup, tmp_path
):
    path = _copy(swept, tmp_path)
    m = json.loads((path / "manifest.json").read_text())
    for text, match in [
        ('{"format": "hsvjax-sweep/1", "n": 8', "damaged"),
        (json.dumps(m | {"format": "hsvjax-sweep/0"}), "format 'hsvjax-sweep/0'"),
        # a hand edit of one entry: the manifest's own fingerprint no longer matches (issue 31)
        (json.dumps(m | {"n": 9}), "different sweep|does not match its entries"),
    ]:
        (path / "manifest.json").write_text(text)
        before = _files(path)
        with pytest.raises(ValueError, match=match):
            _sweep(sweep_setup, path)
        if "different sweep" not in match:
            with pytest.raises(ValueError, match=match):
                hj.load_sweep(path)
        assert _files(path) == before


def test_folder_of_an_older_version_with_fewer_result_codes_resumes(swept, sweep_setup, tmp_path):
    path = _copy(swept, tmp_path)
    m = json.loads((path / "manifest.json").read_text())
    # a version before nonphysical_vehicle, nan_gains and non_finite_start were appended
    old_codes = m["result_codes"][: m["result_codes"].index("nonphysical_vehicle")]
    (path / "manifest.json").write_text(json.dumps(m | {"result_codes": old_codes}))
    out = _sweep(sweep_setup, path)
    assert (
        out.complete
        and json.loads((path / "manifest.json").read_text())["result_codes"] == m["result_codes"]
    )


@pytest.mark.slow
def test_a_second_writer_is_refused_while_the_first_runs(swept, sweep_setup, tmp_path):
    path = _copy(swept, tmp_path)
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (path / ".lock").write_text(
            json.dumps({"pid": holder.pid, "host": os.uname().nodename, "since": "now"})
        )
        before = _files(path)
        with pytest.raises(
            RuntimeError, match=f"being written by another sweep \\(process {holder.pid}"
        ):
            _sweep(sweep_setup, path)
        assert _files(path) == before
    finally:
        holder.kill()
        holder.wait()
    # the holder is gone: its lock is stale, taken over with a warning, and released after
    with pytest.warns(UserWarning, match="no longer runs"):
        out = _sweep(sweep_setup, path)
    assert out.complete and not (path / ".lock").exists()


def test_concurrent_sweeps_in_threads_one_is_refused(swept, sweep_setup, tmp_path):
    import threading

    from hsvjax._sweep_store import _FolderLock

    path = _copy(swept, tmp_path)
    inside, release = threading.Event(), threading.Event()

    def first():
        with _FolderLock(path):
            inside.set()
            release.wait(30)

    t = threading.Thread(target=first)
    t.start()
    try:
        assert inside.wait(30)
        with pytest.raises(RuntimeError, match="being written by another sweep"):
            _sweep(sweep_setup, path)
    finally:
        release.set()
        t.join()
    assert not (path / ".lock").exists()


# ---- the tuner: NaN gradients, an objective infinite everywhere ---------------------------------


class _Plant(eqx.Module):
    k: jax.Array


def _problem(objective):
    space = hj.tuning.GainSpace(
        {"k": jnp.asarray(2.0)},
        {"k": (0.1, 10.0)},
        lambda c, g: eqx.tree_at(lambda p: p.k, c, g["k"]),
    )
    return hj.tuning.Problem(space, _Plant(k=jnp.asarray(2.0)), objective)


def test_tuner_with_a_nan_gradient_counts_it_and_keeps_finite_gains():
    # a finite cost whose derivative is NaN in forward and reverse mode (0 * d sqrt(x)/dx at x = 0)
    obj = lambda c, key=None: (c.k - 1.0) ** 2 + 0.0 * jnp.sqrt(c.k - c.k)
    res = hj.tuning.optimize(_problem(obj), steps=4, progress=False)
    assert res.n_bad_gradients >= 4
    assert all(math.isfinite(float(v)) for v in res.gains.values()) and math.isfinite(res.cost)


def test_tuner_with_an_objective_infinite_everywhere_raises():
    obj = lambda c, key=None: jnp.inf * c.k
    with pytest.raises(FloatingPointError, match="not finite at the starting gains"):
        hj.tuning.optimize(_problem(obj), steps=3, progress=False)
    with pytest.raises(FloatingPointError, match="no sample gave a finite cost"):
        hj.tuning.random_search(_problem(obj), 4, jax.random.key(0), batch=4, progress=False)


def test_no_warning_escapes_for_good_input(parker, nominal_condition):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        hj.FlightCondition(h=85_000.0, V=7702.0808)
        hj.vehicle_from_dict(hj.vehicle_to_dict(parker))


# ---- issue 31: no silent no-ops, clear errors at the API boundary ------------------------------


def test_vehicle_json_with_a_key_given_twice_is_refused(parker_dict, tmp_path):
    text = json.dumps(parker_dict)
    twice = text[:-1] + ', "m": {"value": 1.0}}'  # "m" again at the end: JSON keeps the last
    with pytest.raises(ValueError, match=r"Vehicle file .*\(the key 'm' is given twice\)"):
        _load(tmp_path, twice)
    inner = '{"base": "parker2007", "m": {"value": 300.0, "value": 3.0}}'
    with pytest.raises(ValueError, match="the key 'value' is given twice"):
        _load(tmp_path, inner)


@pytest.mark.parametrize("base", [["parker2007"], 3, True, {"name": "parker2007"}, "parker"])
def test_vehicle_file_base_that_is_not_a_preset_name(base):
    with pytest.raises(ValueError, match=r"base must be the name of a preset.*parker2007"):
        hj.vehicle_from_dict({"base": base, "m": 100.0})


@FAST
@given(
    field=st.sampled_from([f.name for f in hj.FIELDS]),
    big=st.integers(min_value=2**1024, max_value=2**1100),
    sign=st.sampled_from([1, -1]),
)
def test_vehicle_file_with_an_integer_beyond_float64_names_the_field(parker_dict, field, big, sign):
    data = json.loads(json.dumps(parker_dict))
    v = data[field]["value"]
    data[field]["value"] = [sign * big] + v[1:] if isinstance(v, list) else sign * big
    with pytest.raises(ValueError, match=f"field '{field}'.*beyond the range of a float64"):
        hj.vehicle_from_dict(data)


def test_vehicle_file_table_keys_units_and_tags_are_checked(parker_dict, tmp_path):
    entry = lambda **kw: {"base": "parker2007", "m": {"value": 300.0, **kw}}
    with pytest.raises(ValueError, match=r"'m': unknown key\(s\) \['valeu'\]"):
        hj.vehicle_from_dict(entry(valeu=1.0))
    with pytest.raises(ValueError, match=r"'m' is in slug/ft, but its table says unit = 'kg'"):
        hj.vehicle_from_dict(entry(unit="kg"))
    for key, bad in (("tag", 1), ("source", None), ("tag", True)):
        with pytest.raises(ValueError, match=f"'m': {key} must be a text"):
            hj.vehicle_from_dict(entry(**{key: bad}))
    with pytest.raises(TypeError, match="data must be a dict"):
        hj.vehicle_from_dict([("m", 1.0)])
    # the file save_vehicle writes (with units) reads back
    hj.save_vehicle(hj.presets.parker2007(), tmp_path / "v.json")
    assert float(hj.load_vehicle(tmp_path / "v.json").m) == float(parker_dict["m"]["value"])
    assert float(hj.vehicle_from_dict(entry(unit="slug/ft", tag="A")).m) == 300.0


@FAST
@given(
    name=st.sampled_from(["h", "V", "gamma"]),
    bad=st.sampled_from(["85000", "", b"1", True, False, np.bool_(True), [1.0, "2"], [1.0, None]]),
)
def test_flight_condition_refuses_texts_and_bools(name, bad):
    kw = {"h": 85_000.0, "V": 7702.0, name: bad}
    with pytest.raises(TypeError, match=f"FlightCondition: {name} must be a number"):
        hj.FlightCondition(**kw)


def test_trim_at_gamma_180_under_jit_is_flagged_not_successful(parker):
    def one(g):
        return hj.trim(parker, hj.FlightCondition(h=85_000.0, V=7702.0808, gamma=g), throw=False)

    tp = jax.jit(one)(jnp.pi)
    assert int(tp.result._value) == TRIM_CODE["gamma_range"]
    codes = jax.jit(jax.vmap(one))(jnp.array([0.0, jnp.pi, jnp.nan, -jnp.pi / 2])).result._value
    assert [int(c) for c in codes] == [
        TRIM_CODE["successful"],
        TRIM_CODE["gamma_range"],
        TRIM_CODE["gamma_range"],
        TRIM_CODE["gamma_range"],
    ]
    with pytest.raises(Exception, match="flight-path angle"):  # throw=True under jit
        jax.block_until_ready(
            jax.jit(lambda g: hj.trim(parker, hj.FlightCondition(h=85_000.0, V=7702.0, gamma=g)))(
                jnp.pi
            )
        )


def test_trim_outside_the_fits_envelope_is_refused_eagerly_and_flagged_per_member(parker):
    with pytest.raises(ValueError, match=r"outside the envelope .*this condition: Mach 8\.00"):
        hj.trim(parker, hj.FlightCondition(h=0.0, mach=8.0))  # ~1.4e5 psf
    cond = hj.FlightCondition(
        h=jnp.array([85_000.0, 0.0, 85_000.0]), mach=jnp.array([7.8, 8.0, 20.0]), gamma=jnp.zeros(3)
    )
    tp = jax.vmap(lambda c: hj.trim(parker, c, throw=False))(cond)
    assert [int(c) for c in tp.result._value] == [
        TRIM_CODE["successful"],
        TRIM_CODE["fit_envelope"],
        TRIM_CODE["fit_envelope"],
    ]
    lo, hi = hj._trim.FIT_ENVELOPE["qbar"]
    assert lo < 2000.0 < hi  # the fits' own dynamic pressure is inside


@FAST
@given(
    duration=st.one_of(
        st.floats(max_value=0.0, allow_nan=False, allow_infinity=True),
        st.sampled_from([float("nan"), float("inf")]),
    )
)
def test_scenario_duration_that_is_not_finite_and_positive_is_refused(duration):
    with pytest.raises(ValueError, match="give a finite duration > 0"):
        hj.scenarios.get("fpa_step").with_duration(duration)


@pytest.mark.parametrize(
    "kw,err,match",
    [
        (dict(duration=1.0, n_save=1), ValueError, "save at least 2 samples"),
        (dict(duration=1.0, n_save=0), ValueError, "save at least 2 samples"),
        (dict(duration=1.0, n_save=2.5), TypeError, "n_save must be an integer"),
        (dict(duration="3"), TypeError, "duration must be a number"),
        (dict(duration=True), TypeError, "duration must be a number"),
    ],
)
def test_scenario_steps_are_checked(kw, err, match):
    with pytest.raises(err, match=match):
        hj.scenarios.get("parker_climb").with_duration(**kw)


def test_scenario_built_with_a_bad_step_or_mach_range_is_refused(nominal_condition):
    base = hj.scenarios.get("parker_climb")
    import dataclasses

    for kw, match in [
        (dict(max_step=0.0), "max_step = 0.0"),
        (dict(max_step=float("nan")), "max_step = nan"),
        (dict(mach_range=(16.0, 4.0)), "mach_range"),
    ]:
        with pytest.raises(ValueError, match=match):
            dataclasses.replace(base, **kw)


def test_uncertain_entry_past_the_end_of_its_array_is_refused(parker, three, climb, tmp_path):
    U = hj.uncertainty
    with pytest.raises(ValueError, match=r"'beta\[9\]' is past the end of 'beta'.*entries 0 to 7"):
        U.Param("b", U.Normal(1.0, 0.1), ("beta[9]",))
    with pytest.raises(ValueError, match=r"'m' is one number"):
        U.Param("m", U.Normal(1.0, 0.1), ("m[0]",))
    with pytest.raises(ValueError, match="integers >= 0"):
        U.Param("b", U.Normal(1.0, 0.1), ("beta[-1]",))
    model = U.Model([U.Param("w3", U.Normal(1.0, 0.1), ("omega[2]",))])
    past = r"'omega\[2\]' is past the end of 'omega': this vehicle \(parker2007\) has 2 flexible"
    for build in (
        lambda: model.sample_vehicles(parker, jax.random.key(0), 2),
        lambda: model.vehicle(parker, model.nominal()),
        lambda: model.sampler(parker),
        lambda: U.apply_inputs(model.inputs, parker, model.nominal()),  # the check under vmap too
        lambda: jax.jit(lambda v: model.vehicles(parker, v))(jnp.ones((2, 1))),
    ):
        with pytest.raises(ValueError, match=past):
            build()
    # hj.sweep refuses it up front, before it creates the folder
    folder = tmp_path / "sweep"
    with pytest.raises(ValueError, match=past):
        hj.sweep(
            parker, _Gain(k=jnp.zeros(2)), climb, model, n=2, key=jax.random.key(0), path=folder
        )
    assert not folder.exists()
    corr = U.CorrelatedNormal(["a", "b"], ["m", "zeta[2]"], [0.1, 0.1], np.eye(2))
    with pytest.raises(ValueError, match=r"'zeta\[2\]' is past the end"):
        U.Model([corr]).check(parker)
    # on the three-mode vehicle the entry exists and moves only that mode
    vs = model.sample_vehicles(three, jax.random.key(0), 3)
    om = np.asarray(vs.omega)
    assert np.all(om[:, :2] == np.asarray(three.omega)[:2]) and np.all(om[:, 2] != three.omega[2])


class _One(eqx.Module):
    k: jax.Array


def _space(**kw):
    return hj.tuning.GainSpace(
        {"k": 2.0, "j": 1.0},
        {"k": (0.1, 10.0), "j": (0.5, 2.0)},
        lambda c, g: eqx.tree_at(lambda p: p.k, c, g["k"] * g["j"]),
        **kw,
    )


def test_misspelled_gain_and_bound_names_are_refused_listing_the_valid_ones(three):
    with pytest.raises(ValueError, match=r"unknown bound name\(s\) \['kk'\].*\['k', 'j'\]"):
        hj.tuning.GainSpace({"k": 2.0, "j": 1.0}, {"kk": (0.1, 10.0)}, lambda c, g: c)
    ctrl = hj.controllers.Hierarchical.new(three)
    with pytest.raises(ValueError, match=r"hierarchical_space: unknown bound name\(s\) \['k2'\]"):
        hj.tuning.hierarchical_space(ctrl, bounds={"k2": (0.0, 1.0)})
    with pytest.raises(ValueError, match=r"rise_space: unknown bound name\(s\) \['ks'\]"):
        hj.tuning.rise_space(None, bounds={"ks": (1.0, 2.0)})
    with pytest.raises(ValueError, match="bounds must be a pair"):
        hj.tuning.GainSpace({"k": 2.0}, {"k": 1.0}, lambda c, g: c)
    prob = hj.tuning.Problem(_space(), _One(k=jnp.asarray(2.0)), lambda c, key=None: c.k**2)
    with pytest.raises(ValueError, match=r"evaluate: unknown gain name\(s\) \['K'\]"):
        hj.tuning.evaluate(prob, {"K": 1.0})
    assert hj.tuning.evaluate(prob, {"k": 3.0}) == pytest.approx(9.0)
    for call in (
        lambda: prob.space.with_gains(prob.ctrl, {"kk": 1.0}),
        lambda: prob.space.with_initial({"kk": 1.0}),
        lambda: prob.space.params({"kk": 1.0}),
        lambda: prob.space.sample(jax.random.key(0), 2, {"kk": (0.0, 1.0)}),
    ):
        with pytest.raises(ValueError, match=r"\['kk'\]"):
            call()
    with pytest.raises(ValueError, match=r"random_search: unknown range name\(s\) \['jj'\]"):
        hj.tuning.random_search(prob, 2, jax.random.key(0), ranges={"jj": (0.5, 1.0)})


@pytest.mark.parametrize(
    "call,err,match",
    [
        (lambda p: hj.tuning.random_search(p, -4, jax.random.key(0)), ValueError, "n_samples"),
        (lambda p: hj.tuning.random_search(p, 0, jax.random.key(0)), ValueError, "n_samples"),
        (lambda p: hj.tuning.random_search(p, 4.0, jax.random.key(0)), TypeError, "n_samples"),
        (lambda p: hj.tuning.random_search(p, 4, jax.random.key(0), batch=0), ValueError, "batch"),
        (lambda p: hj.tuning.optimize(p, steps=0), ValueError, "steps must be at least 1"),
        (lambda p: hj.tuning.optimize(p, steps=-5), ValueError, "steps must be at least 1"),
        (lambda p: hj.tuning.optimize(p, patience=0), ValueError, "patience"),
        (lambda p: hj.tuning.optimize(p, starts=-1), ValueError, "starts"),
        (lambda p: hj.tuning.optimize(p, max_wall=-1.0), ValueError, "max_wall"),
        (lambda p: hj.tuning.optimize(p, params={"z": 0.0}), ValueError, "params must be"),
    ],
)
def test_tuning_counts_are_checked_before_any_compile(call, err, match):
    prob = hj.tuning.Problem(_space(), _One(k=jnp.asarray(2.0)), lambda c, key=None: c.k**2)
    with pytest.raises(err, match=match):
        call(prob)


@pytest.mark.parametrize("max_steps", [-5, 0, 2.5, True])
def test_simulate_max_steps_is_checked_before_tracing(parker, climb, max_steps):
    with pytest.raises(ValueError, match="max_steps must be an integer >= 1"):
        hj.simulate(parker, _Gain(k=jnp.array([0.0, -0.1])), climb, max_steps=max_steps)


def test_controller_for_another_vehicle_family_is_refused_before_tracing(parker, three):
    sc = hj.scenarios.get("fpa_step").with_duration(0.1, n_save=2)
    hier = hj.controllers.Hierarchical.new(three)
    with pytest.raises(
        ValueError, match=r"designed for a vehicle with 3 flexible modes .*'parker2007' has 2"
    ):
        hj.simulate(parker, hier, sc)
    with pytest.raises(ValueError, match="designed for a vehicle with 3 flexible modes"):
        hj.simulate_ensemble(jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), parker), hier, sc)
    fl = hj.controllers.FeedbackLinearization.parker2007(parker)  # reads Phi, Phi_dot
    with pytest.raises(
        ValueError,
        match=r"measures \['Phi', 'Phi_dot'\], which the plant of scenario 'thermal_tracking'",
    ):
        hj.simulate(three, fl, hj.scenarios.get("thermal_tracking"))


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(max_steps=-5), "max_steps must be an integer >= 1"),
        (dict(max_steps=0), "max_steps must be an integer >= 1"),
        (dict(max_steps=10.0), "max_steps must be an integer >= 1"),
        (dict(rtol=0.0), "rtol must be a finite number > 0"),
        (dict(atol=float("nan")), "atol must be a finite number > 0"),
    ],
)
def test_trim_options_are_checked(parker, nominal_condition, kw, match):
    with pytest.raises(ValueError, match=match):
        hj.trim(parker, nominal_condition, **kw)


def test_vehicle_meta_fields_are_type_checked(parker_dict):
    fields = {f.name: getattr(hj.presets.parker2007(), f.name) for f in hj.FIELDS}
    with pytest.raises(TypeError, match="name must be a text"):
        hj.Vehicle(**fields, name=3)
    with pytest.raises(TypeError, match="mode_forces_scale_with_qbar must be True or False"):
        hj.Vehicle(**fields, mode_forces_scale_with_qbar="no")
    with pytest.raises(ValueError, match=r"'name' must be a str"):
        hj.vehicle_from_dict(json.loads(json.dumps(parker_dict)) | {"name": 7})


def test_eager_nan_reference_is_refused_naming_the_field(parker, climb):
    bad = eqx.tree_at(lambda s: s.reference.qbar, climb, jnp.asarray(jnp.nan))
    with pytest.raises(ValueError, match=r"its reference ClimbProfile\.qbar contains NaN"):
        hj.simulate(parker, _Gain(k=jnp.array([0.0, -0.1])), bad)
