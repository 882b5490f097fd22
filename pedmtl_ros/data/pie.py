"""
Read the PIE dataset layout and implement the PIE intention protocol as PIEPredict does.

Layout under ``ROOT``::

    PIE_clips/setXX/video_XXXX.mp4                        1920x1080, 30 fps
    annotations/setXX/video_XXXX_annt.xml                 CVAT 1.1 boxes of every object
    annotations_attributes/setXX/video_XXXX_attributes.xml
    annotations_vehicle/setXX/video_XXXX_obd.xml          ego speed and heading per frame

The intention protocol: splits train set01, set02, set04 / val set05, set06 / test set03;
per pedestrian the frames from ``exp_start_point`` to ``critical_point``; 15-frame windows at
stride 7 (overlap 0.5) for train and val and stride 1 for test; label
``intention_prob > 0.5``; seeded balancing of train and val tracks only. The optional minimum
height drops frames whose box is shorter: PIEPredict's ``_height_check`` measures
``abs(x1 - x2)``, the box *width*; this reader measures the height ``ybr - ytl``, in pixels of
PIE's 1080-row frames (scaled for datasets at another resolution).
"""

from dataclasses import dataclass
from pathlib import Path
import xml.etree.ElementTree as ET

import numpy as np
from pedmtl_ros.data.cvat import map_values, number, parse_xml, read_cvat
from pedmtl_ros.errors import InputError

SPLITS = {'train': ('set01', 'set02', 'set04'), 'val': ('set05', 'set06'), 'test': ('set03',)}
SEQ_LEN = 15
STRIDES = {'train': 7, 'val': 7, 'test': 1}
LABELS = ('pedestrian', 'vehicle', 'traffic_light', 'sign', 'crosswalk', 'transit_station')
FPS = 30.0

CODES = {
    'occlusion': {'none': 0, 'part': 1, 'full': 2},
    'action': {'standing': 0, 'walking': 1},
    'look': {'not-looking': 0, 'looking': 1},
    'gesture': {'__undefined__': 0, 'hand_ack': 1, 'hand_yield': 2, 'hand_rightofway': 3,
                'nod': 4, 'other': 5},
    'cross': {'not-crossing': 0, 'crossing': 1, 'crossing-irrelevant': -1},
    'vehicle_type': {'car': 0, 'truck': 1, 'bus': 2, 'train': 3, 'bicycle': 4, 'bike': 5},
    'sign_type': {'ped_blue': 0, 'ped_yellow': 1, 'ped_white': 2, 'ped_text': 3,
                  'stop_sign': 4, 'bus_stop': 5, 'train_stop': 6, 'construction': 7,
                  'other': 8},
    'light_type': {'regular': 0, 'transit': 1, 'pedestrian': 2},
    'state': {'__undefined__': 0, 'red': 1, 'yellow': 2, 'green': 3},
    'station_type': {'bus': 0, 'tram': 1, '__undefined__': 2},
}
# per label: (attribute in the file, code table, default when absent or None if required)
TRACK_CODES = {
    'pedestrian': [('occlusion', 'occlusion', None), ('action', 'action', None),
                   ('look', 'look', None), ('gesture', 'gesture', None),
                   ('cross', 'cross', None)],
    'vehicle': [('type', 'vehicle_type', None)],
    'traffic_light': [('type', 'light_type', None), ('state', 'state', None)],
    'sign': [('type', 'sign_type', None)],
    'crosswalk': [],
    'transit_station': [('type', 'station_type', 2)],
}
# the four parts of the layout: directory and file-name suffix after ``video_XXXX``
LAYOUT = {'clip': ('PIE_clips', '.mp4'), 'annotation': ('annotations', '_annt.xml'),
          'attributes': ('annotations_attributes', '_attributes.xml'),
          'vehicle': ('annotations_vehicle', '_obd.xml')}
ATTRIBUTE_NUMBERS = ('intention_prob', 'crossing', 'crossing_point', 'critical_point',
                     'exp_start_point', 'num_lanes')
ATTRIBUTE_STRINGS = ('age', 'gender', 'intersection', 'signalized', 'traffic_direction')


