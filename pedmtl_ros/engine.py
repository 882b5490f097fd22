"""
The streaming engine: a ring buffer of tapped features and the two heads in parallel threads.

Per frame the shared trunk runs once, up to the tapped conv layer. Its output enters a
``T``-frame ring buffer kept on the compute device. Then the rest of the detector and the
ConvLSTM head over the buffered window run in two threads at once, and each detected
pedestrian takes the intention of its own grid cell and anchor. Until ``T`` frames are
buffered, intention is unknown. Optimized, the engine keeps the windows under way
(:class:`RollingWindows`): each frame ends one window with a last step and advances the
other ``T - 1`` by one step together, in batches. With ``lookahead`` those batched steps run
in background threads between frames, so a frame waits for one step. No ROS here.
"""

from concurrent.futures import ThreadPoolExecutor, wait as futures_wait
import ctypes
from dataclasses import dataclass
import math
import os
import statistics
import threading
import time
import warnings

from pedmtl_ros.config import INTENT_CROSSING, INTENT_NOT_CROSSING, INTENT_UNKNOWN
from pedmtl_ros.inference import detections_from_raw, preprocess, resolve_device
from pedmtl_ros.model import onednn
from pedmtl_ros.model.multitask import associate, intention_probs
import torch

COST_RATE = 0.2  # how fast the running means of stage times follow the last frames
RECHECK_EVERY = 50  # after warm_up(choose_heads=True), the 50th frame runs the other heads
# after a recheck that kept the choice, the next comes twice as many frames later, up to this
# (at 10 fps about 5 min): one recheck of a way 5 times slower every 50 frames delayed the
# frames after it and cost latency at 10 Hz (BENCHMARKS.md)
RECHECK_MAX = 3200
SWITCH_AFTER = 3  # frames in a row before lookahead rolls the windows inline, or back
# rolling inline, the way back weighs the steps ahead's running mean from before the switch,
# which nothing times again; after this many frames in a row inline the background is tried
# (a trial that falls back inline within TRIAL_FRAMES doubles the wait, up to TRIAL_MAX): a
# 30 Hz soak had stayed inline on 362 frames of 593 (BENCHMARKS.md)
TRIAL_AFTER = 100
TRIAL_FRAMES = 2 * SWITCH_AFTER
TRIAL_MAX = 3200
ROLL_BATCH = 7  # windows per batched step of RollingWindows (BENCHMARKS.md)
BACKGROUND_NICE = 19  # the steps ahead's thread: the lowest priority, it yields to every other
# the detector's arithmetic: float32 (the reference), or bfloat16, which oneDNN runs on the
# matrix units of CPUs that have them (AMX) and which is not equal to the reference
PRECISIONS = {'fp32': torch.float32, 'bf16': torch.bfloat16}


def detector_dtype(precision):
    """
    Name the element type of a detector precision.

    :param precision: ``fp32`` or ``bf16`` (:data:`PRECISIONS`)
    :returns: the ``torch.dtype``
    :raises ValueError: for another name
    """
    if precision not in PRECISIONS:
        raise ValueError(f'precision must be one of {sorted(PRECISIONS)}, got {precision!r}')
    return PRECISIONS[precision]


def check_precision(dtype, device):
    """
    Refuse a detector arithmetic this machine cannot run.

    :param dtype: ``torch.float32`` or ``torch.bfloat16`` (:func:`detector_dtype`)
    :param device: where the detector runs
    :raises ValueError: for bfloat16 on a CPU where oneDNN has no bfloat16 path
        (:func:`~pedmtl_ros.model.onednn.bf16_supported`)
    :warns RuntimeWarning: for bfloat16 on a CPU where oneDNN runs it without bfloat16 units
        (AVX-512 without its BF16 extension and no AMX, :func:`~pedmtl_ros.model.onednn.
        bf16_native`): oneDNN emulates the arithmetic there (its v0.20 release notes), which
        OpenVINO's bfloat16 guide calls significantly slower than FP32. No such CPU was
        measured here; emulated bfloat16 training on AVX2 took 7-8 times the float32 step
        (RESULTS.md)
    """
    if dtype != torch.bfloat16 or torch.device(device).type != 'cpu':
        return
    if not onednn.bf16_supported():
        raise ValueError("precision 'bf16' needs a CPU on which oneDNN runs bfloat16 (AVX-512 "
                         'BW/VL/DQ, AVX-NE-CONVERT or AMX), and this one has none: use fp32')
    if not onednn.bf16_native():
        warnings.warn("precision 'bf16' on a CPU without bfloat16 units (no AMX, no AVX-512 "
                      'BF16): oneDNN emulates it here, likely slower than fp32 (compare with '
                      'pedmtl bench --precision bf16)', RuntimeWarning, stacklevel=2)


def background_thread(threads, nice=BACKGROUND_NICE):
    """
    Set up the calling thread for work off the latency path: its intra-op threads and priority.

    The thread of the steps ahead is woken as a frame's result is about to come out. At the
    default priority the scheduler let it take the core from the thread returning that result:
    on this project's 2 cores, 50-85% of frames came out of :meth:`StreamingEngine.process`
    late, by 0.8-4.3 ms at the median (BENCHMARKS.md). At the lowest priority it runs on what
    the other threads leave idle, which between frames is a core.

    :param threads: its intra-op threads (:func:`torch.set_num_threads`, kept per thread)
    :param nice: its niceness (Linux gives each thread its own; raising it needs no privilege)
    :returns: whether the priority was set (``False`` where threads cannot have their own)
    """
    torch.set_num_threads(threads)
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, max(nice, os.getpriority(os.PRIO_PROCESS, tid)))
    except (AttributeError, OSError):
        return False
    return True


def available_cores():
    """
    Count the cores this process may run on.

    :returns: the CPUs in its affinity mask where the system tells it, else all of them
    """
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def prepare_detector(detector, dtype, input_shape, device):
    """
    Turn a detector into the optimized engine's, in place (inference only).

    Batch norm is folded into the convolutions; the detector goes channels-last (NHWC
    convolutions skip oneDNN's layout reorders: about 20% off it) and to ``dtype``; then on
    the CPU its convolutions are packed for oneDNN, each weight reordered once with the
    activation as a post-op (:func:`~pedmtl_ros.model.darknet.pack_convolutions`). Packing
    comes last: packed weights cannot be copied or moved.

    :param detector: a :class:`~pedmtl_ros.model.yolov2.YOLOv2` in eval mode (a copy: it
        changes)
    :param dtype: ``torch.float32`` or ``torch.bfloat16`` (:func:`detector_dtype`)
    :param input_shape: ``(N, 3, H, W)`` of the images it will see
    :param device: where it is
    :returns: the number of convolutions packed
    :raises ValueError: for a dtype this machine cannot run (:func:`check_precision`)
    """
    from pedmtl_ros.model.darknet import fuse_batchnorm, pack_convolutions
    check_precision(dtype, device)
    fuse_batchnorm(detector)
    detector.to(memory_format=torch.channels_last)
    detector.to(dtype)
    images = torch.zeros(input_shape, device=device, dtype=dtype)
    return pack_convolutions(detector.net, images.contiguous(memory_format=torch.channels_last))


