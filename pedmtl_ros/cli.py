"""The ``pedmtl`` command line: one verb per task (no ROS imports here)."""

import argparse
import json
import os
from pathlib import Path
import sys

from pedmtl_ros.config import ANCHOR_ASSIGNMENTS, BOX_SOURCES, PRESETS
from pedmtl_ros.errors import InputError, PedmtlError


def _read_rgb(path):
    """
    Read an image file as RGB.

    :param path: the image
    :returns: ``[H, W, 3]`` uint8 RGB
    :raises InputError: when it is missing or not a decodable image
    """
    import cv2
    path = Path(path)
    if not path.is_file():
        raise InputError(str(path), 'no such image file')
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(str(path), 'not a decodable image')
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _load_detector(args):
    """
    Build the detector a ``detect`` call names.

    :param args: parsed arguments with ``cfg``, ``weights``, ``checkpoint``, ``names``
    :returns: ``(detector, class_names)``
    :raises PedmtlError: when a file is missing or does not fit
    """
    from pedmtl_ros.config import read_names
    if args.checkpoint:
        from pedmtl_ros.checkpoint import load_checkpoint
        loaded = load_checkpoint(args.checkpoint, args.device)
        detector = loaded['model'].detector
        names = loaded['config'].class_names
    else:
        from pedmtl_ros.model.darknet_cfg import read_cfg
        from pedmtl_ros.model.darknet_weights import load_darknet_weights
        from pedmtl_ros.model.yolov2 import YOLOv2
        text, _ = read_cfg(args.cfg)
        detector = YOLOv2(text, source=args.cfg)
        load_darknet_weights(detector.net, args.weights)
        detector.to(args.device).eval()
        names_file = Path(args.names) if args.names else Path(args.cfg).with_suffix('.names')
        names = read_names(names_file) if (args.names or names_file.is_file()) else ()
    if args.names and args.checkpoint:
        names = read_names(args.names)
    if len(names) != detector.num_classes:
        names = tuple(f'class_{i}' for i in range(detector.num_classes))
    return detector, names


def cmd_detect(args):
    """
    Run ``pedmtl detect``.

    :param args: parsed arguments
    :returns: the exit code
    """
    from pedmtl_ros.inference import detect, resolve_device
    resolve_device(args.device)
    image = _read_rgb(args.image)
    detector, names = _load_detector(args)
    found = detect(detector, image, args.conf, args.nms, args.device, args.max_det)
    rows = [{'box': [round(v, 2) for v in box], 'score': round(score, 4), 'class_id': label,
             'class_name': names[label]}
            for box, score, label in zip(found.boxes.tolist(), found.scores.tolist(),
                                         found.labels.tolist())]
    if args.json:
        print(json.dumps(rows))
    else:
        print(f'{len(rows)} detections in {args.image} ({image.shape[1]}x{image.shape[0]})')
        for row in rows:
            x1, y1, x2, y2 = row['box']
            print(f'{row["class_name"]:>14s} {row["score"]:.3f}  '
                  f'[{x1:.1f}, {y1:.1f}, {x2:.1f}, {y2:.1f}]')
    return 0


def cmd_arch(args):
    """
    Run ``pedmtl arch``: print the network's layers, shapes and parameter counts.

    :param args: parsed arguments
    :returns: the exit code
    """
    from pedmtl_ros.config import PRESETS, preset
    from pedmtl_ros.model.darknet_cfg import read_cfg
    from pedmtl_ros.model.multitask import MultitaskNet
    from pedmtl_ros.model.yolov2 import YOLOv2
    if args.config in PRESETS:
        model = MultitaskNet(preset(args.config, tap_layer=args.layer))
        detector, head = model.detector, model.intent
    else:
        detector, head = YOLOv2(read_cfg(args.config)[0], args.layer, args.config), None
    conv = 0
    print(f'input 3x{detector.input_size[0]}x{detector.input_size[1]}')
    for index, (kind, shape) in enumerate(zip(detector.net.kinds, detector.net.shapes)):
        conv += kind == 'convolutional'
        tag = ''
        if kind == 'convolutional':
            tag = f'conv {conv}' + ('  <- tap' if conv == args.layer else '')
        print(f'{index:3d} {kind:14s} {shape[0]:5d}x{shape[1]}x{shape[2]}  {tag}')
    floats = sum(t.numel() for t in detector.state_dict().values())
    print(f'detector: {sum(p.numel() for p in detector.parameters()):,} parameters, '
          f'{floats:,} floats in Darknet weights; grid {detector.grid[0]}x{detector.grid[1]}, '
          f'A={detector.num_anchors}, C={detector.num_classes}')
    if head is not None:
        pooled = (f', pooled {head.pool}x{head.pool} to {detector.grid[0] // head.pool}x'
                  f'{detector.grid[1] // head.pool}' if head.pool > 1 else '')
        print(f'intention head: {len(head.cells)}-layer ConvLSTM on conv {args.layer} '
              f'({detector.tap_channels}x{detector.grid[0]}x{detector.grid[1]}{pooled}), '
              f'{sum(p.numel() for p in head.parameters()):,} parameters, output '
              f'{head.num_anchors}x{head.num_intents}x{detector.grid[0]}x{detector.grid[1]}')
    return 0


