"""A cache of traced chunk programs on disk: a warm start skips tracing and lowering.

JAX's persistent compilation cache (:func:`mcrender.cli.compilation_cache`) is keyed
by the *lowered* program, so a process that finds its programs there still traces
and lowers every one of them first: about 1.4 s of a warm ``mcrender render
cornell-box`` when it had three while-loops of the walk (one per tail-compaction
width; one since).  This
module keeps, beside it, each chunk program as a serialized :mod:`jax.export`
artifact (StableHLO in a flatbuffer, read by :func:`jax.export.deserialize`: data,
never pickle), under a key computed *without* tracing:

* what the program is made of: the kernel and its static arguments (an estimator's
  functions, options and policies), the argument tree's node types and their
  auxiliary data, every leaf's shape, dtype and weak type;
* the code behind them: for each module that a function or type of those comes from,
  a hash of every ``.py`` file of its top-level package (the whole of ``mcrender``,
  a plugin's own package), or the version of JAX, NumPy and the standard library;
* the JAX, jaxlib and Python versions, the backend and the configuration flags that
  change how a function traces (x64, promotion rules, matmul precision, PRNG).

Anything the key cannot describe by value (an object without fields, a function
from ``python -c``) makes the program uncacheable: it is traced as without the
cache.  A file that is truncated, altered (it carries the SHA-256 of its payload) or
does not match the arguments is a miss, and is written again.

A program is then always run through its export, also on the run that writes it, so
that a warm run computes the very program of a cold one: on the CPU its StableHLO is
compiled (or read from JAX's persistent cache) as it is and run by the runtime
(:func:`_load`, :class:`Loaded`), elsewhere through ``jax.jit(exported.call)``.  With
the cache off the kernel is lowered directly, as before (they all give the same bits:
``tests/unit/test_programs.py``, ``tests/unit/test_cli.py``).  The file also keeps the
structure of the program's result where only a trace could tell it (a prologue's
walk states), so that a hit traces nothing.  Only the single-device chunk programs of
:mod:`mcrender.stats.harness` go through here.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import json
import math
import os
import sys
import tempfile
import types
from pathlib import Path
from typing import Any

import jax
import numpy as np

__all__ = ["enable", "folder", "prepare", "key_of", "Uncacheable", "Program"]

#: Bumped whenever the key or the file layout changes.
FORMAT = b"mcrender-program 2\n"
_FOLDER: Path | None = None
#: Packages known by their version instead of a hash of their sources.
_VERSIONED = frozenset({"jax", "jaxlib", "numpy", "ml_dtypes", "scipy"})
#: JAX flags that change what a function traces to.
_FLAGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_rank_promotion",
          "jax_numpy_dtype_promotion", "jax_default_prng_impl",
          "jax_threefry_partitionable", "jax_enable_checks", "jax_debug_nans",
          "jax_debug_infs", "jax_dynamic_shapes")  # fmt: skip


class Uncacheable(Exception):
    """The key cannot describe an argument by value."""


def enable(where: str | os.PathLike | None) -> None:
    """Keep programs in the folder ``where`` (made if needed); None turns it off."""
    global _FOLDER
    if where is None:
        _FOLDER = None
        return
    path = Path(where)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:  # only speed: no cache
        path = None
    _FOLDER = path


def folder() -> Path | None:
    """Where programs are kept, or None (off, the default)."""
    return _FOLDER


# --- the key -------------------------------------------------------------------------


@functools.cache
def _package_digest(top: str) -> str:
    """What the code of the top-level package (or module) ``top`` is."""
    if top in _VERSIONED:
        module = sys.modules.get(top)
        return f"{top}={getattr(module, '__version__', '?')}"
    if top in sys.stdlib_module_names or top == "builtins":
        return f"python={sys.version}"
    module = sys.modules.get(top)
    file = getattr(module, "__file__", None)
    if not file:
        raise Uncacheable(f"module {top!r} has no source file")
    file = Path(file)
    if file.name == "__init__.py":
        files = sorted(file.parent.rglob("*.py"))
        root = file.parent
    else:
        files, root = [file], file.parent
    digest = hashlib.sha256(top.encode())
    for path in files:
        digest.update(str(path.relative_to(root)).encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    return f"{top}#{digest.hexdigest()}"


def _code(module: str | None) -> str:
    if not module:
        raise Uncacheable("an object of no module")
    if module == "__main__":
        raise Uncacheable("code defined in __main__")
    return _package_digest(module.partition(".")[0])


def _type(cls: type) -> tuple:
    return ("type", cls.__module__, cls.__qualname__, _code(cls.__module__))


def _value(obj: Any, depth: int = 0) -> Any:
    """A description of ``obj`` by value (nested tuples of strings and numbers)."""
    if depth > 64:
        raise Uncacheable("too deep")
    again = functools.partial(_value, depth=depth + 1)
    if obj is None or isinstance(obj, (bool, int, float, complex, str, bytes)):
        return (type(obj).__name__, repr(obj))
    if isinstance(obj, enum.Enum):
        return (_type(type(obj)), obj.name)
    if isinstance(obj, type):
        return _type(obj)
    if isinstance(obj, (np.ndarray, np.generic)):
        array = np.asarray(obj)
        return ("array", str(array.dtype), array.shape,
                hashlib.sha256(array.tobytes()).hexdigest())  # fmt: skip
    if isinstance(obj, functools.partial):
        keywords = tuple(sorted((k, again(v)) for k, v in obj.keywords.items()))
        return ("partial", again(obj.func), tuple(map(again, obj.args)), keywords)
    if isinstance(obj, types.FunctionType):
        cells = tuple(again(c.cell_contents) for c in obj.__closure__ or ())
        defaults = tuple(map(again, obj.__defaults__ or ()))
        keywords = tuple(
            sorted((k, again(v)) for k, v in (obj.__kwdefaults__ or {}).items())
        )
        return ("function", obj.__module__, obj.__qualname__, _code(obj.__module__),
                cells, defaults, keywords)  # fmt: skip
    if isinstance(obj, (types.BuiltinFunctionType, np.ufunc)):
        return ("builtin", getattr(obj, "__module__", None) or "", obj.__name__,
                _code(getattr(obj, "__module__", None) or "builtins"))  # fmt: skip
    if isinstance(obj, jax.tree_util.PyTreeDef):
        return _tree(obj, depth + 1)
    if hasattr(obj, "_fields") and isinstance(obj, tuple):  # a NamedTuple
        return (_type(type(obj)), tuple(map(again, obj)))
    if isinstance(obj, (tuple, list)):
        return (type(obj).__name__, tuple(map(again, obj)))
    if isinstance(obj, (dict, types.MappingProxyType)):
        return ("dict", tuple(sorted((repr(k), again(v)) for k, v in obj.items())))
    if isinstance(obj, (set, frozenset)):
        return ("set", tuple(sorted(repr(again(v)) for v in obj)))
    if dataclasses.is_dataclass(obj):
        fields = tuple(
            (f.name, again(getattr(obj, f.name))) for f in dataclasses.fields(obj)
        )
        return (_type(type(obj)), fields)
    if hasattr(obj, "shape") and hasattr(obj, "dtype"):  # a JAX array
        return again(np.asarray(obj))
    raise Uncacheable(f"cannot describe a {type(obj).__qualname__} by value")


def _tree(treedef, depth: int = 0) -> Any:
    """A tree structure by value: its nodes' types and auxiliary data."""
    if treedef.num_nodes == 1 and treedef.num_leaves == 1:
        return "*"
    node = treedef.node_data()
    if node is None:
        return "*"
    kind, aux = node
    if kind is type(None):
        return "None"
    children = tuple(_tree(c, depth + 1) for c in treedef.children())
    return (_type(kind) if kind not in (tuple, list, dict) else kind.__name__,
            _value(aux, depth + 1), children)  # fmt: skip


