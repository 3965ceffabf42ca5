"""``mcrender._lazy``: modules imported on first use, or on a thread ahead of it."""

from __future__ import annotations

import subprocess
import sys
import threading

import pytest

from mcrender._lazy import LazyModule


def test_a_lazy_module_imports_at_its_first_attribute_read() -> None:
    calls = []
    lazy = LazyModule("json", setup=lambda: calls.append("setup"))
    assert lazy._module is None and not calls
    assert lazy.dumps([1]) == "[1]"
    assert calls == ["setup"] and lazy._module is sys.modules["json"]
    lazy.loads("2")  # setup runs once
    assert calls == ["setup"]
    with pytest.raises(AttributeError):
        lazy.__wrapped__  # noqa: B018 - dunder reads never import


def test_prefetch_imports_on_a_thread_and_a_first_use_waits_for_it() -> None:
    started, release = threading.Event(), threading.Event()

    def slow_setup():
        started.set()
        assert release.wait(10)

    lazy = LazyModule("textwrap", setup=slow_setup)
    lazy.prefetch()
    assert started.wait(10)  # the thread is inside the import
    assert lazy._module is None
    got = []
    user = threading.Thread(target=lambda: got.append(lazy.dedent(" a")))
    user.start()
    user.join(0.2)
    assert user.is_alive()  # the first use waits for the prefetch
    release.set()
    user.join(10)
    assert got == ["a"]
    lazy.prefetch()  # loaded: nothing more to do


def test_a_failed_prefetch_is_raised_by_the_first_use() -> None:
    lazy = LazyModule("mcrender_no_such_module")
    lazy.prefetch()
    for thread in threading.enumerate():
        if thread.name == "import mcrender_no_such_module":
            thread.join(10)
    with pytest.raises(ModuleNotFoundError, match="mcrender_no_such_module"):
        lazy.anything  # noqa: B018


def test_the_studies_do_not_import_pyplot_until_they_draw() -> None:
    """``matplotlib.pyplot`` takes 0.4-0.6 s to import: loading the studies (as every
    ``mcrender run`` does) must not, and drawing must get the Agg backend."""
    code = (
        "import sys; import mcrender.studies; from mcrender.io import plots;"
        "print('matplotlib.pyplot' in sys.modules);"
        "fig, ax = plots.plt.subplots(); print(plots.plt.get_backend())"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()  # fmt: skip
    assert out[0] == "False" and out[1].lower() == "agg"
