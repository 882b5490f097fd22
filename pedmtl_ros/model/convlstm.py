"""
The auxiliary network: a stacked ConvLSTM over the last T tapped feature maps.

Each cell computes ``gates = W_x * x + W_h * h`` with the input and hidden convolutions kept
apart, so the first layer's input projection ``W_x * x`` of a frame can be computed once and
reused while the frame stays in the window.

With ``pool > 1`` the head runs on the tapped map average-pooled ``pool x pool`` and repeats
each logit back over the ``pool x pool`` cells it covers, so a fine detection grid (stride 16)
can keep the recurrence at the coarse cost (stride 32).

With ``motion`` the first layer's input convolution takes each tapped map beside its change
from the frame before, ``[x_t, x_t - x_{t-1}]`` (a departure from the paper, which gives the
ConvLSTM the maps alone). The frame before a window's first is the stream's frame before it;
where there is none (a video's or a stream's first frame) the change is zero.

With ``coords`` the first layer's input convolution also sees two coordinate channels, each
cell's column and row scaled to ``(-1, 1)`` (CoordConv, Liu et al. 2018; a departure from the
paper). The ConvLSTM applies the same weights at every cell, so without them a cell's gates
know where in the frame it is only through what the tapped maps encode. The coordinates are
the same for every frame, so their share of the projection is one constant map, added to
each frame's (``ConvLSTMCell.coord_conv``).
"""

from pedmtl_ros.model.onednn import can_pack, PackedConv2d
import torch
from torch import nn
from torch.nn import functional


