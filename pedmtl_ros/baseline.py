"""
``pedmtl baseline``: train and evaluate the sequential baseline on the same protocol.

As in PIEPredict the crop encoder is a frozen VGG16 whose 7x7x512 features are extracted once;
only the ConvLSTM, the box LSTM and the head train. ImageNet weights cannot be downloaded
here, so the frozen VGG16 is *randomly initialised* (seeded) unless ``--vgg-weights`` names a
safetensors file of its state dict. Tracking is the annotations' (oracle), boxes are the
ground truth's, and the windows and metrics are :mod:`pedmtl_ros.evaluate`'s.
"""

import json
from pathlib import Path

import numpy as np
from pedmtl_ros.data import pie
from pedmtl_ros.data.frames import frame_step, FrameCache, split_videos, video_targets
from pedmtl_ros.evaluate import ROWS
from pedmtl_ros.metrics import binary_metrics
from pedmtl_ros.model.sequential import crop_pedestrian, SequentialIntent
from pedmtl_ros.progress import Progress
import torch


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


@torch.no_grad()
def _features(model, cache, dataset, tracks, size_of, progress):
    """Encode every sampled crop of the given tracks once with the frozen VGG."""
    feats = {}
    total = sum(len(keep) for _, keep, _ in tracks)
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
        chunks = [model.crop_features(x[j:j + 16]) for j in range(0, len(x), 16)]
        feats[(track.set_id, track.video_id, track.ped_id)] = (
            torch.cat(chunks).half(), torch.tensor(np.stack(boxes), dtype=torch.float32))
        if bar:
            bar.update(len(keep))
    if bar:
        bar.close()
    return feats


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
                 test_root=None, patience=10):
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
        never)
    :returns: a JSON-ready dict of the evaluation rows, as :func:`pedmtl_ros.evaluate.evaluate`
    :raises ValueError: for a patience under 1
    """
    from safetensors.torch import load_file, save_file
    from pedmtl_ros.train import default_cache_dir
    if patience is not None and patience < 1:
        raise ValueError(f'patience must be at least 1 (or None), got {patience}')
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
              'seq_len': seq_len, 'rows': {}}
    if test_root is not None:
        dataset = pie.PieDataset(test_root)
        cache = FrameCache(dataset, cache_dir or default_cache_dir(), (360, 640), fps)
        for set_id, video_id in split_videos(dataset, 'test'):
            t = video_targets(dataset, set_id, video_id)
            size_of[(set_id, video_id)] = (t.height, t.width)
    for name, min_height in ROWS:
        rows_tracks = [t for t in _tracks(dataset, 'test', step, seq_len, min_height)
                       if (t[0].set_id, t[0].video_id) in size_of]
        row_feats = _features(model, cache, dataset, rows_tracks, size_of, False)
        windows = _windows(rows_tracks, row_feats, seq_len)
        scores, labels = [], []
        with torch.no_grad():
            for i in range(0, len(windows), 64):
                f, b, y = _batch(windows[i:i + 64], row_feats)
                scores += model.head_from_features(f, b).tolist()
                labels += y.int().tolist()
        result['rows'][name] = binary_metrics(labels, scores, groups=[w[0] for w in windows])
    all_peds = result['rows'][ROWS[0][0]]
    result.update({k: all_peds[k] for k in ('accuracy', 'f1', 'auc', 'balanced_accuracy',
                                            'trivial_accuracy', 'trivial_f1')})
    (out_dir / 'baseline_eval.json').write_text(json.dumps(result, indent=2, default=float))
    return result
