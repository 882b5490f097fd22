"""
Training samples from a PIE-layout dataset: decoded frames, detection targets, windows.

Frames are decoded once at the network input size and at the training frame rate (every
``30 / fps``-th video frame) into ``.npy`` files under a cache directory, then memory-mapped.
A *window* is the ``T`` sampled video frames ending at a frame where a pedestrian is in its
intention range (``exp_start_point .. critical_point``), as the streaming engine sees them.
"""

from dataclasses import dataclass
import hashlib
import io
import os
from pathlib import Path
import re

import numpy as np
from pedmtl_ros.atomic import atomic_open
from pedmtl_ros.config import PIE_CLASSES
from pedmtl_ros.data import pie
from pedmtl_ros.data.bags import read_clip
from pedmtl_ros.data.image import resize_frame
from pedmtl_ros.errors import InputError

LABEL_TO_CLASS = {name: index for index, name in enumerate(PIE_CLASSES)}


def frame_step(fps):
    """
    Give the video-frame step of a training frame rate.

    :param fps: the training frame rate (a divisor of 30)
    :returns: ``30 / fps`` as an int
    :raises ValueError: when ``fps`` does not divide PIE's 30 fps
    """
    step = pie.FPS / fps
    if fps <= 0 or abs(step - round(step)) > 1e-9:
        raise ValueError(f'fps must divide {pie.FPS:g}, got {fps}')
    return int(round(step))


def _npy_header(shape):
    """
    Give the ``.npy`` (version 1.0) header of a C-ordered uint8 array.

    :param shape: the array's shape
    :returns: the header bytes, padded by NumPy so the first axis can grow in place
    """
    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(buffer, {
        'descr': np.lib.format.dtype_to_descr(np.dtype(np.uint8)),
        'fortran_order': False,
        'shape': tuple(shape),
    })
    return buffer.getvalue()


# a clip's cache file, ``STEM.npy`` (FrameCache._path), and the temporary file a killed write
# left of one: atomic_open's ``.STEM.npy.XXXXXXXX.tmp``, or ``STEM.PID.tmp`` before eca1243
_CACHE_NAME = r'[^/]+_\d+x\d+_s\d+_[0-9a-f]{10}'
_CACHE_FILE = re.compile(rf'^{_CACHE_NAME}\.npy$')
_CACHE_LEFTOVER = re.compile(rf'^(\.{_CACHE_NAME}\.npy\.[^.]+|{_CACHE_NAME}\.\d+)\.tmp$')


def default_cache_dir():
    """
    Give the frame cache directory.

    :returns: ``$XDG_CACHE_HOME/pedmtl_ros`` (``~/.cache/pedmtl_ros``)
    """
    base = os.environ.get('XDG_CACHE_HOME') or Path.home() / '.cache'
    return Path(base) / 'pedmtl_ros'


def cache_files(directory):
    """
    List a frame cache directory's files; any other file there is not the cache's.

    :param directory: the cache directory
    :returns: ``(clips, leftovers)``: sorted paths of the cached clips, and of temporary files
        that writes killed before they finished left behind (none when it does not exist)
    """
    directory = Path(directory)
    if not directory.is_dir():
        return [], []
    names = sorted(path.name for path in directory.iterdir() if path.is_file())
    return ([directory / n for n in names if _CACHE_FILE.match(n)],
            [directory / n for n in names if _CACHE_LEFTOVER.match(n)])


def clear_cache(directory):
    """
    Remove a frame cache directory's clips and leftovers, and nothing else there.

    A run that is writing to the cache at the time loses the clip it is writing, and says so.

    :param directory: the cache directory
    :returns: ``(files, bytes)`` removed
    """
    clips, leftovers = cache_files(directory)
    removed, size = 0, 0
    for path in clips + leftovers:
        try:
            length = path.stat().st_size
            path.unlink()
        except FileNotFoundError:  # another process took it first
            continue
        removed, size = removed + 1, size + length
    return removed, size


