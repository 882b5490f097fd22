"""
Training, written as one readable loop (in the manner of nanoGPT).

Three modes, as in the paper:

- ``detector``: YOLOv2 on single frames, 4 classes, region loss; with ``freeze_trunk``
  only the layers after the tapped conv train, so the head of ``--init`` stays valid;
- ``auxiliary``: the detector (from ``--init``) frozen, only the ConvLSTM head trains on
  windows of tapped features, which are computed once and cached;
- ``multitask``: end to end, region loss on each window's last frame plus the intention loss.

A run directory holds ``last.safetensors`` (with the optimiser state, for ``--resume``),
``best.safetensors`` (lowest validation loss), ``metrics.csv`` and ``curves.png``. With
``--ema`` validation scores a moving average of the weights, which ``best.safetensors``
holds; ``last.safetensors`` holds the trained weights and the average beside them. Shuffling
and augmentation are seeded per epoch, so a resumed run repeats an uninterrupted one.

Multi-GPU: ``torchrun --nproc_per_node=N -m pedmtl_ros.cli train ROOT --device cuda ...``
runs PyTorch DDP (on the CPU, ``gloo``), each rank on an equal share of every epoch's batches
(:func:`rank_share`), validating on its share of the validation samples; the losses are the
means over all ranks, and rank 0 writes the run.
"""

import copy
import csv
from dataclasses import asdict, dataclass, replace
import json
import math
import os
from pathlib import Path

import numpy as np
from pedmtl_ros.checkpoint import load_checkpoint, save_checkpoint
from pedmtl_ros.config import ANCHOR_ASSIGNMENTS, preset
from pedmtl_ros.data import pie
from pedmtl_ros.data.frames import (default_cache_dir, detection_samples, frame_before,
                                    frame_step, FrameCache, split_videos, video_targets,
                                    window_frames, window_samples)
from pedmtl_ros.data.store import disk_tensor
from pedmtl_ros.engine import prepare_detector
from pedmtl_ros.errors import InputError
from pedmtl_ros.model import onednn
from pedmtl_ros.model.convlstm import transfer_head
from pedmtl_ros.model.loss import intention_loss, region_loss, RegionLossConfig
from pedmtl_ros.model.multitask import MultitaskNet
from pedmtl_ros.progress import Progress
import torch

MODES = ('detector', 'auxiliary', 'multitask')
SCHEDULES = ('constant', 'cosine')


