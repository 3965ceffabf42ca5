"""Shared test configuration: JAX settings and the ``seed`` fixture.

JAX stays in float32 (as users run the estimators; x64 is never enabled globally, a
test that needs float64 says so and uses ``jax.enable_x64`` locally) and implicit rank
promotion raises, so a broadcasting slip in library code fails loudly.

Seeds.  Every test that draws random numbers takes the ``seed`` fixture, a uint32
derived from a *base seed* and the test's node id, so two tests never share their
random numbers (their outcomes are independent, and the suite's false-positive rate is
``1 - prod(1 - alpha_i)``) and a test keeps its seed when others are added.

* default: the base seed is fixed (``DEFAULT_BASE_SEED``): runs are repeatable.
* ``MCRENDER_TEST_SEED=random``: a fresh base seed is drawn for the session; it is
  printed in the report header, logged, and every test's seed is recorded as a
  ``seed`` user property (it appears in ``--junitxml`` reports) and printed into the
  captured output of a failing test, so a nightly run can replay a failure and
  compare its observed failure rate with the stated alphas.
* ``MCRENDER_TEST_SEED=<integer>``: that base seed (to replay a nightly run).
"""

from __future__ import annotations

import atexit
import logging
import os
import secrets
import shutil
import tempfile
import zlib

import jax
import pytest

# the command line's caches are off in tests (test_cli and test_programs test them
# apart, in folders of their own)
os.environ.setdefault("MCRENDER_CACHE_DIR", "")


def _suite_compilation_cache() -> None:
    """One JAX persistent compilation cache for the whole run, in a temporary folder.

    The suite compiles the same chunk programs again and again: every module clears
    JAX's caches (``_release_compiled_programs``) and the two pytest-xdist workers
    compile apart.  A program found in this folder is loaded, not compiled; an
    executable loaded is the one compiled, so no result changes, and tracing (what
    the compile-once tests count) happens as before.  The folder is made by the first
    process (the xdist controller, whose environment the workers inherit) and
    removed by it at exit.  Only ``jax.config`` is set, never
    ``JAX_COMPILATION_CACHE_DIR``, so the ``mcrender`` subprocesses of the tests keep
    their own settings.  ``MCRENDER_TEST_JAX_CACHE=""`` turns it off.
    """
    folder = os.environ.get("MCRENDER_TEST_JAX_CACHE")
    if folder is None:
        folder = tempfile.mkdtemp(prefix="mcrender-tests-jax-")
        os.environ["MCRENDER_TEST_JAX_CACHE"] = folder
        atexit.register(shutil.rmtree, folder, ignore_errors=True)
    if folder:
        jax.config.update("jax_compilation_cache_dir", folder)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


_suite_compilation_cache()

jax.config.update("jax_enable_x64", False)
jax.config.update("jax_numpy_rank_promotion", "raise")

DEFAULT_BASE_SEED = 20_240_611

_log = logging.getLogger("mcrender.tests")


def _base_seed() -> tuple[int, str]:
    value = os.environ.get("MCRENDER_TEST_SEED", "").strip().lower()
    if value in ("", "fixed"):
        return DEFAULT_BASE_SEED, "fixed"
    if value == "random":
        return secrets.randbits(32), "random"
    try:
        return int(value, 0) % 2**32, "given"
    except ValueError:
        raise pytest.UsageError(
            f"MCRENDER_TEST_SEED must be 'random', 'fixed' or an integer, got {value!r}"
        ) from None


BASE_SEED, SEED_MODE = _base_seed()
if SEED_MODE == "random":
    # pytest-xdist's workers inherit the environment: one base seed for the session
    os.environ["MCRENDER_TEST_SEED"] = str(BASE_SEED)


def derive_seed(name: str) -> int:
    """The uint32 seed of the test (or sub-case) called ``name`` under BASE_SEED."""
    return zlib.crc32(f"{BASE_SEED}:{name}".encode()) & 0xFFFFFFFF


def pytest_report_header(config):
    del config
    return (
        f"mcrender test seed: base {BASE_SEED} ({SEED_MODE}); replay with "
        f"MCRENDER_TEST_SEED={BASE_SEED}"
    )


def pytest_sessionstart(session):
    del session
    _log.warning("mcrender test base seed %d (%s)", BASE_SEED, SEED_MODE)


@pytest.fixture(scope="session")
def seed_for():
    """``seed_for(name)``: the seed of a named sub-case, shared by the tests that use
    the same name (e.g. a positive test and its negative control on the same runs)."""
    return derive_seed


@pytest.fixture
def seed(request, record_property) -> int:
    """A uint32 seed for this test: fixed by default, random under
    ``MCRENDER_TEST_SEED=random`` (see the module docstring)."""
    value = derive_seed(request.node.nodeid)
    record_property("seed", value)
    record_property("base_seed", BASE_SEED)
    print(f"[seed] {request.node.nodeid}: {value} (base {BASE_SEED}, {SEED_MODE})")
    return value


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """Drop every compiled program after each test module.

    Each XLA:CPU executable maps its code into memory; a whole-suite process compiles
    thousands of programs, and past the kernel's limit of memory maps
    (``vm.max_map_count``, 65530 by default) LLVM's next mapping fails and the
    process dies in a compile (a segfault, seen in this suite at about 1000 tests).
    Clearing JAX's caches and the harness's between modules frees them; within a
    module, compile-once checks see the caches they built.
    """
    yield
    import gc

    from mcrender.stats import harness

    harness._COMPILED.clear()
    jax.clear_caches()
    gc.collect()