def _avals(leaves) -> tuple:
    out = []
    for x in leaves:
        aval = jax.typeof(x) if not isinstance(x, jax.ShapeDtypeStruct) else x
        out.append((tuple(aval.shape), str(aval.dtype), bool(aval.weak_type)))
    return tuple(out)


def key_of(kernel, static, dynamic) -> str:
    """The file name of a program (hex SHA-256), or :class:`Uncacheable`."""
    leaves, treedef = jax.tree.flatten(dynamic)
    flags = tuple((name, repr(getattr(jax.config, name, None))) for name in _FLAGS)
    described = (
        FORMAT.decode(),
        jax.__version__,
        getattr(sys.modules.get("jaxlib"), "__version__", "?"),
        sys.version,
        jax.default_backend(),
        flags,
        _value(getattr(kernel, "__wrapped__", kernel)),
        _value(tuple(static)),
        _tree(treedef),
        _avals(leaves),
    )
    return hashlib.sha256(repr(described).encode()).hexdigest()


# --- the files -----------------------------------------------------------------------


def _read(path: Path) -> bytes | None:
    try:
        data = path.read_bytes()
    except OSError:
        return None
    head = len(FORMAT)
    if data[:head] != FORMAT or len(data) < head + 65:
        return None
    digest, payload = data[head : head + 64], data[head + 65 :]
    if hashlib.sha256(payload).hexdigest().encode() != digest:
        return None
    return payload


