"""The robot side of the ``phasemodels`` command line: ``reproduce`` and ``demo``.

``phasemodels.cli`` imports this module lazily, per subcommand, and wires
:func:`add_reproduce_arguments`/:func:`run_reproduce` and
:func:`add_demo_arguments`/:func:`run_demo` in. ``fit`` calls
:func:`attach_primitives` so that a model file carries its impedance primitives
(``extras["primitives"]``), which ``reproduce`` needs.

Exit status: 0 when the run reached the task's goal, 1 when it ended without
(a safety limit, the time limit), 2 on bad input with one line on stderr.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .evaluation import identifiable_options

__all__ = [
    "DEMO_MODEL_OPTIONS",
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
# phases in task order (robot.evaluation.identifiable_options).
DEMO_MODEL_OPTIONS: dict[str, Any] = identifiable_options("valley")
DEMO_LEARNING_DEMOS, DEMO_EVALUATION_DEMOS, DEMO_RUNS_PER_SIDE = 2, 4, 3
DEMO_MAX_PHASES, DEMO_RESTARTS, DEMO_MAX_ITER, DEMO_PERTURBATION = 5, 2, 100, 0.02


class CommandError(ValueError):
    """Bad input to ``reproduce`` or ``demo`` (exit status 2)."""


def attach_primitives(model, demos: Sequence, **learn_options) -> dict[str, Any]:
    """The model-file extras holding the primitives learned for ``model`` from ``demos``.

    Pass the result as ``extras=`` to :func:`phasemodels.modelfile.save_model`;
    :func:`load_primitives` reads them back.
    """
    from robot.learning import learn_primitives
    from robot.primitives import primitives_to_dict

    primitives = learn_primitives(model, demos, **learn_options)
    return {"primitives": primitives_to_dict(primitives)}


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


def _start(text: str) -> np.ndarray:
    try:
        values = np.array([float(part) for part in text.split(",")])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in metres, got {text!r}") from None
    if values.shape != (3,) or not np.all(np.isfinite(values)):
        raise argparse.ArgumentTypeError(f"expected three finite numbers X,Y,Z, got {text!r}")
    return values


def add_reproduce_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``phasemodels reproduce MODEL --task TASK [--start X,Y,Z] [--seed S] --out RUN.csv``."""
    parser.add_argument("model", metavar="MODEL", help="model file written by 'phasemodels fit' (with primitives)")
    parser.add_argument("--task", choices=TASKS, help="simulated task to reproduce")
    parser.add_argument("--fri", type=int, metavar="PORT", help="serve a KUKA controller over FRI on PORT")
    parser.add_argument("--timeout", type=float, default=1.0, help="--fri: stop after this many seconds of silence (default 1)")
    parser.add_argument("--start", type=_start, metavar="X,Y,Z", help="start position in m (default: the task's)")
    parser.add_argument("--side", help="valley: left or right start (default left)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated sensor noise")
    parser.add_argument("--max-force", type=float, default=40.0, help="force limit in N (default 40)")
    parser.add_argument("--max-time", type=float, default=15.0, help="time limit in s (default 15)")
    parser.add_argument("--out", required=True, metavar="RUN.csv", help="run log to write (.csv or .parquet)")
    parser.add_argument("--force", action="store_true", help="replace an existing --out")


