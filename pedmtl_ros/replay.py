"""
``pedmtl replay``: a bag through the node's per-frame logic offline, with frames dropped.

The bag's images go through :class:`~pedmtl_ros.stream.PedestrianStream`, the logic
``detector_node`` runs on each frame, without ROS and without timing: every run of the same
bag, drop fraction and seed gives the same tables. Frames are dropped at random where a real
stream loses them:

- ``bag``: images lost before the node (a lossy link, a camera driver dropping frames);
- ``node``: frames the node would have taken but was too busy for (a loaded host); the
  images after such a frame are dropped with it until the next one falls due.

With ``fill``, a bridged gap's missed slots are filled with the frame after it (the engine
runs it once per missed slot before the stream takes it): the design the node does not use,
kept here to compare against.

Each run is scored against the bag's ``/pie/ground_truth``: the share of pedestrians after
the stream's first full window that carry a known intent, and intention accuracy on the
detections matched to a ground-truth box (IoU at least 0.5) where both intents are known.
"""

import math

import cv2
import numpy as np
from pedmtl_ros.data.bags import read_bag, table_from_cloud, TRUTH_TOPIC
from pedmtl_ros.errors import InputError
from pedmtl_ros.stream import Camera, PedestrianStream
from pedmtl_ros.tracking import iou_matrix

DROP_POINTS = ('bag', 'node')
BOX_KEYS = ('u_min', 'v_min', 'u_max', 'v_max')


def match_truth(table, truth, threshold=0.5):
    """
    Match a frame's detections to its ground truth, best IoU first, each box once.

    :param table: the frame's ``/pedestrians/intent`` table
    :param truth: its ground-truth table (same schema)
    :param threshold: the least IoU of a match
    :returns: ``[(detection row, truth row), ...]``
    """
    if not len(table) or not len(truth):
        return []
    iou = iou_matrix(np.stack([table[k] for k in BOX_KEYS], 1),
                     np.stack([truth[k] for k in BOX_KEYS], 1))
    pairs, used = [], set()
    for d in np.argsort(-iou.max(axis=1), kind='stable'):
        g = int(np.argmax(iou[d]))
        if iou[d, g] < threshold or g in used:
            continue
        used.add(g)
        pairs.append((int(d), g))
    return pairs


def read_stream(bag):
    """
    Read a bag's camera stream and ground truth.

    :param bag: the bag directory
    :returns: ``(frames, truth, camera)``: ``[(stamp_ns, rgb), ...]`` in stamp order,
        ``{stamp_ns: table}`` and the :class:`~pedmtl_ros.stream.Camera` of its first
        ``CameraInfo`` (PIE's where it has none)
    :raises InputError: when the bag is unreadable or holds no images
    """
    frames, truth, camera = [], {}, None
    for topic, _, msg in read_bag(bag):
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        kind = type(msg).__name__
        if kind == 'sensor_msgs__msg__CompressedImage':
            bgr = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise InputError(str(bag), f'{topic} at {stamp} ns is not a decodable image')
            frames.append((stamp, np.ascontiguousarray(bgr[..., ::-1])))
        elif kind == 'sensor_msgs__msg__Image':
            if msg.encoding not in ('bgr8', 'rgb8'):
                raise InputError(str(bag), f'{topic}: unsupported encoding {msg.encoding!r}')
            image = np.frombuffer(bytes(msg.data), np.uint8).reshape(
                msg.height, msg.step)[:, :msg.width * 3].reshape(msg.height, msg.width, 3)
            frames.append((stamp, np.ascontiguousarray(
                image[..., ::-1] if msg.encoding == 'bgr8' else image)))
        elif kind == 'sensor_msgs__msg__CameraInfo' and camera is None and msg.k[0] > 0:
            camera = Camera((msg.k[0], msg.k[4], msg.k[2], msg.k[5]), (msg.height, msg.width))
        elif topic == TRUTH_TOPIC:
            try:
                truth[stamp] = table_from_cloud(msg)
            except ValueError as exc:
                raise InputError(str(bag), f'{TRUTH_TOPIC}: {exc}') from None
    if not frames:
        raise InputError(str(bag), 'the bag holds no images')
    frames.sort(key=lambda frame: frame[0])
    return frames, truth, camera or Camera()


