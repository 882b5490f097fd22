"""
The one source of model configuration: a frozen dataclass, stored in every checkpoint.

ROS parameters carry only runtime knobs; everything that shapes the network lives here, and
inference rebuilds the model from the copy inside the checkpoint.
"""

from dataclasses import asdict, dataclass, fields
import json
import os
from pathlib import Path
import sys

from pedmtl_ros.errors import ConfigError

PACKAGE = 'pedmtl_ros'
PRESETS = {'paper': 'pedmtl-yolov2.cfg', 'edge': 'pedmtl-yolov2-edge.cfg',
           'edge16': 'pedmtl-yolov2-edge16.cfg'}
PIE_CLASSES = ('pedestrian', 'crosswalk', 'vehicle', 'traffic_light')
INTENT_NOT_CROSSING = 0
INTENT_CROSSING = 1
INTENT_UNKNOWN = 255
# how training gives a ground-truth box its cell and anchor (ModelConfig.anchor_assignment)
ANCHOR_ASSIGNMENTS = ('best', 'free')
# where the sequential baseline's boxes come from (pedmtl_ros.baseline)
BOX_SOURCES = ('truth', 'detector', 'tracked')
# the Fast DDS profile in config/ for raw images over the default 512 KiB shared-memory segment
LARGE_IMAGES_PROFILE = 'fastdds_large_images.xml'


def dds_profile_set(environ):
    """
    Tell whether an environment points Fast DDS at a profile file of its own.

    :param environ: a process environment
    :returns: ``True`` when ``FASTRTPS_DEFAULT_PROFILES_FILE`` (Fast DDS 2) or
        ``FASTDDS_DEFAULT_PROFILES_FILE`` (Fast DDS 3) is set and not empty
    """
    return bool(environ.get('FASTRTPS_DEFAULT_PROFILES_FILE') or
                environ.get('FASTDDS_DEFAULT_PROFILES_FILE'))


def config_dir():
    """
    Locate the package's ``config/`` directory without ROS.

    Searched in order: ``$PEDMTL_CONFIG_DIR``; the source checkout (``config/`` beside the
    package); the install prefix's ``share/pedmtl_ros/config`` (colcon or pip layouts).

    :returns: the directory
    :raises ConfigError: when none exists
    """
    here = Path(__file__).resolve().parent
    candidates = []
    if os.environ.get('PEDMTL_CONFIG_DIR'):
        candidates.append(Path(os.environ['PEDMTL_CONFIG_DIR']))
    candidates.append(here.parent / 'config')
    # <prefix>/lib/pythonX.Y/site-packages/pedmtl_ros -> <prefix>/share/pedmtl_ros/config
    if len(here.parents) > 3:
        candidates.append(here.parents[3] / 'share' / PACKAGE / 'config')
    candidates.append(Path(sys.prefix) / 'share' / PACKAGE / 'config')
    for candidate in candidates:
        if (candidate / PRESETS['paper']).is_file():
            return candidate
    raise ConfigError(PACKAGE, 'config directory not found (set PEDMTL_CONFIG_DIR); looked in '
                               + ', '.join(str(c) for c in candidates))


def read_names(path):
    """
    Read a Darknet ``.names`` file, one class per line.

    :param path: the file
    :returns: a tuple of class names
    :raises ConfigError: when the file cannot be read
    """
    try:
        lines = Path(path).read_text(encoding='utf-8').splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(str(path), f'cannot read class names ({exc})') from None
    return tuple(line.strip() for line in lines if line.strip())


