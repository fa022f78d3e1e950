"""Forward-backward at 10^6 steps: our compiled kernel against hmmlearn's scaling C code.

For K in ``--phases`` (3 and 10) and two layouts of 10^6 steps (one chain of 10^6,
and 50 chains of 20,000), it times, in one run and on the same data:

* ``ours (time-varying)``: ``inference.forward_backward(potentials, method="kernel")``
  with per-step log transitions ``(N, T-1, K, K)`` (the model's case), outputs
  allocated inside as in every call: gamma ``(N, T, K)``, per-step xi ``(N, T-1, K, K)``
  and the log marginal likelihoods;
* ``ours (stationary)``: the same call with hmmlearn's stationary transition matrix
  expanded (copied) to ``(N, T-1, K, K)``: the problem hmmlearn solves, in our layout;
* ``kernel``: ``inference.kernels.scaled_forward_backward`` alone on the time-varying
  problem, into outputs allocated once (no page faults for fresh outputs, no checks);
* ``hmmlearn``: hmmlearn's E-step of ``implementation="scaling"`` chain by chain, as
  ``BaseHMM._score_scaling`` and ``_accumulate_sufficient_statistics_scaling`` run it:
  ``np.exp`` of the log likelihoods, ``_hmmc.forward_scaling``, ``_hmmc.backward_scaling``,
  the posteriors (``_compute_posteriors_scaling``) and ``_hmmc.compute_scaling_xi_sum``.
  hmmlearn has no time-varying transitions and returns the sum of xi over steps, not
  xi per step; ``hmmlearn core`` leaves the ``np.exp`` out.

Each figure is the median of ``--repeats`` runs after a warm-up (which also loads the
compiled kernels), the contenders called in turn in every round so that they share the
load (in an order rotated from round to round); the JSON has the CPU (process) seconds too (``*_cpu_s``), which a loaded machine
inflates less than wall time. ``ratio`` is ours / hmmlearn (``tv/hmm cpu``: of CPU
seconds). The stationary results are checked against hmmlearn's (log-likelihood, gamma,
xi summed over steps). Two floors: the memory bandwidth is the median time of a numpy
copy of ``--copy-mb`` MB into memory already touched (reading and writing that much,
e.g. reading K = 10's transitions and writing its xi at 10^6 steps), and ``floor`` per
row is the time that bandwidth needs for what the kernel must at least read and write
(transitions and likelihoods in, xi and gamma out, each once); ``fresh out`` is the time
of allocating and filling tensors of xi's and gamma's shapes, the page faults that
returning per-step xi costs in every call. Prints a table and then the same as JSON,
with the load average beside every row. Pin it to one core:

    taskset -c 1 python benchmarks/forward_backward.py [--phases 3 10] [--steps 1000000] [--repeats 5]

hmmlearn is a benchmark-only dependency (not one of the package's); without it the
comparison is skipped, and the output says so.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")  # as benchmarks/em.py

import numpy as np
import torch

import inference
from inference.kernels import scaled_forward_backward

try:
    from hmmlearn import _hmmc
    import hmmlearn

    HMMLEARN = hmmlearn.__version__
except ImportError:  # a benchmark-only dependency
    _hmmc = None
    HMMLEARN = None


def interleaved_seconds(functions: dict, repeats: int) -> dict:
    """Median wall and CPU (process) seconds of each function of ``functions``, called in turn
    ``repeats`` times after one untimed call each, so that all of them see the same load."""
    for function in functions.values():
        function()
    wall = {name: [] for name in functions}
    cpu = {name: [] for name in functions}
    names = list(functions)
    for round_ in range(repeats):
        # Rotated from round to round: on this machine the first call to take fresh memory
        # after a pause pays far more page faults than the next, whoever it is.
        for name in names[round_ % len(names):] + names[: round_ % len(names)]:
            function = functions[name]
            start, start_cpu = time.perf_counter(), time.process_time()
            function()
            wall[name].append(time.perf_counter() - start)
            cpu[name].append(time.process_time() - start_cpu)
    return {name: (statistics.median(wall[name]), statistics.median(cpu[name])) for name in functions}


def median_seconds(function, repeats: int) -> float:
    """Median wall time of ``repeats`` calls of ``function`` after one untimed call."""
    return interleaved_seconds({"": function}, repeats)[""][0]


def problem(num_chains: int, num_steps: int, num_states: int, seed: int):
    """A stationary HMM (``log_initial (K,)``, ``log_matrix (K, K)``) and log likelihoods ``(N, T, K)``
    of Gaussian observations of paths sampled from it (sticky, so the posteriors are not flat)."""
    rng = np.random.default_rng(seed)
    matrix = rng.dirichlet(np.full(num_states, 0.5), num_states) * 0.2 + 0.8 * np.eye(num_states)
    initial = np.full(num_states, 1.0 / num_states)
    stay = np.diag(matrix)
    paths = np.empty((num_chains, num_steps), dtype=np.int64)
    for n in range(num_chains):  # runs of geometric lengths, each in a random state
        runs = rng.geometric(1 - stay.mean(), num_steps)
        states = rng.integers(0, num_states, len(runs))
        paths[n] = np.repeat(states, runs)[:num_steps]  # the runs are at least num_steps long
    means = np.linspace(-2.0, 2.0, num_states)
    observations = means[paths] + rng.normal(size=paths.shape)
    log_likelihood = -0.5 * (observations[..., None] - means) ** 2 - 0.5 * np.log(2 * np.pi)
    return np.log(initial), np.log(matrix), log_likelihood


def time_varying(log_matrix: np.ndarray, num_chains: int, num_steps: int, seed: int) -> torch.Tensor:
    """Per-step log transitions ``(N, T-1, K, K)``: the matrix's logits perturbed at every step, renormalised."""
    generator = torch.Generator().manual_seed(seed)
    k = log_matrix.shape[0]
    logits = torch.randn(num_chains, num_steps - 1, k, k, generator=generator, dtype=torch.float64)
    logits.mul_(0.5).add_(torch.from_numpy(log_matrix))
    logits.sub_(torch.logsumexp(logits, -1, keepdim=True))
    return logits


