"""Research runs on the simulated tasks; not part of the library.

* :mod:`experiments.runner` -- runs a sweep of seeded jobs in parallel and resumes it.
* :mod:`experiments.evaluation` -- scores a model on the simulated tasks, BIC's choice of K.
* :mod:`experiments.ablation` -- the force-vs-state ablation (``phasemodels ablate``).

Nothing in ``inference``, ``phasemodels`` or ``robot`` imports this package; the
command line reaches :mod:`experiments.ablation` only when ``ablate`` runs.
"""