def _write(path: Path, payload: bytes) -> None:
    data = FORMAT + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".program")
        with os.fdopen(fd, "wb") as stream:
            stream.write(data)
        os.replace(tmp, path)
    except OSError:  # only speed
        try:
            os.unlink(tmp)
        except (OSError, UnboundLocalError):
            pass


# --- the programs --------------------------------------------------------------------


class Program:
    """A compiled chunk program called like the kernel's ``Compiled`` (``out_info``,
    ``program(*dynamic)``), running the exported function on the flat leaves."""

    def __init__(self, compiled, in_tree, out_tree, out_avals):
        self._compiled = compiled
        self._in_tree = in_tree
        self._out_tree = out_tree
        self.out_info = jax.tree.unflatten(out_tree, list(out_avals))

    def __call__(self, *dynamic):
        leaves, tree = jax.tree.flatten(dynamic)
        if tree != self._in_tree:
            raise TypeError(
                f"arguments of another structure: {tree} != {self._in_tree}"
            )
        return jax.tree.unflatten(self._out_tree, self._compiled(*leaves))


def _specs(leaves) -> list:
    out = []
    for x in leaves:
        aval = jax.typeof(x) if not isinstance(x, jax.ShapeDtypeStruct) else x
        out.append(
            jax.ShapeDtypeStruct(aval.shape, aval.dtype, weak_type=aval.weak_type)
        )
    return out


def prepare(kernel, static, dynamic, options: dict, out_tree, device=None):
    """``kernel`` with ``static`` for ``dynamic`` through the cache: (the shapes of
    its result, a function that compiles it into a :class:`Program`); None when the
    cache is off or cannot hold it (the caller lowers the kernel itself).

    A hit reads the file; a miss traces the kernel now and writes the file.
    ``out_tree(static, dynamic)`` is the structure of the kernel's result, or None
    if only a trace can tell: then :func:`jax.eval_shape` traces it on a miss, and
    the file keeps it (:func:`_describe`) for a hit to rebuild without a trace.
    Where it cannot be kept (JSON null) or rebuilt, a hit traces it too."""
    where = _FOLDER
    if where is None or jax.config.jax_disable_jit:
        return None
    try:
        name = key_of(kernel, static, dynamic)
    except Uncacheable:
        return None
    leaves, in_tree = jax.tree.flatten(dynamic)
    specs = _specs(leaves)
    path = where / f"{name}.program"
    tree = out_tree(static, dynamic) if out_tree is not None else None
    hit = _hit(_read(path), specs)
    if hit is not None:
        exported, described = hit
        if tree is None:  # None where the file cannot give it: traced below
            tree = _rebuild(described, in_tree)
    else:
        fn = getattr(kernel, "__wrapped__", kernel)

        def flat(*xs):
            out = fn(*static, *jax.tree.unflatten(in_tree, list(xs)))
            return jax.tree.leaves(out)

        try:
            exported = jax.export.export(jax.jit(flat))(*specs)
            payload = exported.serialize()
        except Exception:  # noqa: BLE001 - what export cannot hold is traced as before
            return None
    traced = tree is None
    if traced:
        shapes = jax.eval_shape(functools.partial(kernel, *static), *dynamic)
        tree = jax.tree.structure(shapes)
    if hit is None:
        described = _describe(tree, in_tree) if traced else None
        head = json.dumps(described, separators=(",", ":")).encode()
        _write(path, head + b"\n" + bytes(payload))
    if tree.num_leaves != len(exported.out_avals):
        return None
    out_avals = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type)
                 for a in exported.out_avals]  # fmt: skip

    def build() -> Program:
        compiled = _load(exported, specs, options, device)
        if compiled is None:
            call = jax.jit(exported.call).lower(*specs)
            compiled = call.compile(compiler_options=options)
        return Program(compiled, in_tree, tree, out_avals)

    return jax.tree.unflatten(tree, out_avals), build


