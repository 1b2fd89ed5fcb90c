"""Both cores for an ensemble: ``simulate_ensemble`` as it is (one XLA CPU device) against the same
ensemble split over the host's cores as JAX devices (``--xla_force_host_platform_device_count``;
a vmap whose member axis is sharded over a one-axis mesh), in one process.

    python benchmarks/host_sharding.py                 # the fpa_step γ step, 32 vehicles, 2 devices
    python benchmarks/host_sharding.py --n 64 --devices 2 --repeat 2

The flag must be set before JAX starts, so this script sets ``XLA_FLAGS`` itself (before importing
JAX); both variants then run in the same process (the status quo on device 0 only). Prints compile
and warm run time of each and the speed-up, and checks that both give the same trajectories.
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=32)
    p.add_argument("--devices", type=int, default=2)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--repeat", type=int, default=2)
    args = p.parse_args(argv)
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={args.devices}"
    ).strip()

    import equinox as eqx
    import jax
    import numpy as np
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    sys.path.insert(0, os.path.dirname(__file__))
    import _common

    import hsvjax as hj
    from hsvjax.controllers import Hierarchical

    _common.sequential_scheduler()
    hj.enable_x64()
    veh = hj.presets.get("three_mode")
    scenario = hj.scenarios.get("fpa_step")
    ctrl = Hierarchical.new(veh)
    vehs = hj.uncertainty.scale_model(rel=0.05).sample_vehicles(veh, jax.random.key(0), args.n)
    v_arr, v_static = eqx.partition(vehs, eqx.is_array)
    print(
        f"{args.n} members of {scenario.name} ({scenario.duration:g} s); {jax.device_count()} host devices; "
        f"{_common.load()}",
        flush=True,
    )

    def run(v):
        res = hj.simulate_ensemble(
            eqx.combine(v, v_static), ctrl, scenario, batch_size=min(args.batch_size, v.m.shape[0])
        )
        return res.x.V, res.x.alpha, res.result._value

    def run_vmap(v):
        res = jax.vmap(lambda vi: hj.simulate(eqx.combine(vi, v_static), ctrl, scenario))(v)
        return res.x.V, res.x.alpha, res.result._value

    single = jax.jit(run)
    mesh = jax.make_mesh((args.devices,), ("m",))
    # jax.shard_map of simulate_ensemble fails inside the trim's optimistix root find (a
    # closure-converted function meets shard_map's typed arguments), so the batch is sharded by
    # XLA's partitioner instead: jit of a plain vmap with the members' axis split over the devices.
    sharded = jax.jit(run_vmap, in_shardings=NamedSharding(mesh, P("m")))

    v_sharded = jax.device_put(v_arr, NamedSharding(mesh, P("m")))
    out = {}
    for name, f, x in (
        ("one device (status quo)", single, v_arr),
        (f"vmap sharded over {args.devices} devices", sharded, v_sharded),
    ):
        t0 = time.perf_counter()
        try:
            y = jax.block_until_ready(f(x))
        except ValueError as err:  # see the note at `sharded`
            print(f"{name:28s} FAILED: {str(err).splitlines()[0]}", flush=True)
            continue
        first = time.perf_counter() - t0
        runs = []
        for _ in range(args.repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(f(x))
            runs.append((time.perf_counter() - t0, time.process_time() - c0))
        wall, cpu = min(runs)
        out[name] = (wall, y)
        print(
            f"{name:28s} compile+first {first:6.1f} s, run {wall:.2f} s wall / {cpu:.2f} s CPU "
            f"({cpu / wall:.2f} cores busy)",
            flush=True,
        )
    if len(out) < 2:
        print(
            f"no comparison: the sharded variant did not run; peak memory {_common.maxrss_mib():.0f} MiB"
        )
        return
    (w1, y1), (w2, y2) = out.values()
    same = all(
        np.allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=0, equal_nan=True)
        for a, b in zip(y1, y2)
    )
    print(
        f"speed-up of sharding: {w1 / w2:.2f}x; same trajectories: {same}; peak memory "
        f"{_common.maxrss_mib():.0f} MiB; {_common.load()}"
    )


if __name__ == "__main__":
    main()
