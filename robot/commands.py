"""The robot side of the ``phasemodels`` command line: ``reproduce`` and ``demo``.

``phasemodels.cli`` imports this module lazily, per subcommand, and wires
:func:`add_reproduce_arguments`/:func:`run_reproduce` and
:func:`add_demo_arguments`/:func:`run_demo` in. ``fit`` calls
:func:`attach_primitives` so that a model file carries its impedance primitives
(``extras["primitives"]``), which ``reproduce`` needs, and the demonstrations'
workspace box and end point (``extras["workspace"]``, ``extras["goal"]``).

Exit status of ``reproduce`` (:data:`EXIT_STATUS`), one per way a run ends:

- 0: the goal was reached (simulator), or the task's last phase ended (FRI);
- 1: a safety stop: a safety limit broke or a measurement was implausible;
- 2: bad input, with one line on stderr;
- 3: the FRI link fell silent for ``--timeout`` s;
- 4: the time limit ``--max-time`` (or the simulator's own clock) ran out first;
- 130, 143: stopped by SIGINT (Ctrl-C) or SIGTERM, with one line on stderr.

Whatever the ending, the last command is a hold and the run log is written.
"""

from __future__ import annotations

import argparse
import signal
import socket
import sys
import threading
import time
import warnings
from contextlib import contextmanager
from typing import Any, Sequence

import numpy as np

from phasemodels.exceptions import CommandError

from .safety import DEFAULT_WORKSPACE_MARGIN, SafetyLimits
from .sim.model_options import task_options

__all__ = [
    "DEMO_MODEL_OPTIONS",
    "EXIT_STATUS",
    "add_demo_arguments",
    "add_reproduce_arguments",
    "attach_primitives",
    "load_primitives",
    "run_demo",
    "run_reproduce",
]

TASKS = ("valley", "corner", "hose")
# Model options for the demo's valley (phasemodels.InputDrivenARHMM): the wrench term
# and the x-mirror make the left and right plate one phase, 'ordered' keeps the
# phases in task order (the contact preset, robot.sim.model_options.task_options).
DEMO_MODEL_OPTIONS: dict[str, Any] = task_options("valley")
DEMO_LEARNING_DEMOS, DEMO_EVALUATION_DEMOS, DEMO_RUNS_PER_SIDE = 2, 4, 3
DEMO_MAX_PHASES, DEMO_RESTARTS, DEMO_MAX_ITER, DEMO_PERTURBATION = 5, 2, 100, 0.02


def attach_primitives(model, demos: Sequence, **learn_options) -> dict[str, Any]:
    """The model-file extras for reproducing with ``model``, learned from ``demos``.

    ``"primitives"``: the impedance primitives (:func:`load_primitives` reads them back);
    ``"workspace"``: ``{"low": [x, y, z], "high": [x, y, z]}``, the demonstrations'
    position bounding box in m (``reproduce`` adds ``--workspace-margin`` on every side);
    ``"goal"``: ``[x, y, z]``, the mean of the demonstrations' final positions (where the
    last phase ends, :meth:`robot.Sequencer.finished`). Pass the result as ``extras=`` to
    :func:`phasemodels.modelfile.save_model`.
    """
    from robot.learning import learn_primitives
    from robot.primitives import primitives_to_dict

    primitives = learn_primitives(model, demos, **learn_options)
    positions = np.concatenate([np.asarray(demo.state)[:, :3] for demo in demos])
    goal = np.mean([np.asarray(demo.state)[-1, :3] for demo in demos], axis=0)
    return {
        "primitives": primitives_to_dict(primitives),
        "workspace": {"low": positions.min(axis=0).tolist(), "high": positions.max(axis=0).tolist()},
        "goal": goal.tolist(),
    }


def load_primitives(path, header) -> list:
    """The primitives of a model file's header (:class:`phasemodels.modelfile.ModelHeader`)."""
    from robot.primitives import primitives_from_dict

    if "primitives" not in header.extras:
        raise CommandError(
            f"{path}: the model file holds no impedance primitives; refit it with 'phasemodels fit', which stores them"
        )
    try:
        primitives = primitives_from_dict(header.extras["primitives"])
    except ValueError as error:
        raise CommandError(f"{path}: bad impedance primitives ({error})") from None
    if len(primitives) != header.n_phases:
        raise CommandError(f"{path}: {len(primitives)} impedance primitives for {header.n_phases} phases")
    return primitives


# -- reproduce ----------------------------------------------------------------------------