def cmd_info(args):
    """
    Run ``pedmtl info``: summarise a PIE or JAAD dataset.

    :param args: parsed arguments
    :returns: the exit code
    """
    from pedmtl_ros.data.summary import format_summary, summarize
    summary = summarize(args.root)
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


def cmd_cache(args):
    """
    Run ``pedmtl cache``: show the frame cache's size, or clear it.

    :param args: parsed arguments
    :returns: the exit code
    """
    from pedmtl_ros.data.frames import cache_files, clear_cache, default_cache_dir
    directory = Path(args.cache) if args.cache else default_cache_dir()
    if directory.exists() and not directory.is_dir():
        raise InputError(str(directory), 'not a directory')
    if args.clear:
        removed, size = clear_cache(directory)
        print(f'{directory}: removed {removed} files, {size / 1e9:.2f} GB')
        return 0
    clips, leftovers = cache_files(directory)
    size = sum(path.stat().st_size for path in clips + leftovers)
    line = f'{directory}: {len(clips)} clip{"" if len(clips) == 1 else "s"}, {size / 1e9:.2f} GB'
    if leftovers:
        line += f' ({len(leftovers)} temporary files of writes that did not finish)'
    print(line)
    return 0


def cmd_anchors(args):
    """
    Run ``pedmtl anchors``: fit anchor priors to a split's boxes.

    Also prints, per class, the median box height, the mean best IoU with the fitted anchors
    and with the anchors of the ``--config`` cfg, and the share of visible boxes that have
    their cell and anchor in common with another visible box of the frame on that cfg's
    grid (the loss trains one box per cell and anchor).

    :param args: parsed arguments
    :returns: the exit code
    """
    import numpy as np
    from pedmtl_ros.config import PIE_CLASSES, preset
    from pedmtl_ros.data import pie
    from pedmtl_ros.data.frames import split_videos, video_targets
    from pedmtl_ros.model.anchors import format_anchors, kmeans_anchors, shape_iou
    from pedmtl_ros.model.box_coding import shared_slots
    from pedmtl_ros.model.yolov2 import YOLOv2
    import torch
    dataset = pie.PieDataset(args.root)
    detector = YOLOv2(preset(args.config).cfg_text)
    grid_h, grid_w = detector.grid
    boxes, labels, heights, shared = [], [], [], []
    for sv in split_videos(dataset, args.split):
        targets = video_targets(dataset, *sv)
        for frame in targets.boxes:
            boxes.append(targets.boxes[frame])
            labels.append(targets.labels[frame])
            heights.append(targets.heights[frame] * 360.0 / targets.height)
            # fully occluded pedestrians are no detection targets: they hold no slot
            visible = ~targets.hidden[frame]
            mark = np.zeros(len(visible), bool)
            mark[visible] = shared_slots(torch.from_numpy(targets.boxes[frame][visible]),
                                         detector.grid, detector.anchors).numpy()
            shared.append(np.where(visible, mark.astype(float), np.nan))
    if not boxes:
        raise InputError(args.root, f'no {args.split} boxes to fit anchors to')
    boxes, labels, heights, shared = map(np.concatenate, (boxes, labels, heights, shared))
    shapes = (boxes[:, 2:] - boxes[:, :2]) * np.array([grid_w, grid_h])
    keep = (shapes > 0).all(axis=1)
    shapes, labels, heights, shared = shapes[keep], labels[keep], heights[keep], shared[keep]
    anchors, mean_iou = kmeans_anchors(shapes, args.k, seed=args.seed)
    current = shape_iou(shapes, detector.anchors).max(axis=1).mean()
    print(f'{len(shapes)} {args.split} boxes, grid {grid_h}x{grid_w}; mean best IoU '
          f'{mean_iou:.3f} with the fitted anchors, {current:.3f} with the {args.config} cfg')
    for c, name in enumerate(PIE_CLASSES):
        mine = labels == c
        if mine.any():
            seen = shared[mine & ~np.isnan(shared)]
            slots = (f'{seen.mean():.1%} of {len(seen)} visible share their cell and anchor on '
                     f'its {grid_h}x{grid_w} grid' if len(seen) else 'none visible')
            print(f'  {name}: {int(mine.sum())} boxes, median height '
                  f'{np.median(heights[mine]):.1f} px at 360 rows, mean best IoU '
                  f'{shape_iou(shapes[mine], anchors).max(axis=1).mean():.3f} fitted / '
                  f'{shape_iou(shapes[mine], detector.anchors).max(axis=1).mean():.3f} '
                  f'{args.config}; {slots}')
    print(format_anchors(anchors))
    return 0


