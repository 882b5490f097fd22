"""
Sample a live stream by header stamp so the intention window means what it did in training.

The ConvLSTM saw windows of T frames at the training frame rate. A camera at another rate, a
bag loop or a dropped stretch would silently change that meaning, so the sampler takes frames
one training period apart and asks for a buffer reset when the stream breaks: a stamp going
backwards, a gap over 1.5 periods, or a change of resolution.
"""

TAKE = 'take'
SKIP = 'skip'
RESET = 'reset'


class FrameSampler:
    """Decide, frame by frame, whether to use a frame and whether to reset the window."""

    def __init__(self, fps, tolerance=0.25, max_gap=1.5):
        """
        Create the sampler.

        :param fps: the training frame rate
        :param tolerance: fraction of a period a frame may come early and still be taken
        :param max_gap: periods between taken frames beyond which the window resets
        :raises ValueError: for a non-positive ``fps`` or bad fractions
        """
        if not fps > 0 or not 0 <= tolerance < 1 or not max_gap > 1:
            raise ValueError(f'need fps > 0, 0 <= tolerance < 1, max_gap > 1; got {fps}, '
                             f'{tolerance}, {max_gap}')
        self.period = 1.0 / fps
        self.tolerance = tolerance
        self.max_gap = max_gap
        self.reset()

    def reset(self):
        """Forget the stream: the next frame starts a new window."""
        self.last_taken = None
        self.last_seen = None
        self.size = None

    def due(self, stamp):
        """
        Tell, without changing state, whether a frame would be taken or reset the window.

        The node's callback uses it to leave frames the rate skips out of the worker's queue,
        so that only frames the worker could not take count as dropped.

        :param stamp: the header stamp in seconds
        :returns: ``False`` only when :meth:`decide` would return :data:`SKIP` (ignoring a
            resolution change, which :meth:`decide` still catches)
        """
        if self.last_taken is None or self.last_seen is None or stamp < self.last_seen:
            return True
        return stamp - self.last_taken >= (1.0 - self.tolerance) * self.period

    def decide(self, stamp, size):
        """
        Classify one frame.

        :param stamp: the header stamp in seconds
        :param size: ``(height, width)`` of the frame
        :returns: ``(decision, reason)``: :data:`TAKE`, :data:`SKIP` or :data:`RESET` (take
            the frame as the first of a new window), and why, for logs
        """
        previous_seen, self.last_seen = self.last_seen, stamp
        if self.last_taken is None:
            self.last_taken, self.size = stamp, size
            return RESET, 'first frame'
        if stamp < previous_seen:
            self.last_taken, self.size = stamp, size
            return RESET, f'stamp went back {previous_seen - stamp:.3f} s'
        if size != self.size:
            self.last_taken, old, self.size = stamp, self.size, size
            return RESET, f'resolution changed from {old} to {size}'
        gap = stamp - self.last_taken
        if gap > self.max_gap * self.period:
            self.last_taken = stamp
            return RESET, f'gap of {gap:.3f} s (> {self.max_gap} x {self.period:.3f} s)'
        if gap >= (1.0 - self.tolerance) * self.period:
            self.last_taken = stamp
            return TAKE, ''
        return SKIP, ''
