"""Single-shot multitask pedestrian detection and crossing-intention prediction."""

__version__ = '0.1.0'
