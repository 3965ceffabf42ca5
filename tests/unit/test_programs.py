"""The disk cache of traced chunk programs (``mcrender.stats.programs``).

A warm run must load every program instead of tracing it, and compute the same bits
as a cold run and as a run with the cache off; a damaged file is a miss; the key
describes the code and the arguments by value, so that a changed plugin is traced
anew and what cannot be described is never cached.
"""

from __future__ import annotations

import types

import jax
import numpy as np
import pytest
from _cornell import cornell_case

from mcrender.stats import harness, programs

SIZE, SPP = 16, 4


@pytest.fixture(scope="module")
def setup():
    return cornell_case(SIZE)


@pytest.fixture
def exports(monkeypatch):
    """How many programs were exported (traced) since the test began."""
    calls = []
    export = jax.export.export

    def counted(*args, **kwargs):
        calls.append(1)
        return export(*args, **kwargs)

    monkeypatch.setattr(jax.export, "export", counted)
    return calls


def _run(setup, monkeypatch, folder):
    est, scene, rays, params = setup
    monkeypatch.setattr(harness, "_COMPILED", {})  # a fresh process, as far as it goes
    monkeypatch.setattr(programs, "_FOLDER", folder)
    return harness.run(est, scene, rays, params, SPP, seed=3, record_depth=2)


def _same_bits(a, b):
    for name in ("estimate", "per_bounce", "rays", "path_length"):
        x, y = getattr(a, name), getattr(b, name)
        for field in ("count", "mean", "m2", "m3", "m4", "min", "max"):
            np.testing.assert_array_equal(getattr(x, field), getattr(y, field),
                                          err_msg=f"{name}.{field}")  # fmt: skip
    np.testing.assert_array_equal(a.terminated_by_rr, b.terminated_by_rr)


def _files(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_a_warm_run_loads_every_program_and_computes_the_same_bits(
    setup, monkeypatch, tmp_path, exports
):
    off = _run(setup, monkeypatch, None)
    assert not exports  # the cache off: the kernels are lowered directly
    cold = _run(setup, monkeypatch, tmp_path)
    stored = _files(tmp_path)
    assert len(stored) == len(exports) >= 2  # a prologue and a loop at least
    assert all(name.endswith(".program") for name in stored)
    warm = _run(setup, monkeypatch, tmp_path)
    assert len(exports) == len(stored)  # nothing traced again
    assert _files(tmp_path) == stored
    _same_bits(cold, off)
    _same_bits(warm, off)


def test_a_damaged_program_is_a_miss_and_is_written_again(
    setup, monkeypatch, tmp_path, exports
):
    cold = _run(setup, monkeypatch, tmp_path)
    stored = _files(tmp_path)
    first, second, *_ = sorted(stored)
    data = bytearray(stored[first])
    data[-10] ^= 0xFF  # altered payload: its digest no longer matches
    (tmp_path / first).write_bytes(bytes(data))
    (tmp_path / second).write_bytes(stored[second][:100])  # truncated
    exported = len(exports)
    again = _run(setup, monkeypatch, tmp_path)
    assert len(exports) == exported + 2
    assert sorted(_files(tmp_path)) == sorted(stored)  # the same programs, whole again
    assert all(programs._read(tmp_path / name) is not None for name in stored)
    _same_bits(again, cold)


def test_the_key_describes_code_and_arguments_by_value(setup, tmp_path, monkeypatch):
    est, scene, rays, params = setup
    args = (scene, np.int32(0))
    a = programs.key_of(harness._LOOP, (est, 1, 1, 1), args)
    rebuilt = cornell_case(SIZE)[0]
    assert programs.key_of(harness._LOOP, (rebuilt, 1, 1, 1), args) == a
    other = cornell_case(SIZE, nee=False)[0]
    assert programs.key_of(harness._LOOP, (other, 1, 1, 1), args) != a
    assert programs.key_of(harness._LOOP, (est, 2, 1, 1), args) != a
    assert programs.key_of(harness._LOOP, (est, 1, 1, 1), (scene, np.float32(0))) != a
    assert programs.key_of(harness._LOOP, (est, 1, 1, 1), (scene, 0)) != a  # weak

    # what cannot be described by value is never cached
    with pytest.raises(programs.Uncacheable):
        programs._value(object())
    script = types.FunctionType(compile("lambda: 1", "<x>", "eval").co_consts[0],
                                {"__name__": "__main__"})  # fmt: skip
    with pytest.raises(programs.Uncacheable):
        programs._value(script)

    # a plugin's code: every file of its package, and what its closures hold
    package = tmp_path / "mcr_plugin_probe"
    package.mkdir()
    (package / "__init__.py").write_text(
        "def make(k):\n    def f(x):\n        return x * k\n    return f\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    import mcr_plugin_probe

    before = programs._value(mcr_plugin_probe.make(2))
    assert programs._value(mcr_plugin_probe.make(3)) != before
    (package / "helpers.py").write_text("SCALE = 2\n")
    programs._package_digest.cache_clear()
    assert programs._value(mcr_plugin_probe.make(2)) != before
