"""
Read CVAT 1.1 ``interpolation`` annotation files, the format of PIE's and JAAD's boxes.

A file holds ``meta/task`` (``size`` frames, ``original_size`` width and height) and one
``<track label=...>`` per object with one ``<box>`` per frame. Boxes marked ``outside="1"``
are skipped. Attribute values stay strings here; :mod:`pie` and :mod:`jaad` map them.
"""

from dataclasses import dataclass, field
from pathlib import Path
import xml.etree.ElementTree as ET

import numpy as np
from pedmtl_ros.errors import InputError

# frame numbers beyond this are corrupt (a 60 fps video would run for a year)
MAX_FRAME = 2 ** 31


@dataclass
class Track:
    """
    One annotated object over time.

    :param label: the track label (``pedestrian``, ``vehicle``...)
    :param object_id: the ``id`` attribute (PIE ``1_1_7``, JAAD ``0_1_3b``)
    :param frames: ``[n]`` int frame indices, increasing
    :param boxes: ``[n, 4]`` float xyxy pixels (``xtl ytl xbr ybr``)
    :param occluded: ``[n]`` CVAT's ``occluded`` flags
    :param keyframe: ``[n]`` CVAT's ``keyframe`` flags
    :param attributes: ``{name: [n] values}`` of the per-box attributes (strings here)
    :param codes: ``{name: [n] int}``, the attributes mapped by a dataset reader
    """

    label: str
    object_id: str
    frames: np.ndarray
    boxes: np.ndarray
    occluded: np.ndarray
    keyframe: np.ndarray
    attributes: dict = field(default_factory=dict)
    codes: dict = field(default_factory=dict)


@dataclass
class CvatVideo:
    """
    The boxes of one video.

    :param name: the task name (``video_0001``)
    :param num_frames: the task ``size``
    :param width: ``original_size`` width
    :param height: ``original_size`` height
    :param tracks: a list of :class:`Track`
    """

    name: str
    num_frames: int
    width: int
    height: int
    tracks: list


def parse_xml(path):
    """
    Parse an XML file with one-line errors.

    :param path: the file
    :returns: the root ``Element``
    :raises InputError: when the file is missing or malformed
    """
    path = Path(path)
    try:
        return ET.parse(path).getroot()
    except FileNotFoundError:
        raise InputError(str(path), 'no such annotation file') from None
    except OSError as exc:
        raise InputError(str(path), f'cannot read ({exc.strerror})') from None
    except ET.ParseError as exc:
        raise InputError(str(path), f'malformed XML ({exc})') from None


def number(path, element, key, kind=float):
    """
    Read a numeric XML attribute.

    :param path: the file, for messages
    :param element: the element
    :param key: the attribute name
    :param kind: ``int`` or ``float``
    :returns: the value
    :raises InputError: when it is missing or not a number
    """
    raw = element.get(key)
    if raw is None:
        raise InputError(str(path), f'<{element.tag}> lacks attribute {key!r}')
    try:
        value = kind(float(raw)) if kind is int else kind(raw)
    except (ValueError, OverflowError):
        raise InputError(str(path), f'<{element.tag} {key}={raw!r}> is not a number') from None
    if kind is float and not np.isfinite(value):
        raise InputError(str(path), f'<{element.tag} {key}={raw!r}> is not finite')
    return value


def _task_int(path, root, xpath):
    node = root.find(xpath)
    if node is None or node.text is None:
        raise InputError(str(path), f'missing {xpath}')
    try:
        return int(node.text)
    except ValueError:
        raise InputError(str(path), f'{xpath}={node.text!r} is not an integer') from None


