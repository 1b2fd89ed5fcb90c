"""The ``hsvjax`` command line (``hsvjax_cli``): help without JAX, one-line refusals of bad flags
before anything is written, and each command end to end in its smallest mode.

The refusals run the parser in this process. The end-to-end tests start the console script (about
a minute each on 2 cores, most of it compiling); they and the help test are marked ``slow``.
"""

import csv
import dataclasses
import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest
import scipy.io

import hsvjax as hj
import hsvjax_cli
from hsvjax_cli import _args, linearize, sweep, tune

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCRIPT = pathlib.Path(sys.executable).with_name("hsvjax")
TINY_TUNE = ["--objective", "nominal", "--duration", "0.5", "--no-progress", "--steps", "1"]


def _cli(*argv, timeout=600):
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(ROOT / ".jax_cache"))
    exe = [str(SCRIPT)] if SCRIPT.exists() else [sys.executable, "-m", "hsvjax"]
    return subprocess.run(
        [*exe, *map(str, argv)], capture_output=True, text=True, timeout=timeout, env=env
    )


# ---- the names the parser offers without importing hsvjax are the library's ------------------


def test_the_name_lists_are_the_librarys():
    from hsvjax._dynamics import OUTPUT_NAMES
    from hsvjax._linearize import INPUT_NAMES

    assert _args.SCENARIOS == hj.scenarios.NAMES
    assert _args.PRESETS == hj.presets.NAMES
    assert linearize.INPUTS == INPUT_NAMES
    assert linearize.OUTPUTS == OUTPUT_NAMES
    fields = tuple(f.name for f in dataclasses.fields(hj.controllers.HierarchicalGains))
    assert sweep.GAIN_NAMES == fields


# ---- help: answered without JAX ------------------------------------------------------------------


@pytest.mark.slow
def test_help_of_every_command_is_parsed_without_importing_jax():
    code = (
        "import sys, hsvjax_cli\n"
        "for argv in ([], *([c] for c in hsvjax_cli.COMMANDS)):\n"
        "    try:\n"
        "        hsvjax_cli.main([*argv, '--help'])\n"
        "    except SystemExit as e:\n"
        "        assert e.code == 0, (argv, e.code)\n"
        "heavy = sorted(m for m in ('jax', 'jaxlib', 'hsvjax', 'numpy', 'equinox') if m in sys.modules)\n"
        "print('HEAVY', heavy)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "HEAVY []"
    assert "hsvjax trim" in r.stdout and "(default: parker2007)" in r.stdout
    r = _cli("--help", timeout=60)  # the console script itself
    assert r.returncode == 0 and "linearize" in r.stdout


# ---- bad flags: one line, exit status 2, nothing written -----------------------------------------


def _gains_file(tmp_path, gains):
    f = tmp_path / "g.json"
    f.write_text(json.dumps({"gains": gains}))
    return f


@pytest.mark.parametrize(
    "argv,match",
    [
        (["tune", "--objective", "foo"], "--objective: invalid choice: 'foo' \\(choose from"),
        (["tune", "--steps", "0"], "--steps: 0 must be at least 1"),
        (["tune", "--vehicle", "NOFILE.toml"], "--vehicle NOFILE.toml: no such readable file"),
        (["tune", "--gains", "NOFILE.json"], "--gains NOFILE.json: cannot read it"),
        (["sweep", "--n", "0"], "--n: 0 must be at least 1"),
        (["sweep", "--cases", "new-5%"], "--cases: invalid choice: 'new-5%'"),
        (["sweep", "--gains", "GAINS:K9"], "K9 are not gains of the hierarchical laws"),
        (["trim", "--mach", "20"], "--mach: 20 is not a finite number in \\[4, 16\\]"),
        (["trim", "--mach", "8", "--speed", "7000"], "give two of --altitude"),
        (["trim", "--preset", "x43"], "--preset: invalid choice: 'x43'"),
        (["trim", "--out", "OUT:trim.txt"], "the file must end in .json"),
        (["linearize", "--outputs", "V", "speed"], "--outputs: invalid choice: 'speed'"),
        (["linearize", "--inputs", "thrust"], "--inputs: invalid choice: 'thrust'"),
        (["linearize", "--out", "OUT:lin.csv"], "the file must end in .mat or .npz"),
        (["zeros", "--gamma", "95"], "--gamma: 95 is not a finite number in \\(-90, 90\\)"),
        (["zeros", "--out", "OUT:missing/z.mat"], "does not exist or cannot be written"),
        (["report", "OUT:"], "holds no results"),
        (["report", "OUT:nofolder"], "no such folder"),
    ],
)
def test_a_bad_flag_is_a_one_line_error_and_nothing_is_written(tmp_path, capsys, argv, match):
    out = tmp_path / "out"
    out.mkdir()
    gains = _gains_file(tmp_path, {"K9": 1.0, "K2": 0.4})
    argv = [
        str(out / a[4:]) if a.startswith("OUT:") else str(gains) if a == "GAINS:K9" else a
        for a in argv
    ]
    if argv[0] in ("tune", "sweep"):
        argv += ["--out", str(out / "run")]
    with pytest.raises(SystemExit) as exc:
        hsvjax_cli.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"hsvjax {argv[0]}: error: "), err
    assert not err[-1].startswith("usage") and len([e for e in err if "error:" in e]) == 1
    assert pytest.importorskip("re").search(match, err[-1]), err[-1]
    assert list(out.iterdir()) == []


def test_an_unknown_command_is_refused(capsys):
    with pytest.raises(SystemExit) as exc:
        hsvjax_cli.main(["fly"])
    assert exc.value.code == 2
    assert "invalid choice: 'fly'" in capsys.readouterr().err.strip().splitlines()[-1]


