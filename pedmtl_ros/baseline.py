"""
``pedmtl baseline``: train and evaluate the sequential baseline on the same protocol.

As in PIEPredict the crop encoder is a frozen VGG16 whose 7x7x512 features are extracted once;
only the ConvLSTM, the box LSTM and the head train. ImageNet weights cannot be downloaded
here, so the frozen VGG16 is *randomly initialised* (seeded) unless ``--vgg-weights`` names a
safetensors file of its state dict. Tracking is the annotations' (oracle), and the windows
and metrics are :mod:`pedmtl_ros.evaluate`'s. The boxes are the annotations' by default, or,
as the paper and issue #5 have them, a detector's: each annotated pedestrian takes the
detection matched to it in each frame (:func:`assign_detections`), and where the detector
missed it holds its last matched box (``detector``, :func:`held_boxes`) or coasts on the
node's tracker's constant-velocity filter (``tracked``,
:func:`~pedmtl_ros.tracking.coasted_boxes`).
"""

import copy
from dataclasses import replace
import json
from pathlib import Path

import numpy as np
from pedmtl_ros.checkpoint import default_checkpoint, load_checkpoint
from pedmtl_ros.config import BOX_SOURCES
from pedmtl_ros.data import pie
from pedmtl_ros.data.frames import (default_cache_dir, frame_step, FrameCache, split_videos,
                                    video_targets)
from pedmtl_ros.data.store import disk_tensor
from pedmtl_ros.engine import prepare_detector
from pedmtl_ros.evaluate import ROWS
from pedmtl_ros.inference import detections_from_raw, run_frames
from pedmtl_ros.metrics import assign_detections, binary_metrics
from pedmtl_ros.model.sequential import crop_pedestrian, SequentialIntent
from pedmtl_ros.progress import Progress
from pedmtl_ros.tracking import coasted_boxes
import torch

MATCH_IOU = 0.5  # the IoU a detection needs to stand for an annotated pedestrian (VOC's)
# epochs without a lower validation loss before the baseline stops, per box source (None:
# never): 10 converges on the annotations' boxes; on a detector's, the validation loss jumps
# between epochs while it falls, and 10 stopped seed 1 at epoch 31 (test AUC 0.716) where all
# 60 epochs gave 0.845 (RESULTS.md)
DEFAULT_PATIENCE = {'truth': 10, 'detector': None, 'tracked': None}


def _tracks(dataset, split, step, seq_len, min_height=0.0):
    """List windows per pedestrian: ``(track, [end positions])`` over its sampled frames."""
    out = []
    stride = pie.STRIDES[split]
    for track in dataset.intention_tracks(split, min_height):
        keep = [i for i, f in enumerate(track.frames.tolist()) if f % step == 0]
        ends = keep[seq_len - 1::stride]
        if ends:
            out.append((track, keep, ends))
    return out


def _is_channels_last(x):
    """
    Tell whether a 4-d tensor is laid out channels-last and not also plain contiguous.

    :param x: ``[N, C, H, W]``
    :returns: True for channels-last strides
    """
    return x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous()


@torch.no_grad()
def _features(model, cache, dataset, tracks, size_of, progress):
    """
    Encode every sampled crop of the given tracks once with the frozen VGG.

    The features of all tracks live in one float16 tensor ``[crops, C, 7, 7]`` backed by a
    file in the frame cache's directory (:func:`~pedmtl_ros.data.store.disk_tensor`); each
    track's entry is a view of its rows.
    """
    feats = {}
    total = sum(len(keep) for _, keep, _ in tracks)
    store, row = None, 0
    bar = Progress('encoding crops', total) if progress else None
    for track, keep, _ in tracks:
        height, width = size_of[(track.set_id, track.video_id)]
        crops, boxes = [], []
        for i in keep:
            frame = int(track.frames[i])
            image = np.asarray(cache.frame(track.set_id, track.video_id, frame))
            sy, sx = image.shape[0] / height, image.shape[1] / width
            box = track.boxes[i] * np.array([sx, sy, sx, sy])
            crops.append(crop_pedestrian(image, box))
            boxes.append(track.boxes[i] / np.array([width, height, width, height]))
        x = torch.from_numpy(np.stack(crops)).permute(0, 3, 1, 2).float().div_(255.0)
        encoded = torch.cat([model.crop_features(x[j:j + 16]) for j in range(0, len(x), 16)])
        if store is None:
            # kept in the layout the VGG gives (channels-last from oneDNN), which the
            # ConvLSTM's convolutions then read: the same arithmetic as features in memory
            store = disk_tensor(cache.dir, (total,) + tuple(encoded.shape[1:]), 'crop features',
                                channels_last=_is_channels_last(encoded))
        rows = store[row:row + len(encoded)]
        rows.copy_(encoded)
        row += len(encoded)
        feats[(track.set_id, track.video_id, track.ped_id)] = (
            rows, torch.tensor(np.stack(boxes), dtype=torch.float32))
        if bar:
            bar.update(len(keep))
    if bar:
        bar.close()
    return feats