class ConvLSTMCell(nn.Module):
    """One ConvLSTM layer (Shi et al. 2015) with gates ordered input, forget, output, cell."""

    def __init__(self, in_channels, hidden, kernel, input_kernel=None, coord_channels=0):
        """
        Create the input and hidden convolutions.

        :param in_channels: input channels
        :param hidden: hidden (and cell) channels
        :param kernel: odd kernel size of the hidden convolution, and of the input one unless
            ``input_kernel`` is given
        :param input_kernel: odd kernel size of the input convolution (``None``: ``kernel``)
        :param coord_channels: constant channels beside the input (0: none), whose share of
            the input projection ``coord_conv`` holds: the input convolution's weights for
            them, kept apart. It starts at zero, so that a fresh cell starts as one without
            them and draws nothing more from the random stream
        :raises ValueError: for an even kernel
        """
        super().__init__()
        input_kernel = kernel if input_kernel is None else input_kernel
        if kernel % 2 == 0 or input_kernel % 2 == 0:
            raise ValueError(f'ConvLSTM kernels must be odd, got {kernel} and {input_kernel}')
        self.hidden = hidden
        self.input_conv = nn.Conv2d(in_channels, 4 * hidden, input_kernel,
                                    padding=input_kernel // 2)
        self.hidden_conv = nn.Conv2d(hidden, 4 * hidden, kernel, padding=kernel // 2,
                                     bias=False)
        self.coord_conv = None
        if coord_channels:
            # skip_init: made without its random initialisation, which would draw
            self.coord_conv = nn.utils.skip_init(nn.Conv2d, coord_channels, 4 * hidden,
                                                 input_kernel, padding=input_kernel // 2,
                                                 bias=False)
            nn.init.zeros_(self.coord_conv.weight)
        self.tanh_folded = False  # fold_tanh() sets it, for inference

    def fold_tanh(self):
        """
        Fold a factor of 2 into the cell gate's rows of both convolutions, for CPU inference.

        ``tanh(x) = 2 * sigmoid(2 * x) - 1``, so with the cell gate's pre-activations doubled
        in the weights, :meth:`step` runs one sigmoid over the whole dense gates map and
        turns the cell gate's share back into its tanh, and takes ``tanh(c)`` the same way.
        On the CPU PyTorch's tanh kernel is several times slower than its sigmoid (on a
        ``[1, 20, 22, 40]`` map 28 against 5 us, on one 100 times larger 2.5 against 0.34 ms),
        and a sigmoid over a channel slice of a channels-last map is slower than over the
        whole map (63 against 15 us; BENCHMARKS.md). The outputs are the same within float
        rounding. Inference only: the doubled weights would train and save as they are.

        :raises ValueError: when the cell is folded already, or its convolutions were packed
            (fold first)
        """
        if self.tanh_folded:
            raise ValueError('this ConvLSTM cell has its tanh folded already')
        convs = tuple(conv for conv in (self.input_conv, self.hidden_conv, self.coord_conv)
                      if conv is not None)
        if not all(isinstance(conv, nn.Conv2d) for conv in convs):
            raise ValueError('fold_tanh needs the plain convolutions: fold before packing')
        g = slice(3 * self.hidden, 4 * self.hidden)
        with torch.no_grad():
            for conv in convs:
                conv.weight[g] *= 2.0
                if conv.bias is not None:
                    conv.bias[g] *= 2.0
        self.tanh_folded = True

    def step(self, x_gates, state, h_gates=None):
        """
        Advance one time step from a precomputed input projection.

        :param x_gates: ``input_conv(x)``, ``[N, 4 * hidden, H, W]``
        :param state: ``(h, c)``, each ``[N, hidden, H, W]``, or ``None`` for zeros
        :param h_gates: ``hidden_conv(h)`` of ``state``, ``[N, 4 * hidden, H, W]``, when it
            was computed before the input came (``None``: computed here)
        :returns: the new ``(h, c)``
        """
        n = self.hidden
        if state is None:
            # zero state: the hidden convolution (no bias) adds nothing, and c starts at 0
            gates = x_gates
        else:
            h, c = state
            if h_gates is None:
                h_gates = self.hidden_conv(h)
            gates = x_gates + h_gates
        if self.tanh_folded:
            return self._folded_step(gates, state)
        # i, f and o are adjacent: one sigmoid for the three, one tanh for g (each call on
        # a map this small costs more in dispatch than in arithmetic)
        ifo = torch.sigmoid(gates[:, :3 * n])  # [N, 3 * hidden, H, W]
        g = torch.tanh(gates[:, 3 * n:])  # [N, hidden, H, W]
        i, f, o = ifo[:, :n], ifo[:, n:2 * n], ifo[:, 2 * n:]
        c = i * g if state is None else torch.addcmul(f * c, i, g)
        h = o * torch.tanh(c)
        return h, c

    def _folded_step(self, gates, state):
        # gates: [N, 4 * hidden, H, W], the cell gate's rows doubled (fold_tanh): one
        # sigmoid over the dense map, then tanh(x) = 2 * sigmoid(2 * x) - 1 twice, each
        # multiplied out, i * g = 2 * i * s_g - i and o * tanh(c) = 2 * o * sigmoid(2 * c) - o,
        # so that a step runs 8 elementwise kernels instead of 10 (on a window's last step,
        # whose maps the detector has pushed out of the caches, each costs 10-40 us)
        n = self.hidden
        s = torch.sigmoid(gates)  # [N, 4 * hidden, H, W]
        i, f, o, s_g = s[:, :n], s[:, n:2 * n], s[:, 2 * n:3 * n], s[:, 3 * n:]
        if state is None:
            c = torch.addcmul(i.neg(), i, s_g, value=2.0)  # [N, hidden, H, W]
        else:
            c = torch.addcmul(f * state[1], i, s_g, value=2.0).sub_(i)
        h = torch.addcmul(o.neg(), o, torch.sigmoid(c * 2.0), value=2.0)
        return h, c


class ConvLSTMHead(nn.Module):
    """Three stacked ConvLSTM layers and a 1x1 conv to per-anchor intention logits."""

    def __init__(self, in_channels, hidden=(64, 64, 64), kernel=3, num_anchors=5,
                 num_intents=2, pool=1, input_kernel=None, deep_input_kernel=None,
                 motion=False, coords=False):
        """
        Create the layers.

        :param in_channels: channels of the tapped feature map
        :param hidden: hidden channels of each ConvLSTM layer
        :param kernel: odd kernel size
        :param num_anchors: ``A`` of the detector
        :param num_intents: ``N_I`` (2: not crossing, crossing)
        :param pool: the average-pooling factor of the tapped map (1: none, the paper)
        :param input_kernel: odd kernel size of the first layer's input convolution, whose
            projection of each frame the engine keeps (``None``: ``kernel``)
        :param deep_input_kernel: odd kernel size of the deeper layers' input convolutions,
            which a frame's own step runs after its trunk (``None``: ``kernel``)
        :param motion: the first layer takes each map's change from the frame before beside
            it, twice the input channels
        :param coords: the first layer takes two coordinate channels beside the maps, each
            cell's column and row in ``(-1, 1)``; their weights start at zero
        :raises ValueError: for an empty ``hidden``, a ``pool`` below 1 or an even kernel
        """
        super().__init__()
        if not hidden:
            raise ValueError('ConvLSTMHead needs at least one layer')
        if pool < 1:
            raise ValueError(f'ConvLSTMHead pool must be >= 1, got {pool}')
        self.pool = int(pool)
        self.motion = bool(motion)
        self.coords = bool(coords)
        channels = (in_channels * (2 if self.motion else 1),) + tuple(hidden)
        self.cells = nn.ModuleList(
            ConvLSTMCell(channels[i], channels[i + 1], kernel,
                         input_kernel if i == 0 else deep_input_kernel,
                         2 if self.coords and i == 0 else 0)
            for i in range(len(hidden)))
        self.num_anchors = num_anchors
        self.num_intents = num_intents
        self.out = nn.Conv2d(hidden[-1], num_anchors * num_intents, 1)
        self._coordinate_cache = None  # (weight, key, map): _coordinates_like's

    def input_gates(self, features, previous=None):
        """
        Project tapped maps through the first layer's input convolution.

        :param features: ``[N, C_tap, H, W]``, ``H`` and ``W`` divisible by ``pool``
        :param previous: with ``motion``, the maps of each one's frame before, ``[N, C_tap, H,
            W]`` (``None``: none, a zero change); a head without ``motion`` ignores it
        :returns: ``[N, 4 * hidden[0], H / pool, W / pool]``
        """
        if self.pool > 1:
            features = functional.avg_pool2d(features, self.pool)
            if self.motion and previous is not None:
                previous = functional.avg_pool2d(previous, self.pool)
        if self.motion:
            change = torch.zeros_like(features) if previous is None else features - previous
            features = torch.cat([features, change], 1)  # [N, 2 * C_tap, H / pool, W / pool]
        gates = self.cells[0].input_conv(features)  # [N, 4 * hidden[0], H / pool, W / pool]
        if self.coords:
            gates = gates + self._coordinates_like(gates)
        return gates

    def _coordinates_like(self, gates):
        # the coordinates' share for gates [N, 4 * hidden[0], H', W']: where nothing records
        # gradients it is kept, laid out as the gates are (per frame on the engine's latency
        # path, making it and a mixed-layout add took 0.2 ms), until the weights change
        weight = self.cells[0].coord_conv.weight
        if torch.is_grad_enabled() and weight.requires_grad:
            return self.coordinate_gates(gates.shape[-2:], gates.device)
        layout = torch.channels_last if not gates.is_contiguous() and \
            gates.is_contiguous(memory_format=torch.channels_last) else torch.contiguous_format
        key = (tuple(gates.shape[-2:]), gates.device, gates.dtype, layout, weight._version,
               torch.is_inference_mode_enabled())
        kept = self._coordinate_cache
        if kept is None or kept[0] is not weight or kept[1] != key:
            share = self.coordinate_gates(gates.shape[-2:], gates.device)
            kept = (weight, key, share.to(gates.dtype).contiguous(memory_format=layout))
            self._coordinate_cache = kept
        return kept[2]

    def coordinate_gates(self, size, device=None):
        """
        Give the coordinates' share of the first layer's input projection.

        :param size: ``(H', W')`` of the projection, the pooled map's
        :param device: where the map goes (``None``: the weights')
        :returns: ``[1, 4 * hidden[0], H', W']``, the same for every frame
        :raises ValueError: for a head without ``coords``
        """
        conv = self.cells[0].coord_conv
        if conv is None:
            raise ValueError('this ConvLSTM head takes no coordinates (coords=False)')
        height, width = size
        device = conv.weight.device if device is None else device
        # cell centres: column j at (2j + 1) / W - 1, row i at (2i + 1) / H - 1
        rows = torch.arange(height, device=device, dtype=conv.weight.dtype) * 2 + 1
        columns = torch.arange(width, device=device, dtype=conv.weight.dtype) * 2 + 1
        grid = torch.stack([(columns / width - 1).expand(height, width),
                            (rows / height - 1)[:, None].expand(height, width)])  # [2, H', W']
        return conv(grid[None])

    def forward_gates(self, gates):
        """
        Run the recurrence from first-layer input projections.

        :param gates: ``[N, T, 4 * hidden[0], H / pool, W / pool]``, oldest frame first, or a
            sequence of ``T`` maps, as :meth:`advance` takes them
        :returns: intention logits ``[N, A, N_I, H, W]`` for the last frame
        """
        return self.readout(self.advance(gates))

    def advance(self, gates, states=None, h_gates=None):
        """
        Run time steps of the recurrence, from zero state or from earlier steps' states.

        Running steps ``1..k`` and then ``k+1..T`` from their states is the same arithmetic as
        running ``1..T`` at once, so a window's first steps may be computed ahead of time,
        and with them the hidden projections that step ``k+1`` adds (:meth:`hidden_gates`).

        :param gates: ``[N, T', 4 * hidden[0], H / pool, W / pool]``, oldest frame first, or
            a sequence of ``T'`` maps ``[N, 4 * hidden[0], H / pool, W / pool]`` (views of a
            ring's slots, say, read without gathering them into one tensor first)
        :param states: each layer's ``(h, c)`` after the steps before (``None``: zeros)
        :param h_gates: :meth:`hidden_gates` of ``states``, for the first step (``None``:
            computed here)
        :returns: each layer's ``(h, c)``, each ``[N, hidden[l], H / pool, W / pool]``
        """
        states = list(states) if states is not None else [None] * len(self.cells)
        h_gates = list(h_gates) if h_gates is not None else [None] * len(self.cells)
        # unbind, not gates[:, t]: in training the backward of T selections zero-fills a
        # gradient of the whole window for each, that of one unbind stacks the T slices once
        steps = gates.unbind(1) if torch.is_tensor(gates) else gates
        for x_gates in steps:  # T' of [N, 4 * hidden[0], H / pool, W / pool]
            states[0] = self.cells[0].step(x_gates, states[0], h_gates[0])
            x = states[0][0]
            for index in range(1, len(self.cells)):
                cell = self.cells[index]
                states[index] = cell.step(cell.input_conv(x), states[index], h_gates[index])
                x = states[index][0]
            h_gates = [None] * len(self.cells)
        return states

    def hidden_gates(self, states):
        """
        Project each layer's hidden state for the next step, before that step's input comes.

        :param states: each layer's ``(h, c)``, as :meth:`advance` returns them
        :returns: each layer's ``hidden_conv(h)``, ``[N, 4 * hidden[l], H / pool, W / pool]``
            (``None`` for a zero state)
        """
        return [None if state is None else cell.hidden_conv(state[0])
                for cell, state in zip(self.cells, states)]

    def fold_tanh(self):
        """
        Fold every cell's tanh into its sigmoid (:meth:`ConvLSTMCell.fold_tanh`), in place.

        Every method of the head stays consistent, but :meth:`input_gates` then gives the
        cell gate's rows doubled. For CPU inference, before :meth:`pack_convolutions`.

        :raises ValueError: when a cell is folded already or packed
        """
        for cell in self.cells:
            cell.fold_tanh()

    def pack_convolutions(self, size):
        """
        Replace the cells' input and hidden convolutions with oneDNN-packed ones, in place.

        For CPU inference at batch 1: the cells' small maps otherwise take PyTorch's im2col
        path (:mod:`~pedmtl_ros.model.onednn`). The readout, a 1x1 convolution to a few
        logits, is packed too: it ran faster unpacked in a hot loop, but a window's last
        step runs after the detector has swept the caches, and there, right after the
        cells' packed convolutions, it took 78-84 us packed against 148-154 unpacked
        (BENCHMARKS.md). Where oneDNN is missing or switched off, or the weights are not
        float32 or bfloat16 on the CPU, nothing changes.

        :param size: ``(H, W)`` of the tapped maps the head will see (before its pooling)
        :returns: the number of convolutions packed (the cells' and the readout's)
        """
        weight = self.out.weight
        if not can_pack(weight.device, weight.dtype):
            return 0
        height, width = (side // self.pool for side in size)
        packed = 0
        for cell in self.cells:
            for name in ('input_conv', 'hidden_conv'):
                conv = getattr(cell, name)
                if isinstance(conv, nn.Conv2d):
                    setattr(cell, name, PackedConv2d(conv, (1, conv.in_channels, height, width)))
                    packed += 1
        if isinstance(self.out, nn.Conv2d):
            self.out = PackedConv2d(self.out, (1, self.out.in_channels, height, width))
            packed += 1
        return packed

    def readout(self, states):
        """
        Turn the last layer's hidden state into intention logits.

        :param states: each layer's ``(h, c)`` after a window's last step
        :returns: intention logits ``[N, A, N_I, H, W]``
        """
        logits = self.out(states[-1][0])  # [N, A * N_I, H / pool, W / pool]
        if self.pool > 1:
            # [N, A * N_I, H / pool, W / pool] -> [N, A * N_I, H, W], each logit over its cells
            logits = logits.repeat_interleave(self.pool, 2).repeat_interleave(self.pool, 3)
        n, _, h, w = logits.shape
        return logits.view(n, self.num_anchors, self.num_intents, h, w)

    def forward(self, sequence, previous=None):
        """
        Run the head on a window of tapped maps.

        :param sequence: ``[N, T, C_tap, H, W]``, oldest frame first, ``H`` and ``W``
            divisible by ``pool``
        :param previous: with ``motion``, the maps of the frame before each window's first,
            ``[N, C_tap, H, W]`` (``None``: none, the first frame's change is zero); a head
            without ``motion`` ignores it
        :returns: intention logits ``[N, A, N_I, H, W]`` for the last frame
        """
        n, t = sequence.shape[:2]
        before = None
        if self.motion:
            first = sequence[:, :1] if previous is None else previous.unsqueeze(1)
            before = torch.cat([first, sequence[:, :-1]], 1).flatten(0, 1)  # [N*T, C, H, W]
        gates = self.input_gates(sequence.flatten(0, 1), before)  # [N*T, 4*hid, H/p, W/p]
        return self.forward_gates(gates.view(n, t, *gates.shape[1:]))


def transfer_head(source, target):
    """
    Start a head from another's weights, where their shapes allow.

    A tensor of the same shape is copied. A convolution whose kernel alone differs takes
    the source's kernel centre-cropped (a larger source) or zero-padded around it (a
    smaller one): a 3x3 input convolution becomes the 1x1 of its centre taps. Others keep
    their fresh values.

    :param source: the trained :class:`ConvLSTMHead`
    :param target: the fresh :class:`ConvLSTMHead`, changed in place
    :returns: the names of the tensors taken from ``source``
    """
    theirs, ours = source.state_dict(), target.state_dict()
    taken = []
    for name, tensor in ours.items():
        other = theirs.get(name)
        if other is None or other.dim() != tensor.dim():
            continue
        if other.shape == tensor.shape:
            ours[name] = other.clone()
        elif other.dim() == 4 and other.shape[:2] == tensor.shape[:2]:
            ours[name] = _recentred(other, tensor.shape[2:])
        else:
            continue
        taken.append(name)
    target.load_state_dict(ours)
    return taken


def _recentred(weight, kernel):
    # [O, I, k, k] -> [O, I, *kernel]: the centres aligned, cropped or zero-padded
    out = weight.new_zeros(*weight.shape[:2], *kernel)
    source, target = [slice(None)] * 2, [slice(None)] * 2
    for have, want in zip(weight.shape[2:], kernel):
        size = min(have, want)  # the centred window both share
        source.append(slice((have - size) // 2, (have + size) // 2))
        target.append(slice((want - size) // 2, (want + size) // 2))
    out[tuple(target)] = weight[tuple(source)]
    return out
