"""The disk cache of traced chunk programs (``mcrender.stats.programs``).

A warm run must load every program instead of tracing it, and compute the same bits
as a cold run and as a run with the cache off; a damaged file is a miss; the key
describes the code and the arguments by value, so that a changed plugin is traced
anew and what cannot be described is never cached.
"""

from __future__ import annotations

import dataclasses
import json
import types
from typing import NamedTuple

import jax
import numpy as np
import pytest
from _cornell import cornell_case

from mcrender.sampling import sequences, streams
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


@pytest.fixture
def traces(monkeypatch):
    """How many results' structures were found by a trace since the test began."""
    calls = []
    eval_shape = jax.eval_shape

    def counted(*args, **kwargs):
        calls.append(1)
        return eval_shape(*args, **kwargs)

    monkeypatch.setattr(jax, "eval_shape", counted)
    return calls


def _loaded():
    """The chunk programs in memory that run without a lowering (``Loaded``)."""
    assert all(p.ready for p in harness._COMPILED.values())
    ready = [getattr(p.compile(), "_compiled", None)
             for p in harness._COMPILED.values()]  # fmt: skip
    return [p for p in ready if isinstance(p, programs.Loaded)]


def test_a_warm_run_loads_every_program_and_computes_the_same_bits(
    setup, monkeypatch, tmp_path, exports, traces
):
    off = _run(setup, monkeypatch, None)
    assert not exports  # the cache off: the kernels are lowered directly
    cold = _run(setup, monkeypatch, tmp_path)
    stored = _files(tmp_path)
    assert len(stored) == len(exports) >= 2  # a prologue and a loop at least
    assert all(name.endswith(".program") for name in stored)
    assert traces  # the prologue's result: a trace, on a miss
    del traces[:]
    warm = _run(setup, monkeypatch, tmp_path)
    assert len(exports) == len(stored)  # nothing traced again
    assert not traces  # the prologue's result structure was read from its file
    assert _files(tmp_path) == stored
    # on the CPU every program runs without a lowering of a call to it
    assert len(_loaded()) == len(harness._COMPILED) >= 2
    _same_bits(cold, off)
    _same_bits(warm, off)


@pytest.mark.parametrize("head", [b"null", b'["no_such_module", "X", null, []]'])
def test_a_structure_the_file_cannot_give_is_traced_on_a_hit(
    setup, monkeypatch, tmp_path, exports, traces, head
):
    """A kept structure that is null (it could not be described) or does not
    rebuild: the hit traces the structure (as before the file kept it), and neither
    exports nor writes the program again."""
    cold = _run(setup, monkeypatch, tmp_path)
    kept = [n for n, data in _files(tmp_path).items()
            if not data.split(b"\n", 2)[2].startswith(b"null")]  # fmt: skip
    assert kept  # the prologue's structure at least
    for name in kept:
        payload = programs._read(tmp_path / name)
        programs._write(tmp_path / name, head + b"\n" + payload.partition(b"\n")[2])
    stored = _files(tmp_path)
    exported = len(exports)
    traces.clear()
    warm = _run(setup, monkeypatch, tmp_path)
    assert len(exports) == exported and _files(tmp_path) == stored
    assert len(traces) == len(kept)
    _same_bits(warm, cold)


class _Pair(NamedTuple):
    a: object
    b: object


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _Tagged:
    x: object
    tag: object = dataclasses.field(metadata={"static": True})


class _Unregistered:
    pass


def test_the_structure_of_a_result_is_kept_as_data_and_rebuilt():
    stream = streams.stream_seed(1).stream  # an object JSON cannot hold
    arguments = jax.tree.structure((streams.stream_seed(1), 0))
    result = jax.tree.structure(
        (_Pair(1, [2, None]), {"k": _Tagged(3, stream)},
         _Tagged(4, ("label", 2, 0.5, True, None)), None)
    )  # fmt: skip
    described = programs._describe(result, arguments)
    assert described is not None
    text = json.dumps(described)  # plain JSON, through text
    assert programs._rebuild(json.loads(text), arguments) == result
    # the stream is the arguments' own object (["in", k])
    assert '["in", 0]' in text
    # an object neither literal nor among the arguments' cannot be kept
    foreign = jax.tree.structure(_Tagged(1, sequences.Sobol()))
    assert programs._describe(foreign, arguments) is None
    unknown = jax.tree.structure(_Tagged(1, object()))
    assert programs._describe(unknown, arguments) is None

    def rebuilt(edit):
        d = json.loads(text)
        edit(d)
        return programs._rebuild(d, arguments)

    # a stored structure that does not rebuild as itself is a miss (None)
    pair = (3, 0)  # where the _Pair node is
    tagged = (3, 1, 3, 0)  # the _Tagged node inside the dict

    def at(d, where):
        for i in where:
            d = d[i]
        return d

    assert rebuilt(lambda d: at(d, pair).__setitem__(0, "no_such_module")) is None
    assert rebuilt(lambda d: at(d, pair).__setitem__(1, "_Unregistered")) is None
    assert rebuilt(lambda d: at(d, pair).__setitem__(1, "NoSuchClass")) is None
    assert rebuilt(lambda d: at(d, pair)[3].append("*")) is None  # a leaf too many
    assert rebuilt(lambda d: at(d, tagged).__setitem__(2, ["in", 7])) is None
    assert rebuilt(lambda d: at(d, tagged).__setitem__(2, ["eval", "1"])) is None
    assert rebuilt(lambda d: at(d, tagged).__setitem__(2, ["=", {"t": 1}])) is None
    assert programs._rebuild(None, arguments) is None


def test_a_loaded_program_refuses_arguments_of_other_shapes(
    setup, monkeypatch, tmp_path
):
    _run(setup, monkeypatch, tmp_path)
    _run(setup, monkeypatch, tmp_path)
    (loaded, *_) = _loaded()
    spec = loaded._specs[0]
    leaves = [None] * (max(loaded._kept) + 1)
    for i, s in zip(loaded._kept, loaded._specs, strict=True):
        leaves[i] = np.zeros(s.shape, s.dtype)
    leaves[loaded._kept[0]] = np.zeros((*spec.shape, 2), spec.dtype)
    with pytest.raises(TypeError, match="argument"):
        loaded(*leaves)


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
