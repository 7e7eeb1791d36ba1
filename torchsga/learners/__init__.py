"""Learning methods behind one interface: SGA, Q-learning and JSJ, each batched over K trials."""

from torchsga.learners.base import Learner
from torchsga.learners.jsj import JSJLearner
from torchsga.learners.qlearning import BoltzmannSchedule, LinearQLearner, TabularQLearner, boltzmann_probs
from torchsga.learners.sga import SGALearner
from torchsga.learners.shared import SharedPolicyLearner

__all__ = [
    "Learner", "SGALearner", "SharedPolicyLearner", "TabularQLearner", "LinearQLearner", "JSJLearner", "BoltzmannSchedule",
    "boltzmann_probs",
]