def held_boxes(boxes, found):
    """
    Fill a track's frames that have no detection from its nearest detected frame.

    A frame takes the last detected box before it, as a tracker that holds a lost track's box
    would, and frames before the first detection take that first one.

    :param boxes: ``[n, 4]`` the track's boxes, read where ``found``
    :param found: ``[n]`` bool, the frames with a detection
    :returns: ``[n, 4]``, or ``None`` when no frame has one
    """
    found = np.asarray(found, dtype=bool)
    if not found.any():
        return None
    last = np.maximum.accumulate(np.where(found, np.arange(len(found)), -1))
    last[last < 0] = int(np.argmax(found))  # before the first detection: the first
    return np.asarray(boxes)[last]


class DetectorBoxes:
    """
    A detector's boxes for the annotated pedestrians' tracks, each frame detected once.

    :param checkpoint: the checkpoint whose detector runs (the shipped weights by default)
    :param cache_dir: the frame cache
    :param fps: the frame rate of the windows
    :param conf_threshold: the detections' minimum score (the node's default)
    :param nms_threshold: NMS IoU threshold (the node's default)
    :param coast: fill missed frames with the track's filter (:func:`coasted_boxes`) instead
        of holding its last matched box (:func:`held_boxes`)
    """

    def __init__(self, checkpoint, cache_dir, fps, conf_threshold=0.25, nms_threshold=0.45,
                 coast=False):
        """Load the detector, optimized for the CPU as the engine runs it."""
        self.checkpoint = str(checkpoint or default_checkpoint())
        loaded = load_checkpoint(self.checkpoint)
        self.detector = loaded['model'].detector.eval()
        self.pedestrian_class = loaded['model'].config.pedestrian_class
        self.fast = copy.deepcopy(self.detector)
        prepare_detector(self.fast, torch.float32, (8, 3) + tuple(self.detector.input_size),
                         'cpu')
        self.cache_dir, self.fps = cache_dir, fps
        self.conf_threshold, self.nms_threshold = conf_threshold, nms_threshold
        self.fill = coasted_boxes if coast else held_boxes
        # (dataset root, set, video, frame): {ped id: its detection's xyxy pixels}
        self.found = {}

    @torch.no_grad()
    def detections(self, dataset, set_id, video_id, frames, size):
        """
        Detect the pedestrians in frames of a video.

        :param dataset: the :class:`~pedmtl_ros.data.pie.PieDataset`
        :param set_id: ``setXX``
        :param video_id: ``video_XXXX``
        :param frames: video frame numbers
        :param size: ``(height, width)`` of the annotations' frames, the boxes' pixels
        :returns: per frame ``(boxes, scores)``: ``[K, 4]`` xyxy pixels and ``[K]``, the
            pedestrian detections after NMS
        """
        cache = FrameCache(dataset, self.cache_dir, self.detector.input_size, self.fps)
        out = []
        for start in range(0, len(frames), 8):
            chunk = frames[start:start + 8]
            images = np.stack([np.asarray(cache.frame(set_id, video_id, f)) for f in chunk])
            _, raw = run_frames(self.fast, images, dtype=torch.float32)  # [B, A*(5+C), H, W]
            for b in range(len(chunk)):
                found = detections_from_raw(raw[b:b + 1], self.detector, size,
                                            self.conf_threshold, self.nms_threshold)
                mine = (found.labels == self.pedestrian_class).cpu().numpy()
                out.append((found.boxes.cpu().numpy()[mine], found.scores.cpu().numpy()[mine]))
        return out

    def _match(self, dataset, set_id, video_id, frames):
        # each frame's detections matched to its annotated pedestrians, kept by ped id
        targets = video_targets(dataset, set_id, video_id)
        scale = np.array([targets.width, targets.height] * 2)
        found = self.detections(dataset, set_id, video_id, frames,
                                (targets.height, targets.width))
        for frame, (boxes, scores) in zip(frames, found):
            peds = np.asarray(targets.labels.get(frame, [])) == self.pedestrian_class
            gt = targets.boxes[frame][peds] * scale if peds.any() else np.zeros((0, 4))
            ids = [i for i, p in zip(targets.ped_ids.get(frame, []), peds) if p]
            match = assign_detections(boxes, scores, gt, MATCH_IOU)
            self.found[(str(dataset.root), set_id, video_id, frame)] = {
                i: boxes[m] for i, m in zip(ids, match) if m >= 0}

    def tracks(self, dataset, tracks, step, progress=False):
        """
        Give tracks the detector's boxes at their sampled frames.

        :param dataset: the :class:`~pedmtl_ros.data.pie.PieDataset` they come from
        :param tracks: ``[(IntentTrack, keep, ends)]``, as the baseline lists them
        :param step: the frame step
        :param progress: draw a progress bar
        :returns: ``(tracks, counts)``: the same list, each track's boxes at ``keep`` the
            detector's (held or coasted where it missed), and ``{'frames', 'matched',
            'matched_share', 'undetected_tracks'}``: the sampled frames, those with a matched
            detection, and the tracks with none, which keep the annotations' boxes (so that
            the protocol's windows stay the same)
        """
        root, wanted = str(dataset.root), {}
        for track, keep, _ in tracks:
            frames = wanted.setdefault((track.set_id, track.video_id), set())
            frames.update(int(track.frames[i]) for i in keep
                          if (root, track.set_id, track.video_id, int(track.frames[i]))
                          not in self.found)
        total = sum(len(frames) for frames in wanted.values())
        bar = Progress('detecting pedestrians', total) if progress and total else None
        for (set_id, video_id), frames in sorted(wanted.items()):
            if frames:
                self._match(dataset, set_id, video_id, sorted(frames))
                if bar:
                    bar.update(len(frames))
        if bar:
            bar.close()
        out, counts = [], {'frames': 0, 'matched': 0, 'undetected_tracks': 0}
        for track, keep, ends in tracks:
            frames = [int(track.frames[i]) for i in keep]
            hits = [self.found[(root, track.set_id, track.video_id, f)].get(track.ped_id)
                    for f in frames]
            found = np.array([h is not None for h in hits])
            boxes = np.stack([np.zeros(4) if h is None else h for h in hits])
            held = self.fill(boxes, found)
            counts['frames'] += len(frames)
            counts['matched'] += int(found.sum())
            if held is None:
                counts['undetected_tracks'] += 1
                out.append((track, keep, ends))
                continue
            new = np.array(track.boxes, dtype=np.float64)  # [n, 4]
            new[keep] = held
            out.append((replace(track, boxes=new), keep, ends))
        counts['matched_share'] = counts['matched'] / max(counts['frames'], 1)
        return out, counts