class FeatureRing:
    """A fixed-capacity ring of feature maps, preallocated on the device."""

    def __init__(self, capacity, shape, device='cpu', dtype=torch.float32,
                 memory_format=torch.contiguous_format):
        """
        Allocate the buffer.

        :param capacity: ``T``, the number of frames kept
        :param shape: ``(C, H, W)`` of one feature map
        :param device: where the buffer lives
        :param dtype: its element type
        :param memory_format: the layout of :attr:`data`, ``[T, C, H, W]``
            (``torch.channels_last``: each slot ``H x W x C``, as channels-last maps come)
        :raises ValueError: for a capacity below 1, or channels-last for maps that are not
            ``(C, H, W)``
        """
        if capacity < 1:
            raise ValueError(f'capacity must be >= 1, got {capacity}')
        self.capacity = capacity
        self.data = torch.zeros((capacity,) + tuple(shape), device=device, dtype=dtype)
        self.set_memory_format(memory_format)
        self.count = 0
        self.next = 0

    def set_memory_format(self, memory_format):
        """
        Lay the buffer out anew, keeping what it holds.

        Pushes then copy without reordering when the maps come in this layout, and the slots'
        views (:meth:`latest`, :meth:`newest`, :meth:`ordered`) have it, so that arithmetic
        between them and other maps of the layout stays on the dense path.

        :param memory_format: ``torch.contiguous_format`` or ``torch.channels_last``
        :raises ValueError: for channels-last when the maps are not ``(C, H, W)``
        """
        if memory_format == torch.channels_last and self.data.dim() != 4:
            raise ValueError('a channels-last ring holds (C, H, W) maps, got '
                             f'{tuple(self.data.shape[1:])}')
        self.data = self.data.contiguous(memory_format=memory_format)

    def __len__(self):
        """
        Count the buffered frames.

        :returns: ``min(pushed since reset, capacity)``
        """
        return min(self.count, self.capacity)

    @property
    def full(self):
        """
        Tell whether ``capacity`` frames are buffered.

        :returns: ``True`` once full
        """
        return self.count >= self.capacity

    def push(self, features):
        """
        Add the newest frame, overwriting the oldest when full.

        :param features: ``[C, H, W]``
        :raises ValueError: when the shape differs from the buffer's
        """
        if features.shape != self.data.shape[1:]:
            raise ValueError(f'feature shape {tuple(features.shape)} differs from the ring buffer '
                             f'{tuple(self.data.shape[1:])}')
        self.data[self.next].copy_(features)
        self.next = (self.next + 1) % self.capacity
        self.count += 1

    def ordered(self):
        """
        Return the buffered frames oldest first.

        :returns: ``[len(self), C, H, W]`` (a copy when the ring has wrapped)
        """
        if not self.full:
            return self.data[:self.count]
        if self.next == 0:
            return self.data
        return torch.cat([self.data[self.next:], self.data[:self.next]])

    def newest_slots(self, count):
        """
        Name the slots of the newest frames, oldest of them first.

        The slots hold those frames until ``capacity - count`` more are pushed.

        :param count: how many (at most ``len(self)``)
        :returns: ``[count]`` int64 slot indices into :attr:`data`, on the CPU (their users
            take them as numbers, :meth:`views`; on a GPU, a device copy would have to sync)
        :raises ValueError: when fewer frames are buffered
        """
        if not 0 <= count <= len(self):
            raise ValueError(f'{count} frames asked of a ring holding {len(self)}')
        return (self.next - count + torch.arange(count)) % self.capacity

    def newest(self, count):
        """
        Return the newest frames, oldest of them first, as a copy.

        :param count: how many (at most ``len(self)``)
        :returns: ``[count, C, H, W]``, owned by the caller (later pushes do not change it)
        :raises ValueError: when fewer frames are buffered
        """
        return self.data[self.newest_slots(count).to(self.data.device)]

    def views(self, slots):
        """
        Return slots of the ring as views of :attr:`data`, without copying them.

        :param slots: slot indices, as :meth:`newest_slots` names them
        :returns: a list of ``[1, C, H, W]`` views, in the order given, each valid until its
            slot is pushed over
        """
        return [self.data[slot][None] for slot in torch.as_tensor(slots).tolist()]

    def latest(self):
        """
        Return the newest frame as a view of its slot, without copying it.

        :returns: ``[C, H, W]``, valid until ``capacity`` more frames are pushed
        :raises ValueError: when the ring is empty
        """
        if not self.count:
            raise ValueError('latest frame asked of an empty ring')
        return self.data[(self.next - 1) % self.capacity]

    def reset(self):
        """Forget every buffered frame."""
        self.count = 0
        self.next = 0


