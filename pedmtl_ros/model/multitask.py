"""
The single-shot multitask network: YOLOv2 plus the ConvLSTM intention head, and association.

The primary network's output has shape ``[N, A, 5 + C, H, W]`` and the auxiliary network's
``[N, A, N_I, H, W]`` on the same grid, so a pedestrian detected at cell ``(i, j)`` with anchor
``k`` takes the intention softmax at the same ``(i, j, k)``: a gather, in constant time per
frame whatever the number of pedestrians.
"""

from pedmtl_ros.config import INTENT_CROSSING
from pedmtl_ros.errors import ConfigError
from pedmtl_ros.model.convlstm import ConvLSTMHead
from pedmtl_ros.model.yolov2 import YOLOv2
import torch
from torch import nn


class MultitaskNet(nn.Module):
    """YOLOv2 (primary) and a ConvLSTM over its tapped features (auxiliary)."""

    def __init__(self, config):
        """
        Build both networks from a model config.

        :param config: a :class:`~pedmtl_ros.config.ModelConfig`
        :raises ~pedmtl_ros.errors.ConfigError: when the cfg is invalid, its class count
            differs from ``config.class_names``, or ``config.intent_pool`` does not divide
            the grid
        """
        super().__init__()
        self.config = config
        self.detector = YOLOv2(config.cfg_text, config.tap_layer, source=f'{config.name} cfg')
        if self.detector.num_classes != len(config.class_names):
            raise ConfigError(f'{config.name} cfg', f'{self.detector.num_classes} classes in '
                                                    f'the cfg, {len(config.class_names)} names')
        if any(size % config.intent_pool for size in self.detector.grid):
            grid = 'x'.join(str(size) for size in self.detector.grid)
            raise ConfigError(f'{config.name} cfg', f'intent_pool {config.intent_pool} does '
                                                    f'not divide the {grid} grid')
        self.intent = ConvLSTMHead(self.detector.tap_channels, config.lstm_hidden,
                                   config.lstm_kernel, self.detector.num_anchors,
                                   config.num_intents, config.intent_pool,
                                   config.lstm_input_kernel or None,
                                   config.lstm_deep_input_kernel or None,
                                   config.lstm_motion, config.lstm_coords)

    def freeze_detector(self):
        """Freeze the primary network for auxiliary training (batch-norm statistics too)."""
        self.detector.eval()
        for parameter in self.detector.parameters():
            parameter.requires_grad_(False)

    def forward(self, clips, previous=None):
        """
        Run both networks on clips; detection on each clip's last frame.

        :param clips: ``[N, T, 3, H_in, W_in]`` RGB in [0, 1], oldest frame first
        :param previous: with ``config.lstm_motion``, the frame before each clip's first,
            ``[N, 3, H_in, W_in]`` (``None``: none, a zero change); ignored otherwise
        :returns: ``(raw, intent)``: region output ``[N, A * (5 + C), H, W]`` of the last
            frame and intention logits ``[N, A, N_I, H, W]``
        """
        n, t = clips.shape[:2]
        frames = clips.flatten(0, 1)  # [N*T, 3, H_in, W_in]
        if self.intent.motion and previous is not None:
            frames = torch.cat([frames, previous])  # one trunk pass: [N*T + N, ...]
        taps, cache = self.detector.trunk(frames)
        last = {k: v[:n * t].view(n, t, *v.shape[1:])[:, -1] for k, v in cache.items()}
        raw = self.detector.rest(last)
        before = taps[n * t:] if len(taps) > n * t else None  # [N, C_tap, H, W] or none
        intent = self.intent(taps[:n * t].view(n, t, *taps.shape[1:]), before)
        return raw, intent


def intention_probs(intent_logits):
    """
    Turn intention logits into crossing probabilities.

    :param intent_logits: ``[N, A, N_I, H, W]``
    :returns: ``[N, A, H, W]``, the softmax probability of crossing
    """
    return torch.softmax(intent_logits, dim=2)[:, :, INTENT_CROSSING]


def associate(cells, p_cross):
    """
    Give each detection the crossing probability of its own grid cell and anchor.

    :param cells: ``[K, 3]`` (row i, col j, anchor k) of each detection, long
    :param p_cross: ``[A, H, W]`` crossing probabilities of one frame
    :returns: ``[K]`` crossing probabilities
    """
    return p_cross[cells[:, 2], cells[:, 0], cells[:, 1]]