@dataclass(frozen=True)
class TrainConfig:
    """
    Hyper-parameters of a run (stored in its checkpoints).

    :param mode: ``detector``, ``auxiliary`` or ``multitask``
    :param preset: ``paper`` or ``edge``
    :param fps: the training frame rate; windows are ``seq_len`` frames at this rate
    :param epochs: the most epochs
    :param batch_size: samples per step
    :param lr: Adam learning rate
    :param weight_decay: AdamW's decoupled weight decay (each step shrinks the trained
        weights by the fraction ``lr * weight_decay``)
    :param patience: epochs without validation improvement before stopping
    :param seed: the seed of initialisation, shuffling and augmentation
    :param tap_layer: the conv layer feeding the ConvLSTM (``None``: the init checkpoint's,
        else 18)
    :param steps_per_epoch: cap on steps per epoch (0: every sample once); a cap over one
        pass gives one pass, and the run logs so
    :param val_samples: cap on validation samples (0: all)
    :param intent_weight: weight of the intention loss in multitask mode
    :param schedule: ``constant`` learning rate, or ``cosine`` decay to 0 over the run's
        steps
    :param lstm_hidden: ConvLSTM widths of a fresh head (``None``: the init checkpoint's or
        the preset's)
    :param lstm_kernel: ConvLSTM kernel of a fresh head (``None``: as ``lstm_hidden``)
    :param lstm_input_kernel: the kernel of a fresh head's first input convolution (``None``:
        as ``lstm_hidden``; 0: ``lstm_kernel``)
    :param lstm_deep_input_kernel: the kernel of a fresh head's deeper input convolutions
        (``None``: as ``lstm_hidden``; 0: ``lstm_kernel``)
    :param lstm_motion: whether a fresh head's first layer takes each tapped map's change
        from the frame before beside it (``None``: as ``lstm_hidden``)
    :param lstm_coords: whether a fresh head's first layer takes each cell's column and row
        beside the tapped maps (``None``: as ``lstm_hidden``)
    :param keep_head: a fresh head, made because a head setting differs from the init
        checkpoint's, starts from that checkpoint's head where the shapes allow
        (:func:`~pedmtl_ros.model.convlstm.transfer_head`) instead of at random
    :param fresh_head: start the head at random even where the init checkpoint's head has
        every head setting of the run (which it otherwise keeps, and trains on from)
    :param intent_pool: the tapped-map pooling of a fresh head (``None``: as
        ``lstm_hidden``)
    :param flip_windows: mirror each training window of the ``auxiliary`` and ``multitask``
        modes, all its frames and their boxes, with probability 1/2 (the ``detector`` mode's
        frames always are); ``auxiliary`` then taps the mirrored frames too, twice the frames
    :param window_stride: samples between the starts of a track's training windows
        (``auxiliary``, ``multitask``; 0: the PIE protocol's 7, as validation keeps): 1 gives
        about 7 times the windows, each shifted by one sample from the last
    :param iou_weight: weight of the region loss's ``1 - GIoU`` box term
        (:class:`~pedmtl_ros.model.loss.RegionLossConfig`; 0: Darknet's loss)
    :param anchor_assignment: the model's
        :attr:`~pedmtl_ros.config.ModelConfig.anchor_assignment`, ``best`` or ``free``
        (``None``: the init checkpoint's, else ``best``), recorded in its checkpoints
    :param device: ``cpu`` or ``cuda``
    :param amp: bfloat16 autocast on the CPU as well (on CUDA it is always on): the
        convolutions run on the matrix units of CPUs that have them (AMX), and the edge16
        detector's step takes about 0.6 of its float32 time on this project's CPU; a CPU
        without AMX or AVX-512 BF16 emulates bfloat16 (7–8 times the float32 step on one
        with AVX2 alone), and the run warns of it
    :param cache_dir: where decoded frames are cached
    :param ema: the decay of an exponential moving average of the trained module's weights
        (:class:`WeightAverage`), which validation scores and ``best.safetensors`` holds
        (0: none; the trained weights themselves)
    :param freeze_trunk: ``detector`` mode from a trained checkpoint: train only the layers
        after the tapped conv (:meth:`~pedmtl_ros.model.yolov2.YOLOv2.freeze_trunk`). The
        trunk, its batch-norm statistics and the ConvLSTM head keep the init checkpoint's
        weights, so its head reads the same tapped maps as before and stays valid. The frozen
        trunk runs as the optimized engine runs it, without gradients
    """

    mode: str
    preset: str = 'edge'
    fps: float = 10.0
    epochs: int = 20
    batch_size: int = 8
    lr: float = 1e-3
    weight_decay: float = 5e-4
    patience: int = 5
    seed: int = 0
    tap_layer: int = None
    steps_per_epoch: int = 0
    val_samples: int = 0
    intent_weight: float = 1.0
    schedule: str = 'constant'
    lstm_hidden: tuple = None
    lstm_kernel: int = None
    lstm_input_kernel: int = None
    lstm_deep_input_kernel: int = None
    lstm_motion: bool = None
    lstm_coords: bool = None
    keep_head: bool = False
    fresh_head: bool = False
    intent_pool: int = None
    flip_windows: bool = False
    window_stride: int = 0
    iou_weight: float = 0.0
    anchor_assignment: str = None
    device: str = 'cpu'
    amp: bool = False
    cache_dir: str = ''
    ema: float = 0.0
    freeze_trunk: bool = False

    def __post_init__(self):
        """
        Check the values.

        :raises ValueError: for an unknown mode or schedule, a non-positive size, or a value out
            of range or in contradiction with another
        """
        if self.mode not in MODES:
            raise ValueError(f'mode must be one of {MODES}, got {self.mode!r}')
        if self.schedule not in SCHEDULES:
            raise ValueError(f'schedule must be one of {SCHEDULES}, got {self.schedule!r}')
        if self.lstm_hidden is not None:
            object.__setattr__(self, 'lstm_hidden', tuple(int(h) for h in self.lstm_hidden))
        if self.epochs < 1 or self.batch_size < 1 or not self.lr > 0:
            raise ValueError('epochs, batch_size and lr must be positive')
        if not self.iou_weight >= 0:
            raise ValueError(f'iou_weight must be >= 0, got {self.iou_weight}')
        if self.anchor_assignment not in (None,) + ANCHOR_ASSIGNMENTS:
            raise ValueError(f'anchor_assignment must be one of {ANCHOR_ASSIGNMENTS}, got '
                             f'{self.anchor_assignment!r}')
        if self.window_stride < 0:
            raise ValueError(f'window_stride must be >= 0, got {self.window_stride}')
        if not self.weight_decay >= 0:
            raise ValueError(f'weight_decay must be >= 0, got {self.weight_decay}')
        if self.fresh_head and self.keep_head:
            raise ValueError('fresh_head and keep_head contradict each other: choose one')
        if not 0 <= self.ema < 1:
            raise ValueError(f'ema must lie in [0, 1), got {self.ema}')
        if self.freeze_trunk and self.mode != 'detector':
            raise ValueError(f'freeze_trunk is a detector-mode option; {self.mode} mode '
                             'trains the head on a frozen detector or both end to end')
        frame_step(self.fps)


