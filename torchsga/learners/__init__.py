"""Learning methods behind one interface: SGA, Q-learning, JSJ and actor-critic (``ac``,
``stream_ac``), in trials mode (K agents) or shared mode (one policy over N environments).

Each registers itself (:mod:`torchsga.learners.registry`) at the bottom of its own module; the
imports below run those registrations, in the order of the config sections and ``--learner``
choices (sga, q, jsj, ac, stream_ac).
"""

from torchsga.learners.base import Learner
from torchsga.learners.sga import SGALearner  # isort: skip  (registration order)
from torchsga.learners.shared import SharedPolicyLearner  # isort: skip
from torchsga.learners.qlearning import BoltzmannSchedule, LinearQLearner, TabularQLearner, boltzmann_probs  # isort: skip
from torchsga.learners.jsj import JSJLearner  # isort: skip
from torchsga.learners.ac import ACLearner  # isort: skip
from torchsga.learners.stream_ac import StreamACLearner  # isort: skip
from torchsga.learners.registry import (
    BuildContext, LearnerSpec, learner_spec, register_kernel, register_learner, registered_learners,
)

__all__ = [
    "Learner", "SGALearner", "SharedPolicyLearner", "TabularQLearner", "LinearQLearner", "JSJLearner", "ACLearner",
    "StreamACLearner", "BoltzmannSchedule", "boltzmann_probs", "register_learner", "register_kernel",
    "registered_learners", "learner_spec", "LearnerSpec", "BuildContext",
]
