"""``tuning/tune_schedule.py``'s flags: bad values are a one-line argparse error (exit 2) before
anything is imported or written; its list of run names is the library's."""

import importlib.util
import pathlib
import re

import pytest

import hsvjax as hj
from hsvjax import tuning as tu

ROOT = pathlib.Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location(
        "tune_schedule", ROOT / "tuning" / "tune_schedule.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize(
    "flags,match",
    [
        (
            ["--runs", "gamma M10 q1300,climbb"],
            r"--runs: unknown \['climbb'\]; choose from climb, ",
        ),
        (["--runs", ","], r"--runs: unknown \[\]"),
        (["--steps", "0"], r"--steps: '0': give numbers >= 1"),
        (["--steps", "100,x"], r"--steps: '100,x': give int numbers"),
        (["--worst-run-power", "4,0.5"], r"--worst-run-power: '4,0.5': give numbers >= 1.0"),
        (
            ["--steps", "1,2", "--worst-run-power", "4,8,16"],
            r"--steps has 2 legs and --worst-run-power 3",
        ),
        (["--train-climb", "nan"], r"--train-climb: must be positive, got nan"),
        (["--linear-steps", "-2"], r"--linear-steps must be >= 0"),
    ],
)
def test_a_bad_flag_is_a_one_line_error(script, tmp_path, capsys, flags, match):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        script.main([*flags, "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("tune_schedule.py: error: ")
    assert re.search(match, err[-1]), err[-1]
    assert not out.exists()


def test_run_names_are_the_envelope_runs(script, parker):
    runs = tu.envelope_runs(parker, climb_duration=10.0, gamma_duration=1.0, speed_duration=1.0)
    assert tuple(runs) == script.RUN_NAMES
    assert isinstance(runs["climb"], hj.scenarios.Scenario)


def test_legs_broadcast_and_the_power_is_an_array(script):
    args = script.parse_args(["--steps", "150,100", "--worst-run-power", "4"])
    assert args.steps == (150, 100) and args.worst_run_power == (4.0, 4.0)
    args = script.parse_args(["--steps", "200", "--worst-run-power", "4,8"])
    assert args.steps == (200, 200) and args.worst_run_power == (4.0, 8.0)
    args = script.parse_args([])  # the default: the continuation 4 -> 8
    assert args.steps == (150, 100) and args.worst_run_power == (4.0, 8.0)
    # the legs change the objective's exponent only: an array leaf, not a compile-time constant
    import equinox as eqx

    a, b = tu.PowerMean(4.0), tu.PowerMean(8.0)
    assert eqx.tree_equal(
        eqx.filter(a, eqx.is_array, inverse=True), eqx.filter(b, eqx.is_array, inverse=True)
    )