@dataclass(frozen=True)
class ModelConfig:
    """
    Everything that shapes the multitask network.

    :param cfg_text: the Darknet cfg of the primary network, verbatim
    :param class_names: one name per detector class; ``pedestrian`` must be among them
    :param tap_layer: the 1-based conv layer feeding the auxiliary network (paper: 18)
    :param seq_len: ``T``, the frames in the intention window (paper: 15)
    :param lstm_hidden: hidden channels of each ConvLSTM layer (paper: three layers)
    :param lstm_kernel: the ConvLSTM kernel size (odd)
    :param lstm_input_kernel: the kernel of the first layer's input convolution, the
        projection of each frame computed once and kept in the ring (odd; 0: ``lstm_kernel``)
    :param lstm_deep_input_kernel: the kernel of the deeper layers' input convolutions, which
        each frame's own step runs on the layer below's new state (odd; 0: ``lstm_kernel``)
    :param lstm_motion: the first ConvLSTM layer takes each tapped map beside its change from
        the frame before (a departure from the paper, which gives it the maps alone;
        :class:`~pedmtl_ros.model.convlstm.ConvLSTMHead`)
    :param lstm_coords: the first ConvLSTM layer takes two coordinate channels beside the
        maps, each cell's column and row (a departure from the paper; CoordConv)
    :param num_intents: ``N_I`` (2: not crossing, crossing)
    :param intent_pool: the ConvLSTM runs on the tapped map average-pooled by this factor and
        its logits are repeated back over the detector grid (1: the paper; 2 runs a stride-16
        grid's recurrence at stride 32)
    :param anchor_assignment: how training gives each ground-truth box its cell and anchor,
        which the intention protocol's oracle association reads too: ``best`` (Darknet: the
        anchor of best shape IoU, shared where two boxes of a frame have the same cell and
        best anchor) or ``free`` (a box whose best anchor is taken in its cell gets the best
        one free there; :func:`~pedmtl_ros.model.box_coding.encode_targets`). Inference
        does not depend on it
    :param name: a label for the preset or experiment
    """

    cfg_text: str
    class_names: tuple = PIE_CLASSES
    tap_layer: int = 18
    seq_len: int = 15
    lstm_hidden: tuple = (64, 64, 64)
    lstm_kernel: int = 3
    lstm_input_kernel: int = 0
    lstm_deep_input_kernel: int = 0
    lstm_motion: bool = False
    lstm_coords: bool = False
    num_intents: int = 2
    intent_pool: int = 1
    anchor_assignment: str = 'best'
    name: str = 'custom'

    def __post_init__(self):
        """
        Check the values.

        :raises ValueError: when a value is out of range
        """
        object.__setattr__(self, 'class_names', tuple(self.class_names))
        object.__setattr__(self, 'lstm_hidden', tuple(int(h) for h in self.lstm_hidden))
        for key in ('lstm_motion', 'lstm_coords'):
            if not isinstance(getattr(self, key), bool):
                raise ValueError(f'{key} must be true or false, got {getattr(self, key)!r}')
        if 'pedestrian' not in self.class_names:
            raise ValueError(f'class_names {self.class_names} must include "pedestrian"')
        if self.seq_len < 1 or self.tap_layer < 1 or self.num_intents != 2:
            raise ValueError('seq_len and tap_layer must be >= 1 and num_intents must be 2')
        if not self.lstm_hidden or min(self.lstm_hidden) < 1 or self.lstm_kernel % 2 == 0:
            raise ValueError('lstm_hidden must be positive and lstm_kernel odd')
        for key in ('lstm_input_kernel', 'lstm_deep_input_kernel'):
            kernel = getattr(self, key)
            if kernel < 0 or (kernel and kernel % 2 == 0):
                raise ValueError(f'{key} must be odd or 0 (as lstm_kernel), got {kernel}')
        if self.intent_pool < 1:
            raise ValueError(f'intent_pool must be >= 1, got {self.intent_pool}')
        if self.anchor_assignment not in ANCHOR_ASSIGNMENTS:
            raise ValueError(f'anchor_assignment must be one of {ANCHOR_ASSIGNMENTS}, got '
                             f'{self.anchor_assignment!r}')

    @property
    def pedestrian_class(self):
        """
        Give the detector class id of pedestrians.

        :returns: the index of ``pedestrian`` in ``class_names``
        """
        return self.class_names.index('pedestrian')

    def to_json(self):
        """
        Serialise for a checkpoint.

        :returns: a JSON string
        """
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text):
        """
        Rebuild from :meth:`to_json` output.

        :param text: the JSON string
        :returns: a :class:`ModelConfig`
        :raises ValueError: when the JSON is malformed or has unknown keys
        """
        data = json.loads(text)
        if not isinstance(data, dict):
            raise ValueError('model config JSON must be an object')
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f'unknown model config keys: {sorted(unknown)}')
        return cls(**data)


def preset(name, **overrides):
    """
    Build a shipped configuration.

    :param name: ``paper`` (640x360 YOLOv2, Darknet-19 widths), ``edge`` (scaled widths) or
        ``edge16`` (edge with a stride-16 head: the shipped demo weights)
    :param overrides: :class:`ModelConfig` fields to change, e.g. ``tap_layer=17``
    :returns: a :class:`ModelConfig`
    :raises ValueError: for an unknown preset name
    """
    if name not in PRESETS:
        raise ValueError(f'unknown preset {name!r}; choose from {sorted(PRESETS)}')
    text = (config_dir() / PRESETS[name]).read_text(encoding='utf-8')
    hidden = {'paper': (64, 64, 64), 'edge': (32, 32, 32), 'edge16': (20, 20, 20)}[name]
    values = {'cfg_text': text, 'class_names': PIE_CLASSES, 'lstm_hidden': hidden,
              'name': name}
    values.update(overrides)
    return ModelConfig(**values)