def replay(stream, frames, drop=0.0, drop_at='bag', seed=0, camera=Camera(), fill=False):
    """
    Feed frames to a stream, dropping some at random.

    :param stream: a fresh :class:`~pedmtl_ros.stream.PedestrianStream`
    :param frames: ``[(stamp_ns, rgb), ...]``
    :param drop: the fraction of frames dropped, in ``[0, 1)``
    :param drop_at: where (:data:`DROP_POINTS`): ``bag`` images, or frames due at the ``node``
    :param seed: the drops' random seed
    :param camera: the :class:`~pedmtl_ros.stream.Camera`
    :param fill: fill the slots a bridged gap missed with the frame after it
    :returns: ``{stamp_ns: table}`` of the frames the stream took, and the dropped count
    :raises ValueError: for a drop fraction outside ``[0, 1)`` or an unknown ``drop_at``
    """
    if not 0.0 <= drop < 1.0:
        raise ValueError(f'drop must lie in [0, 1), got {drop}')
    if drop_at not in DROP_POINTS:
        raise ValueError(f'drop_at must be one of {", ".join(DROP_POINTS)}, got {drop_at!r}')
    rng = np.random.default_rng(seed)
    period = stream.sampler.period * (1.0 - stream.sampler.tolerance)
    outputs, dropped, busy_since = {}, 0, None
    for stamp_ns, rgb in frames:
        stamp = stamp_ns * 1e-9
        if drop_at == 'bag' and rng.random() < drop:
            dropped += 1
            continue
        if busy_since is not None and stamp - busy_since < period:
            dropped += 1  # the node is still busy with the frame it missed
            continue
        busy_since = None
        if drop_at == 'node' and stream.due(stamp) and rng.random() < drop:
            dropped, busy_since = dropped + 1, stamp
            continue
        if fill:
            _fill(stream, rgb, stamp)
        frame = stream.feed(rgb, rgb.shape[:2], stamp, camera)
        if frame is not None:
            outputs[stamp_ns] = frame.table
    return outputs, dropped


def _fill(stream, rgb, stamp):
    # the slots a gap the sampler will bridge missed, taken by this frame beforehand
    sampler = stream.sampler
    if sampler.last_taken is None or stamp < sampler.last_seen:
        return
    gap = stamp - sampler.last_taken
    if 1.5 * sampler.period < gap <= sampler.max_gap_s:
        for _ in range(round(gap / sampler.period) - 1):
            stream.engine.process(rgb, rgb.shape[:2])


def score(outputs, truth, seq_len):
    """
    Score a replay against the ground truth.

    :param outputs: ``{stamp_ns: table}`` of :func:`replay`
    :param truth: ``{stamp_ns: table}`` of the ground truth
    :param seq_len: the window length: the first ``seq_len - 1`` frames are not counted for
        known intent, since no window can be full yet
    :returns: ``{'frames', 'pedestrians', 'known_share', 'scored', 'accuracy'}``
    """
    pedestrians = known = scored = correct = 0
    for index, (stamp, table) in enumerate(sorted(outputs.items())):
        if index >= seq_len - 1:
            pedestrians += len(table)
            known += int((table['intent'] != 255).sum())
        gt = truth.get(stamp)
        if gt is None:
            continue
        for d, g in match_truth(table, gt):
            if table['intent'][d] != 255 and gt['intent'][g] != 255:
                scored += 1
                correct += int(table['intent'][d] == gt['intent'][g])
    return {'frames': len(outputs), 'pedestrians': pedestrians,
            'known_share': known / pedestrians if pedestrians else math.nan,
            'scored': scored, 'accuracy': correct / scored if scored else math.nan}


def run_replays(bag, loaded, drops=(0.0, 0.1, 0.3), seeds=(0, 1, 2), drop_at='bag',
                max_gap_s=None, fill=False):
    """
    Replay a bag for each drop fraction and seed (one seed for no drop).

    :param bag: the bag directory
    :param loaded: a loaded checkpoint (:func:`~pedmtl_ros.checkpoint.load_checkpoint`)
    :param drops: the drop fractions
    :param seeds: the seeds of each fraction above zero
    :param drop_at: where frames drop (:data:`DROP_POINTS`)
    :param max_gap_s: the longest gap bridged (``None``: the node's default)
    :param fill: fill bridged gaps with the frame after them (:func:`replay`)
    :returns: a list of row dicts: ``drop``, ``seed``, ``dropped``, ``resets``, ``bridged``
        and :func:`score`'s keys
    """
    from pedmtl_ros.engine import StreamingEngine
    from pedmtl_ros.sampling import MAX_GAP_S
    frames, truth, camera = read_stream(bag)
    rows = []
    with StreamingEngine(loaded['model'], optimize=True) as engine:
        for drop in drops:
            for seed in (seeds if drop > 0 else seeds[:1]):
                stream = PedestrianStream(engine, loaded['fps'],
                                          MAX_GAP_S if max_gap_s is None else max_gap_s)
                engine.reset()
                outputs, dropped = replay(stream, frames, drop, drop_at, seed, camera, fill)
                row = {'drop': drop, 'drop_at': drop_at, 'fill': fill, 'seed': seed,
                       'dropped': dropped,
                       'resets': stream.resets, 'bridged': stream.bridged}
                row.update(score(outputs, truth, loaded['config'].seq_len))
                rows.append(row)
    return rows


def format_rows(rows):
    """
    Render replay rows as a Markdown table.

    :param rows: :func:`run_replays`'s rows
    :returns: the table text
    """
    lines = ['| drop | at | fill | seed | dropped | frames | resets | gaps bridged | '
             'pedestrians | known intent | scored | accuracy |', '|' + '---|' * 12]
    for r in rows:
        lines.append(f'| {r["drop"]:.0%} | {r["drop_at"]} | {"yes" if r["fill"] else "no"} | '
                     f'{r["seed"]} | {r["dropped"]} | '
                     f'{r["frames"]} | {r["resets"]} | {r["bridged"]} | {r["pedestrians"]} | '
                     f'{r["known_share"]:.3f} | {r["scored"]} | {r["accuracy"]:.3f} |')
    return '\n'.join(lines)
