"""focal-prep: offline FOCAL-VLA distillation targets for robot-learning datasets."""

__version__ = "0.1.0"