class FrameCache:
    """Decoded, resized, subsampled frames of each clip, cached as ``.npy`` files."""

    def __init__(self, dataset, cache_dir, size, fps):
        """
        Set up the cache.

        :param dataset: a :class:`~pedmtl_ros.data.pie.PieDataset`
        :param cache_dir: where the ``.npy`` files go
        :param size: ``(height, width)`` of the network input
        :param fps: the training frame rate
        """
        self.dataset = dataset
        self.dir = Path(cache_dir)
        self.size = tuple(size)
        self.step = frame_step(fps)
        self._open = {}

    def _path(self, set_id, video_id):
        clip = self.dataset.clip_path(set_id, video_id)
        stat = clip.stat()
        key = hashlib.sha1(f'{clip.resolve()}:{stat.st_size}:{stat.st_mtime_ns}'.encode())
        return self.dir / (f'{set_id}_{video_id}_{self.size[1]}x{self.size[0]}_s{self.step}_'
                           f'{key.hexdigest()[:10]}.npy')

    def frames(self, set_id, video_id):
        """
        Give a clip's sampled frames, decoding them on first use.

        :param set_id: ``setXX``
        :param video_id: ``video_XXXX``
        :returns: ``[n, H, W, 3]`` uint8 RGB (memory-mapped); row ``r`` is video frame
            ``r * step``
        :raises InputError: when the clip is missing or unreadable, or the cache cannot be
            written
        """
        key = (set_id, video_id)
        if key in self._open:
            return self._open[key]
        clip = self.dataset.clip_path(set_id, video_id)
        if not clip.is_file():
            raise InputError(str(clip), 'no such video file')
        path = self._path(set_id, video_id)
        if not path.is_file():
            self._write(clip, path)
        self._open[key] = np.load(path, mmap_mode='r')
        return self._open[key]

    def _write(self, clip, path):
        """
        Decode a clip into ``path`` one sampled frame at a time, never half-written.

        The frames stream into a temporary file behind a placeholder ``.npy`` header, which
        is rewritten with the frame count at the end (NumPy pads the header so that its
        length does not depend on the first axis). Memory stays at one frame, where stacking
        a ten-minute PIE clip at 640x360 and 10 fps would hold 4 GB twice.

        :param clip: the video file
        :param path: the ``.npy`` file to create
        :raises InputError: when the clip cannot be decoded or the cache cannot be written
            (a full disk, say); the temporary file is removed either way
        """
        shape = (self.size[0], self.size[1], 3)
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            with atomic_open(path) as handle:
                header = _npy_header((0, *shape))
                handle.write(header)
                count = 0
                for index, rgb in enumerate(read_clip(clip)):
                    if index % self.step == 0:
                        handle.write(np.ascontiguousarray(resize_frame(rgb, self.size)).data)
                        count += 1
                final = _npy_header((count, *shape))
                if len(final) != len(header):
                    raise ValueError(f'the .npy header of {count} frames changed its length')
                handle.seek(0)
                handle.write(final)
        except OSError as exc:
            reason = exc.strerror or str(exc)
            raise InputError(str(self.dir), f'cannot write the frame cache ({reason}); free '
                                            'space there or pass --cache DIR') from exc

    def frame(self, set_id, video_id, frame):
        """
        Give one sampled video frame.

        :param set_id: ``setXX``
        :param video_id: ``video_XXXX``
        :param frame: a video frame index divisible by the step
        :returns: ``[H, W, 3]`` uint8 RGB
        :raises ValueError: for a frame that is not sampled or past the end
        """
        frames = self.frames(set_id, video_id)
        row, rest = divmod(frame, self.step)
        if rest or not 0 <= row < len(frames):
            raise ValueError(f'frame {frame} is not a sampled frame of {set_id}/{video_id}')
        return frames[row]


@dataclass(frozen=True)
class VideoTargets:
    """
    Per-frame targets of one video.

    :param set_id: ``setXX``
    :param video_id: ``video_XXXX``
    :param width: annotation width
    :param height: annotation height
    :param boxes: ``{frame: [M, 4]}`` normalised xyxy of the four detector classes
    :param labels: ``{frame: [M]}`` class ids
    :param intent: ``{frame: [M]}`` 1/0 for pedestrians with attributes, else -1
    :param heights: ``{frame: [M]}`` box heights in annotation pixels
    :param ped_ids: ``{frame: [M]}`` PIE ids (``''`` for other classes)
    :param hidden: ``{frame: [M]}`` bool, True for a fully occluded pedestrian (PIE
        ``occlusion=full``): nothing of it is visible, so detection neither learns from it nor
        counts it (an ignored box, as KITTI's DontCare); intention still uses it
    """

    set_id: str
    video_id: str
    width: int
    height: int
    boxes: dict
    labels: dict
    intent: dict
    heights: dict
    ped_ids: dict
    hidden: dict