def run_reproduce(args: argparse.Namespace) -> int:
    """Reproduce a task with a model file's phases and primitives; write the run log.

    Bad input raises :class:`CommandError`; the command line reports it with exit status 2.
    """
    from phasemodels.modelfile import load_model

    import robot.sim
    from robot.safety import SafetyLimits
    from robot.sequencer import Sequencer

    out = Path(args.out)
    if out.suffix.lower() not in (".csv", ".parquet"):
        raise CommandError(f"--out {out}: expected a .csv or .parquet file")
    if out.exists() and not args.force:
        raise CommandError(f"--out {out}: exists already; pass --force to replace it")
    if not out.parent.is_dir():
        raise CommandError(f"--out {out}: directory {out.parent} does not exist")
    if (args.fri is None) == (args.task is None):
        raise CommandError("give either --task valley|corner|hose or --fri PORT")
    model, header = load_model(args.model)
    primitives = load_primitives(args.model, header)
    limits = SafetyLimits(max_force=args.max_force, max_time=args.max_time)
    if args.fri is not None:
        from robot.fri import FRIBackend

        # The model must have been trained in the frame FRI reports: msrCartPos (base frame) and
        # estExtTcpFT, which the robot program must express in the base frame too.
        backend = FRIBackend(port=args.fri, timeout=args.timeout)
    else:
        rotational = robot.sim.make_scene(args.task).rotational
        if rotational != (tuple(model.state_names[3:]) == ("rx", "ry", "rz")):
            raise CommandError(
                f"{args.model}: a model of state {list(model.state_names)} cannot drive the {args.task} task"
            )
        backend_type = {"valley": robot.sim.Valley, "corner": robot.sim.Corner, "hose": robot.sim.Hose}[args.task]
        backend = backend_type(args.start, side=args.side, seed=args.seed, time_limit=args.max_time + 1.0)
    try:
        log = Sequencer(model, primitives, backend, limits).run()
    finally:
        backend.close()
    log.save(out, overwrite=args.force)
    where = args.task or f"FRI port {args.fri}"
    if args.fri is not None:  # a real robot's success is judged by the person watching it
        print(f"{where}: stopped after {log.duration:.2f} s ({log.stop_reason}); wrote {out}")
        return 0
    outcome = "reached the goal" if log.success else "did not reach the goal"
    print(f"{where}: {outcome} after {log.duration:.2f} s ({log.stop_reason}); wrote {out}")
    return 0 if log.success else 1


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
    from phasemodels.modelfile import fit_summary, save_model
    from phasemodels.metrics import best_permutation_accuracy

    from robot.report import force_figure, path_figure, phase_figure, write_summary
    from robot.sequencer import Sequencer
    from robot.sim import ValleyScene, simulate_demonstrations
    from robot.simulated_batch import SimulatedBatch, run_batch

    out = Path(args.out)
    existing = [out / name for name in DEMO_FILES if (out / name).exists()]
    if existing and not args.force:
        raise CommandError(f"{existing[0]}: exists already; pass --force to replace it")
    out.mkdir(parents=True, exist_ok=True)
    clock = time.perf_counter()
    torch.set_num_threads(1)  # tiny tensors: a second OpenMP thread costs more than it gives
    demos = simulate_demonstrations("valley", DEMO_LEARNING_DEMOS, args.seed, sides=["left", "right"])
    evaluation = simulate_demonstrations("valley", DEMO_EVALUATION_DEMOS, args.seed + 1)
    print(f"simulated {len(demos)} valley demonstrations for learning, {len(evaluation)} for evaluation")
    model, result, table, figure = _choose_and_fit(demos, args.seed)
    if figure is not None:
        figure.savefig(out / "selection.png", dpi=120)
    k = model.n_phases
    accuracies = {}
    for label, group in (("learning", demos), ("evaluation", evaluation)):
        paths = inference.viterbi(model, group).cpu().numpy()
        truth = np.concatenate([demo.phase[:-1] for demo in group])
        predicted = np.concatenate([path[: demo.num_samples - 1] for path, demo in zip(paths, group)])
        accuracies[label] = float(best_permutation_accuracy(truth, predicted, max(k, 3)))
    print(f"K = {k}; segmentation accuracy (best label permutation): " + ", ".join(f"{a} {v:.3f}" for a, v in accuracies.items()))
    extras = attach_primitives(model, demos)
    save_model(model, out / "model.safetensors", fit_summary(result, DEMO_RESTARTS), extras=extras, overwrite=True)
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
    phase_figure(logs[0]).savefig(out / "phases.png", dpi=120)
    path_figure(logs, scene, demos).savefig(out / "paths.png", dpi=120)
    force_figure(logs[0]).savefig(out / "forces.png", dpi=120)
    write_summary(
        out / "summary.md",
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
