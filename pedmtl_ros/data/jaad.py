"""
Read the JAAD dataset layout (the other standard pedestrian-intention benchmark).

Layout under ``ROOT`` (flat, no sets)::

    annotations/video_XXXX.xml                      CVAT 1.1: pedestrian, ped, people tracks
    annotations_attributes/video_XXXX_attributes.xml
    annotations_traffic/video_XXXX_traffic.xml      per frame: crossing, signs, light state
    annotations_vehicle/video_XXXX_vehicle.xml      per frame: ego action
    split_ids/<split set>/{train,val,test}.txt
"""

from pathlib import Path

import numpy as np
from pedmtl_ros.data.cvat import map_values, number, parse_xml, read_cvat
from pedmtl_ros.errors import InputError

LABELS = ('pedestrian', 'ped', 'people')
CODES = {
    'occlusion': {'none': 0, 'part': 1, 'full': 2},
    'action': {'standing': 0, 'walking': 1},
    'look': {'not-looking': 0, 'looking': 1},
    'cross': {'not-crossing': 0, 'crossing': 1, 'crossing-irrelevant': -1},
    'hand_gesture': {'__undefined__': 0, 'greet': 1, 'yield': 2, 'rightofway': 3, 'other': 4},
    'reaction': {'__undefined__': 0, 'clear_path': 1, 'speed_up': 2, 'slow_down': 3},
    'nod': {'__undefined__': 0, 'nodding': 1},
}
TRAFFIC_LIGHT = {'n/a': 0, 'red': 1, 'green': 2}
VEHICLE_ACTION = {'stopped': 0, 'moving_slow': 1, 'moving_fast': 2, 'decelerating': 3,
                  'accelerating': 4}


class JaadDataset:
    """A JAAD-layout dataset on disk."""

    def __init__(self, root):
        """
        Point at the dataset root.

        :param root: the directory holding ``annotations`` and friends
        :raises InputError: when it has no ``annotations`` directory
        """
        self.root = Path(root)
        if not (self.root / 'annotations').is_dir():
            raise InputError(str(self.root), 'no annotations/ directory: not a JAAD root')

    def videos(self):
        """
        List the annotated videos.

        :returns: sorted ``video_XXXX`` ids
        """
        return sorted(p.stem for p in (self.root / 'annotations').glob('video_*.xml'))

    def split(self, name, split_set='default'):
        """
        Read an official split list.

        :param name: ``train``, ``val`` or ``test``
        :param split_set: ``default``, ``all_videos`` or ``high_visibility``
        :returns: the video ids, in file order
        :raises InputError: when the list is missing
        """
        path = self.root / 'split_ids' / split_set / f'{name}.txt'
        try:
            return [line.strip() for line in path.read_text().splitlines() if line.strip()]
        except OSError:
            raise InputError(str(path), 'no such split list') from None

    def annotations(self, video_id):
        """
        Read a video's boxes and map the pedestrian attributes.

        :param video_id: ``video_XXXX``
        :returns: a :class:`~pedmtl_ros.data.cvat.CvatVideo`; ``pedestrian`` tracks carry
            ``codes`` for occlusion, action, look, cross, hand_gesture, reaction, nod, and
            ``ped``/``people`` tracks for occlusion
        :raises InputError: on a malformed file or an unknown label or value
        """
        path = self.root / 'annotations' / f'{video_id}.xml'
        video = read_cvat(path)
        for track in video.tracks:
            if track.label not in LABELS:
                raise InputError(str(path), f'unknown track label {track.label!r}')
            names = CODES if track.label == 'pedestrian' else ('occlusion',)
            track.codes = {n: map_values(path, track, n, CODES[n]) for n in names}
        return video

    def attributes(self, video_id):
        """
        Read a video's pedestrian attributes.

        :param video_id: ``video_XXXX``
        :returns: ``{ped_id: {name: value}}``; ``crossing``, ``crossing_point``,
            ``decision_point``, ``group_size`` and ``num_lanes`` as ints, others as strings
        :raises InputError: on a malformed file or a bad number
        """
        path = self.root / 'annotations_attributes' / f'{video_id}_attributes.xml'
        root = parse_xml(path)
        ints = ('crossing', 'crossing_point', 'decision_point', 'group_size', 'num_lanes')
        out = {}
        for element in root.iter('pedestrian'):
            ped_id = element.get('id')
            if not ped_id:
                raise InputError(str(path), '<pedestrian> without id')
            values = dict(element.attrib)
            for key in ints:
                if key in values:
                    values[key] = number(path, element, key, int)
            out[ped_id] = values
        return out

    def _frames(self, kind, video_id, suffix, keys):
        path = self.root / kind / f'{video_id}_{suffix}.xml'
        root = parse_xml(path)
        rows = []
        for element in root.iter('frame'):
            row = [number(path, element, 'id', int)]
            for key, mapping in keys.items():
                raw = element.get(key)
                if mapping is None:
                    row.append(number(path, element, key, int))
                elif raw not in mapping:
                    raise InputError(str(path), f'frame {row[0]}: unknown {key} value {raw!r}')
                else:
                    row.append(mapping[raw])
            rows.append(row)
        table = np.array(rows, dtype=np.int64).reshape(-1, 1 + len(keys))
        out = {'frames': table[:, 0]}
        out.update({key: table[:, i + 1] for i, key in enumerate(keys)})
        return out

    def traffic(self, video_id):
        """
        Read a video's per-frame traffic scene.

        :param video_id: ``video_XXXX``
        :returns: ``{'frames', 'ped_crossing', 'ped_sign', 'stop_sign', 'traffic_light'}``
            int arrays (traffic light 0 n/a, 1 red, 2 green)
        :raises InputError: on a malformed file or an unknown value
        """
        return self._frames('annotations_traffic', video_id, 'traffic',
                            {'ped_crossing': None, 'ped_sign': None, 'stop_sign': None,
                             'traffic_light': TRAFFIC_LIGHT})

    def vehicle(self, video_id):
        """
        Read a video's per-frame ego action.

        :param video_id: ``video_XXXX``
        :returns: ``{'frames', 'action'}`` int arrays (see :data:`VEHICLE_ACTION`)
        :raises InputError: on a malformed file or an unknown value
        """
        return self._frames('annotations_vehicle', video_id, 'vehicle',
                            {'action': VEHICLE_ACTION})