def read_cvat(path, labels=None):
    """
    Read a CVAT 1.1 file.

    :param path: the ``.xml`` file
    :param labels: track labels to keep (``None`` keeps all)
    :returns: a :class:`CvatVideo`
    :raises InputError: on a malformed file, a missing field, bad numbers, a frame number
        outside ``[0, 2**31)``, a box with ``xbr < xtl`` or a track without an ``id``
    """
    path = Path(path)
    root = parse_xml(path)
    if root.tag != 'annotations':
        raise InputError(str(path), f'root element is <{root.tag}>, not <annotations>')
    name_node = root.find('meta/task/name')
    num_frames = _task_int(path, root, 'meta/task/size')
    width = _task_int(path, root, 'meta/task/original_size/width')
    height = _task_int(path, root, 'meta/task/original_size/height')
    tracks = []
    for element in root.iter('track'):
        label = element.get('label', '')
        if labels is not None and label not in labels:
            continue
        rows, attrs = [], {}
        object_id = None
        for box in element.iter('box'):
            if box.get('outside') == '1':
                continue
            values = {a.get('name'): (a.text or '') for a in box.iter('attribute')}
            object_id = object_id or values.get('id')
            row = (number(path, box, 'frame', int), number(path, box, 'xtl'),
                   number(path, box, 'ytl'), number(path, box, 'xbr'), number(path, box, 'ybr'),
                   int(box.get('occluded', '0') == '1'), int(box.get('keyframe', '0') == '1'))
            if not 0 <= row[0] < MAX_FRAME:
                raise InputError(str(path), f'{label} box frame {row[0]} is outside '
                                            f'[0, {MAX_FRAME})')
            if row[3] < row[1] or row[4] < row[2]:
                raise InputError(str(path), f'{label} box at frame {row[0]} has xbr<xtl or '
                                            'ybr<ytl')
            rows.append(row)
            for key, value in values.items():
                if key != 'id':
                    attrs.setdefault(key, []).append(value)
        if not rows:
            continue
        if not object_id:
            raise InputError(str(path), f'a {label} track has no id attribute')
        if any(len(v) != len(rows) for v in attrs.values()):
            raise InputError(str(path), f'track {object_id}: an attribute is missing on some '
                                        'boxes')
        order = np.argsort([r[0] for r in rows], kind='stable')
        table = np.array(rows, dtype=np.float64)[order]
        tracks.append(Track(label, object_id, table[:, 0].astype(np.int64), table[:, 1:5],
                            table[:, 5].astype(np.int8), table[:, 6].astype(np.int8),
                            {k: [v[i] for i in order] for k, v in attrs.items()}))
    name = name_node.text if name_node is not None and name_node.text else path.stem
    return CvatVideo(name, num_frames, width, height, tracks)


def map_values(path, track, name, mapping, default=None):
    """
    Map a track's string attribute through a table.

    :param path: the file, for messages
    :param track: the :class:`Track`
    :param name: the attribute
    :param mapping: ``{string: int}``
    :param default: the value when the attribute is absent (``None``: required)
    :returns: ``[n]`` int array
    :raises InputError: for an absent required attribute or an unknown value
    """
    values = track.attributes.get(name)
    if values is None:
        if default is None:
            raise InputError(str(path), f'{track.label} {track.object_id} has no {name!r} '
                                        'attribute')
        return np.full(len(track.frames), default, dtype=np.int64)
    out = np.empty(len(values), dtype=np.int64)
    for i, value in enumerate(values):
        if value not in mapping:
            raise InputError(str(path), f'{track.label} {track.object_id} frame '
                                        f'{track.frames[i]}: unknown {name} value {value!r} '
                                        f'(known: {", ".join(mapping)})')
        out[i] = mapping[value]
    return out


def _fmt(value):
    return f'{value:.2f}'


def cvat_xml(video, labels=None):
    """
    Serialise tracks as CVAT 1.1 ``interpolation`` XML (what :func:`read_cvat` reads).

    :param video: a :class:`CvatVideo` whose tracks hold string ``attributes``
    :param labels: the label names for ``meta/task/labels`` (default: those of the tracks)
    :returns: the XML text
    """
    root = ET.Element('annotations')
    ET.SubElement(root, 'version').text = '1.1'
    task = ET.SubElement(ET.SubElement(root, 'meta'), 'task')
    ET.SubElement(task, 'name').text = video.name
    ET.SubElement(task, 'size').text = str(video.num_frames)
    ET.SubElement(task, 'mode').text = 'interpolation'
    label_node = ET.SubElement(task, 'labels')
    for name in labels or sorted({t.label for t in video.tracks}):
        ET.SubElement(ET.SubElement(label_node, 'label'), 'name').text = name
    size = ET.SubElement(task, 'original_size')
    ET.SubElement(size, 'width').text = str(video.width)
    ET.SubElement(size, 'height').text = str(video.height)
    for track in video.tracks:
        node = ET.SubElement(root, 'track', label=track.label)
        for i, frame in enumerate(track.frames.tolist()):
            x1, y1, x2, y2 = track.boxes[i].tolist()
            box = ET.SubElement(node, 'box', frame=str(frame), keyframe=str(track.keyframe[i]),
                                occluded=str(track.occluded[i]), outside='0', xtl=_fmt(x1),
                                ytl=_fmt(y1), xbr=_fmt(x2), ybr=_fmt(y2))
            ET.SubElement(box, 'attribute', name='id').text = track.object_id
            for key, values in track.attributes.items():
                ET.SubElement(box, 'attribute', name=key).text = str(values[i])
    return ET.tostring(root, encoding='unicode')
