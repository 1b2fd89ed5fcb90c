"""What engineers keep: self-describing gains files that rebuild the controller, linearizations to
.mat/.npz, python-control objects of batches and trims, and versioned vehicle files."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.io

import hsvjax as hj
from hsvjax import tuning as tu


@pytest.fixture(scope="module")
def lin(parker, parker_trim):
    return hj.linearize(parker, parker_trim, inputs=("Phi", "delta_e"), outputs=("V", "gamma"))


@pytest.mark.parametrize("suffix", [".mat", ".npz"])
def test_linearization_file_round_trip(lin, tmp_path, suffix):
    path = tmp_path / f"lin{suffix}"
    lin.save(path)
    back = hj.Linearization.load(path)
    for k in ("A", "B", "C", "D", "x0", "u0"):
        np.testing.assert_array_equal(np.asarray(getattr(back, k)), np.asarray(getattr(lin, k)))
    assert back.state_names == lin.state_names
    assert back.input_names == lin.input_names and back.output_names == lin.output_names


def test_mat_file_reads_in_scipy_as_the_same_matrices(lin, tmp_path):
    path = tmp_path / "lin.mat"
    lin.save(path)
    raw = scipy.io.loadmat(path)
    for k in ("A", "B", "C", "D"):
        np.testing.assert_array_equal(raw[k], np.asarray(getattr(lin, k)))
    assert [str(np.ravel(x)[0]) for x in np.ravel(raw["state_names"])] == list(lin.state_names)


def test_linearization_file_keeps_extra_arrays_beside_the_model(lin, tmp_path):
    poles = np.linalg.eigvals(np.asarray(lin.A))
    lin.save(tmp_path / "lin.npz", extra=dict(poles=poles))
    with np.load(tmp_path / "lin.npz") as f:
        np.testing.assert_array_equal(f["poles"], poles)
    with pytest.raises(ValueError, match="may not replace"):
        lin.save(tmp_path / "x.npz", extra=dict(A=np.eye(2)))


def test_linearization_file_refuses_other_suffixes(lin, tmp_path):
    with pytest.raises(ValueError, match=r"\.mat .*\.npz"):
        lin.save(tmp_path / "lin.csv")
    with pytest.raises(ValueError, match=r"\.mat .*\.npz"):
        hj.Linearization.load(tmp_path / "lin.txt")


def test_batched_to_control_gives_one_state_space_per_member(lin):
    control = pytest.importorskip("control")
    batch = jax.tree.map(lambda a: jnp.stack([a, 1.1 * a]), lin)
    systems = batch.to_control()
    assert isinstance(systems, list) and len(systems) == 2
    for i, sys in enumerate(systems):
        assert isinstance(sys, control.StateSpace)
        np.testing.assert_array_equal(sys.A, np.asarray(batch.A[i]))
        np.testing.assert_array_equal(sys.D, np.asarray(batch.D[i]))
        assert list(sys.state_labels) == list(lin.state_names)
    single = lin.to_control()
    np.testing.assert_array_equal(systems[0].B, single.B)


def test_trim_point_to_control_operating_point_matches_the_linearization(parker_trim, lin):
    control = pytest.importorskip("control")
    op = parker_trim.to_control(inputs=("Phi", "delta_e"))
    assert isinstance(op, control.OperatingPoint)
    np.testing.assert_array_equal(op.states, np.asarray(lin.x0))
    np.testing.assert_array_equal(op.inputs, np.asarray(lin.u0))
    with pytest.raises(ValueError, match="choose from Phi"):
        parker_trim.to_control(inputs=("throttle",))


# ---- gains files ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def short_fpa():
    return hj.scenarios.get("fpa_step").with_duration(1.0, n_save=11)


def test_gains_file_rebuilds_the_controller_that_flies_the_same_run(three, short_fpa, tmp_path):
    ctrl, space, _ = tu.controller_family("hierarchical_new", three, bounds=tu.HIERARCHICAL_WIDE)
    gains = dict(K1=0.3, K2=1.7, K3=2.2, K4=6.5)
    tuned = space.with_gains(ctrl, gains)
    res = tu.TuningResult(
        gains={k: np.asarray(v) for k, v in {**space.initial, **gains}.items()},
        cost=0.25,
        initial_cost=0.7,
        history=tu.History(),
        ctrl=tuned,
        n_evals=3,
        wall=1.0,
        method="adam",
    )
    res.save(tmp_path, space, family="hierarchical_new", vehicle=three, scenario=short_fpa, key=7)
    data = json.loads((tmp_path / "gains.json").read_text())
    assert data["format"] == tu.GAINS_FORMAT and data["family"] == "hierarchical_new"
    assert data["key"] == 7 and data["cost"] == 0.25 and data["method"] == "adam"
    assert set(data["versions"]) >= {"hsvjax", "jax", "diffrax"}
    assert data["bounds"]["K4"] == list(space.bounds["K4"])

    loaded = tu.load_gains(tmp_path / "gains.json")
    assert loaded.family == "hierarchical_new" and loaded.scenario.name == "fpa_step"
    for f in (f.name for f in hj.FIELDS):  # the vehicle travels in the file
        np.testing.assert_array_equal(np.asarray(getattr(loaded.vehicle, f)), getattr(three, f))
    a = hj.simulate(three, tuned, short_fpa)
    b = hj.simulate(loaded.vehicle, loaded.ctrl, short_fpa)
    assert bool(a.ok) and bool(b.ok)
    for x, y in zip(jax.tree.leaves(a.x), jax.tree.leaves(b.x)):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-12, atol=1e-12)
    assert "K2=1.7" in str(loaded)


def test_gains_file_of_the_feedback_linearization_keeps_its_log_weights(parker, tmp_path):
    ctrl, space, _ = tu.controller_family("feedback_linearization", parker)
    gains = dict(R_V=np.log10(3.0), Q_gamma=np.array([0.5, 0.2, 0.0, -0.3]))
    path = tmp_path / "fl.json"
    tu.save_gains(path, "feedback_linearization", {**space.initial, **gains}, parker, space=space)
    loaded = tu.load_gains(path, veh=parker)
    want = space.with_gains(ctrl, gains)
    for x, y in zip(jax.tree.leaves(want), jax.tree.leaves(loaded.ctrl)):
        np.testing.assert_array_equal(np.asarray(y), np.asarray(x))


def test_gains_files_refuse_what_they_cannot_rebuild(three, tmp_path):
    with pytest.raises(ValueError, match="unknown controller family 'pid'"):
        tu.controller_family("pid", three)
    _, space, _ = tu.controller_family("hierarchical_new", three)
    with pytest.raises(ValueError, match="unknown gain name"):
        tu.save_gains(tmp_path / "g.json", "hierarchical_new", dict(K9=1.0), three, space=space)
    with pytest.raises(ValueError, match="not finite"):
        tu.save_gains(tmp_path / "g.json", "hierarchical_new", dict(K1=float("nan")), three)
    old = tmp_path / "old.json"
    old.write_text(json.dumps(dict(method="adam", gains=dict(K1=0.1))))
    with pytest.raises(ValueError, match="no 'format'"):
        tu.load_gains(old)
    new = tmp_path / "new.json"
    new.write_text(json.dumps(dict(format="hsvjax-gains/9")))
    with pytest.raises(ValueError, match="hsvjax-gains/1"):
        tu.load_gains(new)
    with pytest.raises(ValueError, match="also needs vehicle"):
        tu.TuningResult({}, 0.0, 0.0, tu.History(), None, 0, 0.0, "adam").save(
            tmp_path, family="hierarchical_new"
        )


# ---- vehicle files --------------------------------------------------------------------------------


def test_vehicle_files_carry_a_format_version_and_old_files_still_read(parker, tmp_path):
    data = hj.vehicle_to_dict(parker)
    assert data["format_version"] == hj.VEHICLE_FORMAT_VERSION
    path = tmp_path / "v.toml"
    hj.save_vehicle(parker, path)
    assert "format_version = 1" in path.read_text()
    old = {k: v for k, v in data.items() if k != "format_version"}
    back = hj.vehicle_from_dict(old)
    np.testing.assert_array_equal(np.asarray(back.m), np.asarray(parker.m))
    with pytest.raises(ValueError, match="upgrade hsvjax"):
        hj.vehicle_from_dict({**data, "format_version": hj.VEHICLE_FORMAT_VERSION + 1})
    with pytest.raises(ValueError, match="positive integer"):
        hj.vehicle_from_dict({**data, "format_version": "1"})


def test_results_print_as_short_summaries(three, short_fpa):
    ctrl = hj.controllers.Hierarchical.new(three)
    r = hj.simulate(three, ctrl, short_fpa)
    assert repr(r) == "Simulation(successful, t_end = 1.000 s, 11 samples)" and str(r) == repr(r)
    pair = jax.tree.map(lambda a: jnp.stack([a, a]), r)
    assert repr(pair) == "Simulation(ensemble of 2: 2 successful; 11 samples each)"
    res = tu.TuningResult(
        gains=dict(K1=np.asarray(0.5)),
        cost=0.25,
        initial_cost=0.7,
        history=tu.History(),
        ctrl=ctrl,
        n_evals=3,
        wall=1.25,
        method="adam",
        stopped="steps",
    )
    assert repr(res) == (
        "TuningResult(adam: cost 0.7 -> 0.25 in 3 evaluations, 1.2 s, stopped: steps; K1=0.5)"
    )