# Exit status per way a run ends (robot.backend.Ending), and for the two signals.
EXIT_STATUS: dict[str, int] = {
    "goal": 0, "last phase": 0, "safety": 1, "silence": 3, "time": 4, "ended": 4, "SIGINT": 130, "SIGTERM": 143,
}
SIMULATOR_MAX_TIME = 15.0
EXIT_STATUS_EPILOG = """exit status:
  0    the goal was reached (simulator) or the task's last phase ended (FRI)
  1    safety stop: a safety limit broke, or a measurement was implausible
  2    bad input (one line on stderr)
  3    FRI link silent for --timeout s
  4    the time limit (--max-time, or the simulator's own clock) ran out
  130  stopped by SIGINT (Ctrl-C), one line on stderr
  143  stopped by SIGTERM, one line on stderr
Every run ends with a hold command (zero added wrench) and writes --out."""


def _start(text: str) -> np.ndarray:
    try:
        values = np.array([float(part) for part in text.split(",")])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in metres, got {text!r}") from None
    if values.shape != (3,) or not np.all(np.isfinite(values)):
        raise argparse.ArgumentTypeError(f"expected three finite numbers X,Y,Z, got {text!r}")
    return values


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a UDP port 0..65535, got {text!r}")
    return value


def _address(text: str) -> str:
    """An IPv4 address, or a host name resolved to one (the client compares source addresses)."""
    try:
        return socket.gethostbyname(text)
    except (OSError, UnicodeError):
        raise argparse.ArgumentTypeError(f"not an IPv4 address or a known host name: {text!r}") from None


