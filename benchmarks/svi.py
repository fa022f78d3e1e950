"""SVI (MAP guide) against EM on the same synthetic data and the same k-means start.

Prints JSON: seconds per SVI step, the SVI step at which the objective first comes
within ``--tolerance`` nats of EM's final objective (with ``priors="em"`` the MAP
guide's ELBO is exactly EM's objective, log-likelihood plus EM's log prior), and
EM's wall time and iterations; also seconds per step of the mean-field guide.

SVI runs before EM: EM's compiled smoother leaves OpenMP worker threads that slow
small tensor operations afterwards on a busy machine.

Run: ``python benchmarks/svi.py [--demos 5] [--samples 2000] [--steps 1500]``.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import inference  # noqa: E402
from inference.svi import fit_svi  # noqa: E402
from phasemodels import InputDrivenARHMM  # noqa: E402
from phasemodels.pyro_model import ARHMMPyroModel  # noqa: E402
from phasemodels.synthetic import reference_model, sample_demonstrations  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demos", type=int, default=5)
    parser.add_argument("--samples", type=int, default=2000)
    parser.add_argument("--phases", type=int, default=3)
    parser.add_argument("--noise", type=float, default=1e-3, help="state noise per step (m); 1e-3 makes phases overlap")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--lr", type=float, default=0.05)
    parser.add_argument("--normal-steps", type=int, default=100)
    parser.add_argument("--tolerance", type=float, default=1.0, help="nats")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    demos = sample_demonstrations(reference_model(args.phases, noise_std=args.noise), args.demos, args.samples, args.seed)
    model = InputDrivenARHMM(args.phases, preset="paper")
    data = model.prepare(demos)
    factory = functools.partial(ARHMMPyroModel, model)

    def start() -> None:
        model.initialize(data, torch.Generator().manual_seed(args.seed))

    start()
    started = time.perf_counter()
    svi = fit_svi(model, data, guide="map", steps=args.steps, lr=args.lr, priors="em", seed=args.seed, pyro_model=factory)
    svi_seconds = time.perf_counter() - started
    start()
    normal = fit_svi(model, data, guide="normal", steps=args.normal_steps, lr=0.01, seed=args.seed, pyro_model=factory)

    started = time.perf_counter()
    em = inference.fit_em(model, data, restarts=1, seed=args.seed, max_iter=1000)  # the same k-means start
    em_seconds = time.perf_counter() - started

    elbo = torch.tensor(svi.elbo)
    reached = (elbo >= em.objective - args.tolerance).nonzero()
    print(json.dumps({
        "data": {"demos": args.demos, "samples": args.samples, "phases": args.phases, "noise_m": args.noise,
                 "steps_total": em.num_steps},
        "threads": torch.get_num_threads(),
        "svi_map": {
            "seconds_per_step": round(svi.seconds_per_step, 5),
            "steps": args.steps,
            "lr": args.lr,
            "seconds_total": round(svi_seconds, 2),
            "steps_to_em_objective": int(reached[0]) + 1 if len(reached) else None,
            "tolerance_nats": args.tolerance,
            "final_objective_minus_em": round(float(elbo[-1]) - em.objective, 3),
        },
        "svi_mean_field": {"seconds_per_step": round(normal.seconds_per_step, 5), "steps": args.normal_steps},
        "em": {
            "seconds": round(em_seconds, 2),
            "iterations": em.num_iterations,
            "seconds_per_iteration": round(em_seconds / max(em.num_iterations, 1), 4),
            "converged": em.converged,
            "objective": round(em.objective, 3),
        },
    }, indent=2))


if __name__ == "__main__":
    main()
