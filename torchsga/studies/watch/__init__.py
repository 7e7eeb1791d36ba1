"""Watch a trained run play (``train.py --experiment watch --run RUN_DIR``): episode figures, a
video of a Gymnasium task, an animation of the crawler's gait."""

from torchsga.studies.registry import register_study
from torchsga.studies.watch.study import add_arguments, from_command_line

__all__: list[str] = []

register_study("watch", from_command_line, help="plays a trained run's policy (--run RUN_DIR): episode returns and "
               "lengths, --video for Gymnasium tasks, a GIF of the crawler's gait", add_arguments=add_arguments)
