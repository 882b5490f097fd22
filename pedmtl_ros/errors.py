"""
Error hierarchy of pedmtl_ros.

Every error raised at an edge (files, command line, checkpoints) is a :class:`PedmtlError`
whose message is one line naming the problem. Misuse of a public API raises ``ValueError``.
"""


class PedmtlError(Exception):
    """Base class: a one-line message that says what went wrong and where."""


class LocatedError(PedmtlError):
    """An error about one file or section: ``<where>: <problem>``."""

    def __init__(self, where, problem):
        """
        Build the message from the place and the problem.

        :param where: the file or section the problem was found in
        :param problem: what is wrong, in a few words
        """
        super().__init__(f'{where}: {problem}')
        self.where = where


class ConfigError(LocatedError, ValueError):
    """A Darknet cfg or model configuration is malformed or unsupported."""


class WeightsError(LocatedError):
    """A Darknet ``.weights`` file does not fit the network it is loaded into."""


class CheckpointError(LocatedError):
    """A checkpoint is missing, truncated, unsafe or does not match its model."""


class InputError(LocatedError):
    """An input file (image, video, annotation, bag) cannot be used."""


class MessageError(PedmtlError):
    """A ROS message cannot be converted (bad encoding, size, step or payload)."""
