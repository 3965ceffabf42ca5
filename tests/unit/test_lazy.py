"""``mcrender._lazy``: modules imported on first use."""

from __future__ import annotations

import subprocess
import sys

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
