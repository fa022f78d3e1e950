"""Setup shared by every test module; the shared helpers are the plain functions of the ``helpers`` package.

Tensors made without a dtype are float64 in every test, whichever modules a run
collects: the library computes in float64 (the dtype of the demonstrations' numpy
arrays), and the tests' tolerances are float64 round-off.
"""

import torch

torch.set_default_dtype(torch.float64)
