"""
The sequential baseline (the paper's comparison, as PIEPredict builds it).

Per pedestrian and frame: the box enlarged 2x and squarified is cropped and resized to 224,
VGG16's conv trunk turns it into a 512x7x7 map; a ConvLSTM (64 filters, 2x2 kernel, valid
padding) runs over the last 15 maps and an LSTM over the last 15 boxes and their changes from
frame to frame; their states give p(cross). The cost grows with the number of pedestrians,
which is the paper's point.

ImageNet weights cannot be downloaded here: VGG16 starts from random initialisation unless a
user loads weights into :attr:`SequentialIntent.vgg`. ``width_divisor`` > 1 gives the
reduced-width variant (``VGG16/4`` in tables) for CPU training.
"""

from collections import deque

import cv2
import numpy as np
import torch
from torch import nn

VGG16 = (64, 64, 'M', 128, 128, 'M', 256, 256, 256, 'M', 512, 512, 512, 'M', 512, 512, 512, 'M')
CROP = 224
# a normalised box's edges move by 3e-4 of the image a frame at 10 fps (median; 3e-3 at the
# 90th percentile, mini-PIE's training windows): the change is scaled up before the LSTM sees
# it beside the box (RESULTS.md, "The sequential baseline, trained to convergence")
MOTION_SCALE = 10.0


def box_motion(boxes):
    """
    Give the box LSTM its input: each box beside its change since the frame before.

    :param boxes: ``[N, T, 4]`` boxes normalised by the image size
    :returns: ``[N, T, 8]``: the boxes, then ``MOTION_SCALE`` times their change (zero at the
        first frame)
    """
    change = torch.zeros_like(boxes)
    change[:, 1:] = boxes[:, 1:] - boxes[:, :-1]
    return torch.cat([boxes, change * MOTION_SCALE], dim=2)


def vgg16_features(width_divisor=1):
    """
    Build VGG16's convolutional trunk.

    :param width_divisor: divide every width by this (1 = VGG16)
    :returns: an ``nn.Sequential`` mapping ``[N, 3, 224, 224]`` to ``[N, 512 / d, 7, 7]``
    """
    layers, channels = [], 3
    for item in VGG16:
        if item == 'M':
            layers.append(nn.MaxPool2d(2, 2))
        else:
            width = item // width_divisor
            layers += [nn.Conv2d(channels, width, 3, padding=1), nn.ReLU(inplace=True)]
            channels = width
    return nn.Sequential(*layers)


def crop_pedestrian(image, box, scale=2.0, size=CROP):
    """
    Cut PIEPredict's context crop: the box squarified, enlarged, resized.

    :param image: ``[H, W, 3]`` uint8 RGB
    :param box: ``(x1, y1, x2, y2)`` pixels
    :param scale: the enlargement (2)
    :param size: the output side (224)
    :returns: ``[size, size, 3]`` uint8 (zero padding outside the image)
    """
    x1, y1, x2, y2 = (float(v) for v in box)
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    side = max(x2 - x1, y2 - y1, 1.0) * scale  # squarify to the longer side, then enlarge
    left, top = int(round(cx - side / 2)), int(round(cy - side / 2))
    right, bottom = left + int(round(side)), top + int(round(side))
    h, w = image.shape[:2]
    canvas = np.zeros((bottom - top, right - left, 3), np.uint8)
    sx0, sy0, sx1, sy1 = max(left, 0), max(top, 0), min(right, w), min(bottom, h)
    if sx1 > sx0 and sy1 > sy0:
        canvas[sy0 - top:sy1 - top, sx0 - left:sx1 - left] = image[sy0:sy1, sx0:sx1]
    return cv2.resize(canvas, (size, size), interpolation=cv2.INTER_LINEAR)


