"""
Sample a live stream by header stamp so the intention window means what it did in training.

The ConvLSTM saw windows of T frames at the training frame rate. A camera at another rate or a
bag loop would silently change that meaning, so the sampler takes frames one training period
apart and asks for a window reset when the stream breaks: a stamp going backwards, a change of
resolution, or a gap longer than ``max_gap_s``. A shorter gap (a dropped frame, a busy host)
is bridged: the window goes on with the frames that came, so intention stays known. Filling
the missed slots with the frame after the gap instead scored within 0.01 of bridging on
average (at most 0.024 in one run) on the demo bag with 10% and 30% of its frames dropped, for
extra ConvLSTM steps on a frame that is already late (BENCHMARKS.md, "Dropped frames").
"""

TAKE = 'take'
BRIDGE = 'bridge'
SKIP = 'skip'
RESET = 'reset'

# the default longest gap bridged, in seconds: five frames at PIE's 10 fps
MAX_GAP_S = 0.5


class FrameSampler:
    """Decide, frame by frame, whether to use a frame and whether to reset the window."""

    def __init__(self, fps, tolerance=0.25, max_gap_s=MAX_GAP_S):
        """
        Create the sampler.

        :param fps: the training frame rate
        :param tolerance: fraction of a period a frame may come early and still be taken
        :param max_gap_s: the longest gap between taken frames, in seconds, that the window
            bridges; a longer one resets it. A gap of up to 1.5 periods is a late frame, taken
            whatever this is
        :raises ValueError: for a non-positive ``fps`` or ``max_gap_s``, or a bad tolerance
        """
        if not fps > 0 or not 0 <= tolerance < 1 or not max_gap_s > 0:
            raise ValueError(f'need fps > 0, 0 <= tolerance < 1, max_gap_s > 0; got {fps}, '
                             f'{tolerance}, {max_gap_s}')
        self.period = 1.0 / fps
        self.tolerance = tolerance
        self.max_gap_s = max_gap_s
        self.reset()

    def reset(self):
        """Forget the stream: the next frame starts a new window."""
        self.last_taken = None
        self.last_seen = None
        self.size = None

    def due(self, stamp):
        """
        Tell, without changing state, whether a frame would be taken or reset the window.

        The node uses it to leave frames the rate skips out of the worker's queue, so that
        only frames the worker could not take count as dropped.

        :param stamp: the header stamp in seconds
        :returns: ``False`` only when :meth:`decide` would return :data:`SKIP` (ignoring a
            resolution change, which :meth:`decide` still catches)
        """
        if self.last_taken is None or stamp < self.last_seen:  # both None until a first frame
            return True
        return stamp - self.last_taken >= (1.0 - self.tolerance) * self.period

    def decide(self, stamp, size):
        """
        Classify one frame.

        :param stamp: the header stamp in seconds
        :param size: ``(height, width)`` of the frame
        :returns: ``(decision, reason)``: :data:`TAKE`; :data:`BRIDGE` (taken, after a gap of
            more than 1.5 periods that the window bridges); :data:`SKIP`; or :data:`RESET`
            (taken as the first of a new window), and why, for logs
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
        if gap > self.max_gap_s and gap > 1.5 * self.period:
            self.last_taken = stamp
            return RESET, f'gap of {gap:.3f} s (> max_gap_s {self.max_gap_s:g} s)'
        if gap > 1.5 * self.period:
            self.last_taken = stamp
            return BRIDGE, f'gap of {gap:.3f} s bridged'
        if gap >= (1.0 - self.tolerance) * self.period:
            self.last_taken = stamp
            return TAKE, ''
        return SKIP, ''
