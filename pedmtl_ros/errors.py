"""
Error hierarchy of pedmtl_ros.

Every error raised at an edge (files, command line, checkpoints) is a :class:`PedmtlError`
whose message is one line naming the problem. Misuse of a public API raises ``ValueError``.
"""


class PedmtlError(Exception):
    """Base class: a one-line message that says what went wrong and where."""


class ConfigError(PedmtlError, ValueError):
    """A Darknet cfg or model configuration is malformed or unsupported."""

    def __init__(self, source, problem):
        """
        Build the message from the offending source and the problem.

        :param source: the file or section the problem was found in
        :param problem: what is wrong, in a few words
        """
        super().__init__(f'{source}: {problem}')
        self.source = source


class WeightsError(PedmtlError):
    """A Darknet ``.weights`` file does not fit the network it is loaded into."""

    def __init__(self, path, problem):
        """
        Build the message from the file and the problem.

        :param path: the weights file
        :param problem: what is wrong, in a few words
        """
        super().__init__(f'{path}: {problem}')
        self.path = path


class CheckpointError(PedmtlError):
    """A checkpoint is missing, truncated, unsafe or does not match its model."""

    def __init__(self, path, problem):
        """
        Build the message from the file and the problem.

        :param path: the checkpoint file
        :param problem: what is wrong, in a few words
        """
        super().__init__(f'{path}: {problem}')
        self.path = path


class InputError(PedmtlError):
    """An input file (image, video, annotation) cannot be used."""

    def __init__(self, path, problem):
        """
        Build the message from the file and the problem.

        :param path: the input file
        :param problem: what is wrong, in a few words
        """
        super().__init__(f'{path}: {problem}')
        self.path = path


class MessageError(PedmtlError):
    """A ROS message cannot be converted (bad encoding, size, step or payload)."""