def add_reproduce_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``phasemodels reproduce MODEL (--task TASK | --fri PORT) --out RUN.csv``; the exit statuses as epilog."""
    from phasemodels.cli import non_negative_number, positive_number

    parser.epilog = EXIT_STATUS_EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("model", metavar="MODEL", help="model file written by 'phasemodels fit' (with primitives)")
    parser.add_argument("--task", choices=TASKS, help="simulated task to reproduce")
    parser.add_argument("--fri", type=_port, metavar="PORT", help="serve a KUKA controller over FRI on UDP PORT")
    parser.add_argument("--fri-bind", type=_address, default="0.0.0.0", metavar="HOST",
                        help="--fri: interface to listen on (default 0.0.0.0, every interface)")
    parser.add_argument("--fri-peer", type=_address, metavar="HOST",
                        help="--fri: the controller's address; datagrams from elsewhere are ignored "
                             "(default: whoever sends the first valid measurement)")
    parser.add_argument("--timeout", type=positive_number, default=1.0,
                        help="--fri: end the run after this many seconds of silence (default 1)")
    parser.add_argument("--start", type=_start, metavar="X,Y,Z", help="start position in m (default: the task's)")
    parser.add_argument("--side", help="valley: left or right start (default left)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated sensor noise")
    parser.add_argument("--max-force", type=positive_number, default=40.0, help="force limit in N (default 40)")
    parser.add_argument("--max-time", type=positive_number, default=None,
                        help=f"time limit in s (default {SIMULATOR_MAX_TIME:g} in the simulator, none over FRI)")
    parser.add_argument("--workspace-margin", type=non_negative_number, default=None, metavar="M",
                        help="m added on every side of the demonstrations' box that measurements must stay in "
                             f"(default {DEFAULT_WORKSPACE_MARGIN:g})")
    parser.add_argument("--out", required=True, metavar="RUN.csv", help="run log to write (.csv or .parquet)")
    parser.add_argument("--force", action="store_true", help="replace an existing --out")


def _limits(args: argparse.Namespace, header):
    """The run's :class:`SafetyLimits`: ``--max-force``, ``--max-time`` and the model's workspace box."""
    max_time = args.max_time if args.max_time is not None or args.fri is not None else SIMULATOR_MAX_TIME
    workspace = header.extras.get("workspace")
    if workspace is None:
        warnings.warn(f"{args.model}: the model file has no workspace (an older file): running without a workspace "
                      "box; refit it with 'phasemodels fit' to get one")
        return SafetyLimits(max_force=args.max_force, max_time=max_time)
    margin = DEFAULT_WORKSPACE_MARGIN if args.workspace_margin is None else args.workspace_margin
    try:
        return SafetyLimits.box(workspace["low"], workspace["high"], margin, max_force=args.max_force, max_time=max_time)
    except (KeyError, TypeError, ValueError) as error:
        raise CommandError(f"{args.model}: bad workspace in the model file ({error})") from None


@contextmanager
def _stopped_by_signals(sequencer):
    """SIGINT and SIGTERM stop ``sequencer`` (its run ends cleanly) while inside; yields the signal's name, once caught.

    The previous handlers come back on exit. Outside the main thread, where Python
    cannot install handlers, nothing is installed.
    """
    caught: list[str] = []

    def handle(number, frame) -> None:
        if not caught:
            caught.append(signal.Signals(number).name)
        sequencer.stop(f"stopped by {caught[0]}")

    if threading.current_thread() is not threading.main_thread():
        yield caught
        return
    previous = {number: signal.signal(number, handle) for number in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield caught
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


def run_reproduce(args: argparse.Namespace) -> int:
    """Reproduce a task with a model file's phases and primitives; write the run log; return the exit status.

    Bad input raises :class:`CommandError`; the command line reports it with exit status 2.
    The other statuses are :data:`EXIT_STATUS`'s (the module docstring).
    """
    from phasemodels.cli import check_output
    from phasemodels.modelfile import load_model

    import robot.sim
    from robot.sequencer import Sequencer

    out = check_output(args.out, args.force, [args.model])
    if out.suffix.lower() not in (".csv", ".parquet"):
        raise CommandError(f"--out {out}: expected a .csv or .parquet file")
    if (args.fri is None) == (args.task is None):
        raise CommandError("give either --task valley|corner|hose or --fri PORT")
    model, header = load_model(args.model)
    primitives = load_primitives(args.model, header)
    limits = _limits(args, header)
    goal = header.extras.get("goal")
    if args.fri is not None:
        from robot.fri import FRIBackend

        # The model must have been trained in the frame FRI reports: msrCartPos (base frame) and
        # estExtTcpFT, which the robot program must express in the base frame too (docs/reproduce.md).
        backend = FRIBackend(port=args.fri, host=args.fri_bind, timeout=args.timeout, peer=args.fri_peer, limits=limits)
        where = f"FRI {args.fri_bind}:{args.fri}"
    else:
        rotational = robot.sim.make_scene(args.task).rotational
        if rotational != (tuple(model.state_names[3:]) == ("rx", "ry", "rz")):
            raise CommandError(
                f"{args.model}: a model of state {list(model.state_names)} cannot drive the {args.task} task"
            )
        backend_type = {"valley": robot.sim.Valley, "corner": robot.sim.Corner, "hose": robot.sim.Hose}[args.task]
        backend = backend_type(args.start, side=args.side, seed=args.seed, time_limit=limits.max_time + 1.0)
        where = args.task
    try:
        sequencer = Sequencer(model, primitives, backend, limits, goal=goal)
    except ValueError as error:
        backend.close()
        raise CommandError(f"{args.model}: {error}") from None
    if args.fri is not None:
        print(f"{where}: listening for the controller", flush=True)
    log = None
    with _stopped_by_signals(sequencer) as caught:
        try:
            log = sequencer.run()
        finally:
            try:
                backend.close()  # FRI: a final hold if the last command carried a wrench
            finally:
                if log is None:  # run() raised: keep what was logged so far
                    log = sequencer.log("error", None)
                log.save(out, overwrite=args.force)
        peer = getattr(backend, "peer", None)
        if peer is not None:
            where += f", controller {peer[0]}:{peer[1]}"
        if caught:
            print(f"phasemodels reproduce: {where}: {log.stop_reason} after {log.duration:.2f} s; held and wrote {out}",
                  file=sys.stderr)
            return EXIT_STATUS[caught[0]]
    print(f"{where}: {log.ending.value}: {log.stop_reason} after {log.duration:.2f} s; wrote {out}", flush=True)
    return EXIT_STATUS.get(log.ending.value, EXIT_STATUS["ended"])


# -- demo ---------------------------------------------------------------------------------


def add_demo_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``phasemodels demo [--out DIR] [--seed S] [--force]``."""
    parser.add_argument("--out", default="phasemodels-demo", metavar="DIR", help="directory to write (default phasemodels-demo)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--force", action="store_true", help="replace earlier demo output in DIR")


DEMO_FILES = ("model.safetensors", "summary.md", "phases.png", "paths.png", "forces.png", "selection.png")


