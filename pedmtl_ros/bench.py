"""
``pedmtl bench``: the paper's Table 3 measured here, single shot against sequential.

All variants run in one process on the same frames, interleaved round-robin after a warm-up,
for each pedestrian count:

- **detector only**: preprocessing, YOLOv2, decoding and NMS;
- **detector only, optimized**: the same with the optimized engine's detector (batch norm
  folded, channels-last), the fair reference for the optimized single shot;
- **single shot**: the streaming engine, trunk then the detector rest and the ConvLSTM head in
  two threads, then association of ``peds`` pedestrians;
- **single shot, serial heads**: the same engine with the heads one after the other;
- **single shot, optimized**: batch norm folded, each frame's first ConvLSTM projection kept in
  a ring instead of recomputed for the whole window, and the windows under way advanced a
  step each per frame, in batches, instead of the frame's window recomputed; its heads in
  parallel or in series as its warm-up chose and its frames recheck (``optimized_heads``);
- **single shot, lookahead**: the optimized engine that runs the steps of the windows under
  way in the background once a frame's result is out (``lookahead``), with its
  heads in parallel or in series the same way
  (``lookahead_heads``), and its ConvLSTM cells packed for oneDNN, or where they cannot be,
  NCHW or channels-last, the same way (``intent_layout``, for the optimized engine too). Its
  time is
  a frame's latency when the frame arrives after those steps are done (the bench waits for
  them, untimed, before the next variant runs); their own time is the ``ahead`` stage, work
  moved off the latency path, not removed. With frames back to back (``stream_fps``) the
  next frame's trunk runs beside those steps, on a thread of its own;
- **sequential**: the detector, then per pedestrian a VGG16 crop encoding and the ConvLSTM and
  box LSTM over its cached window (per-track caches, as a streaming port would keep).

Pedestrian boxes for the association and the sequential branch are placed on the frame, so the
work per pedestrian is real whatever the (demo or random) weights detect.
"""

import json
import resource
import time

import numpy as np
from pedmtl_ros.config import preset
from pedmtl_ros.engine import StreamingEngine
from pedmtl_ros.inference import detect, detections_from_raw, preprocess
from pedmtl_ros.model.multitask import MultitaskNet
from pedmtl_ros.model.sequential import SequentialIntent, SequentialStream
import torch


def _param_mb(*modules):
    return sum(p.numel() * p.element_size() for m in modules for p in m.parameters()) / 2**20


def count_flops(model):
    """
    Count the floating-point operations of one streaming frame, per head.

    The detector runs once per frame; the intention head projects the new frame's tapped map
    once (the ring buffer keeps the older projections) and runs the recurrence over the whole
    window, since the window's first frame changes every frame. When the detector already
    keeps every core busy, ``1 + intent_share`` bounds the single-shot/detector latency ratio
    from below at equal throughput per FLOP.

    :param model: a :class:`~pedmtl_ros.model.multitask.MultitaskNet`
    :returns: ``{'detector_gflop', 'intent_gflop', 'intent_share'}`` (multiply-adds count 2)
    """
    from torch.utils.flop_counter import FlopCounterMode
    parameter = next(model.parameters())
    grid = model.detector.grid
    frame = parameter.new_zeros(1, 3, *model.detector.input_size)
    tap = parameter.new_zeros(1, model.detector.tap_channels, *grid)
    with torch.inference_mode():
        with FlopCounterMode(display=False) as counter:
            model.detector(frame)
        detector = counter.get_total_flops()
        with FlopCounterMode(display=False) as counter:
            gates = model.intent.input_gates(tap)  # [1, 4 * hidden, H, W]
            window = gates.unsqueeze(1).expand(1, model.config.seq_len, *gates.shape[1:])
            model.intent.forward_gates(window)
        intent = counter.get_total_flops()
    return {'detector_gflop': detector / 1e9, 'intent_gflop': intent / 1e9,
            'intent_share': intent / detector}