def _hit(payload, specs):
    """(the export, the description of its result's structure) that ``payload``
    holds, or None (a miss: damaged, or for other arguments)."""
    if payload is None:
        return None
    head, newline, body = payload.partition(b"\n")
    if not newline:
        return None
    try:
        described = json.loads(head)
        exported = jax.export.deserialize(bytearray(body))
    except Exception:  # noqa: BLE001 - a damaged file is a miss
        return None
    if not _fits(exported, specs):
        return None
    return exported, described


# --- the structure of a result, kept as data ----------------------------------------
#
# A prologue's result holds the walks' states, whose structure only a trace of the
# estimator can tell (about 0.13 s of a warm start on the Cornell box).  The file
# keeps it as JSON: a leaf is "*", None is null, a node [module, qualified name,
# auxiliary data, children].  Auxiliary data is null, a JSON literal (["=", value],
# a tuple as {"t": [...]}) or the k-th auxiliary data of the arguments' own
# structure (["in", k]: a static field such as a sampler's stream, an object that
# JSON cannot hold).  A hit looks each type up among the modules already imported,
# by their dictionaries (nothing is imported, no attribute hook runs), and asks
# JAX's pytree registry to rebuild the node.  The structure must then unflatten
# (each registered class's own unflattening, on placeholder leaves) into what has
# that structure again, and describe as the stored one, or the hit is a miss.


def _auxiliaries(treedef) -> list:
    """The auxiliary data of the nodes of ``treedef`` that are not None, in order."""
    out = []

    def walk(t):
        node = t.node_data()
        if node is None:
            return
        if node[1] is not None:
            out.append(node[1])
        for child in t.children():
            walk(child)

    walk(treedef)
    return out


_NOT_LITERAL = object()


def _literal(x):
    """``x`` as JSON (a tuple as {"t": [...]}), or ``_NOT_LITERAL``."""
    if x is None or type(x) in (bool, str):
        return x
    if type(x) in (int, float):
        return x if math.isfinite(x) else _NOT_LITERAL
    if type(x) in (tuple, list):
        items = [_literal(v) for v in x]
        if any(v is _NOT_LITERAL for v in items):
            return _NOT_LITERAL
        return {"t": items} if type(x) is tuple else items
    return _NOT_LITERAL


def _unliteral(x):
    if isinstance(x, dict):
        if set(x) != {"t"} or not isinstance(x["t"], list):
            raise ValueError("not a literal")
        return tuple(_unliteral(v) for v in x["t"])
    if isinstance(x, list):
        return [_unliteral(v) for v in x]
    return x


def _describe(treedef, in_tree) -> Any:
    """``treedef`` as JSON data (None if some node cannot be described)."""

    def aux(a):
        if a is None:
            return None
        lit = _literal(a)
        if lit is not _NOT_LITERAL:
            return ["=", lit]
        described = _value(a)
        if described in pool:
            return ["in", pool.index(described)]
        raise Uncacheable("auxiliary data neither literal nor of the arguments")

    def walk(t):
        node = t.node_data()
        if node is None:
            return "*"
        kind, data = node
        if kind is type(None):
            return None
        return [kind.__module__, kind.__qualname__, aux(data),
                [walk(c) for c in t.children()]]  # fmt: skip

    try:
        pool = [_value(a) for a in _auxiliaries(in_tree)]
        return walk(treedef)
    except (Uncacheable, RecursionError):
        return None


def _lookup(module: str, qualname: str) -> type:
    """The class ``module.qualname`` of a module already imported."""
    obj = sys.modules.get(module) if isinstance(module, str) else None
    if obj is None or not isinstance(qualname, str):
        raise ValueError(f"no module {module!r} imported")
    for part in qualname.split("."):
        obj = vars(obj).get(part) if hasattr(obj, "__dict__") else None
    if not isinstance(obj, type):
        raise ValueError(f"{module}.{qualname} is not a class")
    return obj


def _rebuild(described, in_tree):
    """The structure that :func:`_describe` wrote, or None."""
    if described is None:
        return None
    pool = _auxiliaries(in_tree)
    registry = jax.tree_util.default_registry
    leaf, empty = jax.tree.structure(0), jax.tree.structure(None)

    def aux(a):
        if a is None:
            return None
        kind, value = a
        if kind == "=":
            return _unliteral(value)
        if kind == "in" and type(value) is int and 0 <= value < len(pool):
            return pool[value]
        raise ValueError("unknown auxiliary data")

    def walk(d):
        if d == "*":
            return leaf
        if d is None:
            return empty
        module, qualname, data, children = d
        node = (_lookup(module, qualname), aux(data))
        return jax.tree_util.PyTreeDef.from_node_data_and_children(
            registry, node, [walk(c) for c in children]
        )

    try:
        tree = walk(described)
        # JAX builds a node of any arity: one built from its leaves must be the same
        same = jax.tree.structure(tree.unflatten(range(tree.num_leaves))) == tree
    except (ValueError, TypeError, KeyError, RuntimeError):  # (RecursionError too)
        return None
    return tree if same and _describe(tree, in_tree) == described else None