def test_tune_gains_the_controller_lacks_are_refused_before_the_folder_is_made(tmp_path, capsys):
    gains = _gains_file(tmp_path, {"K2": 0.3, "Kq": 1.0})
    with pytest.raises(SystemExit) as exc:
        hsvjax_cli.main(["tune", "--gains", str(gains), "--out", str(tmp_path / "run")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("hsvjax tune: error: --gains ") and "Kq" in err
    assert not (tmp_path / "run").exists()


def test_the_main_job_script_keeps_its_parser():
    p, args = tune.parse_args(["--objective", "cvar", "--beta", "0.5"], prog="optimize_gains.py")
    assert p.prog == "optimize_gains.py" and args.ensemble == 3 and args.rel == 0.05
    assert args.start_gains is None and args.vehicle is None


# ---- each command end to end -------------------------------------------------------------------


@pytest.mark.slow
def test_trim_linearize_zeros_print_and_export(tmp_path):
    r = _cli(
        "trim", "--mach", "8", "--altitude", "85000", "--gamma", "1", "--out", tmp_path / "t.json"
    )
    assert r.returncode == 0, r.stderr
    assert "alpha =" in r.stdout and "result: successful" in r.stdout
    t = json.loads((tmp_path / "t.json").read_text())
    assert t["result"] == "successful" and t["vehicle"] == "parker2007"
    assert t["state"]["mach"] == pytest.approx(8.0, rel=1e-9)
    assert t["state"]["gamma"] == pytest.approx(1.0, abs=1e-9)

    r = _cli("linearize", "--outputs", "V", "gamma", "h", "--out", tmp_path / "lin.npz")
    assert r.returncode == 0, r.stderr
    assert "A =" in r.stdout and "poles:" in r.stdout
    d = np.load(tmp_path / "lin.npz")
    n = len(d["state_names"])
    assert d["A"].shape == (n, n) and d["B"].shape == (n, 2) and d["C"].shape == (3, n)
    assert list(d["input_names"]) == ["Phi", "delta_e"]
    assert list(d["output_names"]) == ["V", "gamma", "h"]

    r = _cli(
        "zeros",
        "--preset",
        "three_mode",
        "--mach",
        "8",
        "--qbar",
        "2000",
        "--out",
        tmp_path / "z.mat",
    )
    assert r.returncode == 0, r.stderr
    assert "transmission zeros" in r.stdout and "non-minimum-phase zeros:" in r.stdout
    m = scipy.io.loadmat(tmp_path / "z.mat")
    names = [str(np.ravel(s)[0]) for s in np.ravel(m["state_names"])]
    assert m["A"].shape == (len(names), len(names)) and names[:2] == ["h", "V"]
    assert m["zeros"].size >= 1 and m["poles"].size == len(names)
    assert not [f for f in tmp_path.iterdir() if ".tmp" in f.name]


@pytest.mark.slow
def test_tune_then_sweep_with_its_gains_then_report(tmp_path):
    veh_file = tmp_path / "veh.json"
    hj.save_vehicle(hj.presets.three_mode(), veh_file)
    run = tmp_path / "tune"
    r = _cli("tune", *TINY_TUNE, "--vehicle", veh_file, "--out", run)
    assert r.returncode == 0, r.stdout + r.stderr
    done = json.loads((run / "done.json").read_text())
    assert done["status"] == "complete" and "gains.json" in done["files"]
    rep = json.loads((run / "report.json").read_text())
    assert rep["vehicle_file"] == str(veh_file) and rep["iterations"] == 1
    assert len(list(csv.DictReader((run / "history.csv").open()))) == 1

    # the gains file rebuilds the tuned controller: it flies the run of the gains it reports
    import jax

    from hsvjax import tuning as tu

    loaded = tu.load_gains(run / "gains.json")
    assert loaded.family == "hierarchical_new" and loaded.data["key"] == 0
    veh = hj.load_vehicle(veh_file)
    ctrl, space, _ = tu.controller_family("hierarchical_new", veh, bounds=tu.HIERARCHICAL_WIDE)
    want = space.with_gains(ctrl, rep["gains_after"])
    sc = loaded.scenario.with_duration(0.5, n_save=6)
    a, b = hj.simulate(veh, want, sc), hj.simulate(loaded.vehicle, loaded.ctrl, sc)
    assert bool(a.ok) and bool(b.ok)
    for x, y in zip(jax.tree.leaves(a.x), jax.tree.leaves(b.x)):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-12, atol=1e-12)

    r = _cli("report", run)
    assert r.returncode == 0, r.stderr
    assert "status: complete" in r.stdout and "new on fpa_step (0.5 s)" in r.stdout
    assert "after:  K1=" in r.stdout

    mc = tmp_path / "mc"
    r = _cli(
        "sweep", "--n", "16", "--chunk-size", "16", "--cases", "new-2%", "--gains",
        run / "gains.json", "--out", mc,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    s = json.loads((mc / "summary.json").read_text())
    assert s["cases"]["new-2%"]["n_done"] == 16 and set(s["gains"]) == {"K1", "K2", "K3", "K4"}
    assert (mc / "new-2%" / "manifest.json").exists()
    assert "no regression (regression: 16 usable runs" in (mc / "report.md").read_text()
    r = _cli("report", mc)
    assert r.returncode == 0, r.stderr
    assert "new-2%" in r.stdout and "1 of 1 chunks on disk" in r.stdout
    r = _cli("report", "--json", mc)
    assert json.loads(r.stdout)["summary.json"]["n"] == 16