def cmd_synth(args):
    """
    Run ``pedmtl synth``: write a mini-PIE dataset.

    :param args: parsed arguments
    :returns: the exit code
    """
    from pedmtl_ros.data.synthetic import generate, SynthConfig
    width, height = _size(args.size)
    sets = tuple(args.sets.split(',')) if args.sets else SynthConfig.sets
    config = SynthConfig(videos=args.videos, seconds=args.seconds, seed=args.seed, width=width,
                         height=height, jaad_root=args.jaad, sets=sets)
    written = generate(args.out, config)
    print(f'wrote {len(written)} videos of {args.seconds:g} s at {width}x{height} to {args.out}')
    return 0


def _size(text):
    try:
        width, height = (int(v) for v in text.lower().split('x'))
    except ValueError:
        raise ValueError(f'--size must look like 1920x1080, got {text!r}') from None
    return width, height


def cmd_bag(args):
    """
    Run ``pedmtl bag``: write a rosbag2 bag of one PIE-layout video.

    :param args: parsed arguments
    :returns: the exit code
    """
    from pedmtl_ros.data.bags import make_pie_bag
    from pedmtl_ros.geometry import PIE_CALIBRATION, read_calibration
    calibration = read_calibration(args.calibration) if args.calibration else PIE_CALIBRATION
    set_id, video_id, count = make_pie_bag(args.root, args.out, args.set, args.video,
                                           args.start, args.end, args.compressed, calibration,
                                           progress=not args.quiet)
    print(f'wrote {count} frames of {set_id}/{video_id} to {args.out}')
    return 0


def cmd_play(args):
    """
    Run ``pedmtl play``: publish a bag through rclpy.

    :param args: parsed arguments
    :returns: the exit code
    """
    from pedmtl_ros.ros.player import play
    play(args.bag, args.rate, args.loop, args.clock, args.topics or None, args.wait,
         delay_s=args.delay)
    return 0


def cmd_train(args):
    """
    Run ``pedmtl train``.

    :param args: parsed arguments
    :returns: the exit code
    """
    from pedmtl_ros.engine import BATCH_MALLOC, pin_malloc
    from pedmtl_ros.train import train, TrainConfig
    pin_malloc(**BATCH_MALLOC)  # before the first batch: its blocks stay on the heap
    config = TrainConfig(mode=args.mode, preset=args.config, fps=args.fps,
                         epochs=20 if args.epochs is None else args.epochs,
                         batch_size=args.batch, lr=args.lr, patience=args.patience,
                         seed=args.seed, tap_layer=args.layer,
                         steps_per_epoch=args.steps_per_epoch, val_samples=args.val_samples,
                         schedule=args.schedule, device=args.device, amp=args.amp,
                         lstm_hidden=_widths(args.lstm_hidden), lstm_kernel=args.lstm_kernel,
                         lstm_input_kernel=args.lstm_input_kernel,
                         lstm_deep_input_kernel=args.lstm_deep_input_kernel,
                         lstm_motion=args.lstm_motion, lstm_coords=args.lstm_coords,
                         keep_head=args.keep_head, fresh_head=args.fresh_head,
                         weight_decay=args.weight_decay,
                         flip_windows=args.flip_windows, window_stride=args.window_stride,
                         intent_pool=args.intent_pool, iou_weight=args.iou_loss,
                         anchor_assignment=args.anchor_assignment, ema=args.ema,
                         freeze_trunk=args.freeze_trunk,
                         cache_dir=args.cache or '')
    result = train(args.root, args.out, config, init=args.init, resume=args.resume,
                   head_from=args.head_from, epochs=args.epochs if args.resume else None)
    if int(os.environ.get('RANK', 0)) == 0:  # under torchrun, rank 0 reports as it writes
        print(f'best validation loss {result["best_val_loss"]:.4f} after {result["epochs_run"]} '
              f'epochs: {result["best"]}')
    return 0


def _widths(text):
    """
    Parse ConvLSTM widths.

    :param text: comma-separated positive integers, or ``None``
    :returns: a tuple of ints, or ``None``
    :raises ValueError: when an entry is not a positive integer
    """
    if text is None:
        return None
    try:
        widths = tuple(int(part) for part in text.split(','))
    except ValueError:
        raise ValueError(f'--lstm-hidden must be comma-separated integers, got {text!r}') from None
    if not widths or min(widths) < 1:
        raise ValueError(f'--lstm-hidden widths must be positive, got {text!r}')
    return widths