def _fits(exported, specs) -> bool:
    avals = exported.in_avals
    if len(avals) != len(specs) or exported.nr_devices != 1:
        return False
    if jax.default_backend() not in exported.platforms:
        return False
    return all(tuple(a.shape) == tuple(s.shape) and a.dtype == s.dtype
               for a, s in zip(avals, specs, strict=True))  # fmt: skip


# --- loading without a lowering ------------------------------------------------------


class Loaded:
    """An exported program compiled for one CPU device and run by the runtime itself
    (what :func:`_load` returns): called with the flat leaves of the arguments, it
    returns the flat leaves of the result."""

    def __init__(self, executable, device, kept, specs):
        self._executable = executable
        self._device = device
        self._kept = kept
        self._specs = [specs[i] for i in kept]

    def __call__(self, *leaves):
        args = [leaves[i] for i in self._kept]
        away = [k for k, x in enumerate(args) if not isinstance(x, jax.Array)
                or x.sharding.device_set != {self._device}]  # fmt: skip
        if away:  # host values (a loop's stop width, ...): one transfer for all
            moved = jax.device_put([args[k] for k in away], self._device)
            for k, x in zip(away, moved, strict=True):
                args[k] = x
        for i, x, spec in zip(self._kept, args, self._specs, strict=True):
            if x.shape != spec.shape or x.dtype != spec.dtype:
                raise TypeError(
                    f"argument {i}: {x.dtype}{list(x.shape)}, "
                    f"expected {spec.dtype}{list(spec.shape)}"
                )
        results = self._executable.execute_sharded(args)
        return [out for (out,) in results.disassemble_into_single_device_arrays()]


def _load(exported, specs, options: dict, device) -> Loaded | None:
    """``exported`` compiled for ``device``, or read from JAX's persistent cache,
    without lowering a call to it; None where this does not apply (not the CPU, a
    program with effects, constants or several platforms or devices, or JAX's
    checks of results for NaN or infinities on).

    ``jax.jit(exported.call)`` lowers a call to the program, and JAX's lowering of
    such a call on the CPU first imports ``scipy.linalg`` (to register its LAPACK
    kernels; about 0.12 s, a tenth of a warm start) whether or not the program uses
    it.  Here the program's own StableHLO is compiled through the same function
    JAX's ``jit`` compiles with, which consults the persistent compilation cache, so
    a warm start reads the executable as before.  The result is the same program,
    so the same bits (``tests/unit/test_programs.py``)."""
    if device is None:
        device = jax.local_devices()[0]
    if (
        device.platform != "cpu"
        or tuple(exported.platforms) != ("cpu",)
        or exported.nr_devices != 1
        or exported.ordered_effects
        or exported.unordered_effects
        or exported.uses_global_constants
        or jax.config.jax_debug_nans  # jit's checks of each result
        or jax.config.jax_debug_infs
    ):
        return None
    try:  # JAX's own compile path: internal modules (the jax requirement pins them)
        from jax._src import compiler
        from jax._src.interpreters import mlir
        from jax._src.lib import _jax, xla_client
        from jax._src.lib.mlir import ir
    except ImportError:  # another JAX: lowered as by jit
        return None
    backend = device.client
    with mlir.make_ir_context() as context, ir.Location.unknown(context):
        serialized = exported.mlir_module_serialized
        module = _jax.mlir.deserialize_portable_artifact(serialized)
        try:
            compile_options = compiler.get_compile_options(
                num_replicas=1,
                num_partitions=1,
                device_assignment=np.array([[device]], dtype=object),
                env_options_overrides=dict(options),
                detailed_logging=compiler.use_detailed_logging(module),
                backend=backend,
            )
        except (TypeError, AttributeError):  # another JAX: lowered as by jit
            return None
        executable = compiler.compile_or_get_cached(
            backend,
            module,
            np.array([device], dtype=object),
            compile_options,
            [],
            xla_client.DeviceList((device,)),
        )
    return Loaded(executable, device, tuple(exported.module_kept_var_idx), specs)

