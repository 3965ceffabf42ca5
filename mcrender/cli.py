"""Command line: ``mcrender run [CONFIG] [--out DIR] [--samples N] [--seed S]``.

Without CONFIG, ``mcrender run`` runs the embedded quickstart experiment.  Bad input
(an unknown key, a wrong type, a value out of its domain, a missing file, an output
path that cannot be written or must not be replaced) is reported in one line naming
the file and the key, with exit status 2, before any work and with nothing written.
SIGTERM is handled like SIGINT (Ctrl-C): the outputs in progress are removed and the
previous ones kept (exit status 143 and 130).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
from pathlib import Path

__all__ = ["main"]

#: An error of the system (a file system that refuses a write, ...): outputs are
#: replaced atomically, so what was there before is intact.
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
#: ``--time-limit`` stopped the run: the checkpoint holds it, ``--resume`` goes on.
EXIT_INCOMPLETE = 3
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 128 + signal.SIGTERM
#: Largest preview exposure in stops: 2**100 already saturates every pixel > 1e-30.
MAX_EXPOSURE = 100.0


class _BadInput(Exception):
    pass


class _Incomplete(Exception):
    pass


#: This process's place in a multi-process job (:mod:`mcrender.distributed`), or None.
_EXCHANGE = None
#: Whether this process joined one (its exit is then Python's: :func:`_exit_now`).
_JOINED = False
#: Flags that change how a job runs, not its results (left out of its identity).
_JOB_FLAGS = {"command", "config", "processes", "coordinator", "num_processes",
              "process_id", "distributed", "resume", "time_limit",
              "checkpoint_every", "quiet", "out", "output"}  # fmt: skip


class _Job:
    """The computing part of ``run``, ``render`` and ``calibrate``: its harness
    session (processes, checkpoint, time limit).  Only the ``writer`` (process 0)
    shows progress and writes; a time limit becomes :class:`_Incomplete`."""

    def __init__(self, args, command: str, output, config_text: str, seed,
                 partial: bool = False):  # fmt: skip
        from mcrender.io import checkpoint

        self.args, self.exchange, self.partial = args, _EXCHANGE, partial
        self.session = None
        self.writer = self.exchange is None or self.exchange.index == 0
        settings = {k: v for k, v in vars(args).items() if k not in _JOB_FLAGS}
        self.store = checkpoint.Store(
            checkpoint.checkpoint_path(output),
            checkpoint.identity(command, config_text, seed, settings),
            args.resume,
        )
        if self.writer:
            self.store.check_fresh()  # before any work

    @property
    def quiet(self) -> bool:
        return self.args.quiet or not self.writer

    def __enter__(self):
        import time

        from mcrender import distributed
        from mcrender.stats import harness

        limit = self.args.time_limit
        deadline = None if limit is None else time.monotonic() + limit
        store = distributed.shared_store(self.exchange, self.store)
        sess = harness.Session(self.exchange, store, deadline,
                               self.args.checkpoint_every, self.partial)  # fmt: skip
        self.session = sess
        self._context = harness.session(sess)
        self._context.__enter__()
        return self

    def __exit__(self, kind, err, tb):
        from mcrender.stats import harness

        self._context.__exit__(kind, err, tb)
        if isinstance(err, harness.Stopped):
            raise self.incomplete(err) from None
        return False

    @property
    def stopped(self):
        """The :class:`~mcrender.stats.harness.Stopped` of a time limit, or None
        (a partial job's runs returned what they had)."""
        return None if self.session is None else self.session.stopped

    def incomplete(self, err, written: str = "") -> _Incomplete:
        return _Incomplete(
            f"{err} of the current harness run; {written}the merged statistics are "
            f"in {self.store.path}; continue with the same command and --resume"
        )

    def done(self) -> None:
        """The outputs are written: the checkpoint is no longer needed."""
        if self.writer:
            self.store.remove()


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that every cleanup for SIGINT runs for it too."""


class _Parser(argparse.ArgumentParser):
    """argparse with the one-line errors of every other bad input: ``mcrender: error:
    ...`` and exit status 2 (the usage is in ``--help``)."""

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"mcrender: error: {self.prog}: {message}\n")


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows each flag's default, except where there is none to show (None, the
    False of an on/off flag) or its help already states it."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if default is None or default is False or default == argparse.SUPPRESS:
            return text
        if "default" in text:
            return text
        return super()._get_help_string(action)


def _int_text(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None


def _integer(low: int, high: int | None = None):
    """An argparse type: an integer in [low, high) with a clear message otherwise."""

    def parse(text: str) -> int:
        value = _int_text(text)
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        if high is not None and value >= high:
            raise argparse.ArgumentTypeError(f"must be < {high}, got {value}")
        return value

    return parse


_positive_int = _integer(1)
_seed = _integer(0, 2**32)
#: ``--processes`` starts that many Python processes with JAX here (each a few
#: hundred MB): more than a few per core only share the cores, and a slip of the
#: keyboard (100000) would start a hundred thousand.
MAX_LOCAL_PROCESSES = max(8, 4 * (os.cpu_count() or 1))


def _coordinator(text: str) -> str:
    """``HOST:PORT`` of process 0 of a multi-host job (an IPv6 host in brackets)."""
    host, colon, port = text.rpartition(":")
    if not colon or not host or host == "[]":
        raise argparse.ArgumentTypeError(f"must be HOST:PORT, got {text!r}")
    if not (port.isascii() and port.isdigit()) or not 1 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(
            f"the port must be an integer in [1, 65535], got {port!r} in {text!r}"
        )
    return text


def _local_processes(text: str) -> int:
    value = _positive_int(text)
    if value > MAX_LOCAL_PROCESSES:
        raise argparse.ArgumentTypeError(
            f"must be <= {MAX_LOCAL_PROCESSES} (4 a core on this machine, 8 at "
            f"least: more workers than that only share the cores), got {value}"
        )
    return value


def _limited(check, what: str):
    """An argparse type: an integer accepted by ``check(value, what)`` (a
    :mod:`mcrender.limits` check, whose message states the bound)."""

    def parse(text: str) -> int:
        value = _int_text(text)
        try:
            return check(value, what)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    return parse


def _samples_type():
    from mcrender import limits

    return _limited(limits.check_samples, "the sample count")


def _real(text: str) -> float:
    """An argparse type: a finite number (NaN and infinities are refused)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def _add_overrides(parser, samples_type, quiet: bool = True) -> None:
    """The flags that override a config's samples and seed, and --quiet."""
    if samples_type is not None:
        parser.add_argument(
            "--samples", type=samples_type, default=None,
            help="samples per configuration, up to 2**53 (default: the config's)",
        )  # fmt: skip
    parser.add_argument(
        "--seed", type=_seed, default=None,
        help="stream seed in [0, 2**32) (default: the config's)",
    )  # fmt: skip
    if quiet:
        parser.add_argument(
            "--quiet", "-q", action="store_true", help="no progress bar"
        )


def _positive_real(text: str) -> float:
    value = _real(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def _add_job_flags(parser) -> None:
    """Processes, hosts, checkpoint and time limit (``run``, ``render``,
    ``calibrate``): the results are the same bits whatever the processes."""
    group = parser.add_argument_group("processes, checkpoint and time limit")
    group.add_argument(
        "--processes", type=_local_processes, default=1, metavar="N",
        help="run as N worker processes on this machine (loopback)",
    )  # fmt: skip
    group.add_argument(
        "--coordinator", type=_coordinator, default=None, metavar="HOST:PORT",
        help="join a multi-host job: the address of process 0 (with "
        "--num-processes and --process-id)",
    )  # fmt: skip
    group.add_argument(
        "--num-processes",
        type=_positive_int,
        default=None,
        metavar="N",
        help="processes of the multi-host job",
    )
    group.add_argument(
        "--process-id",
        type=_integer(0),
        default=None,
        metavar="I",
        help="this process's index in the job (0 writes the outputs)",
    )
    group.add_argument(
        "--distributed", action="store_true",
        help="join a multi-host job found by JAX's cluster auto-detection "
        "(SLURM, Open MPI, ...)",
    )  # fmt: skip
    group.add_argument(
        "--resume", action="store_true",
        help="continue an interrupted run from its checkpoint (OUTPUT.checkpoint.npz)",
    )  # fmt: skip
    group.add_argument(
        "--time-limit", type=_positive_real, default=None, metavar="SECONDS",
        help="stop at the first chunk boundary after SECONDS and write the "
        "checkpoint (exit status 3), and for run the results so far, marked "
        "partial; --resume goes on",
    )  # fmt: skip
    group.add_argument(
        "--checkpoint-every", type=_positive_real, default=10.0, metavar="SECONDS",
        help="write the checkpoint after a chunk when this long has passed since "
        "the last write (0: after every chunk)",
    )  # fmt: skip


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="mcrender",
        description="Monte Carlo estimators of light transport: experiments and tests.",
        formatter_class=_HelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    samples_type = _samples_type()
    run = sub.add_parser(
        "run",
        help="run an experiment config (default: the embedded quickstart)",
        description="Run an experiment config and write config.toml, results.json, "
        "results.csv and a plot into the output directory.",
        formatter_class=_HelpFormatter,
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
        help="output directory (default: runs/<name>); an existing one is replaced "
        "only if it holds a previous mcrender output",
    )
    _add_overrides(run, samples_type)
    _add_job_flags(run)

    render = sub.add_parser(
        "render",
        help="render a triangle scene to an OpenEXR image (and a PNG preview)",
        description="Render SCENE (a built-in name such as cornell-box, a scene file "
        "or a folder) with the path estimator; writes an EXR with RGB, per-pixel "
        "variance and standard error, and a tone-mapped PNG preview beside it.",
        formatter_class=_HelpFormatter,
    )
    render.add_argument(
        "scene", help="built-in scene name, OBJ/PLY/glTF file or folder"
    )
    render.add_argument(
        "--spp", type=samples_type, required=True,
        help="samples per pixel (with 1, the per-pixel variance is undefined: the "
        "EXR has no variance and stderr channels)",
    )  # fmt: skip
    render.add_argument(
        "--output",
        "-o",
        type=Path,
        default=Path("image.exr"),
        help="output EXR file (default: image.exr); missing folders are created, "
        "the PNG preview goes beside it",
    )
    render.add_argument(
        "--seed", type=_seed, default=0, help="stream seed in [0, 2**32)"
    )
    render.add_argument(
        "--width", type=_positive_int, default=None,
        help="image width in pixels (default: the scene camera's)",
    )  # fmt: skip
    render.add_argument(
        "--height", type=_positive_int, default=None,
        help="image height in pixels (default: the scene camera's)",
    )  # fmt: skip
    render.add_argument(
        "--camera", type=Path, default=None, metavar="FILE",
        help="camera.json to render with (default: the camera.json beside the scene)",
    )  # fmt: skip
    _plugin_arguments(render)
    render.add_argument(
        "--exposure", type=_real, default=0.0,
        help=f"exposure of the PNG preview in stops, a finite number in "
        f"[-{MAX_EXPOSURE:g}, {MAX_EXPOSURE:g}]",
    )  # fmt: skip
    render.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    _add_job_flags(render)

    test = sub.add_parser(
        "test",
        help="test every configuration of a config for bias (exit 1 if one fails)",
        description="Run a config on its analytic scenes and test each estimator "
        "against the closed form: unbiased estimators must not be rejected, "
        "truncated ones must show their predicted bias. Exit status 0 when every "
        "test passes, 1 otherwise.",
        formatter_class=_HelpFormatter,
    )
    test.add_argument("config", help="a TOML config file or an embedded config name")
    _add_overrides(test, samples_type)

    calibrate = sub.add_parser(
        "calibrate",
        help="measure the bias test's rejection rate under the null and its power",
        description="Replicate the bias test of every analytic row of a config R "
        "times: rejection rate (Clopper-Pearson 95% interval) against alpha and a "
        "KS test of the p-values for unbiased rows, the power curve against the "
        "sample count for FixedDepth(N) rows (exact bias), and the measured rate "
        "of heavy-tailed rows (not testable). Writes results.json, results.csv "
        "and plots.",
        formatter_class=_HelpFormatter,
    )
    calibrate.add_argument("config", help="a TOML config file or an embedded name")
    calibrate.add_argument(
        "--replications", "-R", type=_integer(2), default=1000,
        help="independent replications of each test (default 1000; >= 2)",
    )  # fmt: skip
    calibrate.add_argument(
        "--samples", type=_integer(2), default=None,
        help="samples per replication (default: the config's)",
    )  # fmt: skip
    _add_overrides(calibrate, None, quiet=False)
    calibrate.add_argument(
        "--alpha", type=_real, default=0.05,
        help="level of the replicated test (default 0.05)",
    )  # fmt: skip
    calibrate.add_argument(
        "--out",
        "-o",
        type=Path,
        default=None,
        help="output directory (default: runs/calibrate/<name>)",
    )
    calibrate.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    _add_job_flags(calibrate)

    compare = sub.add_parser(
        "compare",
        help="test whether two EXR images agree within their error bars",
        description="Per-pixel or per-block z-tests of two images (or an image and "
        "a reference without error bars), with Holm (family-wise) or "
        "Benjamini-Hochberg (false discovery rate) correction. Writes the p-value "
        "map and histogram; exit 0 when the images agree, 1 when they differ or "
        "the evidence is inconclusive, 2 on bad input.",
        formatter_class=_HelpFormatter,
    )
    compare.add_argument("image", type=Path, help="EXR with stderr.R/G/B channels")
    compare.add_argument(
        "reference", type=Path, help="EXR to compare with (its stderr channels if any)"
    )
    compare.add_argument(
        "--block",
        type=_positive_int,
        default=1,
        help="test blocks of BxB pixels (default 1: every pixel)",
    )
    compare.add_argument(
        "--alpha", type=_real, default=1e-3,
        help="family-wise error rate (holm) or false discovery rate (bh), in (0, 1); "
        "also the level of the KS uniformity check of the p-values",
    )  # fmt: skip
    compare.add_argument(
        "--correction", choices=("holm", "bh"), default="holm",
        help="multiple-testing correction: Holm (family-wise) or Benjamini-Hochberg",
    )  # fmt: skip
    compare.add_argument(
        "--out", "-o", type=Path, default=Path("runs/compare"),
        help="output folder of the p-value map, histogram and results.json",
    )  # fmt: skip
    sub.add_parser(
        "plugins",
        help="list the registered estimators, termination policies, samplers and "
        "studies",
        description="Every plugin a config or `mcrender render` can name (the "
        "package's and those installed through entry points), with the keys it "
        "declares: domain, default and meaning.",
        formatter_class=_HelpFormatter,
    )
    return parser


#: ``mcrender render``'s defaults where they differ from a config's: NEE on, and
#: throughput-driven roulette from depth 5 (as PBRT and Mitsuba render)
RENDER_DEFAULTS = {"nee": True, "start_depth": 5}


def _plugin_choice(parser, flag: str, registry, default: str, lead: str) -> None:
    """A flag choosing one plugin of ``registry``, its help listing their summaries."""
    summaries = "; ".join(f"{name}: {cls.summary}" for name, cls in registry.items())
    parser.add_argument(
        flag, default=default, choices=registry.names(), help=f"{lead}; {summaries}"
    )


def _plugin_arguments(parser) -> None:
    """The flags of every registered estimator and termination policy (a setting
    shared by several plugins is one flag; each is checked by the chosen plugin)."""
    from mcrender.plugins import ESTIMATORS, SAMPLERS, TERMINATION

    parser.add_argument(
        "--estimator", default="path", choices=ESTIMATORS.names(),
        help="estimator plugin (default: path); its settings are the flags below",
    )  # fmt: skip
    _plugin_choice(
        parser, "--termination", TERMINATION, "throughput",
        "termination policy plugin (default: throughput: survival "
        "min(max throughput, max_survival) after --start-depth bounces)",
    )  # fmt: skip
    _plugin_choice(
        parser, "--sampler", SAMPLERS, "independent",
        "sampler (stream) plugin (default: independent); low-discrepancy ones "
        "render R = --replicates randomisations of spp / R samples each",
    )  # fmt: skip
    seen: set[str] = set()
    for registry in (ESTIMATORS, TERMINATION, SAMPLERS):
        for _, cls in registry.items():
            cls.add_arguments(parser, seen, RENDER_DEFAULTS)


def _render_plugins(args):
    """(estimator, policy, sampler settings) from the flags (_BadInput names the
    flag)."""
    from mcrender.plugins import ESTIMATORS, SAMPLERS, TERMINATION

    try:
        estimator = ESTIMATORS.get(args.estimator).from_arguments(args, RENDER_DEFAULTS)
        policy = TERMINATION.get(args.termination).from_arguments(args, RENDER_DEFAULTS)
        sampler = SAMPLERS.get(args.sampler).from_arguments(args)
    except ValueError as err:
        raise _BadInput(str(err)) from None
    chosen = {ESTIMATORS: args.estimator, TERMINATION: args.termination,
              SAMPLERS: args.sampler}  # fmt: skip
    given = set().union(*(r.get(n).argument_names() for r, n in chosen.items()))
    for name in _all_plugin_flags() - given:
        if getattr(args, name, None) is not None:
            flag = "--" + name.replace("_", "-")
            raise _BadInput(
                f"{flag} does not apply to --estimator {args.estimator} "
                f"--termination {args.termination} --sampler {args.sampler}"
            )
    problem = sampler.check_samples(args.spp)
    if problem is not None:
        raise _BadInput(f"--spp: {problem}")
    return estimator, policy, sampler


def _all_plugin_flags() -> set[str]:
    from mcrender.plugins import ESTIMATORS, SAMPLERS, TERMINATION

    out: set[str] = set()
    for registry in (ESTIMATORS, TERMINATION, SAMPLERS):
        for _, cls in registry.items():
            out |= cls.argument_names()
    return out


def _plugins(args) -> int:
    from mcrender import schema, studies
    from mcrender.plugins import ESTIMATORS, SAMPLERS, TERMINATION

    def fields(settings):
        return [(f.name, f) for f in schema.settings_fields(settings)]

    kinds = (
        ("estimators", "estimator", ESTIMATORS, lambda c: c.documented_settings()),
        ("termination policies", "termination", TERMINATION, fields),
        ("samplers", "sampler", SAMPLERS, fields),
        ("studies", "[plot] kind", studies.STUDIES, lambda c: fields(c.Settings)),
    )
    for title, key, registry, settings in kinds:
        print(f"{title} ({key} = NAME):")
        for name, cls in registry.items():
            print(f"  {name}: {cls.summary}")
            for config_key, f in settings(cls):
                default = "" if schema.is_required(f) else f" = {f.default!r}"
                print(f"      {config_key}{default}: {f.metadata['help']} "
                      f"({f.metadata['domain'].describe()})")  # fmt: skip
        print()
    return 0


def _printable(text: str) -> str:
    from mcrender.schema import printable

    return printable(text)


def _output_file(path: Path, what: str) -> None:
    """Refuse an output file that cannot be written, before any work (exit 2)."""
    from mcrender.io import results

    try:
        results.check_output_file(path, what)
    except results.OutputError as err:
        raise _BadInput(str(err)) from None


def _check_resolution(cam, name: str) -> None:
    """Refuse, before any work, an image too large to render in this memory."""
    from mcrender import limits

    try:
        limits.check_image(cam.width, cam.height, name)
    except ValueError as err:
        raise _BadInput(str(err)) from None


def _render(args) -> int:
    import numpy as np

    from mcrender import __version__, schema
    from mcrender.io import images
    from mcrender.render import render
    from mcrender.scenes import mesh

    # --- every check before any work ------------------------------------------------
    out = args.output
    if out.suffix.lower() != ".exr":
        raise _BadInput(f"--output must be an .exr file, got {str(out)!r}")
    preview = out.with_suffix(".png")
    _output_file(out, "--output")
    _output_file(preview, "--output's PNG preview")
    if abs(args.exposure) > MAX_EXPOSURE:
        raise _BadInput(
            f"--exposure must lie in [-{MAX_EXPOSURE:g}, {MAX_EXPOSURE:g}] stops, "
            f"got {args.exposure:g}"
        )
    settings, policy, sampler = _render_plugins(args)
    loaded = mesh.load(args.scene, camera=args.camera)
    cam = loaded.camera
    if cam is None:
        raise _BadInput(
            f"{args.scene}: the scene has no camera (no camera.json beside it; "
            "give one with --camera FILE)"
        )
    if args.width or args.height:
        cam = cam.with_resolution(args.width or cam.width, args.height or cam.height)
        _check_resolution(cam, "--width/--height")
    else:
        _check_resolution(cam, f"{args.scene}: the camera's resolution")
    if (
        getattr(settings, "nee", False)
        and not np.asarray(loaded.scene.light_pmf).sum() > 0
    ):
        raise _BadInput(f"{args.scene}: next-event estimation needs an emitter")
    from mcrender import termination

    trained = policy.trained(settings, loaded.scene, cam, args.seed)
    estimator, params = settings.build(trained)
    described = termination.describe(trained)
    label = " ".join(filter(None, [settings.label, sampler.label]))

    from tqdm import tqdm

    total = cam.width * cam.height * args.spp
    job = _Job(args, "render", out, "", args.seed, partial=True)
    with (
        tqdm(
            total=total,
            unit="path",
            unit_scale=True,
            disable=job.quiet or None,
            desc="render",
            file=sys.stderr,
            leave=False,
        ) as bar,
        job,
    ):
        image = render(
            estimator,
            loaded.scene,
            cam,
            params,
            args.spp,
            seed=args.seed,
            on_chunk=bar.update,
            stream=sampler.build(),
            replicates=sampler.replicates,
        )
    if not job.writer:
        return 0
    attributes = {
        "mcrender_version": __version__,
        "scene": str(args.scene),
        "spp": int(args.spp),
        "seed": int(args.seed),
        "estimator": label,
        "estimator_settings": settings.to_table(),
        "termination": described,
        "sampler": sampler.name,
        "sampler_settings": schema.to_table(sampler),
        "seconds": float(image.seconds),
        "rays_per_sample": float(image.rays_per_sample),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    images.write_exr_and_preview(out, image, attributes, exposure=args.exposure)
    mean = image.rgb.reshape(-1, 3).mean(axis=0)
    held = (
        f"PARTIAL: {int(image.samples.sum())} of {cam.width * cam.height * args.spp} "
        f"samples, {image.spp} to {int(image.samples.max())} spp of {args.spp}"
        if image.partial
        else f"{args.spp} spp"
    )
    print(f"{loaded.name}: {cam.width}x{cam.height}, {held}, {label}, {described}")
    print(
        f"  {image.seconds:.2f} s (+{image.compile_seconds:.1f} s compile), "
        f"{image.paths_per_second / 1e6:.3f} M paths/s, "
        f"{image.rays_per_second / 1e6:.3f} M rays/s, "
        f"{image.rays_per_sample:.2f} rays/path"
    )
    print(f"  image mean RGB = ({mean[0]:.4f}, {mean[1]:.4f}, {mean[2]:.4f})")
    if image.spp < 2:
        print("  1 sample per pixel: the per-pixel variance is undefined (not written)")
    print(f"wrote {out} and {preview}")
    if image.partial:  # the checkpoint stays for --resume
        raise job.incomplete(
            job.stopped, f"the partial image (a 'samples' channel per pixel) is {out}; "
        )
    job.done()
    return 0


def embedded_configs() -> list[str]:
    """Names of the configs shipped inside the package."""
    from mcrender import studies

    return studies.embedded_configs()


def _run(args) -> int:
    from tqdm import tqdm

    from mcrender import config, studies
    from mcrender.io import results

    cfg = studies.load(args.config).with_overrides(args.samples, args.seed)
    study = studies.build(cfg)
    out_dir = args.out if args.out is not None else Path("runs") / cfg.name
    results.check_output_dir(out_dir, "output folder")  # before any work
    job = _Job(args, "run", out_dir, config.to_toml(cfg.raw), cfg.seed, partial=True)
    with (
        tqdm(
            total=study.total_samples(cfg),
            unit="sample",
            unit_scale=True,
            disable=job.quiet or None,
            desc=cfg.name,
            file=sys.stderr,
            leave=False,
        ) as bar,
        job,
    ):
        result = study.run(cfg, on_samples=bar.update)
    if not job.writer:
        return 0
    stop = job.stopped
    metadata = getattr(result, "metadata", None)
    if stop is not None and not (isinstance(metadata, dict) and
                                 metadata.get("partial")):  # fmt: skip
        raise job.incomplete(stop)  # a study without partial results
    with results.atomic_directory(out_dir, "run") as tmp:
        written = study.write(result, tmp)
    print(study.report(result))
    print(f"wrote {', '.join(written)} to {out_dir}/")
    if stop is not None:  # partial results: the checkpoint stays for --resume
        raise job.incomplete(stop, f"partial results are in {out_dir}/; ")
    job.done()
    return 0


def _test(args) -> int:
    from tqdm import tqdm

    from mcrender import runner, studies
    from mcrender.studies import calibration

    cfg = studies.load(args.config)
    calibration.require_experiment(cfg, "test")  # before any work: exit 2
    cfg = cfg.with_overrides(args.samples, args.seed)
    with tqdm(total=runner.total_samples(cfg), unit="sample", unit_scale=True,
              disable=args.quiet or None, desc=cfg.name, file=sys.stderr,
              leave=False) as bar:  # fmt: skip
        result = runner.run_experiment(cfg, on_samples=bar.update)
    failures = 0
    untestable_rows = 0
    tested = 0
    for row in result.rows:
        if row.reference is None:
            continue
        tested += 1
        untestable = row.verdict.startswith("NOT TESTABLE")
        if row.policy.truncation_depth is not None:
            ok = not row.verdict.startswith("BIAS NOT AS PREDICTED")
        else:
            ok = not row.reject and not untestable
        failures += not ok and not untestable
        untestable_rows += untestable
        mark = "UNTESTABLE" if untestable else ("PASS" if ok else "FAIL")
        print(
            f"{mark}  {row.label:<60} {row.mean:.6g} ± {row.stderr:.2g}  "
            f"exact {row.reference + (row.expected_bias or 0):.6g}  "
            f"p = {row.p_value:.3g}  n = {row.n}  detectable |bias| >= "
            f"{row.detectable_bias:.2g}  {row.verdict}"
        )
    alpha = result.metadata["alpha"]
    passed = tested - failures - untestable_rows
    print(
        f"\n{passed} passed, {failures} failed, {untestable_rows} not testable "
        "(heavy tail or infinite variance: never counted as passed)"
    )
    print(
        f"family-wise false-positive rate of this run: alpha = {alpha:g} (Sidak "
        f"split, {result.metadata['alpha_per_row']:.3g} per test); detectable "
        "|bias|: the bias each test finds with probability 0.8 at its level "
        "(normal approximation, (z_{1-a/2} + z_0.8) x stderr)"
    )
    if tested == 0:
        print("no configuration has a closed form to test against", file=sys.stderr)
        return EXIT_BAD_INPUT
    return 1 if failures or untestable_rows else 0


def _calibrate(args) -> int:
    from tqdm import tqdm

    from mcrender import config, studies
    from mcrender.io import results
    from mcrender.studies import calibration

    cfg = studies.load(args.config)
    calibration.require_experiment(cfg, "calibrate")  # before any work: exit 2
    samples = cfg.samples if args.samples is None else args.samples
    try:
        warnings = calibration.check_arguments(args.replications, samples, args.alpha)
    except ValueError as err:
        raise _BadInput(str(err)) from None
    out_dir = args.out if args.out is not None else Path("runs/calibrate") / cfg.name
    results.check_output_dir(out_dir, "output folder")  # before any work
    for warning in warnings:
        print(f"mcrender: warning: {warning}", file=sys.stderr)
    study = calibration.Calibration(
        calibration.CalibrationSettings(args.replications, args.alpha),
        samples=samples, seed=args.seed,
    )  # fmt: skip
    total = study.total_samples(cfg)
    if total == 0:
        raise _BadInput(f"{cfg.source}: no analytic scene to calibrate on")
    job = _Job(args, "calibrate", out_dir, config.to_toml(cfg.raw), args.seed)
    with tqdm(total=total, unit="sample", unit_scale=True,
              disable=job.quiet or None, desc=f"calibrate {cfg.name}",
              file=sys.stderr, leave=False) as bar, job:  # fmt: skip
        res = study.run(cfg, on_samples=bar.update)
    if not job.writer:
        return 0
    with results.atomic_directory(out_dir, "calibrate") as tmp:
        written = study.write(res, tmp)
    print(study.report(res))
    print(f"wrote {', '.join(written)} to {out_dir}/")
    if job.stopped is not None:  # the complete rows: the checkpoint stays
        raise job.incomplete(job.stopped, f"the complete rows are in {out_dir}/; ")
    job.done()
    return 0


def _compare(args) -> int:
    import numpy as np

    from mcrender.io import exr, plots, results
    from mcrender.stats import image_tests

    if not 0.0 < args.alpha < 1.0:
        raise _BadInput(f"--alpha must lie in (0, 1), got {args.alpha:g}")
    results.check_output_dir(args.out, "--out")  # before any work
    a = exr.read_exr(args.image)
    b = exr.read_exr(args.reference)
    if a.stderr is None:
        raise _BadInput(
            f"{args.image}: no stderr.R/G/B channels (render it with mcrender with 2 "
            "samples per pixel or more, or give it as the reference)"
        )
    if a.rgb.shape != b.rgb.shape:
        raise _BadInput(
            f"{args.image} is {a.rgb.shape[1]}x{a.rgb.shape[0]} pixels, "
            f"{args.reference} {b.rgb.shape[1]}x{b.rgb.shape[0]}: nothing to compare"
        )
    for path, image in ((args.image, a), (args.reference, b)):
        try:
            image_tests.check_image(image.rgb, image.stderr, str(path))
            se_y = image.channels.get("luminance.stderr")
            if se_y is not None:
                image_tests.check_image(se_y, se_y, f"{path}: luminance.stderr")
        except ValueError as err:
            raise _BadInput(str(err)) from None
    try:
        test = image_tests.compare_images(
            a.rgb, a.stderr, b.rgb, b.stderr, block=args.block, alpha=args.alpha,
            correction=args.correction, stderr_y_a=a.channels.get("luminance.stderr"),
            stderr_y_b=b.channels.get("luminance.stderr"),
        )  # fmt: skip
    except ValueError as err:
        raise _BadInput(str(err)) from None
    with results.atomic_directory(args.out, "compare") as tmp:
        plots.heat_map(
            -np.log10(np.maximum(test.p_values, 1e-300)),
            tmp / "p_value_map.png",
            "-log10 p per block (bright: disagree)",
        )
        plots.p_value_histogram(
            test.tested, tmp / "p_value_histogram.png", test.summary()
        )
        results.write_json(tmp / "results.json", {
            "image": str(args.image), "reference": str(args.reference),
            "block": test.block, "alpha": test.alpha, "correction": test.correction,
            "verdict": test.verdict, "reject": test.reject,
            "rejected_blocks": int(test.rejected.sum()),
            "blocks": int(test.p_values.size), "exact_blocks": int(test.exact.sum()),
            "ks_statistic": test.ks_statistic, "ks_p_value": test.ks_p_value,
            "ks_reject": test.ks_reject,
        })  # fmt: skip
    print(test.summary())
    print(f"wrote p_value_map.png, p_value_histogram.png, results.json to {args.out}/")
    return 0 if test.verdict == "agree" else 1


#: Commands that compile JAX programs (the persistent compilation cache serves them).
_COMPUTING = ("run", "render", "test", "calibrate")


def compilation_cache() -> Path | None:
    """Turn on JAX's persistent compilation cache for this process; return its folder.

    A command compiles its walks and harness loops anew in every process: 15 s of a
    20 s render of the Cornell box.  With the cache, a later run of the same programs
    loads them instead (compile 17.3 s -> 3.1 s, measured, benchmarks/README.md).
    The folder is ``$MCRENDER_CACHE_DIR``, else ``$XDG_CACHE_HOME/mcrender/jax`` or
    ``~/.cache/mcrender/jax``; ``MCRENDER_CACHE_DIR=""`` turns it off, and a
    ``JAX_COMPILATION_CACHE_DIR`` already set is the user's choice (left alone).
    The cache is keyed by the program, its compile options and the JAX version, so a
    hit is the same executable: results do not change.  A folder that cannot be
    made leaves the cache off (no error: it is only speed).  Every program is
    stored, whatever its compile time, so what a run stores does not depend on load.
    Its ``programs/`` folder holds the traced chunk programs
    (:mod:`mcrender.stats.programs`), so that a hit skips tracing and lowering too.
    """
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    folder = os.environ.get("MCRENDER_CACHE_DIR")
    if folder == "":
        return None
    if folder is None:
        base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
        folder = Path(base) / "mcrender" / "jax"
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", str(folder))
    # Every program, however quick to compile: a threshold on the compile time makes
    # what is stored depend on the machine's load (a program compiled in 0.4 s by one
    # run and in 0.6 s by the next would be compiled again by both).
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    # and the traced chunk programs, so that a hit need not trace and lower them
    from mcrender.stats import programs

    programs.enable(folder / "programs")
    return folder


def _on_sigterm(signum, frame):
    raise _Terminated()


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit status (2: bad input, nothing done)."""
    if argv is not None:  # a caller in this process (the tests, a script)
        return _main(argv)
    # the program itself: a warning is one line, as an error is
    import gc
    import warnings

    warnings.showwarning = _show_warning
    # Python's collector runs every 700 net allocations, and every 100th time over
    # all objects: a start imports JAX and makes ~10^6 objects that live to the end,
    # so it ran 250-400 times (two or three full passes), 0.1 s of a warm render
    # and 0.22 s of the quickstart.  At 20000 it runs 8-13 times, nothing full
    # (benchmarks/README.md); garbage cycles are still collected.
    gc.set_threshold(20_000, 20, 20)
    status = _main(None)
    # about to exit: Python's last garbage collection walks every object JAX made
    # (0.1-0.2 s of a 2.5 s warm render, benchmarks/README.md); frozen, they are
    # skipped, and the exit gives the memory back anyway
    gc.freeze()
    _exit_now(status)
    return status


def _exit_now(status: int) -> None:
    """End the process with ``status`` at once where nothing is left to do: the
    interpreter's teardown is then JAX's clean-up of its backends and caches and the
    freeing of every module, 0.07-0.1 s of a 2 s warm render (benchmarks/README.md),
    for memory the exit gives back anyway.  Every output is written and closed by
    then (each file whole, by a rename); the standard streams are flushed here.
    Returns, for Python's own exit, in a process of a multi-process job (JAX's
    shutdown barrier), while a thread of ours still runs, or if a stream cannot be
    flushed (Python reports it)."""
    if _JOINED:
        return
    import threading

    main = threading.main_thread()
    running = [t for t in threading.enumerate() if t is not main and not t.daemon]
    if any(t.is_alive() for t in running):
        return
    try:
        if "logging" in sys.modules:
            sys.modules["logging"].shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):
        return
    os._exit(status)


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """``mcrender: warning: MESSAGE`` on one line, not Python's file, line and source
    line (a scene's dropped degenerate triangles, ...)."""
    text = _printable(str(message)).replace("\n", " ")
    try:
        print(f"mcrender: warning: {text}", file=sys.stderr if file is None else file)
    except OSError:  # as Python's own: a warning never fails the command
        pass


def _main(argv: list[str] | None) -> int:
    from mcrender.config import ConfigError
    from mcrender.io.checkpoint import CheckpointError
    from mcrender.io.exr import ImageError
    from mcrender.io.results import OutputError
    from mcrender.plugins import PluginError
    from mcrender.scenes import SceneError
    from mcrender.stats.harness import CheckpointMismatch, RunTooLarge

    commands = {"run": _run, "render": _render, "test": _test, "compare": _compare,
                "calibrate": _calibrate, "plugins": _plugins}  # fmt: skip
    try:
        parser = _parser()  # loads the plugins' entry points (their flags)
    except PluginError as err:
        print(f"mcrender: error: {_printable(str(err))}", file=sys.stderr)
        return EXIT_BAD_INPUT
    args = parser.parse_args(argv)
    if args.command in _COMPUTING and getattr(args, "processes", 1) == 1:
        compilation_cache()
    previous = _install(signal.SIGTERM, _on_sigterm)
    try:
        if getattr(args, "processes", 1) > 1:
            return _launch(argv, args)
        _join(args)
        return commands[args.command](args)
    except (_BadInput, ConfigError, SceneError, ImageError, OutputError,
            PluginError, CheckpointError, CheckpointMismatch,
            RunTooLarge) as err:  # fmt: skip
        print(f"mcrender: error: {_printable(str(err))}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except _Incomplete as err:
        if _EXCHANGE is None or _EXCHANGE.index == 0:
            print(f"mcrender: {_printable(str(err))}", file=sys.stderr)
        return EXIT_INCOMPLETE
    except _Terminated:
        print("mcrender: terminated; nothing was written", file=sys.stderr)
        return EXIT_TERMINATED
    except KeyboardInterrupt:
        print("mcrender: interrupted; nothing was written", file=sys.stderr)
        return EXIT_INTERRUPTED
    except OSError as err:  # the file system refused what no check foresaw
        where = f"{err.filename}: " if err.filename else ""
        reason = _printable(where + (err.strerror or str(err)))
        print(f"mcrender: error: {reason}", file=sys.stderr)
        return EXIT_FAILED
    finally:
        _leave(sys.exc_info()[0] is None)
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _launch(argv, args) -> int:
    """``--processes N``: the same command as N workers on this machine."""
    from mcrender import distributed

    if args.coordinator or args.num_processes or args.process_id is not None:
        message = ("--processes starts its own workers: give it without "
                   "--coordinator, --num-processes and --process-id")  # fmt: skip
        print(f"mcrender: error: {message}", file=sys.stderr)
        return EXIT_BAD_INPUT
    argv = list(sys.argv[1:] if argv is None else argv)
    rest, skip = [], False
    for item in argv:
        if skip:
            skip = False
        elif item == "--processes":
            skip = True
        elif not item.startswith("--processes="):
            rest.append(item)
    return distributed.launch(rest, args.processes)


def _join(args) -> None:
    """Join a multi-process job when the flags ask for one (sets ``_EXCHANGE``)."""
    global _EXCHANGE
    wanted = (getattr(args, "coordinator", None), getattr(args, "num_processes", None),
              getattr(args, "process_id", None))  # fmt: skip
    if not getattr(args, "distributed", False) and all(w is None for w in wanted):
        return
    if not getattr(args, "distributed", False) and any(w is None for w in wanted):
        raise _BadInput(
            "a multi-host job needs --coordinator, --num-processes and --process-id "
            "together (or --distributed for JAX's auto-detection)"
        )
    if wanted[2] is not None and wanted[1] is not None and wanted[2] >= wanted[1]:
        raise _BadInput(f"--process-id must be < --num-processes, got {wanted[2]}")
    from mcrender import distributed

    global _JOINED
    _JOINED = True  # the exit is JAX's (its shutdown barrier), not _exit_now's
    _EXCHANGE = distributed.initialize(*wanted)


def _leave(ok: bool) -> None:
    """Leave a multi-process job together: the others wait until process 0 has
    written the outputs, so that JAX's shutdown barrier does not time out.  A
    process leaving on an error does not wait (its exit ends the job: the launcher,
    or JAX's heartbeats)."""
    global _EXCHANGE
    if _EXCHANGE is None:
        return
    exchange, _EXCHANGE = _EXCHANGE, None
    if not ok:
        return
    if exchange.index == 0:
        exchange.put("job/done", {})
    else:
        exchange.first(["job/done"])
    import jax

    jax.distributed.shutdown()


def _install(signum, handler):
    """Install a signal handler (main thread only); return the previous one."""
    try:
        return signal.signal(signum, handler)
    except ValueError:  # not the main thread (e.g. main() called from a thread)
        return None


if __name__ == "__main__":
    sys.exit(main())
