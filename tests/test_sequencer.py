"""The sequencer: phase decision rule, safety stops, run logs, batch = single runs, the CLI."""

import argparse
import warnings

import numpy as np
import pandas as pd
import pytest

import inference
import phasemodels as pm
import robot
from phasemodels.io import load_demonstration
from phasemodels.modelfile import save_model
from phasemodels import cli
from robot.backend import Ending
from robot.commands import EXIT_STATUS, add_reproduce_arguments, attach_primitives, run_reproduce
from robot.fast_filter import FastPhaseFilter
from robot.sequencer import PhaseDecider
from robot.sim import ValleyScene, simulate_demonstrations
from robot.sim.batch import SimulatedBatch, run_batch

OPTIONS = dict(wrench_observation=True, mirror="x", ordered=True)


@pytest.fixture(scope="module")
def valley_model():
    demos = simulate_demonstrations("valley", 2, 0)
    model = pm.InputDrivenARHMM(3, **OPTIONS, preset="paper")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", inference.ConvergenceWarning)
        inference.fit_em(model, demos, restarts=1, seed=0, max_iter=40)
    return demos, model, robot.learn_primitives(model, demos)


def test_import_exposes_the_api_and_the_simulator_lazily():
    assert callable(robot.learn_primitives) and robot.SafetyLimits().max_force > 0
    assert robot.sim.Valley is not None


# -- the decision rule ----------------------------------------------------------------


def one_hot(k, size=3, p=1.0):
    probabilities = np.full(size, (1 - p) / (size - 1))
    probabilities[k] = p
    return probabilities


def test_forward_needs_confirmation_and_moves_one_phase_at_a_time():
    decider = PhaseDecider([0, 1, 2], confirm_ticks=3, dwell_ticks=0)
    assert decider.phase == 0
    decisions = [decider.decide(one_hot(2)) for _ in range(7)]
    # Three ticks of a later argmax advance to the *next* phase, three more to the one after.
    assert decisions == [0, 0, 1, 1, 1, 2, 2]


def test_backward_needs_high_confidence_for_long():
    decider = PhaseDecider([2, 0, 1], confirm_ticks=1, backward_ticks=5, dwell_ticks=0)
    decider.decide(one_hot(0))
    assert decider.phase == 0
    assert all(decider.decide(one_hot(2, p=0.9)) == 0 for _ in range(50))  # 0.9 < 0.99: stays
    assert [decider.decide(one_hot(2, p=0.995)) for _ in range(5)] == [0, 0, 0, 0, 2]


def test_dwell_and_static_timeout():
    decider = PhaseDecider([0, 1, 2], confirm_ticks=1, dwell_ticks=4, timeout_ticks=[None, 10, None])
    assert [decider.decide(one_hot(1)) for _ in range(6)] == [0, 0, 0, 0, 1, 1]
    # Phase 1 times out after 10 ticks although the filter keeps saying 1.
    assert [decider.decide(one_hot(1)) for _ in range(10)] == [1] * 9 + [2]


def test_bad_phase_order_raises():
    with pytest.raises(ValueError, match="permutation"):
        PhaseDecider([0, 0, 1])


# -- the fast filter ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "options",
    [OPTIONS, {}, dict(OPTIONS, sticking=True), dict(sticking=True), dict(OPTIONS, sticking=True, dynamics_order=2),
     dict(dynamics_order=3), dict(OPTIONS, sticking=True, wrench_dof=4.0)],
    ids=["wrench+mirror+ordered", "paper", "wrench+mirror+ordered+sticking", "sticking",
         "wrench+mirror+ordered+sticking+order2", "order3", "wrench-t+mirror+ordered+sticking"],
)
def test_fast_filter_equals_the_torch_filter(valley_model, options):
    demos, model, _ = valley_model
    if options != OPTIONS:
        model = pm.InputDrivenARHMM(3, **options, preset="paper")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", inference.ConvergenceWarning)
            inference.fit_em(model, demos, restarts=1, seed=0, max_iter=10)
    reference, fast = inference.PhaseFilter(model), FastPhaseFilter(model)
    demo = demos[1]
    for t in range(demo.num_samples):
        expected = reference.update(demo.state[t], demo.wrench[t]).numpy()
        # The same float64 formulas; only the grouping of a few sums differs.
        np.testing.assert_allclose(fast.update(demo.state[t], demo.wrench[t]), expected, atol=1e-10, rtol=0)
        if t > 0:
            np.testing.assert_allclose(fast.filtered, reference.filtered.numpy(), atol=1e-10, rtol=0)
    assert abs(fast.log_likelihood - reference.log_likelihood) <= 1e-10 * abs(reference.log_likelihood)