def stale_epochs(history):
    """
    Count the epochs since validation last improved, as the loop counts them for patience.

    :param history: a run's rows, oldest first, each with ``val_loss``
    :returns: the epochs at the end of ``history`` whose validation loss was not below every
        one before it (0 for no history)
    """
    best, stale = math.inf, 0
    for row in history:
        stale = 0 if row['val_loss'] < best else stale + 1
        best = min(best, row['val_loss'])
    return stale


def learning_rate(config, progress):
    """
    Give the learning rate at a point of the run.

    :param config: a :class:`TrainConfig`
    :param progress: epochs done, fractional (``epoch + step / steps``)
    :returns: ``config.lr``, or for ``cosine`` ``lr * (1 + cos(pi * progress / epochs)) / 2``
    """
    if config.schedule == 'constant':
        return config.lr
    return config.lr * 0.5 * (1.0 + math.cos(math.pi * progress / config.epochs))


def assignment_order(hidden):
    """
    Order a frame's boxes for the anchor assignment: the visible ones first.

    With ``free`` assignment a box's anchor depends on the boxes before it. The region loss
    sees only the visible boxes, so the intention loss, and the protocol's oracle association,
    list them first, in the same order, and the hidden ones after: every visible pedestrian
    then has the cell and anchor its detection trains.

    :param hidden: ``[M]`` bool, the fully occluded boxes
    :returns: ``[M]`` indices into the frame's boxes
    """
    hidden = np.asarray(hidden, bool)
    return np.concatenate([np.flatnonzero(~hidden), np.flatnonzero(hidden)])


def _targets(video, frame, flip, visible_only=False, visible_first=False):
    if visible_only:
        keep = np.flatnonzero(~video.hidden[frame])
    elif visible_first:
        keep = assignment_order(video.hidden[frame])
    else:
        keep = np.arange(len(video.labels[frame]))
    boxes = torch.from_numpy(np.array(video.boxes[frame][keep]))
    if flip:
        boxes = torch.stack([1 - boxes[:, 2], boxes[:, 1], 1 - boxes[:, 0], boxes[:, 3]], 1)
    return {'boxes': boxes, 'labels': torch.from_numpy(video.labels[frame][keep]),
            'intent': torch.from_numpy(video.intent[frame][keep])}


def _image(cache, video, frame, flip, gain):
    rgb = np.asarray(cache.frame(video.set_id, video.video_id, frame))
    x = torch.from_numpy(rgb[:, ::-1].copy() if flip else rgb.copy())
    # [H, W, 3] -> [3, H, W]
    return (x.permute(2, 0, 1).float() * (gain / 255.0)).clamp_(0, 1)


def clip_frames(last, step, seq, motion):
    """
    List the video frames a window's network input reads, oldest first.

    :param last: the window's last video frame
    :param step: source frames between a window's frames
    :param seq: frames per window
    :param motion: the head takes each frame's change from the frame before
        (:attr:`~pedmtl_ros.config.ModelConfig.lstm_motion`), so the frame before the first
        comes first (:func:`~pedmtl_ros.data.frames.frame_before`)
    :returns: ``seq`` frames, or ``seq + 1`` with ``motion``
    """
    frames = window_frames(last, step, seq)
    return [frame_before(last, step, seq)] + frames if motion else frames


def tap_keys(samples, step, seq, flip_windows, motion=False):
    """
    List the frames an ``auxiliary`` run taps once: every frame of every window.

    :param samples: ``{split: [(video, last frame, ...), ...]}``, the windows
    :param step: source frames between a window's frames
    :param seq: frames per window
    :param flip_windows: the training windows may be mirrored, so their frames are tapped
        mirrored as well (validation windows never are)
    :param motion: each window's frame before its first is tapped too (:func:`clip_frames`)
    :returns: sorted ``(split, video, frame, mirrored)`` keys, each once
    """
    keys = set()
    for split, windows in samples.items():
        flips = (False, True) if flip_windows and split == 'train' else (False,)
        keys.update((split, v, frame, flip) for v, f, *_ in windows
                    for frame in clip_frames(f, step, seq, motion) for flip in flips)
    return sorted(keys)


def rank_share(items, rank, world):
    """
    Give one DDP rank its share of an epoch's batches, every rank as many.

    Each of a DDP step's collectives waits for every rank, so a rank with one batch more
    would pair its extra step with another rank's next collective, and the run would
    desynchronise. Where the batches do not divide, the first ones run again at the end
    (as PyTorch's ``DistributedSampler`` pads).

    :param items: the epoch's batches, in order
    :param rank: this rank, ``0 <= rank < world``
    :param world: the number of ranks
    :returns: every ``world``-th item from ``rank`` of the list padded to a multiple of
        ``world``: ``ceil(len(items) / world)`` items (the list itself for one rank)
    :raises ValueError: for a rank outside ``[0, world)``
    """
    if not 0 <= rank < world:
        raise ValueError(f'rank must lie in [0, {world}), got {rank}')
    if world == 1 or not items:
        return list(items)
    count = math.ceil(len(items) / world) * world
    return [items[i % len(items)] for i in range(rank, count, world)]