@dataclass(frozen=True)
class PedAttributes:
    """
    A PIE pedestrian's attributes.

    :param ped_id: e.g. ``1_1_7`` (set, video, pedestrian)
    :param intention_prob: the mean of the annotators' crossing-intention votes
    :param crossing: 1 crossed, 0 did not, -1 irrelevant
    :param crossing_point: the frame the pedestrian starts crossing
    :param critical_point: the last frame of the intention window
    :param exp_start_point: the first frame shown to annotators
    :param num_lanes: lanes of the street
    :param age: child, young, adult, senior
    :param gender: female, male, n/a
    :param intersection: midblock, T, T-left, T-right, four-way
    :param signalized: n/a, C, S, CS
    :param traffic_direction: OW or TW
    """

    ped_id: str
    intention_prob: float
    crossing: int
    crossing_point: int
    critical_point: int
    exp_start_point: int
    num_lanes: int
    age: str
    gender: str
    intersection: str
    signalized: str
    traffic_direction: str

    @property
    def intends_to_cross(self):
        """
        Give the binary intention label.

        :returns: ``intention_prob > 0.5``
        """
        return self.intention_prob > 0.5


def set_of(split):
    """
    List a protocol split's sets.

    :param split: ``train``, ``val`` or ``test``
    :returns: the set ids
    :raises ValueError: for another name
    """
    if split not in SPLITS:
        raise ValueError(f'unknown split {split!r}; choose from {sorted(SPLITS)}')
    return SPLITS[split]


def read_attributes(path):
    """
    Read an ``_attributes.xml`` file.

    :param path: the file
    :returns: ``{ped_id: PedAttributes}``
    :raises InputError: on a malformed file, a missing or non-numeric value, or
        ``exp_start_point > critical_point``
    """
    root = parse_xml(path)
    out = {}
    for element in root.iter('pedestrian'):
        ped_id = element.get('id')
        if not ped_id:
            raise InputError(str(path), '<pedestrian> without id')
        values = {k: number(path, element, k, float if k == 'intention_prob' else int)
                  for k in ATTRIBUTE_NUMBERS}
        if not 0.0 <= values['intention_prob'] <= 1.0:
            raise InputError(str(path), f'{ped_id}: intention_prob '
                                        f'{values["intention_prob"]} is outside [0, 1]')
        if values['exp_start_point'] > values['critical_point']:
            raise InputError(str(path), f'{ped_id}: exp_start_point after critical_point')
        strings = {k: element.get(k, 'n/a') for k in ATTRIBUTE_STRINGS}
        out[ped_id] = PedAttributes(ped_id, **values, **strings)
    return out


def read_vehicle(path):
    """
    Read an ``_obd.xml`` file.

    :param path: the file
    :returns: ``{'frames': [n] int, 'speed': [n] km/h, 'heading': [n] deg, ...}`` with every
        numeric per-frame attribute as an array
    :raises InputError: on a malformed file or a non-numeric value
    """
    root = parse_xml(path)
    rows = {}
    for element in root.iter('frame'):
        frame = number(path, element, 'id', int)
        rows[frame] = {k: number(path, element, k) for k in element.attrib if k != 'id'}
    frames = sorted(rows)
    keys = sorted({k for r in rows.values() for k in r})
    out = {'frames': np.array(frames, dtype=np.int64)}
    for key in keys:
        out[key] = np.array([rows[f].get(key, np.nan) for f in frames])
    speed_key = 'OBD_speed' if 'OBD_speed' in out else 'GPS_speed'
    out['speed'] = out.get(speed_key, np.full(len(frames), np.nan))
    out['heading'] = out.get('heading_angle', np.full(len(frames), np.nan))
    return out


def read_annotations(path):
    """
    Read an ``_annt.xml`` file and map the attribute codes.

    :param path: the file
    :returns: a :class:`~pedmtl_ros.data.cvat.CvatVideo` whose tracks carry ``codes``:
        ``{name: [n] int}`` (pedestrian occlusion 0/1/2, action, look, gesture, cross
        0/1/-1; vehicle ``type``; traffic light ``type`` and ``state``...)
    :raises InputError: on a malformed file, an unknown label or attribute value
    """
    video = read_cvat(path)
    for track in video.tracks:
        if track.label not in TRACK_CODES:
            raise InputError(str(path), f'unknown track label {track.label!r} (known: '
                                        f'{", ".join(LABELS)})')
        track.codes = {name: map_values(path, track, name, CODES[table], default)
                       for name, table, default in TRACK_CODES[track.label]}
    return video


@dataclass(frozen=True)
class IntentTrack:
    """
    One pedestrian's intention sequence.

    :param set_id: ``setXX``
    :param video_id: ``video_XXXX``
    :param ped_id: the pedestrian id
    :param frames: ``[n]`` frame indices from ``exp_start_point`` to ``critical_point``
    :param boxes: ``[n, 4]`` xyxy pixels
    :param intention_prob: the attribute
    :param label: 1 when ``intention_prob > 0.5``
    """

    set_id: str
    video_id: str
    ped_id: str
    frames: np.ndarray
    boxes: np.ndarray
    intention_prob: float
    label: int