def test_fast_filter_refuses_unknown_models():
    model = pm.InputDrivenARHMM(2, transition_features=lambda state, wrench, goal: wrench[..., :1], preset="paper")
    model.build(("x", "y", "z"), ("fx", "fy", "fz"))
    with pytest.raises(ValueError, match="features"):
        FastPhaseFilter(model)


# -- runs ---------------------------------------------------------------------------------


def test_batched_runs_equal_single_backend_runs(valley_model):
    _, model, primitives = valley_model
    scene = ValleyScene()
    starts = np.array([scene.default_start("left") + [0.01, -0.01, 0.0], scene.default_start("right")])
    limits = robot.SafetyLimits(max_time=1.5)
    batch = run_batch([robot.Sequencer(model, primitives, None, limits) for _ in starts], SimulatedBatch(scene, starts, [3, 4]))
    for start, seed, batched in zip(starts, [3, 4], batch):
        single = robot.Sequencer(model, primitives, robot.sim.Valley(start, seed=seed), limits).run()
        # The simulator is batch-invariant and every run draws its own noise: bit for bit.
        for name in ("time", "position", "wrench", "commanded", "phase", "probabilities", "true_phase"):
            np.testing.assert_array_equal(getattr(batched, name), getattr(single, name), err_msg=name)
        assert batched.stop_reason == single.stop_reason


@pytest.mark.parametrize(
    "limits, reason",
    [
        (robot.SafetyLimits(max_time=0.3), "time limit"),
        (robot.SafetyLimits(max_force=2.0), "force limit"),
        (robot.SafetyLimits.around(ValleyScene().default_start("left"), 0.01), "workspace limit"),
    ],
    ids=["time", "force", "workspace"],
)
def test_limits_stop_the_run_with_zero_wrench(valley_model, limits, reason):
    _, model, primitives = valley_model
    backend = robot.sim.Valley(side="left", seed=1)
    log = robot.Sequencer(model, primitives, backend, limits).run()
    assert log.stop_reason.startswith(reason)
    np.testing.assert_array_equal(log.commanded[-1], np.zeros(6))
    np.testing.assert_array_equal(backend._command.numpy()[0], np.zeros(6))  # what the robot holds now
    assert log.success is False


def test_speed_limit_measures_over_the_time_between_readings(valley_model):
    """A reading lost on the way (FRI drops datagrams) must not double the apparent speed."""
    _, model, primitives = valley_model
    start = ValleyScene().default_start("left")
    sequencer = robot.Sequencer(model, primitives, None, robot.SafetyLimits(max_speed=0.5))
    period, speed = 0.01, 0.3  # m/s: below the limit, but twice it is above
    for time in (0.0, period, 3 * period, 4 * period):  # the reading at 2 periods never came
        position = start + np.array([speed * time, 0.0, 0.0])
        reading = robot.RobotReading(time, position, np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(6))
        _, reason = sequencer.control(reading, period)
        assert reason is None, reason
    too_fast = robot.RobotReading(5 * period, position + [0.006, 0.0, 0.0], np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(6))
    assert sequencer.control(too_fast, period)[1].startswith("speed limit: 0.600")


def reading_at(time, position, wrench=np.zeros(6)):
    return robot.RobotReading(time, np.asarray(position, dtype=float), np.array([0.0, 0.0, 0.0, 1.0]), wrench)


@pytest.mark.parametrize(
    "position, wrench, reason",
    [([1e6, 0.05, 0.12], np.zeros(6), "workspace limit"), (None, np.array([1e6, 0, 0, 0, 0, 0]), "peak force limit"),
     (None, np.array([0, 0, np.nan, 0, 0, 0]), "implausible measurement: non-finite")],
    ids=["x=1e6", "1e6 N", "NaN"],
)
def test_an_implausible_reading_never_reaches_the_filter(valley_model, position, wrench, reason):
    _, model, primitives = valley_model
    start = ValleyScene().default_start("left")
    sequencer = robot.Sequencer(model, primitives, None, robot.SafetyLimits.box(start, start, 0.1))
    for tick in range(3):
        assert sequencer.control(reading_at(0.01 * tick, start), 0.01)[1] is None
    log_likelihood = sequencer.filter.log_likelihood
    command, stop = sequencer.control(reading_at(0.03, start if position is None else position, wrench), 0.01)
    assert stop.startswith(reason) and not command.any()
    assert sequencer.filter.log_likelihood == log_likelihood  # not fed to the filter
    log = sequencer.log(stop, None)
    assert log.ending is Ending.SAFETY and len(log.time) == 4  # logged, with the zero command
    np.testing.assert_array_equal(log.probabilities[-1], log.probabilities[-2])


