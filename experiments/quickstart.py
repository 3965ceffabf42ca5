"""Quickstart study: fixed-depth truncation versus Russian roulette in the furnace.

Equivalent to ``mcrender run configs/quickstart.toml``; kept as a script to show how a
study drives the library: load a config, run its study, read the typed rows.
"""

from __future__ import annotations

import sys
from pathlib import Path

from mcrender import studies


def main() -> int:
    cfg = studies.load(
        Path(__file__).resolve().parent.parent / "configs" / "quickstart.toml"
    )
    result = studies.build(cfg).run(cfg)
    for row in result.rows:
        print(
            f"{row.label:<40} {row.mean:.4f} ± {row.stderr:.4f}  "
            f"bias {row.bias:+.4f} (expected {row.expected_bias:+.4f})  "
            f"{row.verdict}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
