"""Local devices through a mesh (``stats.harness._Devices``, ``_Group``): every chunk
program is compiled once for all the devices, and a run on 2 CPU devices
(``JAX_NUM_CPU_DEVICES=2``, in a subprocess) merges to the bits of a run on 1.

The run has tail compaction (one lane per query, 1025 lanes: a prologue, the loop, the
slicing and the pooling programs; slices of 513 lanes, the last one padded), 9 chunks
(an odd count: the last group of 2 is filled with an idle chunk) of unequal sizes
(the last block has fewer queries, the last samples are fewer), and is run both on
one thread and with two groups at once.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from mcrender.sampling import streams
from mcrender.stats import harness
from mcrender.types import Estimator, Ray, StepOutput

Q, N, LANES = 2 * 1025 + 300, 97, 1025
FIELDS = ("estimate", "per_bounce", "rays", "path_length")

SCRIPT = """
import sys
import numpy as np
import jax
sys.path.insert(0, {tests!r})
import test_devices as t
from mcrender.stats import harness

assert len(jax.local_devices()) == 2
one = t.run_once()
compiled = len(harness._COMPILED)
harness._workers = lambda: 4  # two groups of 2 chunks at once
two = t.run_once()
assert len(harness._COMPILED) == compiled
np.savez({out!r}, compiled=compiled, **t.arrays(one), **t.arrays(two, "pool."))
"""


def _init(key, scene, ray, params):
    del scene, params
    return key, ray.direction, jnp.int32(0)


def _step(state, scene, params):
    """A walk of geometric length (mean 1 / params steps): lanes end at unequal
    times, so the tail is compacted; a cheap program to compile."""
    key, direction, k = state
    u = streams.uniforms(key, k + 1, 0)
    done = u[0] < params
    out = StepOutput(contribution=scene * direction * u[1:], depth=k,
                     rays=jnp.int32(1) + (u[3] < 0.5), done=done,
                     terminated_by_rr=done & (u[2] < 0.5))  # fmt: skip
    return (key, direction, k + 1), out


WALK = Estimator(name="walk", options=None, init=_init, step=_step)


def run_once() -> harness.RunResult:
    d = np.stack([np.sin(np.arange(Q)), np.cos(np.arange(Q)), np.ones(Q)], axis=1)
    rays = Ray(jnp.zeros((Q, 3)), jnp.asarray(d, jnp.float32))
    scene = jnp.float32([0.5, 0.7, 0.9])
    return harness.run(WALK, scene, rays, jnp.float32(0.2), N, seed=3,
                       record_depth=3, lanes=LANES)  # fmt: skip


def arrays(res: harness.RunResult, prefix: str = "") -> dict[str, np.ndarray]:
    out = {f"{prefix}{name}.{i}": np.asarray(f)
           for name in FIELDS for i, f in enumerate(getattr(res, name))}  # fmt: skip
    out[prefix + "rr"] = np.asarray(res.terminated_by_rr)
    out[prefix + "occupancy"] = np.asarray(res.lane_occupancy)
    return out


def test_the_grid_has_an_odd_count_of_unequal_compacted_chunks():
    qb, sc, group, team = harness.grid(Q, N, lanes=LANES)
    assert (qb, group, team) == (LANES, 1, 1)
    assert harness._layout(qb * group, team) == (513, 2)
    blocks, chunks = -(-Q // qb), -(-N // sc)
    assert (blocks * chunks) % 2 == 1 and Q % qb and N % sc


def test_two_devices_compile_once_and_merge_to_the_bits_of_one(tmp_path, monkeypatch):
    out = tmp_path / "two.npz"
    script = SCRIPT.format(tests=str(Path(__file__).parent), out=str(out))
    root = Path(harness.__file__).parents[2]
    env = {**os.environ, "PYTHONPATH": str(root), "JAX_NUM_CPU_DEVICES": "2"}
    proc = subprocess.Popen([sys.executable, "-c", script], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    monkeypatch.setattr(harness, "_COMPILED", {})
    one = arrays(run_once())  # meanwhile, on this process's one device
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    # a prologue, the loop, slicing and pooling: once each, on 1 device or 2
    assert len(harness._COMPILED) == 4
    two = np.load(out)
    assert int(two["compiled"]) == 4
    for key, value in one.items():
        np.testing.assert_array_equal(two[key], value, err_msg=key)
        np.testing.assert_array_equal(two["pool." + key], value, err_msg=key)