def cmd_eval(args):
    """
    Run ``pedmtl eval``: intention and detection metrics on the test (or validation) split.

    ``--layer 17..20`` with a ``--checkpoint`` holding ``{layer}`` evaluates one checkpoint per
    tapped layer, the paper's Table 2.

    :param args: parsed arguments
    :returns: the exit code
    """
    from pedmtl_ros.engine import BATCH_MALLOC, pin_malloc
    from pedmtl_ros.evaluate import evaluate, format_result, parse_layers, to_json, write_roc
    pin_malloc(**BATCH_MALLOC)  # its batches of frames' largest maps stay on the heap
    layers = parse_layers(args.layer) if args.layer else [None]
    if len(layers) > 1 and (not args.checkpoint or '{layer}' not in args.checkpoint):
        raise ValueError('a layer range needs --checkpoint with a {layer} placeholder')
    results = []
    for layer in layers:
        checkpoint = args.checkpoint.format(layer=layer) if args.checkpoint else None
        result = evaluate(args.root, checkpoint, split=args.split, batch=args.batch,
                          device=args.device, cache_dir=args.cache, nms_threshold=args.nms,
                          progress=not args.json, precision=args.precision)
        if layer is not None and result['tap_layer'] != layer:
            raise ValueError(f'{checkpoint} taps conv {result["tap_layer"]}, not {layer}')
        if args.out:
            out = Path(args.out)
            out.mkdir(parents=True, exist_ok=True)
            stem = f'layer{result["tap_layer"]}_' if len(layers) > 1 else ''
            write_roc(result, out / f'{stem}roc.png')
            (out / f'{stem}eval.json').write_text(to_json(result))
        results.append(result)
        if not args.json:
            print(format_result(result))
    if args.json:
        print(to_json(results[0] if len(results) == 1 else {'layers': results}))
    elif len(results) > 1:
        print('\nTable 2 (tapped layer sweep, all peds):')
        for r in results:
            print(f'  conv {r["tap_layer"]}: accuracy {r["accuracy"]:.3f}, F1 {r["f1"]:.3f}, '
                  f'AUC {r["auc"]:.3f}, balanced accuracy {r["balanced_accuracy"]:.3f} '
                  f'(always-cross accuracy {r["trivial_accuracy"]:.3f})')
    return 0


def cmd_soak(args):
    """
    Run ``pedmtl soak``: the node under a looped stream, memory and latency recorded.

    :param args: parsed arguments
    :returns: 0 when every bar held, 1 when one failed
    """
    from pedmtl_ros.ros.demo import format_summary
    from pedmtl_ros.ros.soak import parse_node_params, run_soak
    summary = run_soak(args.bag, args.out, args.seconds, args.rate, args.warmup,
                       args.checkpoint, annotated=args.annotated,
                       node_params=parse_node_params(args.param),
                       size=_size(args.size) if args.size else None, raw=args.raw)
    print(format_summary(summary, 'soak summary'))
    print(f'wrote {Path(args.out) / "soak.json"} and {Path(args.out) / "soak.png"}')
    return 0 if summary['passed'] else 1


def cmd_demo(args):
    """
    Run ``pedmtl demo``: detector_node on the demo bag, a planner subscriber, a summary.

    :param args: parsed arguments
    :returns: the exit code
    """
    from pedmtl_ros.ros.demo import format_summary, run_demo
    summary = run_demo(args.bag, args.out, args.checkpoint, args.rate, args.quiet)
    print(format_summary(summary))
    return 0 if summary['frames_out'] else 1


def cmd_replay(args):
    """
    Run ``pedmtl replay``.

    :param args: parsed arguments
    :returns: the exit code
    """
    from pedmtl_ros.checkpoint import default_checkpoint, load_checkpoint
    from pedmtl_ros.replay import format_rows, run_replays
    loaded = load_checkpoint(args.checkpoint or default_checkpoint())
    rows = run_replays(args.bag, loaded, args.drop, args.seeds, args.drop_at, args.max_gap_s,
                       args.fill)
    print(json.dumps(rows, indent=2) if args.json else format_rows(rows))
    return 0


def cmd_compare(args):
    """
    Run ``pedmtl compare``: two evaluations of the same windows, B - A paired by pedestrian.

    :param args: parsed arguments
    :returns: the exit code
    """
    from pedmtl_ros.compare import compare, format_comparison, load_result
    from pedmtl_ros.evaluate import to_json
    result = compare(load_result(args.a), load_result(args.b), rows=args.row or None,
                     rounds=args.rounds, seed=args.seed, names=(args.a, args.b))
    print(to_json(result) if args.json else format_comparison(result))
    return 0


def cmd_bench(args):
    """
    Run ``pedmtl bench``: single shot against sequential, per pedestrian count.

    :param args: parsed arguments
    :returns: the exit code
    """
    from pedmtl_ros.bench import format_table, run_bench, to_json, write_plot
    from pedmtl_ros.engine import pin_malloc
    from pedmtl_ros.inference import resolve_device
    resolve_device(args.device)
    try:
        peds = [int(v) for v in args.peds.split(',')]
    except ValueError:
        raise ValueError(f'--peds must be comma-separated integers, got {args.peds!r}') from None
    pinned = pin_malloc()  # the node's allocator settings, before any model is loaded
    result = run_bench(args.config, peds, args.device, args.repeats, args.warmup,
                       vgg_divisor=args.vgg_divisor, checkpoint=args.checkpoint,
                       log=(lambda _: None) if args.json else print, precision=args.precision)
    result['malloc_pinned'] = pinned
    if args.plot:
        write_plot(result, args.plot)
    print(to_json(result) if args.json else format_table(result))
    return 0


