"""The ``phasemodels`` command line (DESIGN.md section 4).

Every subcommand is a :class:`Subcommand` in :data:`SUBCOMMANDS`: a function
adding its arguments and a function running it, so a subcommand can be replaced
by assigning a new entry before :func:`main` runs. Bad input ends with exit
status 2 and one line on stderr; success is 0.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Sequence

from phasemodels.exceptions import UsageError
from phasemodels.files import check_not_an_input, write_atomically

BAG_SUFFIXES = (".bag", ".mcap", ".db3")
DEFAULT_MAX_PHASES = 8


@dataclass(frozen=True)
class Subcommand:
    """One ``phasemodels`` subcommand.

    Attributes:
        help: one line for ``phasemodels --help``.
        add_arguments: adds the subcommand's arguments to its parser.
        run: runs it and returns the exit status.
        lazy: its arguments come from a ``robot`` or ``experiments`` module, which is
            imported only when this subcommand is the one asked for.
    """

    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]
    lazy: bool = False


# -- shared helpers -----------------------------------------------------------------------


def _add_bag_topics(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pose-topic", help="PoseStamped/TransformStamped topic, for ROS bags")
    parser.add_argument("--wrench-topic", help="WrenchStamped topic, for ROS bags")


def _add_recording_arguments(parser: argparse.ArgumentParser) -> None:
    """The conventions of the demonstration files (docs/files.md), and the ROS bag topics."""
    group = parser.add_argument_group("recordings", "how the demonstration files are written (docs/files.md)")
    group.add_argument("--quaternion", metavar="{xyzw,wxyz}",
                       help="what the columns qx, qy, qz, qw hold, in that order: xyzw their components as named, "
                            "scalar last (the default); wxyz a scalar-first quaternion written under those names "
                            "(qx holds the scalar)")
    group.add_argument("--wrench-sign", metavar="{environment,tool}", default="environment",
                       help="environment: the wrench is what the environment exerts on the tool (the default; "
                            "pressing down on a table reads fz > 0); tool: what the tool exerts on the environment, "
                            "negated (forces and torques) when read")
    group.add_argument("--columns", action="append", metavar="FILE_NAME=NAME,...",
                       help="rename file columns onto the contract's names (time, x, y, z, qx, qy, qz, qw, fx, fy, "
                            "fz, tx, ty, tz, phase), e.g. 'Force X=fx,Force Y=fy'; may be repeated")
    _add_bag_topics(parser)


def _file_conventions(args: argparse.Namespace):
    """The :class:`~phasemodels.conventions.FileConventions` of ``--quaternion``, ``--wrench-sign`` and ``--columns``.

    A bad value is a :class:`UsageError` naming the flag.
    """
    from phasemodels.conventions import QUATERNION_ORDERS, WRENCH_SIGNS, FileConventions, parse_column_map

    quaternion = args.quaternion or QUATERNION_ORDERS[0]
    for flag, value, accepted in (("--quaternion", quaternion, QUATERNION_ORDERS), ("--wrench-sign", args.wrench_sign, WRENCH_SIGNS)):
        if value not in accepted:
            raise UsageError(f"{flag} {value!r}: expected one of {', '.join(accepted)}")
    columns = {}
    if args.columns:
        text = ",".join(args.columns)
        try:
            columns = parse_column_map(text)
        except ValueError as error:
            raise UsageError(f"--columns {text!r}: {error}") from None
    return FileConventions(quaternion=quaternion, wrench_sign=args.wrench_sign, columns=columns)


def _sample_period(args: argparse.Namespace) -> float | None:
    """The period of ``--rate HZ`` (None when not given); a bad value is a :class:`UsageError`."""
    if args.rate is None:
        return None
    try:
        return 1.0 / positive_number(args.rate)
    except argparse.ArgumentTypeError as error:
        raise UsageError(f"--rate: {error} (samples per second)") from None


def _load_demos(
    paths: Sequence[str], args: argparse.Namespace, model_header: dict | None = None, sample_period: float | None = None
) -> tuple[list, list]:
    """Demonstrations as the model sees them, and the :class:`~phasemodels.resampling.Resampling` of each
    resampled one.

    Read from CSV/Parquet files, or from ROS bags when topics are given, in the conventions of
    ``--quaternion``, ``--wrench-sign`` and ``--columns``; with one rotation chart, relative to
    the orientation reference of the model whose header (:func:`phasemodels.modelheader.read_header`)
    is ``model_header``, else to the first file's first orientation; checked against that model's
    columns (``args.model`` its file); then put onto one regular
    ``sample_period`` (by default the first file's average step), each file resampled onto it a note on stderr.
    """
    from phasemodels.io import DemonstrationFileError, conform_wrench, load_demonstrations
    from phasemodels.resampling import recorded_period, regularise

    conventions = _file_conventions(args)
    reference = None
    if model_header is not None and model_header["orientation_reference"] is not None:
        import numpy as np

        reference = np.asarray(model_header["orientation_reference"], dtype=np.float64)
    if args.pose_topic or args.wrench_topic:
        if not (args.pose_topic and args.wrench_topic):
            raise UsageError("ROS bags need both --pose-topic and --wrench-topic")
        given = [flag for flag, value in (("--quaternion", args.quaternion), ("--columns", args.columns)) if value]
        if given:
            raise UsageError(f"{' and '.join(given)}: for CSV and Parquet files; a ROS bag's messages name their fields")
        from phasemodels.rosbag import load_rosbag

        demos = [load_rosbag(paths[0], args.pose_topic, args.wrench_topic, reference)]
        reference = demos[0].orientation_reference  # one chart for all bags, as for files
        demos += [load_rosbag(path, args.pose_topic, args.wrench_topic, reference) for path in paths[1:]]
        demos = conform_wrench(demos, conventions)
    else:
        for path in paths:
            if Path(path).suffix.lower() in BAG_SUFFIXES or Path(path).is_dir():
                raise DemonstrationFileError(path, "looks like a ROS bag; give --pose-topic and --wrench-topic")
        demos = load_demonstrations(list(paths), reference, conventions=conventions)
    if model_header is not None:  # before any note, so that a file the model cannot read is one line
        _check_model_columns(model_header, args.model, demos)
    resampled = []

    def note(resampling) -> None:
        resampled.append(resampling)
        print(f"phasemodels {args.command}: note: {resampling}", file=sys.stderr, flush=True)

    return regularise(demos, sample_period or recorded_period(demos[0].time), note), resampled


def _check_model_columns(model_header: dict, model_path: str, demos: Sequence) -> None:
    """Refuse a demonstration whose state and wrench columns are not those the model was fitted on."""
    from phasemodels.io import DemonstrationFileError

    expected = (*model_header["state_names"], *model_header["wrench_names"])
    for demo in demos:
        found = (*demo.state_names, *demo.wrench_names)
        if found != expected:
            raise DemonstrationFileError(
                demo.name,
                f"the model {model_path} was fitted on {', '.join(expected)}, the file gives {', '.join(found)}",
                column=[name for name in found if name not in expected] + [name for name in expected if name not in found],
            )


def _load_fittable_demos(paths: Sequence[str], args: argparse.Namespace) -> list:
    """:func:`_load_demos` at ``--rate``, refusing numbers a fit cannot standardise
    (:func:`phasemodels.io.check_magnitudes`)."""
    from phasemodels.io import check_magnitudes

    demos, _ = _load_demos(paths, args, sample_period=_sample_period(args))
    check_magnitudes(demos)
    return demos


def _check_phase_count(requested: int | None, option: str, bound) -> int:
    """A number of phases within what the data support (``bound``: a :class:`phasemodels.selection.PhaseBound`).

    ``None`` (an option left at its default) is :data:`DEFAULT_MAX_PHASES`, or the bound where that is lower.
    """
    if requested is None:
        return min(DEFAULT_MAX_PHASES, bound.phases)
    if requested > bound.phases:
        raise UsageError(f"{option} {requested}: {bound.reason}")
    return requested


@contextmanager
def _numerical_failures(demos: Sequence) -> Iterator[None]:
    """Turn a linear-algebra failure while fitting ``demos`` into one line naming their files (exit status 2).

    Magnitudes are checked when the files are loaded; what still fails (a singular
    covariance of a few odd samples, an objective that becomes NaN) is the data's.
    """
    import torch

    try:
        yield
    except (torch.linalg.LinAlgError, FloatingPointError) as error:
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        names = ", ".join(demo.name for demo in demos)
        raise UsageError(
            f"{names}: fitting failed numerically ({reason}); check these files for outliers and units "
            "(docs/files.md), or fit with a larger --ridge or fewer phases"
        ) from None


def _phases(text: str) -> int | str:
    """``--phases``: a positive integer or ``auto``."""
    if text == "auto":
        return text
    try:
        return _positive(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected a positive integer or 'auto', got {text!r}") from None


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def non_negative_number(text: str) -> float:
    """An argparse type: a finite number >= 0."""
    return _finite_number(text, "non-negative", lambda value: value >= 0.0)


def positive_number(text: str) -> float:
    """An argparse type: a finite number > 0."""
    return _finite_number(text, "positive", lambda value: value > 0.0)


def _finite_number(text: str, kind: str, accept) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a {kind} number, got {text!r}") from None
    if not (value < float("inf") and accept(value)):
        raise argparse.ArgumentTypeError(f"expected a {kind} number, got {text!r}")
    return value


def check_output(path: str | os.PathLike, force: bool, inputs: Sequence[str | os.PathLike] = ()) -> Path:
    """An output path that may be written, checked before the work starts.

    Refuses a file the same command reads (also with ``--force``), an existing file
    without ``--force``, a directory, and a missing or unwritable directory. This
    check is early, so that a long fit does not run only to fail at its end; the
    final word on an existing file is :func:`~phasemodels.files.write_atomically`'s
    exclusive creation when the output is written.
    """
    path = Path(path)
    check_not_an_input(path, inputs)
    if path.is_dir():
        raise UsageError(f"{path}: is a directory")
    if (path.exists() or path.is_symlink()) and not force:
        raise UsageError(f"{path}: exists already; pass --force to replace it")
    _check_writable_directory(path, path.parent)
    return path


def check_output_directory(directory: str | os.PathLike) -> Path:
    """A directory that outputs may be written into (created later if missing), checked before the work starts.

    Refuses an existing file and a directory that cannot be created or written.
    """
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise UsageError(f"{directory}: is not a directory; give a directory for the output files")
    existing = next(parent for parent in (directory, *directory.parents) if parent.exists())
    _check_writable_directory(directory, existing)
    return directory


def _check_writable_directory(path: Path, directory: Path) -> None:
    """Refuse writing ``path`` when ``directory`` (where it goes) is missing or not writable."""
    if not directory.is_dir():
        raise UsageError(f"{path}: directory {directory} does not exist")
    if not os.access(directory, os.W_OK | os.X_OK):
        raise UsageError(f"{path}: directory {directory} is not writable")


def _check_figure_format(path: Path) -> None:
    from matplotlib.figure import Figure

    formats = Figure().canvas.get_supported_filetypes()
    if path.suffix.lstrip(".").lower() not in formats:
        raise UsageError(f"{path}: unknown figure format {path.suffix!r}; use one of {', '.join(sorted(formats))}")


def save_figure(figure, path: str | os.PathLike, overwrite: bool = False) -> Path:
    """Write a matplotlib figure through :func:`~phasemodels.files.write_atomically` (format from the suffix)."""
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower()
    return write_atomically(path, lambda temporary: figure.savefig(temporary, format=fmt, dpi=120), overwrite=overwrite)


def segmentation_table(model, demo):
    """``time, phase, filtered_phase, p_0 .. p_{K-1}`` of one demonstration (a DataFrame).

    A demonstration of L samples has L - 1 steps; the last sample repeats the last
    step's values. ``phase`` is the Viterbi path, ``filtered_phase`` the argmax of
    the filtered (online) probabilities, ``p_k`` the smoothed posteriors.
    """
    import numpy as np
    import pandas as pd

    import inference

    gamma = inference.posterior(model, demo).gamma.detach().cpu().numpy()
    path = inference.viterbi(model, demo).cpu().numpy()
    online = inference.filtered(model, demo).filtered.detach().cpu().numpy().argmax(-1)

    def last(values):  # the last sample takes the last step's values
        return np.concatenate([values, values[-1:]], 0)

    table = {"time": demo.time, "phase": last(path), "filtered_phase": last(online)}
    table.update({f"p_{k}": column for k, column in enumerate(last(gamma).T)})
    return pd.DataFrame(table)


# -- fit ----------------------------------------------------------------------------------


def _fit_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("demos", nargs="+", metavar="DEMO", help="demonstration files (CSV, Parquet, or ROS bags)")
    parser.add_argument("--phases", type=_phases, default="auto", help="number of phases, or 'auto' (BIC); default auto")
    parser.add_argument("--max-phases", type=_positive, default=None,
                        help=f"largest K tried by --phases auto (default {DEFAULT_MAX_PHASES}, or fewer where the data support fewer)")
    parser.add_argument("--restarts", type=_positive, default=3, help="EM initialisations (default 3)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-iter", type=_positive, default=300, help="EM iterations per restart (default 300)")
    parser.add_argument("--method", choices=("em", "svi"), default="em")
    _add_jobs(parser)
    _model_option_arguments(parser)
    parser.add_argument("--no-primitives", action="store_true", help="do not learn impedance primitives into the model file")
    parser.add_argument("--out", required=True, metavar="MODEL", help="model file to write (.safetensors)")
    parser.add_argument("--force", action="store_true", help="replace an existing --out")
    _add_recording_arguments(parser)
    _add_rate(parser)


def _add_rate(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rate", metavar="HZ",
                        help="the rate to fit at, in samples per second (default: the first file's); a file at another "
                             "rate or with irregular time stamps is resampled onto it, with a note on stderr")


def _model_option_arguments(parser: argparse.ArgumentParser) -> None:
    """``--preset`` and one flag per field of :class:`~phasemodels.config.ModelConfig`, generated from it.

    A flag left out keeps the preset's value (``argparse.SUPPRESS``), so the namespace
    holds exactly the overrides the user gave.
    """
    from phasemodels.config import DEFAULT_PRESET, OPTIONS, PRESETS, preset_values

    group = parser.add_argument_group(
        "model", "the model's configuration: a preset, and flags that override single options of it"
    )
    group.add_argument("--preset", choices=tuple(PRESETS), default=DEFAULT_PRESET,
                       help="contact: the model that makes the phases of contact tasks identifiable (the default); "
                            "paper: the seed paper's model exactly, for comparisons")
    for name, option in OPTIONS.items():
        help_text = f"{option.help} ({preset_values(name)})"
        flag = _flag(name)
        if option.kind == "flag":
            group.add_argument(flag, action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS, help=help_text)
            continue
        choices = [*option.choices, *(["none"] if option.optional else [])]
        metavar = "{" + ",".join(choices) + "}" if option.kind == "choice" else option.metavar or name.upper()
        group.add_argument(flag, type=_option_type(option), default=argparse.SUPPRESS, metavar=metavar, help=help_text)


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _option_type(option) -> Callable[[str], object]:
    """An argparse type for one configuration option (``none`` for an optional one's None)."""

    def parse(text: str):
        if option.optional and text == "none":
            return None
        value: object = text
        if option.kind != "choice":
            try:
                value = int(text) if option.kind == "count" else float(text)
            except ValueError:
                raise argparse.ArgumentTypeError(f"expected {option.expected()}, got {text!r}") from None
        if not option.accepts(value):
            expected = option.expected().replace(" or None", ", or none") if option.optional else option.expected()
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value

    return parse


def model_config(args: argparse.Namespace):
    """The :class:`~phasemodels.config.ModelConfig` of ``--preset`` and the option flags given.

    A combination the configuration refuses is a :class:`UsageError` naming the flags.
    """
    from phasemodels.config import OPTIONS, resolve_config

    overrides = {name: getattr(args, name) for name in OPTIONS if hasattr(args, name)}
    try:
        return resolve_config(args.preset, **overrides)
    except ValueError as error:
        message = str(error)
        for name in OPTIONS:
            message = re.sub(rf"\b{name}\b", _flag(name), message)
        raise UsageError(f"--preset {args.preset}: {message}") from None


def run_fit(args: argparse.Namespace) -> int:
    """Fit a model (choosing K by BIC with ``--phases auto``) and save it."""
    import inference
    from phasemodels.model import InputDrivenARHMM
    from phasemodels.modelfile import fit_summary, save_model
    from phasemodels.selection import max_supported_phases, select_phases

    config = model_config(args)
    fit_svi = _svi_fitter() if args.method == "svi" else None
    if args.method == "svi":
        from phasemodels.pyro_model import unsupported_options

        if fit_svi is None:
            raise UsageError("--method svi: svi is not available yet")
        refused = unsupported_options(config)
        if refused:
            raise UsageError(f"--method svi: {refused}; use --method em, or --preset paper")
    out = check_output(args.out, args.force, args.demos)
    demos = _load_fittable_demos(args.demos, args)
    bound = max_supported_phases(demos, preset=config)
    fit_options = {"max_iter": args.max_iter}
    with _numerical_failures(demos):
        if args.phases == "auto":
            max_phases = _check_phase_count(args.max_phases, "--max-phases", bound)
            selection = select_phases(
                demos, max_phases, "bic", restarts=args.restarts, seed=args.seed, fit_options=fit_options,
                n_jobs=args.jobs, on_fit=_report_phase_fit, preset=config,
            )
            print(selection.table.to_string(index=False))
            print(f"chosen K = {selection.best} (by bic)")
            n_phases, model, result = selection.best, selection.best_model, selection.fits[selection.best]
        else:
            n_phases = _check_phase_count(args.phases, "--phases", bound)
            model = InputDrivenARHMM(n_phases, preset=config)
            result = inference.fit_em(model, demos, restarts=args.restarts, seed=args.seed, **fit_options)
        summary = fit_summary(result, args.restarts, "em", seed=args.seed)
        if fit_svi is not None:  # SVI starts from the EM fit, as inference.fit_svi asks
            svi = fit_svi(model, demos, seed=args.seed)
            summary.update(method="svi", initialised_by="em", log_likelihood=float(svi.log_likelihood),
                           log_likelihood_per_step=float(svi.log_likelihood) / summary["num_steps"], svi_steps=len(svi.elbo))
        summary["demonstrations"] = [demo.name for demo in demos]
        extras = None if args.no_primitives else _lazy("robot.commands", "attach_primitives")(model, demos)
    save_model(model, out, summary, extras=extras, overwrite=args.force, sample_period=demos[0].sample_period)
    print(f"fitted {n_phases} phases: log-likelihood {summary['log_likelihood']:.6g}; saved {out}")
    return 0


def _report_phase_fit(fit) -> None:
    """One line on standard error as each K of a selection finishes."""
    from inference.selection import describe_phase_fit

    print(describe_phase_fit(fit), file=sys.stderr, flush=True)


def _add_jobs(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--jobs", type=_jobs, default=1, metavar="N",
                        help="processes fitting each K's restarts in parallel (-1: one per CPU; default 1)")


def _jobs(text: str) -> int:
    """``--jobs``: a positive integer or -1."""
    if text.strip() == "-1":
        return -1
    try:
        return _positive(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected a positive integer or -1, got {text!r}") from None


def _svi_fitter() -> Callable | None:
    """``inference.fit_svi`` when it and the model's Pyro model exist, else ``None``."""
    import inference
    from phasemodels.model import InputDrivenARHMM

    fit_svi = getattr(inference, "fit_svi", None)
    if fit_svi is None:
        try:
            from inference.svi import fit_svi
        except ImportError:
            return None
    return fit_svi if hasattr(InputDrivenARHMM, "pyro_model") else None


# -- select -------------------------------------------------------------------------------


def _select_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("demos", nargs="+", metavar="DEMO")
    parser.add_argument("--max-phases", type=_positive, default=None,
                        help=f"largest K tried (default {DEFAULT_MAX_PHASES}, or fewer where the data support fewer)")
    parser.add_argument("--min-phases", type=_positive, default=1)
    parser.add_argument("--criterion", choices=("bic", "aic", "heldout"), default="bic")
    parser.add_argument("--count", choices=("model", "paper"), default="model", help="parameter count of BIC/AIC")
    parser.add_argument("--restarts", type=_positive, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-iter", type=_positive, default=300)
    parser.add_argument("--plot", metavar="FILE", help="write the criterion against K (png, pdf, svg, ...)")
    parser.add_argument("--force", action="store_true", help="replace an existing --plot")
    _add_jobs(parser)
    _model_option_arguments(parser)
    _add_recording_arguments(parser)
    _add_rate(parser)


def run_select(args: argparse.Namespace) -> int:
    """Print the model-order table and the chosen K; plot it if asked."""
    from phasemodels.selection import max_supported_phases, plot_selection, select_phases

    plot = None
    if args.plot:
        plot = check_output(args.plot, args.force, args.demos)
        _check_figure_format(plot)
    if args.max_phases is not None and args.min_phases > args.max_phases:
        raise UsageError(f"--min-phases {args.min_phases} is above --max-phases {args.max_phases}")
    config = model_config(args)
    demos = _load_fittable_demos(args.demos, args)
    bound = max_supported_phases(demos, preset=config)
    max_phases = _check_phase_count(args.max_phases, "--max-phases", bound)
    min_phases = _check_phase_count(args.min_phases, "--min-phases", bound)
    with _numerical_failures(demos):
        result = select_phases(
            demos,
            max(min_phases, max_phases),
            args.criterion,
            restarts=args.restarts,
            seed=args.seed,
            count=args.count,
            min_phases=min_phases,
            fit_options={"max_iter": args.max_iter},
            n_jobs=args.jobs,
            on_fit=_report_phase_fit,
            preset=config,
        )
    print(result.table.to_string(index=False))
    print(f"chosen K = {result.best} (by {args.criterion})")
    if plot is not None:
        save_figure(plot_selection(result).figure, plot, overwrite=args.force)
    return 0


# -- segment ------------------------------------------------------------------------------


def _segment_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", metavar="MODEL", help="model file written by 'phasemodels fit'")
    parser.add_argument("demo", metavar="DEMO", help="demonstration file")
    parser.add_argument("--out", metavar="LABELS.csv", help="CSV to write (default: standard output)")
    parser.add_argument("--keep-rate", action="store_true",
                        help="one row per sample of the file, at its own time stamps, each with the labels of the "
                             "last model-rate sample at or before it (default: the rows of the model's rate, onto "
                             "which a file at another rate or with irregular time stamps is resampled)")
    parser.add_argument("--plot", metavar="FIGURE",
                        help="also draw the recording with its phases shaded and the smoothed and filtered phase "
                             "probabilities beneath (png, pdf, svg, ...)")
    parser.add_argument("--force", action="store_true", help="replace an existing --out or --plot")
    _add_recording_arguments(parser)


def run_segment(args: argparse.Namespace) -> int:
    """Write the phase posteriors, Viterbi path and online phase of one demonstration (and plot them)."""
    from phasemodels.modelheader import read_header

    inputs = [args.model, args.demo]
    out = check_output(args.out, args.force, inputs) if args.out else None
    plot = check_output(args.plot, args.force, inputs) if args.plot else None
    if plot is not None:
        _check_figure_format(plot)
        if out is not None and plot.resolve() == out.resolve():
            raise UsageError(f"--plot {plot}: is also --out; give the figure another name")
    # The model file's header and the recording first, both without torch: either one refused is one
    # line within a second. Measured as the fit measured its files: the model's orientation chart,
    # at the model's rate.
    model_header = read_header(args.model)
    (demo,), resampled = _load_demos([args.demo], args, model_header, model_header["sample_period"])
    from phasemodels.modelfile import load_model

    model, _ = load_model(args.model)
    table = segmentation_table(model, demo)
    figure = None
    if plot is not None:
        from phasemodels.segment_plot import plot_segmentation

        figure = plot_segmentation(model, demo, table, title=f"{demo.name} segmented by {args.model}")
    if args.keep_rate and resampled:
        table = _at_times(table, resampled[0].source_time)
    if out is None:
        table.to_csv(sys.stdout, index=False)
    else:
        write_atomically(out, lambda temporary: table.to_csv(temporary, index=False), overwrite=args.force)
    if figure is not None:
        save_figure(figure, plot, overwrite=args.force)
    return 0


def _at_times(table, times):
    """The rows of ``table`` (a segmentation, its ``time`` increasing from ``times[0]``) in force at
    ``times``: at each, the last row at or before it, with the ``time`` column ``times``."""
    import numpy as np

    rows = np.searchsorted(table["time"].to_numpy(), times, side="right") - 1
    held = table.iloc[rows].reset_index(drop=True)
    held["time"] = times
    return held


# -- simulate -----------------------------------------------------------------------------


def _simulate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("task", metavar="TASK", help="valley, corner or hose")
    parser.add_argument("--demos", type=_positive, default=5, help="number of demonstrations (default 5)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, metavar="DIR")
    parser.add_argument("--force", action="store_true", help="replace existing demonstration files in DIR")


def run_simulate(args: argparse.Namespace) -> int:
    """Simulate demonstrations of a task with the torch simulator and write them as CSV."""
    try:
        from robot.sim import write_demonstrations
    except ImportError:
        raise UsageError("simulate is not available yet") from None
    out = check_output_directory(args.out)
    if out.is_dir():  # each file as any output; the directory is created when missing
        for i in range(args.demos):
            check_output(out / f"{args.task}_{i:03d}.csv", args.force)
    for path in write_demonstrations(args.task, args.demos, args.seed, out, overwrite=args.force):
        print(path)
    return 0


# -- subcommands that act (robot) ------------------------------------------------------------


def _lazy(module: str, name: str) -> Callable:
    """A function of a ``robot`` or ``experiments`` module, imported only when that subcommand runs."""

    def call(*args):
        import importlib

        return getattr(importlib.import_module(module), name)(*args)

    return call


SUBCOMMANDS: dict[str, Subcommand] = {
    "fit": Subcommand("fit a model to demonstrations and save it", _fit_arguments, run_fit),
    "select": Subcommand("choose the number of phases (BIC, AIC, held-out)", _select_arguments, run_select),
    "segment": Subcommand("label every sample of a demonstration with its phase", _segment_arguments, run_segment),
    "simulate": Subcommand("simulate demonstrations of a task", _simulate_arguments, run_simulate),
    "reproduce": Subcommand(
        "reproduce a task with a model (simulator or FRI)",
        _lazy("robot.commands", "add_reproduce_arguments"), _lazy("robot.commands", "run_reproduce"), lazy=True,
    ),
    "ablate": Subcommand(
        "compare transition features over many seeds",
        _lazy("experiments.ablation", "add_ablate_arguments"), _lazy("experiments.ablation", "run_ablate"), lazy=True,
    ),
    "demo": Subcommand(
        "the whole pipeline on the simulated valley: demonstrate, choose K, fit, learn, reproduce, report",
        _lazy("robot.commands", "add_demo_arguments"), _lazy("robot.commands", "run_demo"), lazy=True,
    ),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser of the subcommands; lazy ones get their arguments only when ``command`` is
    theirs (all of them for ``None``, none for a name that is no subcommand's)."""
    parser = argparse.ArgumentParser(
        prog="phasemodels", description="Segment in-contact robot demonstrations into phases."
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, spec in SUBCOMMANDS.items():
        sub = commands.add_parser(name, help=spec.help, description=spec.help)
        if not spec.lazy or command in (None, name):
            spec.add_arguments(sub)
        sub.set_defaults(run=spec.run)
    return parser


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings as one line, without the source line that Python would print."""
    print(f"phasemodels: warning: {category.__name__}: {message}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 success, 2 bad input, 130 interrupted)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    asked = next((word for word in argv if not word.startswith("-")), None)
    # No subcommand named: the top-level help and errors need no lazy subcommand's arguments.
    args = build_parser(asked if asked in SUBCOMMANDS else "").parse_args(argv)
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning
        try:
            return args.run(args)
        except BrokenPipeError:  # the reader of standard output went away (e.g. `| head`)
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 0
        except (ValueError, OSError) as error:  # bad input: files, columns, rows, arguments
            message = " ".join(str(error).split())
            print(f"phasemodels {args.command}: error: {message}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:  # Ctrl-C outside a run that handles it itself (reproduce does)
            print(f"phasemodels {args.command}: interrupted", file=sys.stderr)
            return 130


if __name__ == "__main__":
    sys.exit(main())