class ValidConvLSTM(nn.Module):
    """A ConvLSTM with Keras' ``padding='valid'``: one conv over ``[x, h_padded]``."""

    def __init__(self, in_channels, hidden=64, kernel=2):
        """
        Create the gate convolutions.

        :param in_channels: input channels
        :param hidden: filters (64)
        :param kernel: kernel size (2)
        """
        super().__init__()
        self.hidden, self.kernel = hidden, kernel
        self.input_conv = nn.Conv2d(in_channels, 4 * hidden, kernel)
        # the recurrent conv keeps the state's size: "same" padding, right/bottom for even k
        self.hidden_conv = nn.Conv2d(hidden, 4 * hidden, kernel, bias=False)

    def forward(self, sequence):
        """
        Run over a sequence.

        :param sequence: ``[N, T, C, 7, 7]``
        :returns: the last hidden state ``[N, hidden, 7 - k + 1, 7 - k + 1]``
        """
        n, t = sequence.shape[:2]
        gates_x = self.input_conv(sequence.flatten(0, 1))  # [N*T, 4h, s, s]
        gates_x = gates_x.view(n, t, *gates_x.shape[1:])
        h = gates_x.new_zeros(n, self.hidden, *gates_x.shape[3:])
        c = torch.zeros_like(h)
        pad = self.kernel - 1
        for step in range(t):
            padded = nn.functional.pad(h, (pad // 2, pad - pad // 2, pad // 2, pad - pad // 2))
            i, f, o, g = (gates_x[:, step] + self.hidden_conv(padded)).chunk(4, dim=1)
            c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
            h = torch.sigmoid(o) * torch.tanh(c)
        return h


class SequentialIntent(nn.Module):
    """VGG16 crop features, a ConvLSTM over them and an LSTM over the boxes, to p(cross)."""

    def __init__(self, width_divisor=1, seq_len=15, box_hidden=64, fc=128):
        """
        Create the networks.

        :param width_divisor: 1 for VGG16, 4 for the reduced-width variant
        :param seq_len: ``T`` (15)
        :param box_hidden: the box LSTM's hidden size
        :param fc: the width of the image branch's projection
        """
        super().__init__()
        self.seq_len = seq_len
        self.vgg = vgg16_features(width_divisor)
        channels = 512 // width_divisor
        self.convlstm = ValidConvLSTM(channels, 64, 2)
        self.image_fc = nn.Linear(64 * 6 * 6, fc)
        self.box_lstm = nn.LSTM(8, box_hidden, batch_first=True)  # box_motion's
        self.head = nn.Linear(fc + box_hidden, 1)
        self.name = 'VGG16' if width_divisor == 1 else f'VGG16/{width_divisor}'

    def crop_features(self, crops):
        """
        Encode crops.

        :param crops: ``[N, 3, 224, 224]`` RGB in [0, 1]
        :returns: ``[N, C, 7, 7]``
        """
        return self.vgg(crops)

    def head_from_features(self, features, boxes):
        """
        Predict from cached crop features and boxes.

        :param features: ``[N, T, C, 7, 7]``
        :param boxes: ``[N, T, 4]`` boxes normalised by the image size
        :returns: ``[N]`` crossing probabilities
        """
        image = torch.relu(self.image_fc(self.convlstm(features).flatten(1)))
        _, (h, _) = self.box_lstm(box_motion(boxes))
        return torch.sigmoid(self.head(torch.cat([image, h[-1]], dim=1))).squeeze(1)

    def forward(self, crops, boxes):
        """
        Predict from crops.

        :param crops: ``[N, T, 3, 224, 224]``
        :param boxes: ``[N, T, 4]``
        :returns: ``[N]`` crossing probabilities
        """
        n, t = crops.shape[:2]
        features = self.crop_features(crops.flatten(0, 1))
        return self.head_from_features(features.view(n, t, *features.shape[1:]), boxes)


class SequentialStream:
    """
    Run the baseline frame by frame, caching each track's features (a sane streaming port).

    Each frame costs one VGG16 pass per pedestrian (its new crop) and the two recurrent heads
    per pedestrian over the cached window; the 14 older crops are not encoded again.
    """

    def __init__(self, model, device='cpu'):
        """
        Wrap a model.

        :param model: a :class:`SequentialIntent`
        :param device: where it runs
        """
        self.model = model.to(device).eval()
        self.device = torch.device(device)
        self.features = {}
        self.boxes = {}

    def fill(self, track_ids, feature, box):
        """
        Fill tracks' windows with one feature map, as if they had been seen ``T`` times.

        Benchmarks use it to reach the steady state without encoding ``T`` crops per track.

        :param track_ids: the tracks
        :param feature: ``[C, 7, 7]`` a crop feature map
        :param box: ``[4]`` a normalised box
        """
        box = torch.as_tensor(box, dtype=torch.float32, device=self.device)
        for track in track_ids:
            self.features[track] = deque([feature] * self.model.seq_len, maxlen=self.model.seq_len)
            self.boxes[track] = deque([box] * self.model.seq_len, maxlen=self.model.seq_len)

    @torch.inference_mode()
    def process(self, image, boxes, track_ids):
        """
        Process one frame.

        :param image: ``[H, W, 3]`` uint8 RGB
        :param boxes: ``[K, 4]`` pixel boxes of the detected pedestrians
        :param track_ids: ``[K]`` their track ids (the paper uses the annotations' ids)
        :returns: ``[K]`` crossing probabilities (NaN until a track has ``T`` frames)
        """
        h, w = image.shape[:2]
        out = np.full(len(boxes), np.nan)
        if not len(boxes):
            return out
        crops = np.stack([crop_pedestrian(image, b) for b in boxes])
        x = torch.from_numpy(crops).to(self.device).permute(0, 3, 1, 2).float().div_(255.0)
        feats = self.model.crop_features(x)
        ready = []
        for k, (track, box) in enumerate(zip(track_ids, boxes)):
            cache = self.features.setdefault(track, deque(maxlen=self.model.seq_len))
            box_cache = self.boxes.setdefault(track, deque(maxlen=self.model.seq_len))
            cache.append(feats[k])
            box_cache.append(torch.tensor([box[0] / w, box[1] / h, box[2] / w, box[3] / h],
                                          dtype=torch.float32, device=self.device))
            if len(cache) == self.model.seq_len:
                ready.append((k, track))
        if ready:
            f = torch.stack([torch.stack(list(self.features[t])) for _, t in ready])
            b = torch.stack([torch.stack(list(self.boxes[t])) for _, t in ready])
            p = self.model.head_from_features(f, b).cpu().numpy()
            for (k, _), value in zip(ready, p):
                out[k] = value
        return out