class PieDataset:
    """A PIE-layout dataset on disk (real PIE or mini-PIE); any part may be absent."""

    def __init__(self, root):
        """
        Point at the dataset root.

        :param root: the directory holding ``PIE_clips``, ``annotations``...
        :raises InputError: when ``root`` is not a directory
        """
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(str(self.root), 'dataset root is not a directory')

    def _dir(self, kind, set_id):
        return self.root / kind / set_id

    def _file(self, part, set_id, video_id):
        kind, suffix = LAYOUT[part]
        return self.root / kind / set_id / f'{video_id}{suffix}'

    def sets(self):
        """
        List the sets present in any part of the layout.

        :returns: sorted set ids
        """
        found = set()
        for kind, _ in LAYOUT.values():
            base = self.root / kind
            if base.is_dir():
                found.update(p.name for p in base.iterdir() if p.is_dir())
        return sorted(found)

    def videos(self, set_id):
        """
        List a set's videos present in any part of the layout.

        :param set_id: ``setXX``
        :returns: sorted ``video_XXXX`` ids
        """
        found = set()
        for kind, suffix in LAYOUT.values():
            base = self._dir(kind, set_id)
            if base.is_dir():
                found.update(p.name[:-len(suffix)] for p in base.iterdir()
                             if p.name.endswith(suffix))
        return sorted(found)

    def clip_path(self, set_id, video_id):
        """
        Give a video's mp4 path.

        :param set_id: ``setXX``
        :param video_id: ``video_XXXX``
        :returns: the path (it may not exist)
        """
        return self._file('clip', set_id, video_id)

    def clip_frames(self, set_id, video_id):
        """
        Count a clip's frames, as its container records them.

        :param set_id: ``setXX``
        :param video_id: ``video_XXXX``
        :returns: the count, or ``None`` without a clip
        :raises InputError: when the clip cannot be opened as a video
        """
        clip = self.clip_path(set_id, video_id)
        if not clip.is_file():
            return None
        import cv2
        capture = cv2.VideoCapture(str(clip))
        try:
            if not capture.isOpened():
                raise InputError(str(clip), 'not a readable video')
            return int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        finally:
            capture.release()

    def check_clip(self, set_id, video_id, annotated_frames):
        """
        Refuse a clip shorter than its annotations, before anything decodes it.

        :param set_id: ``setXX``
        :param video_id: ``video_XXXX``
        :param annotated_frames: the frame count its box annotations give
        :returns: the clip's frame count (``None`` without a clip)
        :raises InputError: one line naming the clip and both counts, when the clip has fewer
        """
        frames = self.clip_frames(set_id, video_id)
        if frames is not None and frames < annotated_frames:
            raise InputError(str(self.clip_path(set_id, video_id)),
                             f'the clip has {frames} frames, its annotations '
                             f'({self.annotation_path(set_id, video_id).name}) '
                             f'{annotated_frames}: a truncated download? fetch the clip again')
        return frames

    def annotation_path(self, set_id, video_id):
        """
        Give a video's box annotation path.

        :param set_id: ``setXX``
        :param video_id: ``video_XXXX``
        :returns: the path (it may not exist)
        """
        return self._file('annotation', set_id, video_id)

    def attributes_path(self, set_id, video_id):
        """
        Give a video's pedestrian attribute path.

        :param set_id: ``setXX``
        :param video_id: ``video_XXXX``
        :returns: the path (it may not exist)
        """
        return self._file('attributes', set_id, video_id)

    def vehicle_path(self, set_id, video_id):
        """
        Give a video's OBD path.

        :param set_id: ``setXX``
        :param video_id: ``video_XXXX``
        :returns: the path (it may not exist)
        """
        return self._file('vehicle', set_id, video_id)

    def annotations(self, set_id, video_id):
        """
        Read a video's boxes.

        :param set_id: ``setXX``
        :param video_id: ``video_XXXX``
        :returns: a :class:`~pedmtl_ros.data.cvat.CvatVideo`
        :raises InputError: when missing or malformed
        """
        return read_annotations(self.annotation_path(set_id, video_id))

    def attributes(self, set_id, video_id):
        """
        Read a video's pedestrian attributes.

        :param set_id: ``setXX``
        :param video_id: ``video_XXXX``
        :returns: ``{ped_id: PedAttributes}``
        :raises InputError: when missing or malformed
        """
        return read_attributes(self.attributes_path(set_id, video_id))

    def vehicle(self, set_id, video_id):
        """
        Read a video's ego-vehicle data.

        :param set_id: ``setXX``
        :param video_id: ``video_XXXX``
        :returns: see :func:`read_vehicle`
        :raises InputError: when missing or malformed
        """
        return read_vehicle(self.vehicle_path(set_id, video_id))

    def intention_tracks(self, split, min_height=0.0):
        """
        Build the intention sequences of a split (needs boxes and attributes).

        :param split: ``train``, ``val`` or ``test``
        :param min_height: drop frames whose box is shorter than this, in pixels of a
            1080-row frame (PIE's resolution; a smaller frame scales the threshold down)
        :returns: a list of :class:`IntentTrack`, sorted by set, video and pedestrian
        :raises InputError: when a pedestrian with attributes has no boxes
        """
        out = []
        for set_id in set_of(split):
            for video_id in self.videos(set_id):
                if not self.attributes_path(set_id, video_id).is_file():
                    continue
                attributes = self.attributes(set_id, video_id)
                boxes = self.annotations(set_id, video_id)
                tracks = {t.object_id: t for t in boxes.tracks if t.label == 'pedestrian'}
                threshold = min_height * boxes.height / 1080.0
                for ped_id in sorted(attributes):
                    attrs = attributes[ped_id]
                    track = tracks.get(ped_id)
                    if track is None:
                        raise InputError(str(self.annotation_path(set_id, video_id)),
                                         f'pedestrian {ped_id} has attributes but no boxes')
                    keep = (track.frames >= attrs.exp_start_point) & \
                        (track.frames <= attrs.critical_point)
                    heights = track.boxes[:, 3] - track.boxes[:, 1]
                    keep &= heights >= threshold
                    out.append(IntentTrack(set_id, video_id, ped_id, track.frames[keep],
                                           track.boxes[keep], attrs.intention_prob,
                                           int(attrs.intends_to_cross)))
        return out