def cmd_baseline(args):
    """
    Run ``pedmtl baseline``: train and evaluate the sequential baseline.

    :param args: parsed arguments
    :returns: the exit code
    """
    from pedmtl_ros.baseline import default_patience, describe_boxes, run_baseline
    from pedmtl_ros.engine import BATCH_MALLOC, pin_malloc
    from pedmtl_ros.evaluate import format_result
    pin_malloc(**BATCH_MALLOC)  # the crops' VGG16 maps (51 MB at 16 crops) stay on the heap
    patience = default_patience(args.boxes) if args.patience is None else args.patience or None
    result = run_baseline(args.root, args.out, args.fps, width_divisor=args.vgg_divisor,
                          epochs=args.epochs, patience=patience, seed=args.seed,
                          cache_dir=args.cache,
                          vgg_weights=args.vgg_weights, test_root=args.test_root,
                          boxes=args.boxes, detector=args.detector)
    result.update({'checkpoint': str(Path(args.out) / 'baseline.safetensors'), 'split': 'test',
                   'tap_layer': '-', 'map50': {}})
    print(format_result(result).replace('tap conv -, ', ''))
    for split, counts in result.get('detector_boxes', {}).get('splits', {}).items():
        print(describe_boxes(split, counts))
    return 0


def build_parser():
    """
    Build the argument parser.

    :returns: an ``argparse.ArgumentParser``
    """
    parser = argparse.ArgumentParser(prog='pedmtl', description=__doc__)
    verbs = parser.add_subparsers(dest='verb', required=True)

    detect = verbs.add_parser('detect', help='detect objects in one image')
    detect.add_argument('image', help='an image file (anything OpenCV reads)')
    source = detect.add_mutually_exclusive_group(required=True)
    source.add_argument('--cfg', help='a Darknet cfg (needs --weights)')
    source.add_argument('--checkpoint', help='a pedmtl_ros .safetensors checkpoint')
    detect.add_argument('--weights', help='Darknet .weights for --cfg')
    detect.add_argument('--names', help='class names, one per line (default: CFG.names)')
    detect.add_argument('--conf', type=float, default=0.25, help='minimum score (0.25)')
    detect.add_argument('--nms', type=float, default=0.45,
                        help='NMS IoU threshold; 1.0 disables suppression (0.45)')
    detect.add_argument('--max-det', type=int, default=300, help='most detections kept (300)')
    detect.add_argument('--device', default='cpu', help='cpu or cuda (cpu)')
    detect.add_argument('--json', action='store_true', help='print a JSON array')
    detect.set_defaults(func=cmd_detect)

    arch = verbs.add_parser('arch', help='print the layers and sizes of a network')
    arch.add_argument('--config', default='paper', help='paper, edge, or a Darknet cfg file')
    arch.add_argument('--layer', type=int, default=18, help='tapped conv layer (18)')
    arch.set_defaults(func=cmd_arch)

    info = verbs.add_parser('info', help='summarise a PIE or JAAD dataset')
    info.add_argument('root', help='the dataset root')
    info.add_argument('--json', action='store_true', help='print JSON')
    info.set_defaults(func=cmd_info)

    cache = verbs.add_parser('cache', help='the frame cache: its size, or --clear it')
    cache.add_argument('--cache', help='frame cache directory (~/.cache/pedmtl_ros)')
    cache.add_argument('--clear', action='store_true',
                       help='remove its clips and leftovers (nothing else there)')
    cache.set_defaults(func=cmd_cache)

    anchors = verbs.add_parser('anchors', help='fit anchor priors to a dataset (k-means, IoU)')
    anchors.add_argument('root', help='a PIE-layout dataset')
    anchors.add_argument('--config', default='edge', choices=tuple(PRESETS),
                         help='whose grid and anchors to compare with (edge)')
    anchors.add_argument('--k', type=int, default=5, help='anchors (5)')
    anchors.add_argument('--split', default='train', choices=('train', 'val', 'test'))
    anchors.add_argument('--seed', type=int, default=0)
    anchors.set_defaults(func=cmd_anchors)

    synth = verbs.add_parser('synth', help='write a synthetic mini-PIE dataset')
    synth.add_argument('out', help='the output root (new or empty)')
    synth.add_argument('--videos', type=int, default=12, help='videos over set01..06 (12)')
    synth.add_argument('--seconds', type=float, default=10.0, help='seconds per video (10)')
    synth.add_argument('--seed', type=int, default=0, help='the seed (0)')
    synth.add_argument('--size', default='1920x1080', help='frame size (PIE: 1920x1080)')
    synth.add_argument('--jaad', help='a JAAD root whose pedestrian tracks some walkers replay')
    synth.add_argument('--sets', help='comma-separated sets to fill (default: set01..set06)')
    synth.set_defaults(func=cmd_synth)

    bag = verbs.add_parser('bag', help='write a rosbag2 (MCAP) bag of a PIE-layout video')
    bag.add_argument('root', help='the dataset root')
    bag.add_argument('out', help='the bag directory to create')
    bag.add_argument('--set', help='setXX (default: the first test set with a clip)')
    bag.add_argument('--video', help='video_XXXX (default: the first in the set)')
    bag.add_argument('--start', type=int, default=0, help='first frame (0)')
    bag.add_argument('--end', type=int, help='one past the last frame (default: all)')
    bag.add_argument('--compressed', action='store_true', help='JPEG CompressedImage')
    bag.add_argument('--calibration', help='a PIE calibration_data.json (default: built in)')
    bag.add_argument('--quiet', action='store_true', help='no progress bar')
    bag.set_defaults(func=cmd_bag)

    train = verbs.add_parser('train', help='train the detector, the ConvLSTM head, or both')
    train.add_argument('root', help='a PIE-layout dataset (real PIE or mini-PIE)')
    train.add_argument('--mode', required=True, choices=('detector', 'auxiliary', 'multitask'))
    train.add_argument('--config', default='edge', choices=tuple(PRESETS))
    train.add_argument('--out', default='runs/latest', help='the run directory')
    train.add_argument('--init', help='start from this checkpoint (auxiliary: the detector)')
    train.add_argument('--resume', help='continue a run from its last.safetensors')
    train.add_argument('--fps', type=float, default=10.0, help='training frame rate (10)')
    train.add_argument('--epochs', type=int,
                       help='the most epochs (20); with --resume, the epochs to run to in all, '
                            'extending a finished run of the constant schedule')
    train.add_argument('--batch', type=int, default=8)
    train.add_argument('--lr', type=float, default=1e-3)
    train.add_argument('--weight-decay', type=float, default=5e-4,
                       help="AdamW's decoupled weight decay (5e-4)")
    train.add_argument('--patience', type=int, default=5)
    train.add_argument('--seed', type=int, default=0)
    train.add_argument('--layer', type=int, help='tapped conv layer (default: as --init, or 18)')
    train.add_argument('--steps-per-epoch', type=int, default=0,
                       help='cap (0: all; a cap over one pass gives one pass, and says so)')
    train.add_argument('--val-samples', type=int, default=0, help='cap (0: all)')
    train.add_argument('--schedule', default='constant', choices=('constant', 'cosine'),
                       help='learning rate: constant, or cosine decay to 0 (constant)')
    train.add_argument('--lstm-hidden',
                       help="a fresh ConvLSTM head of these widths, e.g. 32,32 (where --init's "
                            'differ; see --fresh-head)')
    train.add_argument('--lstm-kernel', type=int, help='a fresh ConvLSTM head of this kernel')
    train.add_argument('--lstm-input-kernel', type=int,
                       help="a fresh ConvLSTM head with this kernel in its first layer's input "
                            'convolution, the per-frame projection the engine keeps (0: as '
                            '--lstm-kernel)')
    train.add_argument('--lstm-deep-input-kernel', type=int,
                       help="a fresh ConvLSTM head with this kernel in its deeper layers' input "
                            "convolutions, which each frame's own step runs (0: as "
                            '--lstm-kernel)')
    train.add_argument('--lstm-motion', action=argparse.BooleanOptionalAction,
                       help="a fresh ConvLSTM head whose first layer takes each tapped map's "
                            'change from the frame before beside it (--no-lstm-motion: the '
                            "maps alone, the paper's; default: as --init)")
    train.add_argument('--lstm-coords', action=argparse.BooleanOptionalAction,
                       help="a fresh ConvLSTM head whose first layer takes each cell's column "
                            'and row beside the tapped maps (CoordConv; --no-lstm-coords: the '
                            "maps alone, the paper's; default: as --init)")
    train.add_argument('--keep-head', action='store_true',
                       help="start a fresh head from --init's where the shapes allow (kernels "
                            'centre-cropped or zero-padded) instead of at random')
    train.add_argument('--fresh-head', action='store_true',
                       help="start the head at random even where --init's has every head "
                            'setting asked for (it is otherwise kept and trained on)')
    train.add_argument('--head-from',
                       help="start the ConvLSTM head from this checkpoint's where the shapes "
                            'allow (a trained head on the --init detector)')
    train.add_argument('--intent-pool', type=int,
                       help='a fresh ConvLSTM head on the tapped map pooled by this factor')
    train.add_argument('--flip-windows', action='store_true',
                       help='mirror each training window (auxiliary, multitask) with '
                            'probability 1/2; auxiliary taps twice the frames')
    train.add_argument('--window-stride', type=int, default=0,
                       help="samples between a track's training windows (auxiliary, multitask; "
                            "0: the PIE protocol's 7, which validation keeps)")
    train.add_argument('--iou-loss', type=float, default=0.0,
                       help="weight of a 1 - GIoU box loss beside Darknet's (0: Darknet's only)")
    train.add_argument('--anchor-assignment', choices=ANCHOR_ASSIGNMENTS,
                       help="best: Darknet's (boxes of a frame may share a cell and anchor); "
                            'free: such a box takes the best anchor free in its cell '
                            "(default: the init checkpoint's, else best)")
    train.add_argument('--ema', type=float, default=0.0,
                       help='validate and keep as best a moving average of the weights with '
                            'this decay, e.g. 0.995 (0: the weights themselves)')
    train.add_argument('--freeze-trunk', action='store_true',
                       help='detector, from --init: train only the layers after the tapped '
                            "conv, so the trunk and --init's ConvLSTM head stay as they are "
                            '(the head then needs no new training)')
    train.add_argument('--device', default='cpu')
    train.add_argument('--amp', action='store_true',
                       help='bfloat16 autocast on the CPU too (always on with cuda); fast on '
                            'CPUs with AMX')
    train.add_argument('--cache', help='frame cache directory (~/.cache/pedmtl_ros)')
    train.set_defaults(func=cmd_train)

    evaluation = verbs.add_parser('eval', help='intention and detection metrics (test split)')
    evaluation.add_argument('root', help='a PIE-layout dataset (real PIE or mini-PIE)')
    evaluation.add_argument('--checkpoint', help='default: the shipped demo weights; may hold '
                                                 '{layer} for a --layer range')
    evaluation.add_argument('--layer', help='N or A..B (e.g. 17..20: Table 2 of the paper)')
    evaluation.add_argument('--split', default='test', choices=('test', 'val'),
                            help='test (the protocol), or val to choose between runs (test)')
    evaluation.add_argument('--nms', type=float, default=0.45,
                            help='NMS IoU threshold of the detections scored for AP (0.45)')
    evaluation.add_argument('--json', action='store_true', help='print JSON')
    evaluation.add_argument('--out', help='write roc.png and eval.json here')
    evaluation.add_argument('--batch', type=int, default=8)
    evaluation.add_argument('--device', default='cpu')
    evaluation.add_argument('--precision', default='fp32', choices=('fp32', 'bf16'),
                            help="the detector's arithmetic, as detector_node's precision "
                                 'parameter (fp32)')
    evaluation.add_argument('--cache', help='frame cache directory (~/.cache/pedmtl_ros)')
    evaluation.set_defaults(func=cmd_eval)

    comparison = verbs.add_parser('compare', help='two pedmtl eval --json results, paired by '
                                                  'pedestrian: is B better than A?')
    comparison.add_argument('a', help='the eval JSON of model A')
    comparison.add_argument('b', help='the eval JSON of model B, on the same split')
    comparison.add_argument('--row', action='append',
                            help='a row to compare (repeatable; default: every row)')
    comparison.add_argument('--rounds', type=int, default=1000, help='bootstrap rounds (1000)')
    comparison.add_argument('--seed', type=int, default=0)
    comparison.add_argument('--json', action='store_true', help='print JSON')
    comparison.set_defaults(func=cmd_compare)

    demo = verbs.add_parser('demo', help='detector_node on a bag, with a planner and a summary')
    demo.add_argument('bag', nargs='?', default='bags/pedmtl_demo', help='the bag directory')
    demo.add_argument('--out', default='out', help='where the annotated video goes (out/)')
    demo.add_argument('--checkpoint', help='default: the shipped demo weights')
    demo.add_argument('--rate', type=float, default=1.0, help='playback speed (1.0)')
    demo.add_argument('--quiet', action='store_true', help='print only the summary')
    demo.set_defaults(func=cmd_demo)

    replay = verbs.add_parser('replay', help="a bag through the node's per-frame logic "
                                             'offline, with frames dropped at random')
    replay.add_argument('bag', nargs='?', default='bags/pedmtl_demo', help='the bag directory')
    replay.add_argument('--checkpoint', help='default: the shipped demo weights')
    replay.add_argument('--drop', type=float, nargs='+', default=[0.0, 0.1, 0.3],
                        help='fractions of frames dropped (0 0.1 0.3)')
    replay.add_argument('--drop-at', choices=('bag', 'node'), default='bag',
                        help='drop images of the bag, or frames due at a busy node (bag)')
    replay.add_argument('--seeds', type=int, nargs='+', default=[0, 1, 2],
                        help='random seeds of each fraction (0 1 2)')
    replay.add_argument('--max-gap-s', type=float,
                        help="the longest gap the window bridges (the node's default, 0.5)")
    replay.add_argument('--fill', action='store_true',
                        help="fill a bridged gap's missed slots with the frame after it (not "
                             'what the node does; for comparison)')
    replay.add_argument('--json', action='store_true', help='print JSON')
    replay.set_defaults(func=cmd_replay)

    soak = verbs.add_parser('soak', help='detector_node on a looped stream: RSS and latency')
    soak.add_argument('bag', nargs='?', default='bags/pedmtl_demo', help='the bag directory')
    soak.add_argument('--seconds', type=float, default=600.0, help='duration (600)')
    soak.add_argument('--rate', type=float, default=30.0, help='images per second (30)')
    soak.add_argument('--warmup', type=float, help='seconds not judged (10%%, at least 5)')
    soak.add_argument('--out', default='out', help='where soak.json and soak.png go (out/)')
    soak.add_argument('--checkpoint', help='default: the shipped demo weights')
    soak.add_argument('--annotated', action='store_true',
                      help='also subscribe to /pedestrians/image_annotated, as RViz would')
    soak.add_argument('--param', action='append', default=[], metavar='NAME:=VALUE',
                      help='a detector_node parameter, e.g. lookahead:=false (repeatable)')
    soak.add_argument('--size', metavar='WxH',
                      help="rescale the bag's images to this size first, e.g. 1920x1080")
    soak.add_argument('--raw', action='store_true',
                      help='send compressed images decoded, as raw bgr8 (the raw transport)')
    soak.set_defaults(func=cmd_soak)

    bench = verbs.add_parser('bench', help='latency of single shot against sequential')
    bench.add_argument('--config', default='edge', choices=tuple(PRESETS))
    bench.add_argument('--checkpoint', help='time this checkpoint instead of --config')
    bench.add_argument('--peds', default='0,1,2,4,8,16,32', help='pedestrian counts')
    bench.add_argument('--device', default='cpu')
    bench.add_argument('--repeats', type=int, default=5, help='timed rounds per count (5)')
    bench.add_argument('--warmup', type=int, default=2, help='untimed rounds first (2)')
    bench.add_argument('--vgg-divisor', type=int, default=1,
                       help='sequential backbone width divisor (1 = VGG16)')
    bench.add_argument('--precision', default='fp32', choices=('fp32', 'bf16'),
                       help="the optimized engines' detector arithmetic (fp32)")
    bench.add_argument('--json', action='store_true', help='print JSON')
    bench.add_argument('--plot', help='write a latency plot (PNG)')
    bench.set_defaults(func=cmd_bench)

    baseline = verbs.add_parser('baseline', help='train and evaluate the sequential baseline')
    baseline.add_argument('root', help='a PIE-layout dataset')
    baseline.add_argument('--out', default='runs/baseline', help='the run directory')
    baseline.add_argument('--fps', type=float, default=10.0)
    baseline.add_argument('--vgg-divisor', type=int, default=4,
                          help='VGG16 width divisor (4: the reduced-width VGG16/4)')
    baseline.add_argument('--vgg-weights', help='safetensors VGG16 trunk weights (default: '
                                                'random, as no ImageNet weights ship)')
    baseline.add_argument('--epochs', type=int, default=60, help='the most epochs (60)')
    baseline.add_argument('--patience', type=int,
                          help='stop after this many epochs without a lower validation loss '
                               '(0: never; default 10 with --boxes truth, never with detector '
                               'or tracked)')
    baseline.add_argument('--test-root', help='evaluate on the test split of this dataset')
    baseline.add_argument('--boxes', choices=BOX_SOURCES, default='truth',
                          help="the pedestrians' boxes: the annotations' (truth), or a "
                               "detector's matched to them, holding the last one where it "
                               "missed (detector) or coasting on the tracker's filter (tracked)")
    baseline.add_argument('--detector',
                          help='the checkpoint whose detector gives --boxes detector or tracked '
                               '(default: the shipped weights)')
    baseline.add_argument('--seed', type=int, default=0)
    baseline.add_argument('--cache', help='frame cache directory')
    baseline.set_defaults(func=cmd_baseline)

    play = verbs.add_parser('play', help='publish a bag through rclpy with its timing')
    play.add_argument('bag', help='the bag directory')
    play.add_argument('--rate', type=float, default=1.0, help='speed factor (1.0)')
    play.add_argument('--loop', action='store_true', help='play again at the end')
    play.add_argument('--clock', action='store_true', help='publish /clock')
    play.add_argument('--topics', nargs='+', help='only these topics')
    play.add_argument('--wait', type=float, default=2.0,
                      help='seconds to wait for subscribers on every topic first (2)')
    play.add_argument('--delay', type=float, default=0.0,
                      help='seconds to sleep before every pass, as ros2 bag play --delay (0)')
    play.set_defaults(func=cmd_play)
    return parser


def main(argv=None):
    """
    Run the command line.

    :param argv: arguments (default: ``sys.argv[1:]``)
    :returns: the exit code: 0 on success, 2 on a usage or input error
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, 'cfg', None) and not args.weights:
        parser.error('--cfg needs --weights')
    for name in ('conf', 'nms'):
        value = getattr(args, name, None)
        if value is not None and not 0.0 <= value <= 1.0:
            parser.error(f'--{name} must lie in [0, 1], got {value}')
    try:
        return args.func(args)
    except (PedmtlError, ValueError) as exc:
        print(f'pedmtl: error: {exc}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