class Broken:
    """A valley whose fifth reading has a wrench of the wrong shape, so that ``control`` raises."""

    def __init__(self) -> None:
        self.valley = robot.sim.Valley(side="left", seed=1)
        self.control_period = self.valley.control_period
        self.ticks = 0

    def tick(self) -> bool:
        self.ticks += 1
        return self.valley.tick()

    def read(self):
        reading = self.valley.read()
        return reading if self.ticks < 5 else reading_at(reading.time, reading.position, np.zeros(2))

    def send(self, wrench) -> None:
        self.valley.send(wrench)

    def close(self) -> None:
        self.valley.close()


def test_run_sends_a_zero_wrench_whatever_control_raises(valley_model):
    _, model, primitives = valley_model
    backend = Broken()
    sequencer = robot.Sequencer(model, primitives, backend)
    with pytest.raises(ValueError, match="broadcast"):
        sequencer.run()
    assert backend.ticks == 5 and np.abs(sequencer.log("error", None).commanded[-1]).sum() > 0  # it was pushing
    np.testing.assert_array_equal(backend.valley._command.numpy()[0], np.zeros(6))  # what the robot holds now


class WithoutSuccessTest(Broken):
    """A valley that does not tell the sequencer when it succeeded (as FRI cannot)."""

    def read(self):
        return self.valley.read()


def test_without_a_success_test_the_run_ends_with_the_last_phase(valley_model):
    demos, model, primitives = valley_model
    goal = attach_primitives(model, demos)["goal"]
    backend = WithoutSuccessTest()
    log = robot.Sequencer(model, primitives, backend, robot.SafetyLimits(max_time=8.0), goal=goal).run()
    assert log.ending is Ending.LAST_PHASE and log.stop_reason == "last phase ended: reached the demonstrations' end"
    assert backend.valley.success()  # the simulator's own test held on the way
    last = log.info["phase_order"][-1]
    assert log.phase[-1] == last
    # Stopped at the tick it came within the 2 mm tolerance of the goal along the last primitive's direction.
    progress = (log.position - goal) @ primitives[last].direction
    assert progress[-1] >= -0.002 and (progress[:-1] < -0.002).all()


class HeldAWhile(WithoutSuccessTest):
    """A link that holds (``commanding`` false) for 3 s, from 2 s on, while the last phase slides: longer
    than that phase's demonstrated duration (2.6 s), after which a tool at rest may have ended it."""

    @property
    def commanding(self) -> bool:
        return not 200 <= self.ticks < 500


def test_a_tool_at_rest_because_the_link_held_it_has_not_ended_its_phase(valley_model):
    demos, model, primitives = valley_model
    goal = attach_primitives(model, demos)["goal"]
    backend = HeldAWhile()
    log = robot.Sequencer(model, primitives, backend, robot.SafetyLimits(max_time=8.0), goal=goal).run()
    last = log.info["phase_order"][-1]
    held = slice(200 - 1, 500 - 1)  # the ticks the link held (rows count from the first tick)
    assert (log.phase[held] == last).all() and not log.commanded[held].any()
    # The tool came to rest while held (less than 0.5 mm in the held stretch's last 0.1 s) ...
    assert np.linalg.norm(log.position[held][-1] - log.position[held][-11]) < 5e-4
    # ... yet the run went on to the demonstrations' end once the link passed force on again.
    assert log.stop_reason == "last phase ended: reached the demonstrations' end" and backend.valley.success()


def test_a_stop_before_the_run_ends_it_at_once(valley_model):
    _, model, primitives = valley_model
    sequencer = robot.Sequencer(model, primitives, robot.sim.Valley(side="left"))
    sequencer.stop("stopped by test")
    log = sequencer.run()
    assert log.ending is Ending.STOPPED and log.stop_reason == "stopped by test" and len(log.time) == 0


