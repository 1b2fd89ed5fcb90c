"""Issue 31: the main job (``tuning/optimize_gains.py``) never loses or mislabels its results, and
``hj.tuning.optimize`` checkpoints and resumes.

The flag checks run the script's parser in this process (no tuning). The subprocess tests run the
job in its smallest mode: the nominal objective on 0.5 s of the γ step (about 30 s on 2 cores, most
of it compiling); they are marked ``slow``.
"""

import csv
import fcntl
import importlib.util
import json
import math
import os
import pathlib
import re
import signal
import subprocess
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hsvjax as hj

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "tuning" / "optimize_gains.py"
TINY = ["--objective", "nominal", "--duration", "0.5", "--no-progress"]


@pytest.fixture(scope="module")
def job():
    spec = importlib.util.spec_from_file_location("optimize_gains", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# ---- flags: a one-line argparse error, exit status 2, nothing written ---------------------------


@pytest.mark.parametrize(
    "flags,match",
    [
        (["--objective", "foo"], "--objective: invalid choice: 'foo'"),
        (["--controller", "pid"], "--controller: invalid choice"),
        (["--scenario", "fpa_stepp"], "--scenario: invalid choice"),
        (["--steps", "0"], "--steps: 0 must be at least 1"),
        (["--steps", "-3"], "--steps: -3 must be at least 1"),
        (["--steps", "2.5"], "--steps: '2.5' is not an integer"),
        (["--duration", "0"], "--duration: 0 is not a finite number in \\(0, inf\\)"),
        (["--duration", "-1"], "--duration: -1 is not a finite number"),
        (["--duration", "nan"], "--duration: nan is not a finite number"),
        (["--ensemble", "0"], "--ensemble: 0 must be at least 1"),
        (["--starts", "-1"], "--starts: -1 must be at least 0"),
        (["--patience", "0"], "--patience: 0 must be at least 1"),
        (["--lr", "0"], "--lr: 0 is not a finite number in \\(0, inf\\)"),
        (["--rel", "1.5"], "--rel: 1.5 is not a finite number in \\[0, 1\\)"),
        (["--objective", "cvar", "--beta", "1"], "--beta: 1 is not a finite number in \\[0, 1\\)"),
        (["--objective", "mean", "--beta", "0.5"], "--beta is the CVaR level"),
        (["--objective", "nominal", "--ensemble", "4"], "--ensemble does not apply"),
        (["--objective", "lyapunov", "--duration", "5"], "--duration does not apply"),
        (["--objective", "lyapunov", "--controller", "backstepping"], "hierarchical laws'"),
        (["--method", "lbfgs", "--lr", "0.3"], "--lr is Adam's learning rate"),
        (["--resume"], "--resume: there is no checkpoint.npz"),
    ],
)
def test_a_bad_flag_is_a_one_line_error_and_nothing_is_written(job, tmp_path, capsys, flags, match):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        job.main([*flags, "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("optimize_gains.py: error: ")
    assert re.search(match, err[-1]), err[-1]
    assert not out.exists()


def test_an_unwritable_out_is_refused_before_anything_runs(job, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(SystemExit) as exc:
        job.main(["--out", str(blocker / "out"), *TINY, "--steps", "1"])
    assert exc.value.code == 2
    assert "cannot write there" in capsys.readouterr().err
    assert blocker.read_text() == "not a folder"


def test_a_second_writer_is_refused_while_the_first_holds_the_folder(job, tmp_path, capsys):
    out = tmp_path / "out"
    first = job.OutputFolder(out)  # what a running job holds
    try:
        assert job.main(["--out", str(out), *TINY, "--steps", "1"]) == 1
        err = capsys.readouterr().err
        assert f"being written by another job (process {os.getpid()}" in err
        assert sorted(p.name for p in out.iterdir()) == [".lock", f".staging-{os.getpid()}"]
    finally:
        first.close()
    second = job.OutputFolder(out)  # free again once the first is closed
    second.close()


def test_the_set_is_committed_whole_and_replaces_the_previous_one(job, tmp_path):
    out = job.OutputFolder(tmp_path / "out")
    try:
        for name in ("gains.json", "report.json", "before_after.png"):
            pathlib.Path(out.file(name)).write_text("old " + name)
        assert out.commit("complete") == ["before_after.png", "gains.json", "report.json"]
    finally:
        out.close()
    out = job.OutputFolder(tmp_path / "out")  # a second run without the simulation plot
    try:
        pathlib.Path(out.file("gains.json")).write_text("new")
        out.commit("interrupted", dict(iterations=3))
    finally:
        out.close()
    folder = tmp_path / "out"
    done = json.loads((folder / "done.json").read_text())
    assert done["status"] == "interrupted" and done["files"] == ["gains.json"]
    assert (folder / "gains.json").read_text() == "new"
    assert not (folder / "before_after.png").exists()  # never beside another run's files
    assert not (folder / "report.json").exists()
    assert not any(p.name.startswith(".staging") for p in folder.iterdir())


# ---- hj.tuning.optimize: checkpoint and resume ---------------------------------------------------


class _Plant(eqx.Module):
    k: jax.Array


def _problem():
    space = hj.tuning.GainSpace(
        {"k": 2.0, "j": 1.0},
        {"k": (0.1, 10.0), "j": (0.2, 5.0)},
        lambda c, g: eqx.tree_at(lambda p: p.k, c, g["k"] * g["j"]),
    )
    return hj.tuning.Problem(
        space, _Plant(k=jnp.asarray(2.0)), lambda c, key=None: (c.k - 1.0) ** 2
    )


def test_resumed_run_equals_an_uninterrupted_one(tmp_path):
    prob, ck = _problem(), tmp_path / "ck.npz"
    kw = dict(patience=100, progress=False, key=jax.random.key(3))
    full = hj.tuning.optimize(prob, steps=9, **kw)
    part = hj.tuning.optimize(prob, steps=4, checkpoint=ck, **kw)
    assert len(part.history.cost) == 4 and ck.exists()
    resumed = hj.tuning.optimize(prob, steps=9, checkpoint=ck, resume=True, **kw)
    np.testing.assert_allclose(resumed.history.cost, full.history.cost, rtol=1e-12)
    np.testing.assert_allclose(resumed.gains["k"], full.gains["k"], rtol=1e-12)
    assert resumed.cost == full.cost and resumed.initial_gains_cost == full.initial_gains_cost


def test_resume_refuses_another_run_or_a_missing_checkpoint(tmp_path):
    prob, ck = _problem(), tmp_path / "ck.npz"
    hj.tuning.optimize(prob, steps=2, checkpoint=ck, progress=False, key=jax.random.key(3))
    with pytest.raises(ValueError, match="belongs to another run: key differ"):
        hj.tuning.optimize(
            prob, steps=4, checkpoint=ck, resume=True, progress=False, key=jax.random.key(4)
        )
    other = hj.tuning.Problem(prob.space.with_free(("k",)), prob.ctrl, prob.objective)
    with pytest.raises(ValueError, match="belongs to another run: .*free"):
        hj.tuning.optimize(
            other, steps=4, checkpoint=ck, resume=True, progress=False, key=jax.random.key(3)
        )
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        hj.tuning.optimize(prob, checkpoint=tmp_path / "none.npz", resume=True, progress=False)
    with pytest.raises(ValueError, match="resume=True needs checkpoint"):
        hj.tuning.optimize(prob, resume=True, progress=False)


def test_an_interrupt_keeps_the_best_gains_so_far(tmp_path, monkeypatch):
    prob, ck = _problem(), tmp_path / "ck.npz"
    done = hj.tuning.optimize(prob, steps=3, progress=False, patience=100)
    module = sys.modules["hsvjax.tuning.optimize"]
    original, count = module._step_first_order, []

    def step(*a, **k):  # Ctrl-C arriving during the fourth iteration
        count.append(1)
        if len(count) == 4:
            raise KeyboardInterrupt
        return original(*a, **k)

    monkeypatch.setattr(module, "_step_first_order", step)
    res = hj.tuning.optimize(
        prob, steps=50, patience=100, progress=False, interruptible=True, checkpoint=ck
    )
    assert res.stopped == "interrupted" and len(res.history.cost) == 3
    np.testing.assert_allclose(res.history.cost, done.history.cost, rtol=1e-12)
    assert res.cost == min(done.history.cost)
    best = int(np.argmin(done.history.cost))
    np.testing.assert_allclose(res.gains["k"], done.history.gains[best]["k"], rtol=1e-12)
    count.clear()
    with pytest.raises(KeyboardInterrupt):  # not interruptible: it propagates, checkpoint written
        hj.tuning.optimize(prob, steps=50, patience=100, progress=False, checkpoint=ck)
    monkeypatch.undo()
    again = hj.tuning.optimize(prob, steps=3, checkpoint=ck, resume=True, progress=False)
    assert len(again.history.cost) == 3  # the checkpoint holds the three whole iterations


def test_initial_gains_cost_belongs_to_the_initial_gains_with_random_starts():
    prob = _problem()
    res = hj.tuning.optimize(
        prob, steps=2, starts=6, key=jax.random.key(1), progress=False, patience=100
    )
    at_initial = hj.tuning.evaluate(prob, prob.space.initial, jax.random.key(1))
    assert res.initial_gains_cost == pytest.approx(at_initial, rel=1e-12)
    assert res.initial_cost < at_initial  # the gradient steps started from a better random start
    assert len(res.history.cost) == 8 and len(res.history.evals) == 2


# ---- the job in a subprocess -------------------------------------------------------------------


def _default_sigint():  # a test runner's worker may ignore SIGINT, and children inherit that
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _run(out, *flags, **kw):
    return subprocess.Popen(
        [sys.executable, str(SCRIPT), "--out", str(out), *TINY, *flags],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        preexec_fn=_default_sigint,
        **kw,
    )


@pytest.mark.slow
def test_unwritable_out_fails_before_tuning(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    t0 = time.perf_counter()
    p = _run(blocker / "out", "--steps", "1")
    text, _ = p.communicate(timeout=300)
    assert p.returncode == 2, text
    assert "cannot write there" in text.strip().splitlines()[-1]
    assert "Tuning" not in text  # refused before the job built anything
    assert time.perf_counter() - t0 < 60


@pytest.mark.slow
def test_sigint_mid_run_leaves_the_best_gains_so_far_a_second_writer_is_refused_and_resume(
    tmp_path,
):
    out = tmp_path / "out"
    p = _run(out, "--steps", "100000", "--patience", "100000")
    try:
        deadline = time.time() + 400
        while not (out / "checkpoint.npz").exists():  # written after each iteration
            assert p.poll() is None, p.communicate()[0]
            assert time.time() < deadline, "the job wrote no checkpoint"
            time.sleep(0.2)
        time.sleep(1.0)
        # a second job on the same folder is refused at once, and writes nothing
        q = _run(out, "--steps", "1")
        text, _ = q.communicate(timeout=300)
        assert q.returncode == 1 and f"being written by another job (process {p.pid}" in text
        assert not (out / "done.json").exists()
        assert p.poll() is None, "the job ended before it was interrupted"
        p.send_signal(signal.SIGINT)
        text, _ = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 130, text
    assert "interrupted after" in text and "best gains so far" in text
    done = json.loads((out / "done.json").read_text())
    assert done["status"] == "interrupted"
    assert done["files"] == ["convergence.png", "gains.json", "history.csv", "report.json"]
    for name in done["files"]:
        assert (out / name).stat().st_size > 0
    assert not any(
        x.name.startswith((".staging", ".")) and x.name != ".lock" for x in out.iterdir()
    )
    rows = list(csv.DictReader((out / "history.csv").open()))
    costs = [float(r["cost"]) for r in rows]
    assert len(costs) >= 2
    best = int(np.argmin(costs))
    gains = json.loads((out / "gains.json").read_text())
    report = json.loads((out / "report.json").read_text())
    assert gains["stopped"] == "interrupted" and report["interrupted"] is True
    assert gains["cost"] == pytest.approx(costs[best], rel=1e-12)
    assert report["cost_after"] == pytest.approx(costs[best], rel=1e-12)
    for k in ("K1", "K2", "K3", "K4"):
        assert gains["gains"][k] == pytest.approx(float(rows[best][k]), rel=1e-9)
        assert report["gains_after"][k] == gains["gains"][k]
    # cost_before is the cost of gains_before: the first iteration starts from them
    assert report["cost_before"] == pytest.approx(costs[0], rel=1e-12)
    for k in ("K1", "K2", "K3", "K4"):
        assert report["gains_before"][k] == pytest.approx(float(rows[0][k]), rel=1e-9)
    # the lock died with the job: the folder can be taken again
    fd = os.open(out / ".lock", os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    finally:
        os.close(fd)
    assert math.isfinite(report["cost_before"])
    # --resume goes on from the checkpoint to --steps iterations in all, and completes the set
    n = report["iterations"]
    r = _run(out, "--steps", str(n + 2), "--patience", "100000", "--resume")
    text, _ = r.communicate(timeout=400)
    assert r.returncode == 0, text
    done = json.loads((out / "done.json").read_text())
    assert done["status"] == "complete" and "before_after.png" in done["files"]
    again = json.loads((out / "report.json").read_text())
    assert again["resumed"] is True and again["iterations"] == n + 2
    assert again["cost_before"] == report["cost_before"]
    assert again["cost_after"] <= report["cost_after"]
    assert len(list(csv.DictReader((out / "history.csv").open()))) == n + 2


def test_a_ctrl_c_inside_an_iterations_record_waits_for_its_end():
    hold = sys.modules["hsvjax.tuning.optimize"]._hold_sigint
    steps = []
    before = signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a plain program
    try:
        with pytest.raises(KeyboardInterrupt):
            with hold():
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.05)  # the handler has run by now: held, not raised
                steps.append("recorded")
            steps.append("not reached")
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, before)
    assert steps == ["recorded"]
