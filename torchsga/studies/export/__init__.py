"""The export study: a trained run's policy as TorchScript or ONNX, checked against torch
(``train.py --experiment export --export-run RUN_DIR``)."""

from torchsga.studies.export.study import add_arguments, from_command_line
from torchsga.studies.registry import register_study

__all__: list[str] = []

register_study("export", from_command_line, help="writes a run's policy as policy.onnx or policy.ts into its folder "
               "(--export-run RUN_DIR), checked against torch", add_arguments=add_arguments)
