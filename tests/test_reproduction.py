"""Reproduction in the simulator from 2 demonstrations: >= 95 % of perturbed starts reach the goal.

Learned from one demonstration per side (valley) or two (corner), the fitted model's
filter and its primitives drive 20 runs per start side, each start perturbed by up to
2 cm per axis. A run counts when the scene's success test holds within the time
limit (15 s) and no safety limit stopped it (force: 40 N over 30 ms, 150 N peak).
"""

import warnings

import numpy as np
import pytest

import inference
import phasemodels as pm
import robot
from robot.sim import CornerScene, ValleyScene, simulate_demonstrations
from robot.sim.batch import SimulatedBatch, run_batch

RUNS_PER_SIDE = 20
PERTURBATION = 0.02  # m, uniform per axis
REQUIRED_RATE = 0.95

# Model options per task (phasemodels.InputDrivenARHMM). Valley: the plain paper model
# labels the left and right plate as different phases; the wrench term, the x-mirror
# and ordered phases make them one (Viterbi accuracy ~0.99 on these demonstrations).
# Corner: ordered phases alone give accuracy 1.0; the wrench term lowers it to ~0.5.
TASKS = {
    "valley": (ValleyScene(), 3, dict(wrench_observation=True, mirror="x", ordered=True)),
    "corner": (CornerScene(), 4, dict(ordered=True)),
}


def fitted(task):
    scene, num_phases, options = TASKS[task]
    demos = simulate_demonstrations(task, 2, 0)
    model = pm.InputDrivenARHMM(num_phases, **options, preset="paper")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", inference.ConvergenceWarning)
        inference.fit_em(model, demos, restarts=2, seed=0)
    return scene, model, robot.learn_primitives(model, demos)


def reproduce(scene, model, primitives, side, seed):
    rng = np.random.default_rng(seed)
    starts = scene.default_start(side) + rng.uniform(-PERTURBATION, PERTURBATION, (RUNS_PER_SIDE, 3))
    sequencers = [robot.Sequencer(model, primitives, None) for _ in starts]
    return run_batch(sequencers, SimulatedBatch(scene, starts, [seed * 100 + i for i in range(RUNS_PER_SIDE)]))


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(TASKS))
def test_reproduction_reaches_the_goal(task, capsys):
    scene, model, primitives = fitted(task)
    for index, side in enumerate(scene.sides):
        logs = reproduce(scene, model, primitives, None if side == "default" else side, seed=index + 1)
        reached = [log.stop_reason == "success" and log.success for log in logs]
        rate = float(np.mean(reached))
        times = [log.duration for log, ok in zip(logs, reached) if ok]
        with capsys.disabled():
            print(
                f"\n{task} {side}: {sum(reached)}/{len(logs)} reached the goal, "
                f"median time {np.median(times) if times else float('nan'):.2f} s; "
                f"others: {[log.stop_reason for log, ok in zip(logs, reached) if not ok]}"
            )
        assert not any(log.stop_reason.startswith(("force", "peak force")) for log in logs)
        assert rate >= REQUIRED_RATE, [log.stop_reason for log in logs]