def scene_region(raw, num_anchors, pedestrian_class, count, seed=0):
    """
    Build a region output holding ``count`` confident, separate pedestrians.

    The bench's weights are random and detect nothing meaningful, so each frame's region
    output is replaced by this one after the real head has run: the engine's decode, NMS,
    association and per-pedestrian records then handle ``count`` pedestrians in view.
    They sit on anchor 0 of cells two apart in both directions, with boxes a twentieth of the
    anchor, so no two overlap and NMS keeps them all.

    :param raw: ``[1, A * (5 + C), H, W]``, a real head output (shape, dtype, device kept)
    :param num_anchors: ``A``
    :param pedestrian_class: the pedestrian class id
    :param count: pedestrians to place
    :param seed: the seed choosing their cells
    :returns: ``[1, A * (5 + C), H, W]``
    :raises ValueError: when ``count`` is negative or more than the cells two apart
    """
    _, channels, h, w = raw.shape
    rows, cols = np.meshgrid(np.arange(0, h, 2), np.arange(0, w, 2), indexing='ij')
    if not 0 <= count <= rows.size:
        raise ValueError(f'{count} pedestrians do not fit {rows.size} separate cells')
    chosen = np.random.default_rng(seed).choice(rows.size, count, replace=False)
    r = torch.as_tensor(rows.ravel()[chosen], device=raw.device)
    c = torch.as_tensor(cols.ravel()[chosen], device=raw.device)
    out = torch.full_like(raw, -20.0)
    view = out.view(1, num_anchors, channels // num_anchors, h, w)  # [1, A, 5 + C, H, W]
    view[0, 0, 0:2, r, c] = 0.0  # centred in the cell
    view[0, 0, 2:4, r, c] = -3.0  # exp(-3): a twentieth of the anchor
    view[0, 0, 4, r, c] = 10.0  # objectness
    view[0, 0, 5 + pedestrian_class, r, c] = 10.0
    return out


class _SceneDetector:
    """A detector whose region output is swapped for a scene after it has run."""

    def __init__(self, detector):
        self._detector = detector
        self.scene = None

    def __getattr__(self, name):
        return getattr(self._detector, name)

    def __call__(self, x):
        raw = self._detector(x)  # the real cost is paid
        return raw if self.scene is None else self.scene

    def rest(self, cache):
        raw = self._detector.rest(cache)
        return raw if self.scene is None else self.scene


def _boxes(count, size, rng):
    h, w = size
    x = rng.uniform(0, w - 40, count)
    y = rng.uniform(h * 0.4, h - 90, count)
    return np.stack([x, y, x + 30, y + 80], axis=1)


def _stream_fps(engines, next_frame, frames, blocks, sync):
    # frames back to back, each one as soon as the last result is out, as from a camera faster
    # than the engine; the lookahead engine's last background steps are counted. Blocks of
    # each engine alternate, and each engine's figure is its median block
    rounds = {name: [] for name in engines}
    for engine in engines.values():
        engine.wait_ahead()
    for _ in range(blocks):
        for name, engine in engines.items():
            sync()
            start = time.perf_counter()
            for _ in range(frames):
                engine.process(next_frame())
            engine.wait_ahead()
            sync()
            rounds[name].append(frames / (time.perf_counter() - start))
    fps = {name: float(np.median(values)) for name, values in rounds.items()}
    fps.update(frames=frames, rounds_fps=rounds)
    return fps


def run_bench(config='edge', peds=(0, 1, 2, 4, 8, 16, 32), device='cpu', repeats=5, warmup=2,
              seed=0, vgg_divisor=1, checkpoint=None, log=print, precision='fp32'):
    """
    Measure every variant.

    :param config: ``paper`` or ``edge`` (ignored when ``checkpoint`` is given)
    :param peds: the pedestrian counts
    :param device: ``cpu`` or ``cuda``
    :param repeats: timed rounds per count
    :param warmup: untimed rounds first
    :param seed: the seed of weights, frames and boxes
    :param vgg_divisor: 1 for VGG16 in the sequential branch, 4 for the reduced variant
    :param checkpoint: a checkpoint to time instead of a fresh ``config`` model
    :param log: where progress goes
    :param precision: the optimized and lookahead engines' detector arithmetic (``fp32`` or
        ``bf16``, :class:`~pedmtl_ros.engine.StreamingEngine`), and so the optimized
        detector's alone; the other variants stay float32
    :returns: the JSON-ready result (median and p95 in ms per variant and count). Every
        variant, the detectors alone too, sees ``peds`` pedestrians a frame
        (:func:`scene_region`); a
        row's ``postprocess_ms`` is the optimized engine's median for decode, NMS,
        association and records, the only stage that depends on the count; its
        ``rounds_ms`` holds every timed round of each variant (and of ``postprocess``);
        ``stream_fps`` the optimized and lookahead engines' throughput with frames back to
        back (at the last count): the median of three alternating blocks of ``2 T`` frames
        each (``frames``; every block's figure in ``rounds_fps``)
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    if checkpoint:
        from pedmtl_ros.checkpoint import load_checkpoint
        model = load_checkpoint(checkpoint, device)['model']
    else:
        model = MultitaskNet(preset(config)).eval()
    model.to(device)
    sequential = SequentialIntent(width_divisor=vgg_divisor).eval()
    stream = SequentialStream(sequential, device)
    size = (360, 640)
    frames = [rng.integers(0, 256, size + (3,), dtype=np.uint8) for _ in range(16)]
    parallel = StreamingEngine(model, device, conf_threshold=0.25)
    serial = StreamingEngine(model, device, conf_threshold=0.25, parallel=False)
    optimized = StreamingEngine(model, device, conf_threshold=0.25, optimize=True,
                                precision=precision)
    lookahead = StreamingEngine(model, device, conf_threshold=0.25, optimize=True,
                                lookahead=True, precision=precision)
    # as the node runs it: heads in parallel or in series and the ConvLSTM NCHW or
    # channels-last, whichever warm-up timed faster (the optimized engine chooses its layout)
    heads = {'lookahead': lookahead.warm_up(choose_heads=True, choose_layout=True),
             'optimized': optimized.warm_up(choose_heads=True, choose_layout=True)}
    engines = (parallel, serial, optimized, lookahead)
    # the detectors alone see the row's pedestrians too: they decode and suppress as many
    detector_plain = _SceneDetector(model.detector)
    detector_optimized = _SceneDetector(optimized.detector)
    scenes = [_SceneDetector(engine.detector) for engine in engines]
    for engine, scene in zip(engines, scenes):
        engine.detector = scene
    scenes += [detector_plain, detector_optimized]
    sync = torch.cuda.synchronize if str(device).startswith('cuda') else (lambda: None)
    results = []
    frame_index = [0]

    def next_frame():
        frame_index[0] += 1
        return frames[frame_index[0] % len(frames)]

    # per-stage times of the single-shot engines, from each timed frame's FrameResult: of
    # the current count in per_count, of every count in stages (merged after each count)
    stages = {name: {} for name in ('single_shot', 'single_shot_serial',
                                    'single_shot_optimized', 'single_shot_lookahead')}
    recording = [False]

    def single_shot(engine, count, name):
        def run():
            result = engine.process(next_frame())
            if len(result.pedestrians) != count:
                raise RuntimeError(f'{name} saw {len(result.pedestrians)} pedestrians, '
                                   f'not {count}')
            if recording[0]:
                for stage, (begin, end) in result.timings.items():
                    per_count[name].setdefault(stage, []).append((end - begin) * 1e3)
            return result
        return run

    def detector_only(count, optimize):
        def run():
            if optimize:
                with torch.inference_mode():
                    x = preprocess(next_frame(), detector_optimized.input_size,
                                   device).contiguous(memory_format=torch.channels_last)
                    x = x.to(optimized.dtype)
                    found = detections_from_raw(detector_optimized(x), detector_optimized,
                                                size, 0.25, 0.45)
            else:
                found = detect(detector_plain, next_frame(), 0.25, 0.45, device)
            seen = int((found.labels == model.config.pedestrian_class).sum())
            if seen != count:
                raise RuntimeError(f'the detector alone saw {seen} pedestrians, not {count}')
        return run

    def sequential_run(count):
        boxes = _boxes(count, size, rng)
        tracks = list(range(count))

        def run():
            image = next_frame()
            detect(detector_plain, image, 0.25, 0.45, device)
            stream.process(image, boxes, tracks)
        return run

    with torch.inference_mode():
        template = model.detector(preprocess(frames[0], model.detector.input_size, device))
    for count in peds:
        for scene in scenes:
            scene.scene = scene_region(template, model.detector.num_anchors,
                                       model.config.pedestrian_class, count, seed)
        per_count = {name: {} for name in stages}
        # fill every engine's window and every track's cache first
        for _ in range(model.config.seq_len):
            for engine in engines:
                engine.process(next_frame())
        with torch.inference_mode():
            feature = sequential.crop_features(torch.rand(1, 3, 224, 224, device=device))[0]
        stream.fill(range(count), feature, [0.4, 0.4, 0.45, 0.6])
        variants = {'detector': detector_only(count, optimize=False),
                    'single_shot': single_shot(parallel, count, 'single_shot'),
                    'single_shot_serial': single_shot(serial, count, 'single_shot_serial'),
                    'detector_optimized': detector_only(count, optimize=True),
                    'single_shot_optimized': single_shot(optimized, count,
                                                         'single_shot_optimized'),
                    'single_shot_lookahead': single_shot(lookahead, count,
                                                         'single_shot_lookahead'),
                    'sequential': sequential_run(count)}
        times = {name: [] for name in variants}
        for round_index in range(warmup + repeats):
            recording[0] = round_index >= warmup
            for name, run in variants.items():
                sync()
                start = time.perf_counter()
                run()
                sync()
                if round_index >= warmup:
                    times[name].append((time.perf_counter() - start) * 1e3)
                lookahead.wait_ahead()  # its background steps end before the next variant
        row = {'peds': count}
        for name, values in times.items():
            row[f'{name}_ms'] = float(np.median(values))
            row[f'{name}_p95_ms'] = float(np.percentile(values, 95))
        post = per_count['single_shot_optimized']['associate']
        row['postprocess_ms'] = float(np.median(post))
        # every timed round, in order, so that an outlying median can be traced to its rounds
        row['rounds_ms'] = {name: [round(v, 3) for v in values]
                            for name, values in times.items()}
        row['rounds_ms']['postprocess'] = [round(v, 3) for v in post]
        for name, found in per_count.items():
            for stage, values in found.items():
                stages[name].setdefault(stage, []).extend(values)
        results.append(row)
        log(f'{count:3d} peds: detector {row["detector_ms"]:.1f} ms (optimized '
            f'{row["detector_optimized_ms"]:.1f}), single shot '
            f'{row["single_shot_ms"]:.1f} ms (serial {row["single_shot_serial_ms"]:.1f}, '
            f'optimized {row["single_shot_optimized_ms"]:.1f}, lookahead '
            f'{row["single_shot_lookahead_ms"]:.1f}), sequential {row["sequential_ms"]:.1f} ms')
    throughput = _stream_fps({'single_shot_optimized': optimized,
                              'single_shot_lookahead': lookahead},
                             next_frame, 2 * model.config.seq_len, 3, sync) if results else None
    for engine in engines:
        engine.close()
    crop_ms = None
    if results:
        # the per-crop cost of the sequential branch, for the ratio's ceiling
        crop = torch.rand(1, 3, 224, 224, device=device)
        with torch.inference_mode():
            for _ in range(2):
                sequential.crop_features(crop)
            samples = []
            for _ in range(repeats):
                sync()
                start = time.perf_counter()
                sequential.crop_features(crop)
                sync()
                samples.append((time.perf_counter() - start) * 1e3)
        crop_ms = float(np.median(samples))
    return {'config': model.config.name, 'device': str(device), 'precision': precision,
            'threads': torch.get_num_threads(), 'repeats': repeats,
            'sequential_backbone': sequential.name, 'results': results,
            'vgg16_crop_ms': crop_ms, 'stream_fps': throughput,
            # whether frames back to back left the lookahead engine rolling its windows inline
            'lookahead_inline_rolls_at_end': lookahead.inline_rolls,
            **{f'{name}_heads': dict(heads[name], parallel_at_end=engine.heads_parallel,
                                     parallel=heads[name]['parallel_ms'] <=
                                     heads[name]['serial_ms'])
               for name, engine in (('optimized', optimized), ('lookahead', lookahead))},
            'intent_layout': {name: dict(engine.layout_ms or {}, layout=engine.intent_layout)
                              for name, engine in (('single_shot_optimized', optimized),
                                                   ('single_shot_lookahead', lookahead))},
            # medians over every timed frame; in parallel engines detector and intent overlap
            'stages_ms': {name: {stage: float(np.median(v)) for stage, v in found.items()}
                          for name, found in stages.items()},
            'flops': count_flops(model),
            'param_mb': {'single_shot': _param_mb(model),
                         'sequential': _param_mb(model.detector, sequential)},
            'peak_rss_mb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def write_plot(result, path):
    """
    Plot latency against pedestrian count.

    :param result: the dict of :func:`run_bench`
    :param path: the PNG
    :returns: the path
    """
    from pedmtl_ros.plotting import line_plot
    peds = [r['peds'] for r in result['results']]
    series = {name.replace('_', ' '): (peds, [r[f'{name}_ms'] for r in result['results']])
              for name in ('detector', 'detector_optimized', 'single_shot',
                           'single_shot_serial', 'single_shot_optimized',
                           'single_shot_lookahead', 'sequential')}
    return line_plot(path, series, 'pedestrians', 'ms per frame',
                     f'{result["config"]} on {result["device"]} ({result["threads"]} threads)')


def format_table(result):
    """
    Render the measurements as a Markdown table.

    :param result: the dict of :func:`run_bench`
    :returns: the table text
    """
    lines = ['| peds | detector ms | single shot ms | serial heads ms | optimized detector ms | '
             'optimized single shot ms | optimized ratio | lookahead single shot ms | '
             'lookahead ratio | sequential ms |',
             '|---|---|---|---|---|---|---|---|---|---|']
    for r in result['results']:
        ratio = r['single_shot_optimized_ms'] / r['detector_optimized_ms']
        ahead = r['single_shot_lookahead_ms'] / r['detector_optimized_ms']
        lines.append(f'| {r["peds"]} | {r["detector_ms"]:.1f} | {r["single_shot_ms"]:.1f} | '
                     f'{r["single_shot_serial_ms"]:.1f} | {r["detector_optimized_ms"]:.1f} | '
                     f'{r["single_shot_optimized_ms"]:.1f} | {ratio:.2f} | '
                     f'{r["single_shot_lookahead_ms"]:.1f} | {ahead:.2f} | '
                     f'{r["sequential_ms"]:.1f} |')
    stream = result.get('stream_fps')
    if stream:
        lines.append('')
        blocks = len(stream['rounds_fps']['single_shot_optimized'])
        lines.append(f'back to back (median of {blocks} blocks of {stream["frames"]} frames): '
                     f'optimized single shot {stream["single_shot_optimized"]:.1f} fps, '
                     f'lookahead {stream["single_shot_lookahead"]:.1f} fps')
    for name in ('optimized', 'lookahead'):
        heads = result.get(f'{name}_heads')
        if heads:
            lines.append(f'{name} heads {"in parallel" if heads["parallel"] else "in series"} '
                         f'after warm-up (the heads {heads["parallel_ms"]:.1f} ms a frame in '
                         f'parallel, {heads["serial_ms"]:.1f} in series)')
    layouts = result.get('intent_layout')
    if layouts:
        shown = {'nchw': 'NCHW', 'channels_last': 'channels-last',
                 'packed': 'packed for oneDNN (no layout to choose)'}
        lines.append('ConvLSTM layout after warm-up (a frame of intention work, NCHW / '
                     'channels-last): ' + ', '.join(
                         f'{name.replace("single_shot_", "")} {shown[v["layout"]]}' + (
                             f' ({v["nchw"]:.1f} / {v["channels_last"]:.1f} ms)'
                             if 'nchw' in v else '')
                         for name, v in layouts.items()))
    return '\n'.join(lines)


def format_stages(result):
    """
    Render the single-shot engines' stage medians as a Markdown table.

    :param result: the dict of :func:`run_bench`
    :returns: the table text
    """
    names = ('trunk', 'detector', 'intent', 'associate', 'ahead')
    lines = ['| engine | ' + ' | '.join(f'{n} ms' for n in names) + ' |',
             '|---|' + '---|' * len(names)]
    for engine, found in result['stages_ms'].items():
        cells = ' | '.join(f'{found[n]:.1f}' if n in found else '-' for n in names)
        lines.append(f'| {engine.replace("_", " ")} | {cells} |')
    rows = result['results']
    if len(rows) > 1 and 'postprocess_ms' in rows[0]:
        first, last = rows[0], rows[-1]
        growth = (last['postprocess_ms'] - first['postprocess_ms']) / \
            first['single_shot_optimized_ms']
        lines.append('')
        worst = max(rows, key=lambda r: r['postprocess_ms'])
        lines.append(f'per-pedestrian stage (decode, NMS, association, records; optimized): '
                     f'{first["postprocess_ms"]:.2f} ms at {first["peds"]} peds, '
                     f'{last["postprocess_ms"]:.2f} ms at {last["peds"]}: '
                     f'{100 * growth:+.2f}% of the optimized single shot at {first["peds"]}; '
                     f'largest {worst["postprocess_ms"]:.2f} ms at {worst["peds"]}')
    flops = result.get('flops')
    if flops:
        lines.append('')
        lines.append(f'FLOPs per frame: detector {flops["detector_gflop"]:.2f} G, intention '
                     f'head {flops["intent_gflop"]:.2f} G ({100 * flops["intent_share"]:.0f}% '
                     f'of the detector): single shot / detector >= '
                     f'{1 + flops["intent_share"]:.2f} at equal throughput per FLOP')
    return '\n'.join(lines)


def to_json(result):
    """
    Serialise a result.

    :param result: the dict of :func:`run_bench`
    :returns: JSON text
    """
    return json.dumps(result, indent=2)