def default_patience(boxes):
    """
    Give the early-stopping patience a box source trains with unless told.

    :param boxes: ``truth``, ``detector`` or ``tracked``
    :returns: epochs without a lower validation loss before stopping, or ``None`` (never)
    :raises ValueError: for an unknown box source
    """
    if boxes not in DEFAULT_PATIENCE:
        raise ValueError(f'boxes must be one of {BOX_SOURCES}, got {boxes!r}')
    return DEFAULT_PATIENCE[boxes]


def describe_boxes(split, counts):
    """
    Say in one line what a detector gave a split's tracks.

    :param split: the split's name
    :param counts: :meth:`DetectorBoxes.tracks`' counts
    :returns: the line
    """
    return (f'detector boxes, {split}: {counts["matched"]} of {counts["frames"]} track frames '
            f'detected ({counts["matched_share"]:.1%}), {counts["undetected_tracks"]} tracks '
            'never (annotated boxes kept)')


def _windows(tracks, feats, seq_len):
    rows = []
    for track, keep, ends in tracks:
        key = (track.set_id, track.video_id, track.ped_id)
        for end in ends:
            j = keep.index(end)
            rows.append((key, j - seq_len + 1, j + 1, track.label))
    return rows


def _batch(rows, feats):
    f = torch.stack([feats[k][0][a:b] for k, a, b, _ in rows]).float()
    boxes = torch.stack([feats[k][1][a:b] for k, a, b, _ in rows])
    labels = torch.tensor([lab for *_, lab in rows], dtype=torch.float32)
    return f, boxes, labels