def ours(log_initial, log_transition, log_likelihood) -> inference.Posterior:
    num_chains, num_steps, _ = log_likelihood.shape
    potentials = inference.HMMPotentials(
        log_initial, log_transition, log_likelihood, torch.ones(num_chains, num_steps, dtype=torch.bool)
    )
    return inference.forward_backward(potentials, method="kernel")


def hmmlearn_e_step(initial, matrix, log_likelihood, exp=True):
    """hmmlearn's scaling E-step of every chain: (log-likelihood, posteriors (N,T,K), xi summed (K,K))."""
    log_prob, xi_sum = 0.0, np.zeros_like(matrix)
    posteriors = []
    for chain in log_likelihood:
        frameprob = np.exp(chain) if exp else chain
        log_prob_chain, forward, scaling = _hmmc.forward_scaling(initial, matrix, frameprob)
        backward = _hmmc.backward_scaling(initial, matrix, frameprob, scaling)
        posterior = forward * backward  # BaseHMM._compute_posteriors_scaling
        posterior /= posterior.sum(1, keepdims=True)
        posteriors.append(posterior)
        xi_sum += _hmmc.compute_scaling_xi_sum(forward, matrix, backward, frameprob)
        log_prob += log_prob_chain
    return log_prob, posteriors, xi_sum