def test_the_model_file_carries_the_workspace_and_an_older_one_runs_without_with_a_warning(
        valley_model, model_files, tmp_path, capsys):
    demos, model, _ = valley_model
    extras = attach_primitives(model, demos)
    positions = np.concatenate([demo.state[:, :3] for demo in demos])
    np.testing.assert_array_equal(extras["workspace"]["low"], positions.min(axis=0))
    np.testing.assert_array_equal(extras["workspace"]["high"], positions.max(axis=0))
    older = save_model(model, tmp_path / "older.safetensors", extras={"primitives": extras["primitives"]})
    args = reproduce_args(str(older), "--task", "valley", "--max-time", "0.1", "--out", str(tmp_path / "run.csv"))
    with pytest.warns(UserWarning, match="no workspace"):
        assert run_reproduce(args) == EXIT_STATUS["time"]
    # With the box, a start outside it (0.1 m beyond the demonstrations' x range) is a safety stop.
    outside = f"{positions[:, 0].max() + 0.11},0.1,0.1"
    args = reproduce_args(str(model_files[0]), "--task", "valley", "--start", outside, "--out", str(tmp_path / "box.csv"))
    assert run_reproduce(args) == EXIT_STATUS["safety"] == 1
    assert "workspace limit" in capsys.readouterr().out


def test_run_log_has_the_demonstration_columns_and_reads_back(valley_model, tmp_path):
    _, model, primitives = valley_model
    log = robot.Sequencer(model, primitives, robot.sim.Valley(side="right"), robot.SafetyLimits(max_time=0.5)).run()
    frame = log.to_dataframe()
    expected = ["time", "x", "y", "z", "fx", "fy", "fz", "phase"] + [f"commanded_{c}" for c in ("fx", "fy", "fz", "tx", "ty", "tz")]
    assert list(frame.columns[: len(expected)]) == expected
    path = log.save(tmp_path / "run.csv")
    np.testing.assert_array_equal(pd.read_csv(path)["commanded_fz"].to_numpy(), log.commanded[:, 2])
    demo = load_demonstration(path)  # a run log is a valid demonstration file
    np.testing.assert_array_equal(demo.state, log.position)
    with pytest.raises(FileExistsError):
        log.save(path)


def test_sequencer_checks_its_primitives(valley_model):
    _, model, primitives = valley_model
    with pytest.raises(ValueError, match="primitives"):
        robot.Sequencer(model, primitives[:2], None)


# -- the command line ---------------------------------------------------------------------


def reproduce_args(*argv):
    parser = argparse.ArgumentParser()
    add_reproduce_arguments(parser)
    return parser.parse_args(list(argv))


@pytest.fixture(scope="module")
def model_files(valley_model, tmp_path_factory):
    demos, model, _ = valley_model
    folder = tmp_path_factory.mktemp("models")
    with_primitives = save_model(model, folder / "model.safetensors", extras=attach_primitives(model, demos))
    without = save_model(model, folder / "bare.safetensors")
    return with_primitives, without


def test_reproduce_command_writes_a_run_log(model_files, tmp_path, capsys):
    out = tmp_path / "run.csv"
    args = reproduce_args(str(model_files[0]), "--task", "valley", "--side", "left", "--max-time", "0.4", "--out", str(out))
    assert run_reproduce(args) == EXIT_STATUS["time"] == 4  # the time limit ended it before the goal
    # Ticks at 0.01 .. 0.42 s: 0.41 s after the first tick is the first past the 0.4 s limit.
    assert len(pd.read_csv(out)) == 42 and "time limit" in capsys.readouterr().out


@pytest.mark.parametrize("problem", ["missing", "no primitives", "wrong task", "existing output"])
def test_reproduce_command_rejects_bad_input(model_files, tmp_path, capsys, problem):
    path = {"missing": tmp_path / "none.safetensors", "no primitives": model_files[1]}.get(problem, model_files[0])
    task = "hose" if problem == "wrong task" else "valley"
    out = tmp_path / "run.csv"
    if problem == "existing output":
        out.write_text("keep me")
    status = cli.main(["reproduce", str(path), "--task", task, "--out", str(out)])
    error = capsys.readouterr().err
    assert status == 2 and error.count("\n") == 1 and error.startswith("phasemodels reproduce: error:")
    assert out.read_text() == "keep me" if problem == "existing output" else not out.exists()


def test_reproduce_help_lists_every_exit_status(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["reproduce", "--help"])
    help_text = capsys.readouterr().out
    assert exit_info.value.code == 0 and "exit status:" in help_text
    for status in set(EXIT_STATUS.values()) | {2}:
        assert f"\n  {status} " in help_text, status


@pytest.mark.parametrize("argument", [["--fri", "70000"], ["--fri", "1", "--fri-peer", "300.1.2.3"],
                                      ["--fri", "1", "--timeout", "0"], ["--task", "valley", "--workspace-margin", "-1"]])
def test_reproduce_rejects_bad_fri_and_limit_arguments(model_files, tmp_path, capsys, argument):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["reproduce", str(model_files[0]), *argument, "--out", str(tmp_path / "run.csv")])
    assert exit_info.value.code == 2 and "Traceback" not in capsys.readouterr().err