def _all_mean(total, count, world, device):
    # the mean over every rank's samples: the sums and counts summed across ranks (on the
    # ranks' device: NCCL reduces CUDA tensors only)
    if world > 1:
        both = torch.tensor([float(total), float(count)], dtype=torch.float64, device=device)
        torch.distributed.all_reduce(both)
        total, count = both.tolist()
    return total / max(count, 1)


class WeightAverage:
    """
    An exponential moving average of a module's weights, as YOLO trainers keep one.

    It averages every floating-point tensor of the module's state dict, the batch-norm
    statistics as well as the parameters. Early updates weigh the new weights more: after
    ``n`` updates the next uses the decay ``min(decay, (1 + n) / (10 + n))``, so the initial
    weights keep under 1e-6 of the average after 30 updates, where a fixed decay of 0.995
    would keep 0.86 of it.

    :param module: the trained module
    :param decay: the most each update keeps of the average, in ``[0, 1)``
    :param updates: updates done before (a resumed run's)
    :param shadow: the average so far, ``{state-dict key: tensor}`` (``None``: the module's
        weights now)
    """

    def __init__(self, module, decay, updates=0, shadow=None):
        """Start the average at the module's weights, or at a stored one."""
        self.decay, self.updates = decay, updates
        state = module.state_dict()
        if shadow is None:
            shadow = {key: value.detach().clone() for key, value in state.items()
                      if value.is_floating_point()}
        self.shadow = {key: shadow[key].to(state[key].device) for key in shadow}

    def rate(self):
        """
        Give the decay the next update uses.

        :returns: ``min(decay, (1 + n) / (10 + n))`` after ``n`` updates
        """
        return min(self.decay, (1 + self.updates) / (10 + self.updates))

    @torch.no_grad()
    def update(self, module):
        """
        Move the average towards the module's weights after an optimiser step.

        :param module: the trained module
        """
        keep = self.rate()
        for key, value in module.state_dict().items():
            if key in self.shadow:
                self.shadow[key].lerp_(value.detach(), 1.0 - keep)
        self.updates += 1

    @torch.no_grad()
    def swap(self, module):
        """
        Exchange the module's weights and the average, in place: twice restores both.

        :param module: the trained module
        """
        for key, value in module.state_dict().items():
            if key in self.shadow:
                held = value.detach().clone()
                value.copy_(self.shadow[key])
                self.shadow[key].copy_(held)


def engine_copy(detector, batch, device):
    """
    Copy a frozen detector as the optimized engine runs it, for its trunk's outputs.

    Batch norm is folded, the layout channels-last and the convolutions packed for oneDNN
    (:func:`~pedmtl_ros.engine.prepare_detector`): 2.3 times as fast here as the training
    model's trunk, and within 1e-5 of it. The detector itself is not changed.

    :param detector: a :class:`~pedmtl_ros.model.yolov2.YOLOv2`
    :param batch: the frames per call it is packed for
    :param device: the device it runs on
    :returns: the copy, float32, in eval mode
    """
    fast = copy.deepcopy(detector).eval()
    prepare_detector(fast, torch.float32, (batch, 3) + tuple(fast.input_size), device)
    return fast


class DetectorRest(torch.nn.Module):
    """The layers of a detector after its tapped conv, as a module that DDP can wrap."""

    def __init__(self, detector):
        """
        Wrap a detector.

        :param detector: a :class:`~pedmtl_ros.model.yolov2.YOLOv2` with a tapped conv
        """
        super().__init__()
        self.detector = detector

    def forward(self, cache):
        """
        Finish the detector.

        :param cache: the trunk's outputs that the rest reads, ``{layer index: tensor}``, as
            :meth:`~pedmtl_ros.model.yolov2.YOLOv2.trunk` gives them
        :returns: raw region output ``[N, A * (5 + C), H, W]``
        """
        return self.detector.rest(cache)


def _optimizer_tensors(optimizer):
    state = optimizer.state_dict()
    tensors = {f'optim.{index}.{key}': value for index, slots in state['state'].items()
               for key, value in slots.items() if torch.is_tensor(value)}
    return tensors, state['param_groups']


def _restore_optimizer(optimizer, tensors, groups):
    state = {}
    for name, value in tensors.items():
        if name.startswith('optim.'):
            _, index, key = name.split('.', 2)
            state.setdefault(int(index), {})[key] = value
    optimizer.load_state_dict({'state': state, 'param_groups': groups})


def _plot_curves(path, rows):
    from pedmtl_ros.plotting import line_plot
    epochs = [r['epoch'] for r in rows]
    series = {'train loss': (epochs, [r['train_loss'] for r in rows]),
              'val loss': (epochs, [r['val_loss'] for r in rows])}
    line_plot(path, series, 'epoch', 'loss', 'training curves')