class RollingWindows:
    """
    The ConvLSTM windows under way in a stream of frames, each advanced a step per frame.

    A window of ``T`` frames ending at frame ``e`` starts at frame ``e - T + 1``, so each
    frame is in ``T`` windows. The one it ends takes its last step alone (:meth:`finish`);
    the other ``T - 1``, the newest starting from zero state in the slot the finished one
    left, take theirs together (:meth:`roll`), in batches of ``batch`` windows, each batch
    one convolution per layer and step. Recomputing a window from zero state at every frame
    costs the same ``T`` steps, but as ``T`` convolutions at batch 1 in a row per layer,
    which keep the CPU's vector units less busy: on a CPU with AVX2 alone the steps of
    ``T - 1`` windows took a quarter to a third less time in batches of 7 than one window
    after another (BENCHMARKS.md). Each window's arithmetic is that of
    :meth:`~pedmtl_ros.model.convlstm.ConvLSTMHead.advance` over it from zero state, within
    float rounding. Call it under ``torch.inference_mode``: the slots are zeroed in place.
    """

    def __init__(self, head, length, batch=ROLL_BATCH, memory_format=torch.contiguous_format):
        """
        Set up empty windows.

        :param head: the :class:`~pedmtl_ros.model.convlstm.ConvLSTMHead`
        :param length: ``T``, frames per window
        :param batch: windows per batched step
        :param memory_format: the layout of the zero states (``torch.channels_last`` where the
            head's maps are)
        :raises ValueError: for a length below 2 or a batch below 1
        """
        if length < 2:
            raise ValueError(f'rolling windows need a length of at least 2, got {length}')
        if batch < 1:
            raise ValueError(f'batch must be >= 1, got {batch}')
        self.head = head
        self.slots = length - 1  # windows under way between frames
        self.batch = batch
        self.memory_format = memory_format
        self.reset()

    @property
    def batches(self):
        """
        Count the batches the windows under way take their steps in.

        :returns: ``ceil((T - 1) / batch)``
        """
        return -(-self.slots // self.batch)

    def reset(self):
        """Forget the windows under way: the next frame starts them anew."""
        self.states = None  # per batch of slots, each layer's (h, c), [b, hidden, H', W']
        self.h_gates = None  # of the next window to finish: each layer's hidden projection
        self.frame = None  # the number of the last frame rolled in
        self.count = 0  # frames rolled in since the windows started

    def ready(self, frame):
        """
        Tell whether the window ending at a frame has taken all but its last step.

        :param frame: the frame's number (consecutive frames, consecutive numbers)
        :returns: ``True`` when the ``T - 1`` frames before it were rolled in
        """
        return self.count >= self.slots and self.frame == frame - 1

    def finish(self, x_gates, frame):
        """
        Take the last step of the window ending at a frame.

        :param x_gates: the frame's first-layer input projection, ``[1, 4 * hidden[0], H',
            W']``
        :param frame: its number
        :returns: that window's state, each layer's ``(h, c)``, ``[1, hidden[l], H', W']``
            (:meth:`~pedmtl_ros.model.convlstm.ConvLSTMHead.readout` takes it)
        :raises ValueError: when the window is not ready (:meth:`ready`)
        """
        if not self.ready(frame):
            raise ValueError(f'the window ending at frame {frame} is not under way '
                             f'(last frame rolled in: {self.frame})')
        return self.head.advance([x_gates], self._slot(frame % self.slots), self.h_gates)

    def roll(self, x_gates, frame, executor=None):
        """
        Advance every window under way by a frame, the one that starts with it among them.

        A frame whose number does not follow the last one's starts the windows anew. With an
        executor, the batches after the first take their step on its threads while the
        caller takes the first's: the batches share nothing, so each thread's arithmetic is
        that of the one-thread roll. Either way the states advance only once every batch has
        taken its step: a batch that fails leaves them unadvanced, and its error is raised
        after the other batches are done.

        :param x_gates: the frame's first-layer input projection, ``[1, 4 * hidden[0], H',
            W']``
        :param frame: its number
        :param executor: a ``concurrent.futures`` executor for the batches after the first
            (``None``: all on the caller)
        """
        if self.states is None or self.frame != frame - 1:
            self.reset()
            self.states = [self._zeros(min(self.batch, self.slots - first), x_gates)
                           for first in range(0, self.slots, self.batch)]
        else:
            # the slot of the window this frame ended (or would have, in a longer stream)
            # goes to the one that starts with it
            for h, c in self._slot(frame % self.slots):
                h.zero_()
                c.zero_()
        if executor is None or len(self.states) == 1:
            self.states = [self.head.advance([x_gates], states) for states in self.states]
        else:
            futures = [executor.submit(self._advance_batch, x_gates, states)
                       for states in self.states[1:]]
            try:
                first = self.head.advance([x_gates], self.states[0])
            finally:
                futures_wait(futures)  # none still runs when this returns or raises
            self.states = [first] + [future.result() for future in futures]
        self.frame, self.count = frame, self.count + 1
        self.h_gates = None
        if self.count >= self.slots:
            # the next window to end: its hidden projections, before its last input comes
            self.h_gates = self.head.hidden_gates(self._slot((frame + 1) % self.slots))

    def _advance_batch(self, x_gates, states):
        # one batch's step on an executor's thread: inference mode is kept per thread
        with torch.inference_mode():
            return self.head.advance([x_gates], states)

    def _slot(self, slot):
        # each layer's (h, c) of one window, [1, hidden[l], H', W'] views of its batch
        batch, index = divmod(slot, self.batch)
        return [(h[index:index + 1], c[index:index + 1]) for h, c in self.states[batch]]

    def _zeros(self, count, x_gates):
        # each layer's zero (h, c), [count, hidden[l], H', W'], as x_gates' device and dtype
        size = x_gates.shape[2:]
        return [tuple(x_gates.new_zeros((count, cell.hidden) + tuple(size)).contiguous(
            memory_format=self.memory_format) for _ in range(2)) for cell in self.head.cells]


@dataclass(frozen=True)
class PedestrianRecord:
    """
    One detected pedestrian.

    :param box: ``(x1, y1, x2, y2)`` in source-image pixels
    :param score: detection score
    :param p_cross: crossing probability, NaN while intention is unknown
    :param intent: 1 crossing, 0 not crossing, 255 unknown
    :param cell: ``(row i, col j, anchor k)`` of the grid cell it came from
    """

    box: tuple
    score: float
    p_cross: float
    intent: int
    cell: tuple


@dataclass(frozen=True)
class FrameResult:
    """
    The engine's output for one frame.

    :param pedestrians: a tuple of :class:`PedestrianRecord`
    :param detections: all classes' :class:`~pedmtl_ros.model.postprocess.Detections`
    :param intent_ready: whether the window was full, so intention is known
    :param buffer_fill: frames in the ring buffer
    :param timings: ``{stage: (start, end)}`` in ``time.perf_counter`` seconds. Every frame
        has ``trunk``, ``detector``, ``heads`` (the detector's rest and the intention stage
        together, as they ran) and ``associate``, and ``intent`` where it ran. Some have
        ``ahead`` (the steps of the windows under way that ran in the background before
        this frame, for it), ``ahead_wait`` (the frame's wait for them) and
        ``roll_inline`` (those steps taken inside its intention stage instead)
    """

    pedestrians: tuple
    detections: object
    intent_ready: bool
    buffer_fill: int
    timings: dict


class StreamingEngine:
    """Run the multitask network frame by frame."""

    def __init__(self, model, device='cpu', conf_threshold=0.25, nms_threshold=0.45,
                 intent_threshold=0.5, parallel=True, max_detections=300, optimize=False,
                 lookahead=False, precision='fp32'):
        """
        Prepare the model, the ring buffer and the two head threads.

        :param model: a :class:`~pedmtl_ros.model.multitask.MultitaskNet`
        :param device: ``cpu`` or ``cuda[:N]``
        :param conf_threshold: minimum detection score
        :param nms_threshold: NMS IoU threshold
        :param intent_threshold: ``p_cross`` at or above which intent is "crossing"
        :param parallel: run the two heads in parallel threads, each on one intra-op thread
            (``False``: one after the other, on the caller's threads); kept in
            :attr:`heads_parallel`, which :meth:`warm_up` may change
        :param max_detections: the most detections kept per frame
        :param optimize: run a copy of the model with batch norm folded into the convs, the
            detector in channels-last memory format (on the CPU its convolutions through
            oneDNN with prepacked weights and the activation fused,
            :func:`~pedmtl_ros.model.darknet.pack_convolutions`; the count in
            :attr:`packed_layers`), the ConvLSTM's convolutions (its cells' and its readout)
            prepacked the same way
            (:meth:`~pedmtl_ros.model.convlstm.ConvLSTMHead.pack_convolutions`; the count in
            :attr:`packed_intent_layers`) or, where they cannot be, the ConvLSTM in NCHW (or
            in the format :meth:`warm_up` times faster), and keep each frame's first-layer
            ConvLSTM input projection in the ring instead of its tap, laid out as the
            ConvLSTM's maps, so it is computed once instead of ``T`` times, and keep the
            windows under way (:class:`RollingWindows`, in :attr:`rolling`): a frame takes
            its own window's last step and the other ``T - 1`` windows' steps, those in
            batches, instead of its window's ``T`` steps one after the other (outputs equal
            the reference within 1e-4; :attr:`ring` is then :attr:`gates`)
        :param lookahead: with ``optimize``, once a frame's result is out, run the steps of
            the windows under way in a background thread, so the next frame waits for one
            step. The arithmetic is the same; the work moves between frames, off the latency
            path, when there is idle time between them (at the weights' frame rate). A frame
            that comes while those steps have longer to run than its trunk would lose on one
            thread runs its trunk beside them, in a thread of its own, and only its
            intention step waits for them. Frames back to back leave those steps no idle
            time: after ``SWITCH_AFTER`` frames in a row that came while they still ran, the
            windows roll in the intention stage instead, as without lookahead (on all the
            threads with the heads in series; :attr:`inline_rolls`), until ``SWITCH_AFTER``
            frames in a row come after an idle time that, with that roll moved out of the
            frame, would leave the steps the time they took in the background
        :param precision: with ``optimize``, the detector's arithmetic: ``fp32`` (the
            reference) or ``bf16`` (its convolutions in bfloat16, packed the same way: about
            1.5 times as fast on this project's CPU, which has AMX, and refused on a CPU where
            oneDNN has no bfloat16 path; the ConvLSTM stays float32, and the detections differ
            from the reference by bfloat16's rounding)
        :raises ValueError: for a bad device, threshold or precision, ``lookahead`` or
            ``bf16`` without ``optimize``, or ``bf16`` on a CPU without it
            (:func:`prepare_detector` checks it)
        """
        if not 0.0 <= intent_threshold <= 1.0:
            raise ValueError(f'intent_threshold must lie in [0, 1], got {intent_threshold}')
        if lookahead and not optimize:
            raise ValueError('lookahead needs optimize=True (it keeps the input projections)')
        self.dtype = detector_dtype(precision)
        if self.dtype != torch.float32 and not optimize:
            raise ValueError(f'precision {precision!r} needs optimize=True (the reference path '
                             'is float32)')
        self.precision = precision
        self.device = resolve_device(device)
        model = model.to(self.device).eval()
        self.packed_layers = self.packed_intent_layers = 0
        if optimize:
            import copy
            model = copy.deepcopy(model)
            height, width = model.detector.input_size
            self.packed_layers = prepare_detector(model.detector, self.dtype,
                                                  (1, 3, height, width), self.device)
            # the ConvLSTM NCHW until warm_up(choose_layout=True) times both: its gates are
            # channel slices (strided in NHWC) and its ring is NCHW, and a narrow head ran
            # faster NCHW, a wide one channels-last
            model.intent.to(memory_format=torch.contiguous_format)
            if self.device.type == 'cpu':
                # one sigmoid for all four gates, and no tanh: the CPU's tanh is slow
                model.intent.fold_tanh()
            # at batch 1 the cells' small maps would take PyTorch's im2col path (packed, the
            # steps ahead ran 25-30% faster, BENCHMARKS.md)
            self.packed_intent_layers = model.intent.pack_convolutions(model.detector.grid)
        self.optimize = optimize
        self.model = model
        self.detector = model.detector
        self.conf_threshold = conf_threshold
        self.nms_threshold = nms_threshold
        self.intent_threshold = intent_threshold
        self.max_detections = max_detections
        self.pedestrian_class = model.config.pedestrian_class
        # the window's ring: the taps on the reference path; optimized, their first-layer
        # projections (gates), laid out as the ConvLSTM is (_set_layout) and pushed by the
        # intention stage. The optimized path keeps no taps: nothing reads them, and the
        # copy of each channels-last tap into an NCHW ring took 170-180 us a frame on the
        # latency path (BENCHMARKS.md)
        if optimize:
            gate_shape = (model.intent.cells[0].input_conv.out_channels,) + tuple(
                size // model.intent.pool for size in self.detector.grid)
            self.gates = FeatureRing(model.config.seq_len, gate_shape, self.device)
            self.ring = self.gates
            # the windows under way: each frame ends one and advances the others a step
            self.rolling = RollingWindows(model.intent, model.config.seq_len, ROLL_BATCH) \
                if model.config.seq_len > 1 else None
        else:
            shape = (self.detector.tap_channels,) + tuple(self.detector.grid)
            self.ring, self.gates = FeatureRing(model.config.seq_len, shape, self.device), None
            self.rolling = None
        # Every helper thread below runs its torch work on one intra-op thread (OpenMP keeps
        # the count per thread). A helper with more would open a second OpenMP team, and
        # libgomp, managing more threads than cores, then throttles the spin-waits of every
        # team, the caller's too: with the steps ahead on two threads, the trunk took 16.2-17.1
        # ms a frame against 9.2-9.6 (BENCHMARKS.md). On 2 cores that is half the threads,
        # as before; on more, a helper is slower than it could be, and the engine's timings
        # (heads in series or in parallel, the trunk beside the steps or after them) see it.
        self.head_threads = 1
        self.heads_parallel = parallel  # warm_up(choose_heads=True) may change it
        # each head on a thread of its own, always the same: a pool's two threads took
        # either head, and a thread that rolled the windows inline (their states allocated
        # on its heap, which keeps them) for the first time after warm-up stepped the
        # resident set up (in the engine alone by 1-29 MB at the first such frames, 2 MB
        # with a thread per head; BENCHMARKS.md)
        self.head_pools = {name: ThreadPoolExecutor(1, thread_name_prefix=f'pedmtl-head-{name}',
                                                    initializer=torch.set_num_threads,
                                                    initargs=(self.head_threads,))
                           for name in ('detector', 'intent')} if parallel else None
        # the steps of the windows under way run here, at the lowest priority
        # (:func:`background_thread`), so they never hold up a frame's result. Their small
        # convolutions gained little from a second intra-op thread, but their batches share
        # nothing: each batch after the first takes its step on a helper thread of its own,
        # one intra-op thread each, up to one per core besides the first (on the 2-core AMD
        # EPYC, in the node at 10 Hz, the shipped weights' two batches took 34-38 ms on two
        # threads against 37-48 on one, BENCHMARKS.md)
        self.lookahead = lookahead
        self.ahead_pool = ThreadPoolExecutor(1, thread_name_prefix='pedmtl-ahead',
                                             initializer=background_thread,
                                             initargs=(self.head_threads,)) \
            if lookahead else None
        helpers = 0 if self.rolling is None or self.device.type != 'cpu' else min(
            self.rolling.batches - 1, available_cores() - 1)
        self.ahead_helpers = ThreadPoolExecutor(helpers, thread_name_prefix='pedmtl-ahead-batch',
                                                initializer=background_thread,
                                                initargs=(self.head_threads,)) \
            if lookahead and helpers > 0 else None
        # a frame that comes while those steps still run may run its trunk here, on another
        # thread, beside them (one thread of its own, so that one heap arena
        # grows to the trunk's working memory, once, in warm_up)
        self.trunk_pool = ThreadPoolExecutor(1, thread_name_prefix='pedmtl-trunk',
                                             initializer=torch.set_num_threads,
                                             initargs=(self.head_threads,)) \
            if lookahead else None
        # a head with motion input takes each tap's change from the frame before: the tap
        # of the frame before the newest (optimized), or of the one before the window's
        # first (the reference path); None where the stream has none since the last reset
        self._before = None
        self._ahead = None  # the future of those steps (their span), for the next frame
        self._ahead_started = None  # when they were submitted, in perf_counter seconds
        self._ahead_span = None  # the (start, end) of the steps the current frame used
        self._ahead_wait = None  # the (start, end) of the current frame's wait for them
        self._roll_span = None  # the (start, end) of the current frame's inline roll
        # frames back to back leave the steps ahead no idle time to run in: after
        # SWITCH_AFTER frames in a row that came while they still ran, the windows roll
        # inline, in the intention stage (on all the threads with the heads in series,
        # :attr:`inline_rolls`); after SWITCH_AFTER frames in a row that left them the
        # time, in the background again, and after TRIAL_AFTER frames in a row inline, the
        # background once on trial
        self._start_roll_choice()
        # running means of the trunk on all threads, the trunk beside the steps ahead, and
        # those steps, in seconds: whether a frame waits for the steps or runs beside them
        self.costs = {'trunk': None, 'trunk_beside': None, 'ahead': None,
                      'heads_parallel': None, 'heads_series': None, 'roll_inline': None}
        self._choosing = False  # warm_up(choose_heads=True) sets it: heads_parallel adapts
        # the ConvLSTM's memory format ('nchw' or 'channels_last'; 'packed' when its cells'
        # convolutions are, which give channels-last maps either way and leave nothing to
        # choose), and, once warm_up has timed them, a frame's intention work each way (ms)
        self.intent_layout = None
        if optimize:
            self._set_layout('packed' if self.packed_intent_layers else 'nchw')
        self.layout_ms = None
        self._since_other = 0  # frames since the heads last ran the way not chosen
        self._recheck_every = RECHECK_EVERY  # frames between those rechecks
        # the thread that built the engine: frames run on another are warned about, once
        self._built_on, self._thread_warned = threading.get_ident(), False

    def reset(self):
        """Empty the ring buffer: intention is unknown until it refills."""
        self._drop_ahead()  # first: the steps ahead read the ring
        self._before = None
        self.ring.reset()  # optimized, the gates ring: the engine keeps one ring either way
        if self.rolling is not None:
            self.rolling.reset()

    def close(self):
        """Stop the head threads."""
        self._drop_ahead()
        for pool in (self.head_pools or {}).values():
            pool.shutdown(wait=True)
        self.head_pools = None
        for name in ('ahead_pool', 'ahead_helpers', 'trunk_pool'):
            if getattr(self, name) is not None:
                getattr(self, name).shutdown(wait=True)
                setattr(self, name, None)

    def _drop_ahead(self):
        ahead, self._ahead = self._ahead, None
        if ahead is not None and not ahead.cancel():
            ahead.exception()  # let a running job finish before its window goes

    def __enter__(self):
        """
        Use the engine as a context manager.

        :returns: the engine
        """
        return self

    def __exit__(self, *exc):
        """Close the engine."""
        self.close()

    @staticmethod
    def _timed(name, timings, function, *args):
        with torch.inference_mode():
            start = time.perf_counter()
            result = function(*args)
            timings[name] = (start, time.perf_counter())
        return result

    def _intent_head(self, window):
        before = None if self._before is None else self._before[None]  # [1, C, H, W]
        return self.model.intent(window.unsqueeze(0), before)

    def _intent_from_gates(self, tap):
        # the new frame's input projection, once; the window's older ones are in the ring
        head = self.model.intent
        tap = tap.float()  # a bf16 detector's tap: the head is float32
        gates = head.input_gates(tap, self._before)[0]  # [4 * hidden, H', W']
        if head.motion:
            self._before = tap  # the next frame's change is from this one
        ahead, self._ahead = self._ahead, None
        if ahead is not None and not ahead.done():
            # the trunk ran beside the steps ahead: the ring takes this frame only after
            # they are done (they read it), and the one step needs their states
            start = time.perf_counter()
            futures_wait([ahead])
            self._ahead_wait = (start, time.perf_counter())
        self.gates.push(gates)
        frame, newest = self.gates.count, self.gates.latest()[None]  # [1, 4 * hidden, H', W']
        if ahead is not None:
            # the windows under way took the last frame's step after it: this frame's window
            # has one left (a failure of theirs is raised here, once, after this frame entered
            # the ring; the windows then start anew, and a full ring is computed whole)
            self._ahead_span = ahead.result()
        logits = None
        if self.gates.full:
            if self.rolling is not None and self.rolling.ready(frame):
                logits = head.readout(self.rolling.finish(newest, frame))
            else:
                # the window as views of its slots, oldest first (ordered() copies a wrapped
                # ring): after a reset of the windows under way, until they catch up
                logits = head.forward_gates(
                    self.gates.views(self.gates.newest_slots(self.gates.capacity)))
        if self.rolling is not None and (not self.lookahead or self.inline_rolls):
            start = time.perf_counter()
            self.rolling.roll(newest, frame)  # the other windows' steps, here and now
            self._roll_span = (start, time.perf_counter())
            self._learn('roll_inline', self._roll_span)
        return logits

    def _schedule_ahead(self):
        if self.rolling is None or not len(self.gates):
            return
        # the newest frame's projection, a view of its slot, read in the job off the latency
        # path: the next push waits for the job (``_intent_from_gates``), and reset drops it
        # before emptying the ring
        self._ahead_started = time.perf_counter()
        self._ahead = self.ahead_pool.submit(self._advance, self.gates.latest()[None],
                                             self.gates.count)

    def _advance(self, x_gates, frame, rolling=None):
        # the windows under way (the engine's unless given) take the frame's step, and the
        # next one to end its hidden projections: the next frame's own step then adds only
        # its input's
        with torch.inference_mode():
            start = time.perf_counter()
            (self.rolling if rolling is None else rolling).roll(x_gates, frame,
                                                                self.ahead_helpers)
            return start, time.perf_counter()

    def wait_ahead(self):
        """
        Wait for the steps of the windows under way in the background (``lookahead``).

        :returns: their ``(start, end)`` in ``time.perf_counter()`` seconds, or ``None`` when
            none are under way
        """
        return None if self._ahead is None else self._ahead.result()

    def _learn(self, name, span):
        seconds, mean = span[1] - span[0], self.costs[name]
        self.costs[name] = seconds if mean is None else mean + COST_RATE * (seconds - mean)

    def _trunk_beside_pays(self):
        # beside the steps, the trunk has one thread: on 2 cores that costs about its own
        # time again, until measured. It pays when the steps have longer than that still to run
        if self.trunk_pool is None or None in (self.costs['trunk'], self.costs['ahead']):
            return False
        trunk, beside = self.costs['trunk'], self.costs['trunk_beside']
        slower = (2.0 * trunk if beside is None else beside) - trunk
        left = self.costs['ahead'] - (time.perf_counter() - self._ahead_started)
        return left > slower

    def _set_layout(self, layout):
        # the ConvLSTM's and its gates ring's: packed cells give channels-last maps, and with
        # the ring laid out as they are a push copies without reordering and each step adds
        # maps of one layout (on a [1, 80, 22, 40] map a mixed-layout add took 30-50 us
        # against 6-13, a reordering push 32-45 against 7-8)
        formats = {'nchw': torch.contiguous_format, 'channels_last': torch.channels_last,
                   'packed': torch.channels_last}
        if layout != 'packed':
            self.model.intent.to(memory_format=formats[layout])
        self.gates.set_memory_format(formats[layout])
        if self.rolling is not None:
            # their states laid out anew as they start again
            self.rolling.memory_format = formats[layout]
            self.rolling.reset()
        self.intent_layout = layout

    def _intent_work(self, rolling):
        # a frame's intention work as the engine runs it: the frame's projection, its
        # window's last step and the other windows' steps (with lookahead, in their thread),
        # on rolling windows under way; with no windows to roll (T = 1), the whole window
        head = self.model.intent
        tap = torch.zeros((1, self.detector.tap_channels) + tuple(self.detector.grid),
                          device=self.device).contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            # [1, 4 * hidden, H', W'], a change from a frame before as a stream's frames have
            x_gates = head.input_gates(tap, tap)
            if rolling is None:
                logits = head.forward_gates(x_gates.unsqueeze(1))
            else:
                frame = rolling.frame + 1
                logits = head.readout(rolling.finish(x_gates, frame))
                if self.lookahead:
                    self.ahead_pool.submit(self._advance, x_gates, frame, rolling).result()
                else:
                    rolling.roll(x_gates, frame)
            logits.cpu()  # waits for a GPU

    def _scratch_windows(self, memory_format):
        # windows under way for _intent_work, of this layout, all but one step taken
        if self.rolling is None:
            return None
        t = self.gates.capacity
        rolling = RollingWindows(self.model.intent, t, self.rolling.batch, memory_format)
        x_gates = torch.zeros((1,) + tuple(self.gates.data.shape[1:]), device=self.device)
        x_gates = x_gates.contiguous(memory_format=memory_format)
        with torch.inference_mode():
            for frame in range(1, t):
                rolling.roll(x_gates, frame)
        return rolling

    def _choose_layout(self, rounds):
        times = {'nchw': [], 'channels_last': []}
        formats = {'nchw': torch.contiguous_format, 'channels_last': torch.channels_last}
        scratch = {}
        for index in range(2 * rounds + 2):
            layout = ('nchw', 'channels_last')[index % 2]
            self._set_layout(layout)
            if layout not in scratch:
                scratch[layout] = self._scratch_windows(formats[layout])
            start = time.perf_counter()
            self._intent_work(scratch[layout])
            if index >= 2:  # one of each way first, untimed
                times[layout].append(time.perf_counter() - start)
        self.layout_ms = {name: 1e3 * statistics.median(values)
                          for name, values in times.items()}
        self._set_layout(min(self.layout_ms, key=self.layout_ms.get))

    def warm_up(self, choose_heads=False, rounds=5, choose_layout=False):
        """
        Run a window of blank frames through every path a frame may take, then reset.

        The first frames of each thread allocate its working memory and oneDNN's kernels;
        here they do so before the camera's first frame, and the resident set stays flatter
        after. With ``lookahead`` that includes ``rounds`` frames with the windows rolled
        inline (:attr:`inline_rolls`) each way the heads may run.
        Call it from the thread that will call :meth:`process`, and load the model and build
        the engine there too: parallel torch work on a second thread gives the process a
        second OpenMP pool, and libgomp, managing more threads than cores, then throttles its
        spin-waits. The frames were measurably slower (the trunk about 30% in one
        measurement, 60% in another, BENCHMARKS.md).

        :param choose_heads: with ``parallel``, also time frames with the heads in parallel
            (each on one thread) and one after the other (on all of them), alternately, and
            keep the faster (:attr:`heads_parallel`). With ``lookahead`` a frame's intention
            is one step: where the detector's rest is much longer, it runs faster on all the
            threads than beside that step. Without, on a CPU with AVX2 alone, the two heads
            on one thread each ran slower than in series on both (BENCHMARKS.md, session
            26). The choice stays open: later frames keep a running mean of the heads' time
            the chosen way, the ``RECHECK_EVERY``-th times them the other way, and the faster
            way is kept. A recheck that keeps the choice doubles the frames to the next, up to
            ``RECHECK_MAX``; a change of the choice brings them back to ``RECHECK_EVERY``
        :param rounds: frames timed each way
        :param choose_layout: with ``optimize``, first time a frame's intention work (with
            ``lookahead``, the steps ahead and the frame's own step) with the ConvLSTM NCHW
            and channels-last, alternately, ``rounds`` times each, and keep the faster
            (:attr:`intent_layout`, the medians in :attr:`layout_ms`). The outputs are the
            same either way, within float rounding. With the cells' convolutions packed
            there is nothing to choose, and nothing is timed
        :returns: ``{'parallel_ms', 'serial_ms'}``, the medians of the heads' time (the
            ``heads`` stage: the detector's rest and the intention, with their hand-offs),
            when heads were chosen, else ``None``
        """
        if choose_layout and self.optimize and not self.packed_intent_layers:
            self._drop_ahead()  # no steps of an earlier frame may run while the format changes
            self._choose_layout(rounds)
        height, width = self.detector.input_size
        frame = torch.zeros((height, width, 3), dtype=torch.uint8).numpy()
        for _ in range(self.ring.capacity + 1):
            self.process(frame)
            self.wait_ahead()
        if self.trunk_pool is not None:
            self.trunk_pool.submit(self._trunk, frame, {}).result()
        chosen = None
        if choose_heads and self.head_pools is not None:
            self._choosing = False
            times = {True: [], False: []}
            for index in range(2 * rounds + 2):
                self.heads_parallel = index % 2 == 0
                begin, end = self.process(frame).timings['heads']
                if index >= 2:  # one frame of each way first, untimed
                    times[self.heads_parallel].append(end - begin)
                self.wait_ahead()
            chosen = {'parallel_ms': 1e3 * statistics.median(times[True]),
                      'serial_ms': 1e3 * statistics.median(times[False])}
            self.heads_parallel = chosen['parallel_ms'] <= chosen['serial_ms']
            # the frames go on timing the heads, and now and then one runs them the other
            # way: the running means start from these medians
            self.costs['heads_parallel'] = chosen['parallel_ms'] / 1e3
            self.costs['heads_series'] = chosen['serial_ms'] / 1e3
            self._choosing, self._since_other = True, 0
            self._recheck_every = RECHECK_EVERY
        if self.lookahead:
            # frames back to back roll the windows inline: that path too, each way the heads
            # may run. Its thread allocates the windows' states there, and the heads in
            # parallel put it on the intention's head thread (27 and 44 MB more resident in one
            # measurement, BENCHMARKS.md). The heads' means stay as timed; the
            # inline roll's, which the way back to the background weighs, is that of the
            # heads' kept way
            choosing, self._choosing = self._choosing, False
            kept = self.heads_parallel
            for parallel in (not kept, kept) if self.head_pools is not None else (kept,):
                self.heads_parallel = parallel
                self.costs['roll_inline'] = None
                for _ in range(rounds):
                    self.inline_rolls, self._in_a_row = True, 0
                    self.process(frame)
            self.heads_parallel, self._choosing = kept, choosing
        # the warm-up's frames waited for their steps ahead: the camera's decide from here
        self._start_roll_choice()
        self.reset()
        return chosen

    def _trunk(self, image, timings):
        with torch.inference_mode():
            start = time.perf_counter()
            x = preprocess(image, self.detector.input_size, self.device)
            if self.optimize:
                x = x.contiguous(memory_format=torch.channels_last).to(self.dtype)
            tap, cache = self.detector.trunk(x)
            if self.optimize:
                # the intention stage pushes this frame's projection: the window is full
                # then if it holds all but one frame now
                ready = len(self.gates) + 1 >= self.gates.capacity
            else:
                if self.model.intent.motion:
                    # the frame the push overwrites comes before the window's first
                    self._before = self.ring.data[self.ring.next].clone() \
                        if self.ring.full else None
                self.ring.push(tap[0])
                ready = self.ring.full
            timings['trunk'] = (start, time.perf_counter())
            window = self.ring.ordered() if ready and not self.optimize else None
        return tap, cache, ready, window

    def process(self, image, source_size=None):
        """
        Process one frame.

        :param image: ``[H, W, 3]`` uint8 RGB, any size (boxes come back in its pixels)
        :param source_size: ``(height, width)`` of the frame ``image`` was decoded or scaled
            from, to give boxes in its pixels instead (``None``: the image's own)
        :returns: a :class:`FrameResult`
        :raises ValueError: when the image is not ``[H, W, 3]`` uint8, or ``source_size`` is
            not two positive sides
        :warns RuntimeWarning: once, when it runs on another thread than the one that built
            the engine (see :meth:`warm_up`)
        """
        if not self._thread_warned and threading.get_ident() != self._built_on:
            self._thread_warned = True
            warnings.warn('StreamingEngine.process runs on another thread than the one that '
                          'built the engine: torch work on two threads gives OpenMP two thread '
                          'pools, and each frame may be much slower (load the model and build '
                          'the engine on the thread that runs the frames)', RuntimeWarning,
                          stacklevel=2)
        if source_size is None:
            source_size = image.shape[:2]
        elif len(source_size) != 2 or min(source_size) < 1:
            raise ValueError(f'source_size must be (height, width), got {source_size!r}')
        timings = {}
        beside = False
        if self.lookahead:
            self._choose_rolls()
        if self._ahead is not None and not self._ahead.done():
            beside = self._trunk_beside_pays()
            if beside:
                # the steps ahead run at the lowest priority: the trunk takes a thread of
                # its own beside them, and the intention stage waits for them before its one
                # step
                trunk = self.trunk_pool.submit(self._trunk, image, timings)
                tap, cache, ready, window = trunk.result()
            else:
                start = time.perf_counter()
                futures_wait([self._ahead])
                timings['ahead_wait'] = (start, time.perf_counter())
        if not beside:
            tap, cache, ready, window = self._trunk(image, timings)
        self._learn('trunk_beside' if beside else 'trunk', timings['trunk'])
        jobs = [('detector', self.detector.rest, cache)]
        if self.optimize:
            jobs.append(('intent', self._intent_from_gates, tap))
        elif ready:
            jobs.append(('intent', self._intent_head, window))
        parallel = self.head_pools is not None and self.heads_parallel
        # frames of a full window whose steps ahead were done before their trunk (so their
        # intention stage cannot wait for them either) time the heads
        settled = self._choosing and ready and not beside and 'ahead_wait' not in timings
        if settled:
            self._since_other += 1
            if self._since_other >= self._recheck_every:  # now and then, the other way once
                self._since_other, parallel = 0, not parallel
        start = time.perf_counter()
        if parallel:
            futures = [self.head_pools[name].submit(self._timed, name, timings, fn, arg)
                       for name, fn, arg in jobs]
            outputs = [future.result() for future in futures]
        else:
            outputs = [self._timed(name, timings, fn, arg) for name, fn, arg in jobs]
        timings['heads'] = (start, time.perf_counter())
        if settled:
            # the heads' time each way, from frames that did not wait for the steps ahead:
            # the chosen way's running mean, and the other way's last recheck as it is (a
            # choice made on a busy start heals at the next recheck); the faster is kept
            name, was = 'heads_parallel' if parallel else 'heads_series', self.heads_parallel
            if parallel == was:
                self._learn(name, timings['heads'])
            else:
                self.costs[name] = timings['heads'][1] - timings['heads'][0]
            self.heads_parallel = self.costs['heads_parallel'] <= self.costs['heads_series']
            if self.heads_parallel != was:  # a new choice: the other way soon again
                self._recheck_every = RECHECK_EVERY
            elif parallel != was:  # a recheck that kept it: the next one later
                self._recheck_every = min(2 * self._recheck_every, RECHECK_MAX)
        if self._ahead_span is not None:
            timings['ahead'], self._ahead_span = self._ahead_span, None  # ran before this frame
            self._learn('ahead', timings['ahead'])
        if self._ahead_wait is not None:
            timings['ahead_wait'], self._ahead_wait = self._ahead_wait, None
        if self._roll_span is not None:  # inside the intention stage
            timings['roll_inline'], self._roll_span = self._roll_span, None
        with torch.inference_mode():
            start = time.perf_counter()
            detections = detections_from_raw(outputs[0], self.detector, tuple(source_size),
                                             self.conf_threshold, self.nms_threshold,
                                             self.max_detections)
            is_ped = detections.labels == self.pedestrian_class
            cells = detections.cells[is_ped]
            if ready:
                p_cross = associate(cells, intention_probs(outputs[1].float())[0]).cpu().tolist()
            else:
                p_cross = [math.nan] * int(cells.shape[0])
            records = tuple(
                PedestrianRecord(tuple(box), score, p, self._intent_label(p), tuple(cell))
                for box, score, p, cell in zip(detections.boxes[is_ped].cpu().tolist(),
                                               detections.scores[is_ped].cpu().tolist(),
                                               p_cross, cells.cpu().tolist()))
            timings['associate'] = (start, time.perf_counter())
        if self.lookahead and not self.inline_rolls:
            self._schedule_ahead()
        self._last_end = time.perf_counter()
        return FrameResult(records, detections, ready, len(self.ring), timings)

    def _start_roll_choice(self):
        # where the windows roll, in the background, and the state _choose_rolls keeps
        self.inline_rolls = False
        self._in_a_row = 0  # frames in a row that argue for the other way
        self._inline_frames = 0  # frames in a row rolled inline
        self._trial_after = TRIAL_AFTER  # inline frames in a row before a trial
        self._trial = None  # frames since a trial went to the background (None: no trial)
        self._last_end = None  # when the last frame's result came out, perf_counter seconds

    def _choose_rolls(self):
        # as a frame comes: background steps that are still under way argue for inline rolls;
        # inline, an idle time since the last frame that, with the inline roll moved out of
        # the frame, would have left the background steps their time (their last running
        # mean, from before the switch) argues for the background
        if self.inline_rolls:
            self._inline_frames += 1
            if self._inline_frames > self._trial_after:  # a trial of the background
                self.inline_rolls, self._in_a_row, self._trial = False, 0, 0
                return
            idle = None if self._last_end is None else time.perf_counter() - self._last_end
            other = idle is not None and self.costs['ahead'] is not None and \
                idle + (self.costs['roll_inline'] or 0.0) > self.costs['ahead']
        else:
            other = self._ahead is not None and not self._ahead.done()
            if self._trial is not None:
                self._trial += 1
                if self._trial > TRIAL_FRAMES:  # it held: the steps ahead have their time
                    self._trial, self._trial_after = None, TRIAL_AFTER
        self._in_a_row = self._in_a_row + 1 if other else 0
        if self._in_a_row >= SWITCH_AFTER:
            if self.inline_rolls:  # back by the rule: it works, the trials start over
                self._trial_after = TRIAL_AFTER
            elif self._trial is not None:  # a trial that failed: the next one later
                self._trial, self._trial_after = None, min(2 * self._trial_after, TRIAL_MAX)
            self.inline_rolls, self._in_a_row, self._inline_frames = not self.inline_rolls, 0, 0

    def _intent_label(self, p_cross):
        if math.isnan(p_cross):
            return INTENT_UNKNOWN
        return INTENT_CROSSING if p_cross >= self.intent_threshold else INTENT_NOT_CROSSING


# glibc's allocator thresholds for the commands that run batches (train, eval, baseline):
# under its dynamic regime every block over 32 MiB is mmapped and unmapped again on free, so
# each batch faults its largest maps in afresh (edge16's first conv over a batch of 8 frames
# is 59 MB). An elementwise op over such a map took 25-30 ms that way on this project's CPU,
# and 9-11 ms from the heap
BATCH_MALLOC = {'mmap_threshold': 1 << 30, 'trim_threshold': 1 << 30}


def pin_malloc(libc=None, mmap_threshold=32 << 20, trim_threshold=64 << 20):
    """
    Fix glibc's mmap and trim thresholds, so a process running the engine has one regime.

    The node calls it first thing, and ``pedmtl bench`` too, so that the benchmark measures
    frames as the node runs them (a few per cent faster in the trunk than under glibc's
    dynamic thresholds, in BENCHMARKS.md).

    Frames allocate and free blocks of several MB (about 17 MB in the soak; which tensor was
    not traced). glibc serves such a block with mmap and returns it on free, until a free
    raises its dynamic mmap threshold; from then on the block lives on the heap and stays
    resident. That step came at a random time in a 10-minute soak (+17 MB, 5.8%, at 144 s),
    which reads like growth. Fixed thresholds switch the dynamic adjustment off and keep
    such blocks on the heap from the first frame, so warm-up reaches the high-water mark.

    ``pedmtl train``, ``eval`` and ``baseline`` call it too, with thresholds over their
    batches' largest blocks (:data:`BATCH_MALLOC`).

    :param libc: the C library (``None``: load glibc; a parameter for tests)
    :param mmap_threshold: bytes from which an allocation is mmapped (32 MiB by default)
    :param trim_threshold: free bytes at the heap top before it is given back (64 MiB)
    :returns: whether both thresholds were set (``False`` without glibc, or where it refused)
    :raises ValueError: for a threshold outside ``1 .. 2**31 - 1`` (``mallopt`` takes a C
        ``int``: a larger value would wrap, and 4 GiB would set 0)
    """
    for name, value in (('mmap_threshold', mmap_threshold), ('trim_threshold', trim_threshold)):
        if not 0 < value < 1 << 31:
            raise ValueError(f'{name} must be in 1 .. 2**31 - 1 (a C int), got {value}')
    if libc is None:
        try:
            libc = ctypes.CDLL('libc.so.6')
        except OSError:
            return False
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    return bool(libc.mallopt(m_mmap_threshold, mmap_threshold) and
                libc.mallopt(m_trim_threshold, trim_threshold))