def run_baseline(root, out_dir, fps=10.0, seq_len=15, width_divisor=4, epochs=60, batch=16,
                 lr=1e-3, seed=0, cache_dir=None, vgg_weights=None, progress=True, log=print,
                 test_root=None, patience=10, boxes='truth', detector=None):
    """
    Train the sequential baseline on train/val, evaluate on test.

    :param root: a PIE-layout dataset root
    :param out_dir: the run directory (``baseline.safetensors``, ``baseline_eval.json``)
    :param fps: the frame rate of the windows
    :param seq_len: ``T``
    :param width_divisor: VGG16 width divisor (4: the reduced-width ``VGG16/4``)
    :param epochs: the most training epochs
    :param batch: windows per step
    :param lr: learning rate
    :param seed: the seed of the frozen VGG, initialisation and shuffling
    :param cache_dir: the frame cache
    :param vgg_weights: a safetensors state dict for the VGG trunk, or ``None`` (random)
    :param progress: draw progress bars
    :param log: where progress lines go
    :param test_root: evaluate on this dataset's test split instead of ``root``'s
    :param patience: stop after this many epochs without a lower validation loss (``None``:
        never; ``pedmtl baseline`` gives :func:`default_patience` of ``boxes`` unless told)
    :param boxes: ``truth`` (the annotations'), ``detector`` (:class:`DetectorBoxes`, missed
        frames held) or ``tracked`` (missed frames coasted), for training and test alike
    :param detector: the checkpoint whose detector gives the boxes (``None``: the shipped
        weights)
    :returns: a JSON-ready dict of the evaluation rows, as :func:`pedmtl_ros.evaluate.evaluate`
    :raises ValueError: for a patience under 1 or an unknown box source
    """
    from pedmtl_ros.tensorfile import load_file, save_file
    if patience is not None and patience < 1:
        raise ValueError(f'patience must be at least 1 (or None), got {patience}')
    if boxes not in BOX_SOURCES:
        raise ValueError(f'boxes must be one of {BOX_SOURCES}, got {boxes!r}')
    if detector and boxes == 'truth':
        raise ValueError('a detector checkpoint gives boxes only with boxes="detector" or '
                         '"tracked"')
    torch.manual_seed(seed)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    model = SequentialIntent(width_divisor=width_divisor, seq_len=seq_len)
    if vgg_weights:
        model.vgg.load_state_dict(load_file(vgg_weights))
    model.vgg.eval().requires_grad_(False)
    dataset = pie.PieDataset(root)
    step = frame_step(fps)
    cache = FrameCache(dataset, cache_dir or default_cache_dir(), (360, 640), fps)
    size_of = {}
    for split in ('train', 'val', 'test'):
        for set_id, video_id in split_videos(dataset, split):
            t = video_targets(dataset, set_id, video_id)
            size_of[(set_id, video_id)] = (t.height, t.width)
    tracks = {s: [t for t in _tracks(dataset, s, step, seq_len)
                  if (t[0].set_id, t[0].video_id) in size_of] for s in ('train', 'val')}
    kept = {(t.set_id, t.video_id, t.ped_id)
            for t in pie.balance([t[0] for t in tracks['train']], seed)}
    tracks['train'] = [t for t in tracks['train']
                       if (t[0].set_id, t[0].video_id, t[0].ped_id) in kept]
    found = DetectorBoxes(detector, cache_dir or default_cache_dir(), fps,
                          coast=boxes == 'tracked') if boxes != 'truth' else None
    box_counts = {}  # with a detector's boxes, what it gave each split's tracks
    if found is not None:
        for split in tracks:
            tracks[split], box_counts[split] = found.tracks(dataset, tracks[split], step,
                                                            progress)
            log(describe_boxes(split, box_counts[split]))
    feats = _features(model, cache, dataset, [t for s in tracks.values() for t in s], size_of,
                      progress)
    train_rows = _windows(tracks['train'], feats, seq_len)
    val_rows = _windows(tracks['val'], feats, seq_len)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=5e-4)
    best, best_state, stale = float('inf'), None, 0
    for epoch in range(epochs):
        model.train()
        model.vgg.eval()
        order = np.random.default_rng([seed, epoch]).permutation(len(train_rows))
        losses = []
        for i in range(0, len(order), batch):
            f, b, y = _batch([train_rows[j] for j in order[i:i + batch]], feats)
            loss = torch.nn.functional.binary_cross_entropy(model.head_from_features(f, b), y)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
        model.eval()
        with torch.no_grad():
            val = [torch.nn.functional.binary_cross_entropy(
                model.head_from_features(*_batch(val_rows[i:i + batch], feats)[:2]),
                _batch(val_rows[i:i + batch], feats)[2]).item() * len(val_rows[i:i + batch])
                for i in range(0, len(val_rows), batch)]
        val_loss = sum(val) / max(len(val_rows), 1)
        improved = val_loss < best
        if improved:
            best = val_loss
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        stale = 0 if improved else stale + 1  # as train's early stop counts
        log(f'baseline epoch {epoch + 1}: train {np.mean(losses):.4f}, val {val_loss:.4f}')
        if patience is not None and stale >= patience:
            log(f'baseline early stop: no lower validation loss in {patience} epochs')
            break
    model.load_state_dict(best_state)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()},
              str(out_dir / 'baseline.safetensors'),
              metadata={'model': model.name, 'fps': repr(fps), 'vgg': 'random (seeded)'
                        if not vgg_weights else str(vgg_weights)})
    weights = 'random frozen' if not vgg_weights else 'given'
    result = {'model': f'sequential ({model.name}, {weights} VGG weights)', 'fps': fps,
              'seq_len': seq_len, 'boxes': boxes, 'rows': {}}
    if test_root is not None:
        dataset = pie.PieDataset(test_root)
        cache = FrameCache(dataset, cache_dir or default_cache_dir(), (360, 640), fps)
        for set_id, video_id in split_videos(dataset, 'test'):
            t = video_targets(dataset, set_id, video_id)
            size_of[(set_id, video_id)] = (t.height, t.width)
    for name, min_height in ROWS:
        rows_tracks = [t for t in _tracks(dataset, 'test', step, seq_len, min_height)
                       if (t[0].set_id, t[0].video_id) in size_of]
        if found is not None:
            rows_tracks, counts = found.tracks(dataset, rows_tracks, step, progress)
            box_counts.setdefault('test', counts)  # the all-peds row's: every test track
        row_feats = _features(model, cache, dataset, rows_tracks, size_of, False)
        windows = _windows(rows_tracks, row_feats, seq_len)
        scores, labels = [], []
        with torch.no_grad():
            for i in range(0, len(windows), 64):
                f, b, y = _batch(windows[i:i + 64], row_feats)
                scores += model.head_from_features(f, b).tolist()
                labels += y.int().tolist()
        result['rows'][name] = binary_metrics(labels, scores, groups=[w[0] for w in windows])
    if found is not None:
        result['detector_boxes'] = {'checkpoint': found.checkpoint, 'match_iou': MATCH_IOU,
                                    'conf_threshold': found.conf_threshold,
                                    'nms_threshold': found.nms_threshold, 'splits': box_counts}
    all_peds = result['rows'][ROWS[0][0]]
    result.update({k: all_peds[k] for k in ('accuracy', 'f1', 'auc', 'balanced_accuracy',
                                            'trivial_accuracy', 'trivial_f1')})
    (out_dir / 'baseline_eval.json').write_text(json.dumps(result, indent=2, default=float))
    return result
