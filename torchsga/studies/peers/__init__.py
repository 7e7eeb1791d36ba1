"""The peers study: torchsga's learners beside Stable-Baselines3's PPO and A2C and a random policy
(``train.py --experiment peers``)."""

from torchsga.studies.peers.study import add_arguments, from_command_line
from torchsga.studies.registry import register_study

__all__: list[str] = []

register_study("peers", from_command_line, add_arguments=add_arguments,
               help="compares torchsga's learners (SGA, Stream AC, AC) with Stable-Baselines3 PPO and A2C into "
                    "reports/peers/ (the peers extra)")