def video_targets(dataset, set_id, video_id):
    """
    Collect one video's detection and intention targets.

    :param dataset: a :class:`~pedmtl_ros.data.pie.PieDataset`
    :param set_id: ``setXX``
    :param video_id: ``video_XXXX``
    :returns: a :class:`VideoTargets`
    :raises InputError: when the annotations are malformed, or the clip is shorter than they
        are (:meth:`~pedmtl_ros.data.pie.PieDataset.check_clip`)
    """
    video = dataset.annotations(set_id, video_id)
    dataset.check_clip(set_id, video_id, video.num_frames)
    attributes = (dataset.attributes(set_id, video_id)
                  if dataset.attributes_path(set_id, video_id).is_file() else {})
    per_frame = {}
    scale = np.array([video.width, video.height, video.width, video.height], np.float64)
    for track in video.tracks:
        if track.label not in LABEL_TO_CLASS:
            continue
        cls = LABEL_TO_CLASS[track.label]
        attrs = attributes.get(track.object_id) if track.label == 'pedestrian' else None
        label = int(attrs.intends_to_cross) if attrs is not None else -1
        hidden = (track.codes['occlusion'] == pie.CODES['occlusion']['full']
                  if track.label == 'pedestrian' else np.zeros(len(track.frames), bool))
        for frame, box, full in zip(track.frames.tolist(), track.boxes, hidden.tolist()):
            per_frame.setdefault(frame, []).append(
                (box / scale, cls, label, box[3] - box[1],
                 track.object_id if track.label == 'pedestrian' else '', full))
    boxes, labels, intent, heights, ids, hidden_boxes = {}, {}, {}, {}, {}, {}
    for frame, rows in per_frame.items():
        boxes[frame] = np.clip(np.array([r[0] for r in rows], np.float32), 0.0, 1.0)
        labels[frame] = np.array([r[1] for r in rows], np.int64)
        intent[frame] = np.array([r[2] for r in rows], np.int64)
        heights[frame] = np.array([r[3] for r in rows], np.float32)
        ids[frame] = [r[4] for r in rows]
        hidden_boxes[frame] = np.array([r[5] for r in rows], bool)
    return VideoTargets(set_id, video_id, video.width, video.height, boxes, labels, intent,
                        heights, ids, hidden_boxes)


def split_videos(dataset, split):
    """
    List a split's videos that have a clip and boxes.

    :param dataset: a :class:`~pedmtl_ros.data.pie.PieDataset`
    :param split: ``train``, ``val`` or ``test``
    :returns: ``[(set_id, video_id)]``
    """
    return [(s, v) for s in pie.set_of(split) for v in dataset.videos(s)
            if dataset.clip_path(s, v).is_file() and dataset.annotation_path(s, v).is_file()]


def detection_samples(targets, step):
    """
    List the sampled frames that have boxes.

    :param targets: a list of :class:`VideoTargets`
    :param step: the frame step
    :returns: ``[(video index, frame)]``
    """
    return [(i, f) for i, t in enumerate(targets) for f in sorted(t.boxes) if f % step == 0]


def window_frames(last, step, seq_len):
    """
    Give the sampled video frames of the window that ends at a frame, oldest first.

    :param last: the window's last video frame
    :param step: the frame step
    :param seq_len: ``T``
    :returns: ``[last - (T - 1) * step, ..., last - step, last]``
    """
    return [last - (seq_len - 1 - k) * step for k in range(seq_len)]


def frame_before(last, step, seq_len):
    """
    Give the sampled video frame before the first of the window that ends at a frame.

    A head with motion input (:attr:`~pedmtl_ros.config.ModelConfig.lstm_motion`) takes each
    window frame's change from the frame before, the first frame's from this one.

    :param last: the window's last video frame
    :param step: the frame step
    :param seq_len: ``T``
    :returns: ``last - T * step``, or the window's first frame where that is before the
        video's start (its change is then zero)
    """
    first = last - (seq_len - 1) * step
    return first - step if first >= step else first


def window_samples(dataset, targets, split, step, seq_len, min_height=0.0, balance_seed=None,
                   stride=None):
    """
    List intention windows as in the PIE protocol, at the training frame rate.

    Each pedestrian's range ``exp_start_point .. critical_point`` is sampled every ``step``
    frames; windows of ``seq_len`` consecutive samples start every 7 samples (train, val) or
    every sample (test), so a track of ``n`` samples gives
    :func:`~pedmtl_ros.data.pie.window_count` windows. The network sees the video's sampled
    frames ending at the window's last frame.

    :param dataset: a :class:`~pedmtl_ros.data.pie.PieDataset`
    :param targets: :class:`VideoTargets` of the split's videos
    :param split: ``train``, ``val`` or ``test``
    :param step: the frame step
    :param seq_len: ``T``
    :param min_height: drop frames whose box is shorter (pixels), as PIE's "> 120 px" rows
    :param balance_seed: balance tracks by label with this seed (train/val), or ``None``
    :param stride: samples between window starts (``None``: the protocol's for ``split``)
    :returns: ``[(video index, last frame, ped_id, label)]``
    :raises ValueError: for a stride under 1
    """
    if stride is not None and stride < 1:
        raise ValueError(f'stride must be >= 1, got {stride}')
    index = {(t.set_id, t.video_id): i for i, t in enumerate(targets)}
    tracks = [t for t in dataset.intention_tracks(split, min_height)
              if (t.set_id, t.video_id) in index]
    if balance_seed is not None:
        tracks = pie.balance(tracks, balance_seed)
    stride = pie.STRIDES[split] if stride is None else stride
    out = []
    for track in tracks:
        frames = [f for f in track.frames.tolist() if f % step == 0]
        # PIEPredict's windows: seq_len consecutive samples of the range, every stride samples
        for end in frames[seq_len - 1::stride]:
            out.append((index[(track.set_id, track.video_id)], end, track.ped_id, track.label))
    return out
