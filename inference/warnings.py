"""Warning classes of the project, in one place (scikit-learn style)."""


class ConvergenceWarning(UserWarning):
    """An iterative fit stopped at its iteration limit before meeting its tolerance."""


class LikelihoodDecreaseWarning(RuntimeWarning):
    """EM's objective went down by more than round-off: a bug or an inexact M-step."""


class LargestPhaseCountWarning(UserWarning):
    """Model selection chose the largest number of phases it tried: more might score better still."""