def train(root, out_dir, config, init=None, resume=None, log=print, head_from=None,
          epochs=None):
    """
    Run a training.

    :param root: a PIE-layout dataset root (real PIE or mini-PIE)
    :param out_dir: the run directory
    :param config: a :class:`TrainConfig`
    :param init: a checkpoint to start from (required for ``auxiliary``: the detector)
    :param resume: a run's ``last.safetensors`` to continue with the configuration stored
        in it (``config`` is then ignored)
    :param log: where progress lines go
    :param head_from: a checkpoint whose ConvLSTM head the head starts from, where the shapes
        allow (:func:`~pedmtl_ros.model.convlstm.transfer_head`), instead of ``init``'s
        (``keep_head``) or a fresh one: a trained head on a new detector
    :param epochs: with ``resume``, the epochs to run to in all, in place of the stored
        configuration's: a run of a constant schedule that ran all its epochs continues as if
        it had been started with that many (a cosine schedule's decay is set by its epochs,
        and a run that stopped early would have stopped there, so neither can)
    :returns: ``{'best_val_loss', 'epochs_run', 'best'}`` (the best checkpoint's path)
    :raises InputError: when the dataset lacks clips or annotations for a split
    :raises ValueError: for ``auxiliary`` or ``freeze_trunk`` without ``init``, ``head_from``
        with ``resume`` or ``fresh_head``, ``epochs`` without ``resume``, under a cosine
        schedule, not past the epochs run, or for a run that stopped early, or
        ``freeze_trunk`` with a head setting, ``fresh_head``, ``head_from`` or anchor
        assignment that differs from ``init``'s
    """
    # --- setup ---------------------------------------------------------------------------
    rank, world = int(os.environ.get('RANK', 0)), int(os.environ.get('WORLD_SIZE', 1))
    device = torch.device(config.device if config.device == 'cpu' else
                          f'cuda:{int(os.environ.get("LOCAL_RANK", 0))}')
    if world > 1:
        if device.type == 'cuda':
            torch.cuda.set_device(device)  # each rank's NCCL communicator on its own GPU
        torch.distributed.init_process_group('nccl' if device.type == 'cuda' else 'gloo')
    out_dir = Path(out_dir)  # made at the loop, so a refused run leaves no directory
    torch.manual_seed(config.seed)
    start_epoch, rows, best = 0, [], math.inf
    head = {key: getattr(config, key)
            for key in ('tap_layer', 'lstm_hidden', 'lstm_kernel', 'lstm_input_kernel',
                        'lstm_deep_input_kernel', 'lstm_motion', 'lstm_coords',
                        'intent_pool')
            if getattr(config, key) is not None}
    if resume and head_from:
        raise ValueError('head_from starts a run; a resumed run has its head already')
    if epochs is not None and not resume:
        raise ValueError("epochs overrides a resumed run's; a new run takes config.epochs")
    if head_from and config.fresh_head:
        raise ValueError('head_from and fresh_head contradict each other: choose one')
    head_source = None  # (a trained head the model's head starts from, the file it is in)
    if resume:
        loaded = load_checkpoint(resume)
        model = loaded['model']
        config = TrainConfig(**loaded['extra']['train_config'])
        start_epoch, rows = loaded['extra']['epoch'] + 1, loaded['extra']['history']
        best = loaded['extra']['best_val_loss']
        if epochs is not None:
            if config.schedule != 'constant':
                raise ValueError(f'a {config.schedule} schedule decays over its {config.epochs} '
                                 'epochs, so its run cannot be extended')
            if epochs <= start_epoch:
                raise ValueError(f'the run has done {start_epoch} epochs; epochs must exceed '
                                 f'that, got {epochs}')
            if stale_epochs(rows) >= config.patience:
                raise ValueError(f'the run stopped early after {start_epoch} epochs (no '
                                 f'validation improvement in {config.patience}), so there is '
                                 'no run to extend')
            config = replace(config, epochs=epochs)
    elif init:
        model = load_checkpoint(init)['model']
        changes = {key: value for key, value in head.items()
                   if getattr(model.config, key) != value}
        reassigned = config.anchor_assignment not in (None, model.config.anchor_assignment)
        if config.freeze_trunk and (changes or config.fresh_head or head_from or reassigned):
            # the head's tap, its weights and the slots it reads intention at stay init's
            raise ValueError(f"freeze_trunk keeps {init}'s head as it was trained: a changed "
                             'head setting, --fresh-head, --head-from or another anchor '
                             'assignment would not')
        if changes or config.fresh_head:
            # the same detector, tapped elsewhere or with another head: a fresh head
            fresh = MultitaskNet(replace(model.config, **changes))
            fresh.detector.load_state_dict(model.detector.state_dict())
            if config.keep_head:
                head_source = (model.intent, init)
            model = fresh
        if rank == 0 and config.mode != 'detector' and not (head_from or config.keep_head):
            log('head: fresh' if changes or config.fresh_head else
                f"head: {init}'s, whose settings match (--fresh-head starts one at random)")
    elif config.mode == 'auxiliary':
        raise ValueError('auxiliary training freezes a trained detector: pass --init CK')
    elif config.freeze_trunk:
        raise ValueError('freeze_trunk keeps a trained trunk: pass --init CK')
    else:
        model = MultitaskNet(preset(config.preset, **{'tap_layer': 18, **head}))
    if config.anchor_assignment and config.anchor_assignment != model.config.anchor_assignment:
        # the targets' assignment, not the network: the weights stay as they are
        model.config = replace(model.config, anchor_assignment=config.anchor_assignment)
    if head_from:  # it takes precedence over --keep-head's: one transfer
        head_source = (load_checkpoint(head_from)['model'].intent, head_from)
    if head_source is not None:
        taken = transfer_head(head_source[0], model.intent)
        if rank == 0:
            log(f'head: {len(taken)} of {len(model.intent.state_dict())} tensors '
                f'from {head_source[1]}')
    model.to(device)
    if config.mode == 'detector':
        # channels-last: oneDNN's convolutions and max_pool2d skip their layout reorders, and
        # the step takes about 15% less time on this project's CPU (checkpoints are saved
        # contiguous either way)
        model.detector.to(memory_format=torch.channels_last)
    if config.mode == 'auxiliary':
        model.freeze_detector()
    fast_trunk = None  # with freeze_trunk, the trunk as the optimized engine runs it
    if config.freeze_trunk:
        model.detector.freeze_trunk()
        # training runs this copy, never the trunk itself, so model.train() cannot move its
        # batch-norm statistics
        fast_trunk = engine_copy(model.detector, config.batch_size, device)
    dataset = pie.PieDataset(root)
    cache = FrameCache(dataset, config.cache_dir or default_cache_dir(),
                       model.detector.input_size, config.fps)
    step, seq = frame_step(config.fps), model.config.seq_len
    videos = {s: [video_targets(dataset, *sv) for sv in split_videos(dataset, s)]
              for s in ('train', 'val')}
    for split, found in videos.items():
        if not found:
            raise InputError(str(root), f'no {split} videos with clips and annotations')
    if config.mode == 'detector':
        samples = {s: detection_samples(videos[s], step) for s in videos}
    else:
        strides = {'train': config.window_stride or None, 'val': None}  # None: the protocol's
        samples = {s: window_samples(dataset, videos[s], s, step, seq, balance_seed=config.seed,
                                     stride=strides[s])
                   for s in videos}
    for split in samples:
        if not samples[split]:
            kind = 'frames' if config.mode == 'detector' else 'windows'
            raise InputError(str(root), f'no {split} {kind} to train on')
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    if resume:
        groups = loaded['extra']['optimizer_groups']
        _restore_optimizer(optimizer, loaded['tensors'], groups)
    # the module each mode trains: the detector (with freeze_trunk, the layers after its
    # tapped conv, from the trunk's outputs), the intention head, or both
    net = {'detector': DetectorRest(model.detector) if fast_trunk is not None else
           model.detector,
           'auxiliary': model.intent, 'multitask': model}[config.mode]
    # validation runs the module itself, each rank on its share, without DDP's collectives
    inner = net
    if world > 1:
        # a Darknet cfg may hold a layer no output reads: its parameters get no gradient
        net = torch.nn.parallel.DistributedDataParallel(net, find_unused_parameters=True)
    average = None  # the weights validation scores and best.safetensors holds, with --ema
    if config.ema:
        stored = ({key[len('ema.'):]: value for key, value in loaded['tensors'].items()
                   if key.startswith('ema.')} if resume else {})
        average = WeightAverage(inner, config.ema,
                                loaded['extra'].get('ema_updates', 0) if resume else 0,
                                stored or None)
    use_amp = device.type == 'cuda' or config.amp
    if rank == 0 and config.amp and device.type == 'cpu' and not onednn.bf16_native():
        log('warning: --amp on a CPU without AMX or AVX-512 BF16: bfloat16 is emulated here '
            'and slower than float32')
    anchors = model.detector.anchors
    free = model.config.anchor_assignment == 'free'
    motion = model.config.lstm_motion  # windows then read the frame before their first too
    box_loss = RegionLossConfig(iou_scale=config.iou_weight, free_anchors=free)

    stale = stale_epochs(rows)  # a resumed run's patience goes on counting where it stopped
    # a resumed run that ran all its epochs or stopped early has no epoch left to train
    finished = start_epoch >= config.epochs or stale >= config.patience
    if rank == 0 and finished:
        log(f'nothing to train: the run has done its epochs ({start_epoch} of {config.epochs})'
            if start_epoch >= config.epochs else
            f'nothing to train: the run stopped early after {start_epoch} epochs (no '
            f'validation improvement in {config.patience})')

    # --- tapped features of the frozen trunk, computed once (auxiliary) --------------------
    taps = {}
    if config.mode == 'auxiliary' and not finished:  # no taps for a run with nothing to train
        needed = tap_keys(samples, step, seq, config.flip_windows, motion)
        # within 1e-5 of the training model's trunk, far inside the float16 the taps are kept
        # in (1e-3)
        trunk = engine_copy(model.detector, 16, device)
        bar = Progress('tapping frozen trunk', len(needed)) if rank == 0 else None
        # every tap lives in one float16 tensor [len(needed), C_tap, H, W], made at the first
        # batch: kept one batch at a time, they left the heap fragmented between the trunk's
        # freed activations, and 216 videos' 7.7 GB of taps took 24 GB. The tensor is a
        # file in the cache directory (disk_tensor), so a set whose taps outgrow the RAM pages
        # them from disk instead of ending the run
        store = None
        with torch.no_grad():
            for i in range(0, len(needed), 16):
                chunk = needed[i:i + 16]
                x = torch.stack([_image(cache, videos[split][v], f, flip, 1.0)
                                 for split, v, f, flip in chunk]).to(device)
                tap, _ = trunk.trunk(x.contiguous(memory_format=torch.channels_last))
                if store is None:
                    store = disk_tensor(cache.dir, (len(needed),) + tuple(tap.shape[1:]),
                                        'tapped features')
                store[i:i + len(chunk)].copy_(tap)
                for offset, key in enumerate(chunk):
                    taps[key] = store[i + offset]
                if bar:
                    bar.update(len(chunk))
        if bar:
            bar.close()
            log(f'taps: {len(needed)} frames, {store.numel() * store.element_size() / 1e9:.2f} '
                f'GB in an unnamed file under {cache.dir}')
        del trunk

    def batch_loss(batch, split, epoch_rng, module):
        """Compute one batch's losses through ``module``; augmentation only on train batches."""
        flips = (epoch_rng.random(len(batch)) < 0.5) if split == 'train' else [False] * len(batch)
        gains = epoch_rng.uniform(0.75, 1.25, len(batch)) if split == 'train' else \
            [1.0] * len(batch)
        vids = videos[split]
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_amp):
            if config.mode == 'detector':
                x = torch.stack([_image(cache, vids[v], f, fl, g)
                                 for (v, f), fl, g in zip(batch, flips, gains)]).to(device)
                x = x.contiguous(memory_format=torch.channels_last)
                if fast_trunk is not None:
                    # float32, whatever the autocast: the frozen trunk's packed convolutions
                    with torch.no_grad(), torch.autocast(device.type, enabled=False):
                        x = fast_trunk.trunk(x)[1]  # the outputs the rest reads
                # fully occluded pedestrians are invisible: not detection targets
                targets = [_targets(vids[v], f, fl, visible_only=True)
                           for (v, f), fl in zip(batch, flips)]
                parts = region_loss(module(x).float(),
                                    [{k: t.to(device) for k, t in tg.items()} for tg in targets],
                                    anchors, box_loss)
                return parts['total'], {'det': parts['total'].item()}
            # a window is mirrored whole, or not at all
            mirror = [bool(fl) and config.flip_windows for fl in flips]
            # the visible boxes first, as the region loss lists them (assignment_order)
            targets = [{k: t.to(device)
                        for k, t in _targets(vids[v], f, fl, visible_first=free).items()}
                       for (v, f, _, _), fl in zip(batch, mirror)]
            if config.mode == 'auxiliary':
                # [N, T (+ 1 with motion: the frame before first), C_tap, H, W]
                window = torch.stack([torch.stack([taps[(split, v, frame, fl)]
                                                   for frame in clip_frames(f, step, seq,
                                                                            motion)])
                                      for (v, f, _, _), fl in zip(batch, mirror)])
                window = window.to(device).float()
                intent = module(window[:, -seq:], window[:, 0] if motion else None)
                loss, _ = intention_loss(intent.float(), targets, anchors, free)
                return loss, {'intent': loss.item()}
            # [N, T (+ 1 with motion), 3, H_in, W_in]
            clips = torch.stack([torch.stack([_image(cache, vids[v], frame, fl, g)
                                              for frame in clip_frames(f, step, seq, motion)])
                                 for (v, f, _, _), fl, g in zip(batch, mirror, gains)])
            clips = clips.to(device)
            raw, intent = module(clips[:, -seq:], clips[:, 0] if motion else None)
            visible = [{k: t.to(device) for k, t in _targets(vids[v], f, fl, True).items()}
                       for (v, f, _, _), fl in zip(batch, mirror)]
            det = region_loss(raw.float(), visible, anchors, box_loss)['total']
            aux, _ = intention_loss(intent.float(), targets, anchors, free)
            return det + config.intent_weight * aux, {'det': det.item(), 'intent': aux.item()}

    @torch.no_grad()
    def evaluate_split(split):
        model.eval()
        if world > 1:
            # the batch-norm statistics rank 0 saves: each rank's last step moved its own
            for buffer in inner.buffers():
                torch.distributed.broadcast(buffer, 0)
        rng = np.random.default_rng(config.seed)
        chosen = samples[split]
        if config.val_samples and len(chosen) > config.val_samples:
            chosen = [chosen[i] for i in sorted(rng.choice(len(chosen), config.val_samples,
                                                           replace=False))]
        chosen = chosen[rank::world]
        total, count = 0.0, 0
        for i in range(0, len(chosen), config.batch_size):
            loss, _ = batch_loss(chosen[i:i + config.batch_size], split, rng, inner)
            total += loss.item() * len(chosen[i:i + config.batch_size])
            count += len(chosen[i:i + config.batch_size])
        return _all_mean(total, count, world, device)  # the same on every rank: the same stop

    # --- the loop --------------------------------------------------------------------------
    out_dir.mkdir(parents=True, exist_ok=True)
    passes = math.ceil(len(samples['train']) / config.batch_size)  # batches in one pass
    if rank == 0 and config.steps_per_epoch > passes:
        log(f'steps_per_epoch {config.steps_per_epoch} is a cap over one pass '
            f'({passes} batches): each epoch is one pass')
    for epoch in range(start_epoch, config.epochs):
        if stale >= config.patience:  # a resumed run that had stopped early
            break
        epoch_rng = np.random.default_rng([config.seed, epoch])
        order = epoch_rng.permutation(len(samples['train']))
        batches = [order[i:i + config.batch_size]
                   for i in range(0, len(order), config.batch_size)]
        if config.steps_per_epoch:
            batches = batches[:config.steps_per_epoch]
        batches = rank_share(batches, rank, world)
        # the ranks share the shuffle; each other rank augments from a stream of its own
        aug_rng = epoch_rng if rank == 0 else np.random.default_rng([config.seed, epoch, rank])
        model.train()
        if config.mode == 'auxiliary':
            model.freeze_detector()
        bar = Progress(f'epoch {epoch + 1}/{config.epochs}', len(batches)) if rank == 0 else None
        losses = []
        for index, indices in enumerate(batches):
            for group in optimizer.param_groups:
                group['lr'] = learning_rate(config, epoch + index / len(batches))
            loss, _ = batch_loss([samples['train'][i] for i in indices], 'train', aug_rng, net)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 10.0)
            optimizer.step()
            if average:
                average.update(inner)
            losses.append(loss.item())
            if bar:
                bar.update()
        if bar:
            bar.close()
        if average:
            average.swap(inner)  # validation scores the average, and best.safetensors holds it
        val_loss = evaluate_split('val')
        train_loss = _all_mean(sum(losses), len(losses), world, device)
        row = {'epoch': epoch + 1, 'train_loss': train_loss, 'val_loss': val_loss,
               'lr': learning_rate(config, epoch)}
        rows.append(row)
        improved = val_loss < best
        best = min(best, val_loss)
        stale = 0 if improved else stale + 1
        if rank == 0:
            tensors, groups = _optimizer_tensors(optimizer)
            extra = {'train_config': asdict(config), 'epoch': epoch, 'history': rows,
                     'best_val_loss': best, 'optimizer_groups': groups, 'mode': config.mode}
            if improved:
                save_checkpoint(out_dir / 'best.safetensors', model, config.fps, extra)
        if average:
            average.swap(inner)  # the trained weights again, which last.safetensors resumes
        if rank == 0:
            if average:
                extra['ema_updates'] = average.updates
                tensors.update({f'ema.{key}': value for key, value in average.shadow.items()})
            save_checkpoint(out_dir / 'last.safetensors', model, config.fps, extra, tensors)
            with open(out_dir / 'metrics.csv', 'w', newline='') as handle:
                # one column order: a resumed run's rows come back from the checkpoint's
                # JSON metadata with their keys sorted
                writer = csv.DictWriter(handle, fieldnames=['epoch', 'train_loss', 'val_loss',
                                                            'lr'])
                writer.writeheader()
                writer.writerows(rows)
            _plot_curves(out_dir / 'curves.png', rows)
            log(f'epoch {epoch + 1}: train loss {row["train_loss"]:.4f}, val loss '
                f'{val_loss:.4f}{" (best)" if improved else ""}')
        if stale >= config.patience:
            if rank == 0:
                log(f'early stop: no validation improvement in {config.patience} epochs')
            break
    if world > 1:
        # every rank at the end before any tears down, and DDP's reducer, which holds the
        # process group, gone first: without both a rank aborted at exit now and then
        # ('terminate called without an active exception': 2 of 60 two-rank runs, 0 of 145
        # with both; which of the two it needs was not isolated)
        torch.distributed.barrier()
        del net
        torch.distributed.destroy_process_group()
    if rank == 0:
        (out_dir / 'run.json').write_text(json.dumps({'config': asdict(config),
                                                     'history': rows}, indent=2))
    return {'best_val_loss': best, 'epochs_run': len(rows), 'best': out_dir / 'best.safetensors'}
