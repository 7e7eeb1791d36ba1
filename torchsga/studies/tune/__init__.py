"""The tuner: an Optuna study over the engine's runs (``train.py --experiment tune``; the ``tune``
extra): samplers, pruning on the interval records, a persistent storage, several seeds per trial,
and the best setting written as a TOML file that ``--config`` takes (:mod:`torchsga.studies.tune.study`)."""

from torchsga.studies.registry import register_study
from torchsga.studies.tune.space import Dimension, parse_search
from torchsga.studies.tune.study import TuneResult, add_arguments, from_command_line, tune

__all__ = ["Dimension", "TuneResult", "parse_search", "tune"]

register_study("tune", from_command_line, add_arguments=add_arguments,
               help="an Optuna study over --search settings, best setting to <out>/best.toml (the tune extra)")
