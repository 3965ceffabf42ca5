"""Command line: ``mcrender run [CONFIG] [--out DIR] [--samples N] [--seed S]``.

Without CONFIG, ``mcrender run`` runs the embedded quickstart experiment.  Bad input
(an unknown key, a wrong type, a value out of its domain, a missing file) is reported
in one line naming the file and the key, with exit status 2 and nothing written.
"""

from __future__ import annotations

import argparse
import sys
from importlib import resources
from pathlib import Path

__all__ = ["main"]

EXIT_BAD_INPUT = 2


class _BadInput(Exception):
    pass


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if not 0 <= value < 2**32:
        raise argparse.ArgumentTypeError(f"must lie in [0, 2**32), got {value}")
    return value


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mcrender",
        description="Monte Carlo estimators of light transport: experiments and tests.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser(
        "run",
        help="run an experiment config (default: the embedded quickstart)",
        description="Run an experiment config and write config.toml, results.json, "
        "results.csv and a plot into the output directory.",
    )
    run.add_argument(
        "config", nargs="?", default=None,
        help="a TOML config file, or the name of an embedded config "
        "(default: quickstart)",
    )  # fmt: skip
    run.add_argument(
        "--out",
        "-o",
        type=Path,
        default=None,
        help="output directory (default: runs/<name>)",
    )
    run.add_argument(
        "--samples",
        type=_positive_int,
        default=None,
        help="samples per configuration (overrides the config)",
    )
    run.add_argument(
        "--seed", type=_seed, default=None, help="stream seed (overrides the config)"
    )
    run.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    return parser


def embedded_configs() -> list[str]:
    """Names of the configs shipped inside the package."""
    folder = resources.files("mcrender") / "data" / "configs"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def _load_config(spec: str | None):
    from mcrender import config

    if spec is None:
        spec = "quickstart"
    path = Path(spec)
    if path.suffix != ".toml" and not path.exists() and spec in embedded_configs():
        text = resources.files("mcrender") / "data" / "configs" / f"{spec}.toml"
        return config.loads(text.read_text(encoding="utf-8"), f"<embedded {spec}>")
    return config.load(path)


def _format_table(rows: list[dict]) -> str:
    header = ("configuration", "mean ± stderr", "exact L", "bias", "p", "verdict",
              "rays/s.", "variance", "efficiency")  # fmt: skip
    lines = []
    for r in rows:
        verdict = r["verdict"]
        lines.append((
            r["label"],
            f"{r['mean']:.5f} ± {r['stderr']:.5f}",
            f"{r['reference']:.5f}",
            f"{r['bias']:+.5f}",
            f"{r['p_value']:.2g}",
            verdict,
            f"{r['rays_per_sample']:.2f}",
            f"{r['variance']:.4g}",
            f"{r['efficiency']:.4g}",
        ))  # fmt: skip
    widths = [
        max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(header)
    ]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    out = [fmt.format(*header), fmt.format(*("-" * w for w in widths))]
    out += [fmt.format(*line) for line in lines]
    return "\n".join(out)


def _run(args) -> int:
    from mcrender import config
    from mcrender.io import plots, results

    cfg = _load_config(args.config).with_overrides(args.samples, args.seed)
    out_dir = args.out if args.out is not None else Path("runs") / cfg.name

    from tqdm import tqdm

    from mcrender import runner

    total = runner.total_samples(cfg)
    with tqdm(
        total=total,
        unit="sample",
        unit_scale=True,
        disable=args.quiet or None,
        desc=cfg.name,
        file=sys.stderr,
        leave=False,
    ) as bar:
        result = runner.run_experiment(cfg, on_samples=bar.update)
    for row in result.rows:
        row["alpha_per_row"] = result.metadata["alpha_per_row"]
    with results.atomic_directory(out_dir) as tmp:
        (tmp / "config.toml").write_text(config.to_toml(cfg.raw), encoding="utf-8")
        results.write_json(tmp / "results.json", {
            "metadata": result.metadata,
            "results": result.rows,
            "per_bounce": result.per_bounce,
        })  # fmt: skip
        results.write_csv(tmp / "results.csv", result.rows)
        plot_name = None
        if cfg.plot == "mean-ci":
            plot_name = "mean_ci.png"
            plots.mean_ci(
                result.rows, tmp / plot_name, title=cfg.description or cfg.name
            )
    print(f"{cfg.name}: {cfg.description}" if cfg.description else cfg.name)
    print(_format_table(result.rows))
    alpha = result.metadata["alpha"]
    print(
        f"\nbias test: t-test of the mean against the exact L, family-wise alpha = "
        f"{alpha:g} over {len(result.rows)} rows (per row "
        f"{result.metadata['alpha_per_row']:.3g}); '(!)' marks a variance estimate "
        "flagged unreliable (heavy tail)."
    )
    written = ["config.toml", "results.json", "results.csv"] + (
        [plot_name] if plot_name else []
    )
    print(f"wrote {', '.join(written)} to {out_dir}/")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from mcrender.config import ConfigError
    from mcrender.scenes import SceneError

    try:
        if args.command == "run":
            return _run(args)
    except (ConfigError, SceneError) as err:
        print(f"mcrender: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("mcrender: interrupted; nothing was written", file=sys.stderr)
        return 130
    return 1


if __name__ == "__main__":
    sys.exit(main())