def run_demo(args: argparse.Namespace) -> int:
    """The whole pipeline on the simulated valley: demonstrate, choose K, fit, learn, reproduce, report.

    Bad input raises :class:`CommandError`; the command line reports it with exit status 2.
    """
    import torch

    import inference
    from phasemodels.cli import check_output_directory, save_figure
    from phasemodels.modelfile import fit_summary, save_model
    from phasemodels.metrics import best_permutation_accuracy

    from robot.report import force_figure, path_figure, phase_figure, write_summary
    from robot.sequencer import Sequencer
    from robot.sim import ValleyScene, simulate_demonstration_sets
    from robot.sim.batch import SimulatedBatch, run_batch

    out = check_output_directory(args.out)
    existing = [out / name for name in DEMO_FILES if (out / name).exists()]
    if existing and not args.force:
        raise CommandError(f"{existing[0]}: exists already; pass --force to replace it")
    out.mkdir(parents=True, exist_ok=True)
    clock = time.perf_counter()
    torch.set_num_threads(1)  # tiny tensors: a second OpenMP thread costs more than it gives
    # One simulator batch for both sets; the sides alternate from the left (learning: left, right).
    requests = [(DEMO_LEARNING_DEMOS, args.seed), (DEMO_EVALUATION_DEMOS, args.seed + 1)]
    demos, evaluation = simulate_demonstration_sets("valley", requests)
    print(f"simulated {len(demos)} valley demonstrations for learning, {len(evaluation)} for evaluation")
    model, result, table, figure = _choose_and_fit(demos, args.seed)
    if figure is not None:
        save_figure(figure, out / "selection.png", overwrite=args.force)
    k = model.n_phases
    accuracies = {}
    for label, group in (("learning", demos), ("evaluation", evaluation)):
        paths = inference.viterbi(model, group).cpu().numpy()
        truth = np.concatenate([demo.phase[:-1] for demo in group])
        predicted = np.concatenate([path[: demo.num_samples - 1] for path, demo in zip(paths, group)])
        accuracies[label] = float(best_permutation_accuracy(truth, predicted, max(k, 3)))
    print(f"K = {k}; segmentation accuracy (best label permutation): " + ", ".join(f"{a} {v:.3f}" for a, v in accuracies.items()))
    extras = attach_primitives(model, demos)
    save_model(model, out / "model.safetensors", fit_summary(result, DEMO_RESTARTS), extras=extras, overwrite=args.force,
               sample_period=demos[0].sample_period)
    from robot.primitives import primitives_from_dict

    primitives = primitives_from_dict(extras["primitives"])
    scene = ValleyScene()
    rng = np.random.default_rng(args.seed)
    logs, sides = [], []
    for side in scene.sides:
        starts = scene.default_start(side) + rng.uniform(-DEMO_PERTURBATION, DEMO_PERTURBATION, (DEMO_RUNS_PER_SIDE, 3))
        sequencers = [Sequencer(model, primitives, None) for _ in starts]
        seeds = [args.seed * 1000 + len(logs) + i for i in range(len(starts))]
        logs += run_batch(sequencers, SimulatedBatch(scene, starts, seeds))
        sides += [side] * len(starts)
    successes = [log.stop_reason == "success" for log in logs]
    times = [log.duration for log in logs if log.stop_reason == "success"]
    print(f"reproduction: {sum(successes)}/{len(logs)} reached the end of the valley"
          + (f", median time {np.median(times):.2f} s" if times else ""))
    save_figure(phase_figure(logs[0]), out / "phases.png", overwrite=args.force)
    save_figure(path_figure(logs, scene, demos), out / "paths.png", overwrite=args.force)
    save_figure(force_figure(logs[0]), out / "forces.png", overwrite=args.force)
    write_summary(
        out / "summary.md",
        overwrite=args.force,
        table=table,
        num_phases=k,
        accuracies=accuracies,
        primitives=primitives,
        logs=logs,
        sides=sides,
        model_options=DEMO_MODEL_OPTIONS,
        seconds=time.perf_counter() - clock,
    )
    print(f"wrote {', '.join(DEMO_FILES)} to {out} in {time.perf_counter() - clock:.0f} s")
    return 0


def _choose_and_fit(demos, seed: int):
    """``(model, EM result, BIC table or None, selection figure or None)``: K by BIC when available."""
    import warnings

    import inference
    from phasemodels import InputDrivenARHMM

    try:
        from phasemodels.selection import plot_selection, select_phases
    except ImportError:
        select_phases = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", inference.ConvergenceWarning)
        if select_phases is not None:
            selection = select_phases(
                demos, DEMO_MAX_PHASES, "bic", restarts=DEMO_RESTARTS, seed=seed,
                fit_options={"max_iter": DEMO_MAX_ITER}, progress=False, **DEMO_MODEL_OPTIONS,
            )
            print(selection.table.to_string(index=False))
            return selection.best_model, selection.fits[selection.best], selection.table, plot_selection(selection).figure
        model = InputDrivenARHMM(3, **DEMO_MODEL_OPTIONS)
        result = inference.fit_em(model, demos, restarts=DEMO_RESTARTS, seed=seed, max_iter=DEMO_MAX_ITER)
        return model, result, None, None
