"""
YOLOv2, the primary network, split at a tapped convolutional layer.

The paper taps "the features generated after the application of batch normalization and
activation on the L-th convolutional layer" (L=18 by default). :meth:`YOLOv2.trunk` runs the
layers up to and including that conv once per frame; :meth:`YOLOv2.rest` finishes the detector
from the trunk's cache, so the auxiliary ConvLSTM can run beside it on the tapped map.
"""

from pedmtl_ros.errors import ConfigError
from pedmtl_ros.model.darknet import Darknet, RegionLayer
from pedmtl_ros.model.darknet_cfg import parse_cfg_text
from torch import nn


class YOLOv2(nn.Module):
    """A Darknet detector ending in a ``[region]`` layer, with a trunk/rest split."""

    def __init__(self, cfg_text, tap_layer=None, source='<cfg>'):
        """
        Build the network from cfg text.

        :param cfg_text: the Darknet cfg contents
        :param tap_layer: the 1-based conv layer whose output feeds the auxiliary network, or
            ``None`` for a plain detector
        :param source: a name for messages
        :raises ConfigError: when the cfg is malformed, does not end in ``[region]``, or the
            tapped layer's grid differs from the output grid
        """
        super().__init__()
        self.net = Darknet(parse_cfg_text(cfg_text, source))
        region = self.net.layers[-1]
        if not isinstance(region, RegionLayer):
            raise ConfigError(source, 'a YOLOv2 cfg must end with a [region] layer')
        self.anchors = region.anchors
        self.num_classes = region.num_classes
        self.num_anchors = len(region.anchors)
        self.grid = self.net.shapes[-1][1:]
        self.input_size = (self.net.height, self.net.width)
        self.tap_layer = tap_layer
        if tap_layer is None:
            self.split = len(self.net.layers)
        else:
            try:
                self.split = self.net.conv_index(tap_layer) + 1
            except ValueError as exc:
                raise ConfigError(source, f'tap layer: {exc}') from None
            if self.net.shapes[self.split - 1][1:] != self.grid:
                raise ConfigError(source, f'conv layer {tap_layer} has grid '
                                          f'{self.net.shapes[self.split - 1][1:]}, the output '
                                          f'grid is {self.grid}; association needs them equal')
        self.keep = self.net.kept_outputs(self.split)
        self.rest_keep = self.net.routed()

    @property
    def tap_channels(self):
        """
        Give the channel count of the tapped feature map.

        :returns: ``C_tap``
        """
        return self.net.shapes[self.split - 1][0]

    def freeze_trunk(self):
        """
        Freeze the layers up to the tapped conv, batch-norm statistics too.

        The layers after it still train, so a ConvLSTM head trained on the tapped map stays
        valid. Call it again after each ``train()``, which would set the statistics moving.

        :raises ValueError: for a plain detector, which has no tapped conv
        """
        if self.tap_layer is None:
            raise ValueError('a plain detector has no tapped conv: its trunk is every layer')
        for layer in list(self.net.layers)[:self.split]:
            layer.eval()
            for parameter in layer.parameters():
                parameter.requires_grad_(False)

    def trunk(self, images):
        """
        Run the shared layers up to the tapped conv.

        :param images: ``[N, 3, H_in, W_in]`` RGB in [0, 1]
        :returns: ``(tap, cache)``: the tapped map ``[N, C_tap, H, W]`` and the outputs that the
            rest of the detector reads, ``{layer_index: tensor}``
        """
        cache = {}
        tap = self.net.run(images, 0, self.split, cache, set(self.keep))
        return tap, cache

    def rest(self, cache):
        """
        Finish the detector from a trunk cache.

        :param cache: the ``cache`` returned by :meth:`trunk` (not modified)
        :returns: raw region output ``[N, A * (5 + C), H, W]``
        """
        local = dict(cache)
        x = local[self.split - 1]
        return self.net.run(x, self.split, len(self.net.layers), local, self.rest_keep)

    def forward(self, images):
        """
        Run the whole detector.

        :param images: ``[N, 3, H_in, W_in]`` RGB in [0, 1]
        :returns: raw region output ``[N, A * (5 + C), H, W]``
        """
        return self.net(images)
