"""Helpers shared by the test modules (plain functions: fixtures live in ``tests/conftest.py``).

* :mod:`helpers.processes` -- the repository root and the command line in a child process.
* :mod:`helpers.enumeration` -- the brute-force oracle: every state path of a short chain.
* :mod:`helpers.models` -- small fitted models and the model's definition written out in numpy.
* :mod:`helpers.fri` -- a hand-driven FRI controller socket for the client's tests.

Test modules import these (``from helpers.models import fitted_model``) instead of each other.
"""