def windows(tracks, stride, seq_len=SEQ_LEN):
    """
    Cut tracks into windows as PIEPredict's ``get_tracks`` does.

    :param tracks: a list of :class:`IntentTrack` (or anything with ``frames``)
    :param stride: the step between window starts (7 for train/val, 1 for test)
    :param seq_len: frames per window
    :returns: ``[W, 2]`` int array of ``(track index, start position)``
    :raises ValueError: for a stride or length below 1
    """
    if stride < 1 or seq_len < 1:
        raise ValueError(f'stride and seq_len must be >= 1, got {stride}, {seq_len}')
    rows = [(index, start) for index, track in enumerate(tracks)
            for start in range(0, len(track.frames) - seq_len + 1, stride)]
    return np.array(rows, dtype=np.int64).reshape(-1, 2)


def window_count(length, stride, seq_len=SEQ_LEN):
    """
    Count the windows of a track of ``length`` frames.

    :param length: frames in the track
    :param stride: the step between window starts
    :param seq_len: frames per window
    :returns: the count
    """
    return 0 if length < seq_len else (length - seq_len) // stride + 1


def balance(tracks, seed=42):
    """
    Balance tracks by label: keep the minority, sample as many of the majority (seeded).

    :param tracks: a list of :class:`IntentTrack`
    :param seed: the sampling seed
    :returns: the kept tracks in their original order
    """
    labels = np.array([t.label for t in tracks])
    pos, neg = np.flatnonzero(labels == 1), np.flatnonzero(labels == 0)
    if not len(pos) or not len(neg):
        return list(tracks)
    small, large = (pos, neg) if len(pos) < len(neg) else (neg, pos)
    rng = np.random.RandomState(seed)
    chosen = np.sort(np.concatenate([small, rng.choice(large, len(small), replace=False)]))
    return [tracks[i] for i in chosen]


def attributes_xml(attributes):
    """
    Serialise pedestrian attributes as PIE's ``_attributes.xml``.

    :param attributes: an iterable of :class:`PedAttributes`
    :returns: the XML text
    """
    root = ET.Element('ped_attributes')
    for a in attributes:
        values = {k: (f'{getattr(a, k):.10g}' if k == 'intention_prob' else str(getattr(a, k)))
                  for k in ATTRIBUTE_NUMBERS + ATTRIBUTE_STRINGS}
        ET.SubElement(root, 'pedestrian', id=a.ped_id, **values)
    return ET.tostring(root, encoding='unicode')


def vehicle_xml(speed_kmh, heading_deg):
    """
    Serialise ego data as PIE's ``_obd.xml``.

    :param speed_kmh: ``[n]`` per-frame speed
    :param heading_deg: ``[n]`` per-frame heading
    :returns: the XML text
    """
    root = ET.Element('vehicle_info')
    for frame, (speed, heading) in enumerate(zip(speed_kmh, heading_deg)):
        ET.SubElement(root, 'frame', id=str(frame), OBD_speed=f'{speed:.3f}',
                      GPS_speed=f'{speed:.3f}', heading_angle=f'{heading:.3f}')
    return ET.tostring(root, encoding='unicode')
