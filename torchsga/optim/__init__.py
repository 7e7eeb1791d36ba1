"""Optimizers of torchsga: imports torch only, usable in any training loop."""

from torchsga.optim.sga import NonFiniteRewardError, NonFiniteWeightsError, SGAOptimizer, sga
from torchsga.optim.traces import EligibilityTraces

__all__ = ["EligibilityTraces", "NonFiniteRewardError", "NonFiniteWeightsError", "SGAOptimizer", "sga"]

from torchsga.optim.td import TDLambda, td_lambda  # noqa: E402  (TD-error traces: actor-critic, TD(lambda))

__all__ += ["TDLambda", "td_lambda"]