def copy_seconds(megabytes: int, repeats: int) -> float:
    """Median time of a numpy copy of ``megabytes`` MB into an already-touched buffer."""
    source = np.ones(megabytes * 2**20 // 8)
    target = np.zeros_like(source)
    return median_seconds(lambda: np.copyto(target, source), repeats)


def compare(k: int, num_chains: int, num_steps: int, repeats: int, bandwidth: float) -> dict:
    log_initial, log_matrix, log_likelihood = problem(num_chains, num_steps, k, seed=k)
    entry = {"chains": num_chains, "steps_per_chain": num_steps, "load_average_before": os.getloadavg()}
    initial_t = torch.from_numpy(log_initial).expand(num_chains, k).contiguous()
    likelihood_t = torch.from_numpy(log_likelihood)
    transitions = time_varying(log_matrix, num_chains, num_steps, seed=k)
    stationary = torch.from_numpy(log_matrix).expand(num_chains, num_steps - 1, k, k).contiguous()
    outputs = [np.empty(log_likelihood.shape), np.empty(stationary.shape), np.empty(num_chains), np.empty((num_chains, num_steps))]
    arrays = (initial_t.numpy(), transitions.numpy(), log_likelihood, np.full(num_chains, num_steps))
    functions = {
        "ours_time_varying": lambda: ours(initial_t, transitions, likelihood_t),
        "ours_stationary": lambda: ours(initial_t, stationary, likelihood_t),
        # The kernel alone, time-varying, into outputs allocated once (no page faults, no checks).
        "ours_kernel_reused_outputs": lambda: scaled_forward_backward(*arrays, *outputs),
        # What returning per-step xi and gamma costs by itself: fresh memory, page faults and a write.
        "fresh_outputs": lambda: (torch.empty_like(stationary).fill_(0.0), torch.empty_like(likelihood_t).fill_(0.0)),
    }
    if _hmmc is not None:
        initial, matrix = np.exp(log_initial), np.exp(log_matrix)
        frameprob = np.exp(log_likelihood)
        functions["hmmlearn"] = lambda: hmmlearn_e_step(initial, matrix, log_likelihood)
        functions["hmmlearn_core"] = lambda: hmmlearn_e_step(initial, matrix, frameprob, exp=False)
    for name, (wall, cpu) in interleaved_seconds(functions, repeats).items():
        entry[f"{name}_s"], entry[f"{name}_cpu_s"] = wall, cpu
    # The kernel reads the transitions and likelihoods and writes as much (xi, gamma): a copy of that many bytes.
    entry["floor_s"] = 8 * (stationary.numel() + log_likelihood.size) / bandwidth
    if _hmmc is not None:
        for name in ("time_varying", "stationary", "kernel_reused_outputs"):
            entry[f"ratio_{name}"] = entry[f"ours_{name}_s"] / entry["hmmlearn_s"]
            entry[f"ratio_{name}_cpu"] = entry[f"ours_{name}_cpu_s"] / entry["hmmlearn_cpu_s"]
        # The same answers (round-off apart).
        posterior = ours(initial_t, stationary, likelihood_t)
        log_prob, posteriors, xi_sum = hmmlearn_e_step(initial, matrix, log_likelihood)
        entry["max_abs_difference"] = {
            "log_likelihood": abs(float(posterior.log_likelihood.sum()) - log_prob),
            "gamma": float(np.abs(posterior.gamma.numpy() - np.stack(posteriors)).max()),
            "xi_sum_relative": float(np.abs(posterior.xi.sum((0, 1)).numpy() - xi_sum).max() / num_chains / num_steps),
        }
        del posterior, posteriors
    del transitions, stationary, outputs, arrays
    entry["load_average_after"] = os.getloadavg()
    return entry


def print_table(rows: dict) -> None:
    width = max(len(name) for name in rows) + 2
    columns = {
        "ours tv": "ours_time_varying_s", "ours stat": "ours_stationary_s", "kernel": "ours_kernel_reused_outputs_s",
        "hmmlearn": "hmmlearn_s", "hmm core": "hmmlearn_core_s", "tv/hmm": "ratio_time_varying",
        "stat/hmm": "ratio_stationary", "kern/hmm": "ratio_kernel_reused_outputs", "tv/hmm cpu": "ratio_time_varying_cpu",
        "floor": "floor_s", "fresh out": "fresh_outputs_s",
    }
    print(f"{'seconds':<{width}}" + "".join(f"{c:>11}" for c in columns) + f"{'load':>8}")
    for name, entry in rows.items():
        values = [entry.get(key) for key in columns.values()]
        print(f"{name:<{width}}" + "".join("        n/a" if v is None else f"{v:>11.3f}" for v in values)
              + f"{entry['load_average_before'][0]:>8.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--phases", type=int, nargs="+", default=[3, 10], help="numbers of states K")
    parser.add_argument("--steps", type=int, default=1_000_000, help="steps in all, per layout")
    parser.add_argument("--chains", type=int, nargs="+", default=[1, 50], help="layouts: the steps split into this many chains")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per figure (the median is reported)")
    parser.add_argument("--copy-mb", type=int, default=800, help="size of the numpy copy that measures the memory bandwidth")
    arguments = parser.parse_args()
    if _hmmc is None:
        print("hmmlearn is not installed: the comparison with its scaling C code is skipped "
              "(pip install hmmlearn; it is a benchmark-only dependency)")
    report = {"hmmlearn": HMMLEARN, "torch_threads": torch.get_num_threads(),
              "THP_MEM_ALLOC_ENABLE": os.environ["THP_MEM_ALLOC_ENABLE"], "load_average_start": os.getloadavg()}
    copy = copy_seconds(arguments.copy_mb, arguments.repeats)
    bandwidth = arguments.copy_mb * 2**20 / copy  # bytes copied (each read once and written once) per second
    report["memory_copy"] = {"megabytes": arguments.copy_mb, "seconds": copy, "copy_GB_per_s": bandwidth / 1e9}
    rows = {}
    for k in arguments.phases:
        for num_chains in arguments.chains:
            rows[f"K={k} {num_chains}x{arguments.steps // num_chains}"] = compare(
                k, num_chains, arguments.steps // num_chains, arguments.repeats, bandwidth
            )
    report["rows"] = rows
    report["load_average_end"] = os.getloadavg()
    print(f"numpy copy of {arguments.copy_mb} MB: {copy:.3f} s ({bandwidth / 1e9:.1f} GB/s copied); "
          f"hmmlearn {HMMLEARN or 'missing'}; load average {report['load_average_start']}")
    print_table(rows)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
