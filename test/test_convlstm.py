"""The ConvLSTM intention head."""

from pedmtl_ros.model.convlstm import ConvLSTMCell, ConvLSTMHead, transfer_head
import pytest
import torch


def _head():
    torch.manual_seed(0)
    return ConvLSTMHead(6, hidden=(4, 5, 3), kernel=3, num_anchors=5, num_intents=2).eval()


def test_convlstm_head_output_shape():
    out = _head()(torch.randn(2, 7, 6, 3, 4))
    assert out.shape == (2, 5, 2, 3, 4)


def test_convlstm_head_forward_gates_equals_forward():
    head = _head()
    seq = torch.randn(2, 4, 6, 3, 4)
    gates = head.input_gates(seq.flatten(0, 1)).view(2, 4, -1, 3, 4)
    torch.testing.assert_close(head.forward_gates(gates), head(seq))


def test_convlstm_head_advance_in_parts_equals_the_whole_window():
    head = _head()
    gates = head.input_gates(torch.randn(5, 6, 3, 4)).view(1, 5, -1, 3, 4)
    whole = head.advance(gates)
    first = head.advance(gates[:, :4])
    h_gates = head.hidden_gates(first)
    assert [g.shape for g in h_gates] == [(1, 4 * n, 3, 4) for n in (4, 5, 3)]
    computed = head.advance(gates[:, 4:], first)
    ahead = head.advance(gates[:, 4:], first, h_gates)
    for (h_w, c_w), (h_c, c_c), (h_a, c_a) in zip(whole, computed, ahead):
        torch.testing.assert_close(h_c, h_w)
        torch.testing.assert_close(c_c, c_w)
        # the hidden projections made ahead are the ones the step would make: same numbers
        torch.testing.assert_close(h_a, h_c, rtol=0, atol=0)
        torch.testing.assert_close(c_a, c_c, rtol=0, atol=0)
    assert head.hidden_gates([None] * 3) == [None] * 3  # zero states add nothing


def test_convlstm_head_advance_takes_a_sequence_of_maps_as_the_window():
    head = _head()
    gates = head.input_gates(torch.randn(5, 6, 3, 4))  # [T, 4 * hidden, H, W]
    whole = head.advance(gates.unsqueeze(0))
    # out of order in memory, as a wrapped ring's slots are: the list gives the order
    slots = torch.cat([gates[3:], gates[:3]])
    views = [slots[index][None] for index in (2, 3, 4, 0, 1)]
    for (h_w, c_w), (h_v, c_v) in zip(whole, head.advance(views)):
        torch.testing.assert_close(h_v, h_w, rtol=0, atol=0)
        torch.testing.assert_close(c_v, c_w, rtol=0, atol=0)


def test_convlstm_head_advance_uses_the_given_hidden_projections_for_its_first_step():
    head = _head()
    gates = head.input_gates(torch.randn(4, 6, 3, 4)).view(1, 4, -1, 3, 4)
    first = head.advance(gates[:, :2])
    shifted = [g + 1.0 for g in head.hidden_gates(first)]
    got = head.advance(gates[:, 2:], first, shifted)
    assert not torch.allclose(got[-1][0], head.advance(gates[:, 2:], first)[-1][0])
    # the second step projects the first one's states itself
    want = head.advance(gates[:, 3:], head.advance(gates[:, 2:3], first, shifted))
    for (h_g, c_g), (h_w, c_w) in zip(got, want):
        torch.testing.assert_close(h_g, h_w, rtol=0, atol=0)
        torch.testing.assert_close(c_g, c_w, rtol=0, atol=0)


def test_convlstm_head_depends_on_frame_order():
    head = _head()
    seq = torch.randn(1, 5, 6, 3, 4)
    assert not torch.allclose(head(seq), head(seq.flip(1)))


@pytest.mark.parametrize('pool', [1, 2])
def test_convlstm_head_motion_steps_equal_the_window_with_its_frame_before(pool):
    torch.manual_seed(0)
    head = ConvLSTMHead(6, hidden=(4, 3), kernel=3, pool=pool, input_kernel=1, motion=True)
    assert head.cells[0].input_conv.in_channels == 12  # the maps and their changes
    seq, before = torch.randn(2, 5, 6, 4, 8), torch.randn(2, 6, 4, 8)
    # frame by frame, as the engine projects them: each from the frame before it
    earlier = [before] + list(seq.unbind(1))[:-1]
    gates = torch.stack([head.input_gates(x, e) for x, e in zip(seq.unbind(1), earlier)], 1)
    torch.testing.assert_close(head.forward_gates(gates), head(seq, before))
    # without a frame before, the first frame's change is zero: as if it came twice
    torch.testing.assert_close(head(seq), head(seq, seq[:, 0]))
    assert not torch.allclose(head(seq), head(seq, before))


def test_convlstm_head_motion_change_is_of_the_pooled_maps():
    torch.manual_seed(0)
    head = ConvLSTMHead(3, hidden=(4,), kernel=1, pool=2, motion=True)
    x, before = torch.randn(1, 3, 4, 4), torch.randn(1, 3, 4, 4)
    with torch.no_grad():
        head.cells[0].input_conv.weight[:, :3].zero_()  # the maps' half: only the change
    pooled = torch.nn.functional.avg_pool2d(x - before, 2)
    want = head.cells[0].input_conv(torch.cat([torch.zeros_like(pooled), pooled], 1))
    torch.testing.assert_close(head.input_gates(x, before), want)


def test_convlstm_head_without_motion_ignores_the_frame_before():
    head = _head()
    seq = torch.randn(1, 3, 6, 3, 4)
    assert not head.motion and head.cells[0].input_conv.in_channels == 6
    torch.testing.assert_close(head(seq, torch.randn(1, 6, 3, 4)), head(seq))


def test_convlstm_head_coords_start_as_the_plain_head_and_draw_nothing_more():
    torch.manual_seed(0)
    plain = ConvLSTMHead(6, hidden=(4, 3), kernel=3, input_kernel=1)
    after_plain = torch.rand(1)
    torch.manual_seed(0)
    head = ConvLSTMHead(6, hidden=(4, 3), kernel=3, input_kernel=1, coords=True)
    assert torch.equal(torch.rand(1), after_plain)  # the same random stream after it
    mine, theirs = head.state_dict(), plain.state_dict()
    assert set(mine) - set(theirs) == {'cells.0.coord_conv.weight'}
    assert not mine['cells.0.coord_conv.weight'].any()
    seq = torch.randn(2, 4, 6, 3, 5)
    for key, value in theirs.items():
        assert torch.equal(mine[key], value), key
    torch.testing.assert_close(head(seq), plain(seq), rtol=0, atol=0)


@pytest.mark.parametrize('pool,kernel', [(1, 1), (1, 3), (2, 3)])
def test_convlstm_head_coords_equal_one_convolution_over_maps_and_coordinates(pool, kernel):
    torch.manual_seed(0)
    head = ConvLSTMHead(6, hidden=(4,), kernel=3, pool=pool, input_kernel=kernel, coords=True)
    with torch.no_grad():
        head.cells[0].coord_conv.weight.normal_()
    x = torch.randn(2, 6, 4, 6)
    pooled = torch.nn.functional.avg_pool2d(x, pool)  # [2, 6, 4 / pool, 6 / pool]
    h, w = pooled.shape[-2:]
    # the cells' centres by hand: column j at (2j + 1) / W - 1, row i at (2i + 1) / H - 1
    column = torch.tensor([(2 * j + 1) / w - 1 for j in range(w)]).expand(h, w)
    row = torch.tensor([(2 * i + 1) / h - 1 for i in range(h)])[:, None].expand(h, w)
    grid = torch.stack([column, row]).expand(2, 2, h, w)
    assert grid[0, 0, 0, 0] == pytest.approx(-1 + 1 / w) and grid[0, 1, -1, 0] > 0
    cell = head.cells[0]
    weight = torch.cat([cell.input_conv.weight, cell.coord_conv.weight], 1)  # [16, 8, k, k]
    want = torch.nn.functional.conv2d(torch.cat([pooled, grid], 1), weight,
                                      cell.input_conv.bias, padding=kernel // 2)
    torch.testing.assert_close(head.input_gates(x), want)
    assert head.coordinate_gates((h, w)).shape == (1, 16, h, w)
    # the coordinates tell the cells apart where the maps do not
    flat = head.input_gates(torch.zeros(1, 6, 4, 6))
    assert not torch.allclose(flat[..., 0], flat[..., -1])


def test_convlstm_head_coords_share_is_kept_where_nothing_trains_until_the_weights_change(
        monkeypatch):
    torch.manual_seed(0)
    head = ConvLSTMHead(6, hidden=(4,), kernel=3, input_kernel=1, coords=True)
    made = []
    original = head.coordinate_gates
    monkeypatch.setattr(head, 'coordinate_gates', lambda *a: made.append(a) or original(*a))
    x = torch.randn(1, 6, 3, 5)
    plain = head.cells[0].input_conv(x)
    # training: made anew each call, and the coordinates' weights take gradients
    head.input_gates(x).sum().backward()
    head.input_gates(x)
    assert len(made) == 2 and head.cells[0].coord_conv.weight.grad.abs().sum() > 0
    with torch.inference_mode():
        with torch.no_grad():
            head.cells[0].coord_conv.weight.normal_()
        nhwc = x.contiguous(memory_format=torch.channels_last)
        got = [head.input_gates(x), head.input_gates(x), head.input_gates(nhwc),
               head.input_gates(nhwc)]
        assert len(made) == 4  # once for each layout of the gates, then kept
        assert got[3].is_contiguous(memory_format=torch.channels_last)
        want = plain + original((3, 5))
        for gates in got:
            torch.testing.assert_close(gates, want)
        head.cells[0].coord_conv.weight.mul_(2.0)  # changed in place, as fold_tanh does
        torch.testing.assert_close(head.input_gates(x), plain + original((3, 5)))
        assert len(made) == 5
        head.input_gates(torch.randn(1, 6, 4, 5))  # another map size
        assert len(made) == 6


def test_convlstm_head_without_coords_has_no_coordinate_gates():
    with pytest.raises(ValueError, match='no coordinates'):
        _head().coordinate_gates((3, 4))


def test_convlstm_head_pool_runs_on_pooled_map_and_repeats_logits():
    torch.manual_seed(3)
    pooled = ConvLSTMHead(6, hidden=(4, 3), kernel=3, pool=2).eval()
    plain = ConvLSTMHead(6, hidden=(4, 3), kernel=3).eval()
    plain.load_state_dict(pooled.state_dict())
    seq = torch.randn(2, 3, 6, 4, 6)
    out = pooled(seq)
    assert out.shape == (2, 5, 2, 4, 6)
    coarse = plain(torch.nn.functional.avg_pool2d(seq.flatten(0, 1), 2).view(2, 3, 6, 2, 3))
    # every fine cell (i, j) carries the logits of coarse cell (i // 2, j // 2)
    want = coarse.repeat_interleave(2, 3).repeat_interleave(2, 4)
    torch.testing.assert_close(out, want)
    assert pooled.input_gates(seq[:, 0]).shape == (2, 16, 2, 3)


@pytest.mark.skipif(not torch.backends.mkldnn.is_available(), reason='needs oneDNN')
@pytest.mark.parametrize('fold', [False, True])
@pytest.mark.parametrize('pool', [1, 2])
@pytest.mark.parametrize('motion,coords', [(False, False), (True, False), (False, True)])
def test_convlstm_head_packed_convolutions_keep_the_logits(pool, fold, motion, coords):
    from pedmtl_ros.model.onednn import PackedConv2d
    head = ConvLSTMHead(6, hidden=(4, 5, 3), kernel=3, pool=pool, motion=motion,
                        coords=coords).eval()
    if coords:  # trained coordinate weights (they start at zero)
        with torch.no_grad():
            head.cells[0].coord_conv.weight.normal_()
    seq, before = torch.randn(1, 4, 6, 6, 8), torch.randn(1, 6, 6, 8)
    with torch.inference_mode():
        want = head(seq, before)
        if fold:  # each cell's tanh as a sigmoid first, as the optimized engine runs it
            head.fold_tanh()
            torch.testing.assert_close(head(seq, before), want, atol=1e-5, rtol=1e-5)
        assert head.pack_convolutions((6, 8)) == 2 * len(head.cells) + 1
        got = head(seq, before)
    assert all(isinstance(getattr(cell, name), PackedConv2d) for cell in head.cells
               for name in ('input_conv', 'hidden_conv'))
    assert isinstance(head.out, PackedConv2d)  # the readout too
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    assert head.pack_convolutions((6, 8)) == 0  # packed already


def test_convlstm_head_packs_nothing_without_onednn_or_float32():
    head = _head()
    with torch.backends.mkldnn.flags(enabled=False):
        assert head.pack_convolutions((3, 4)) == 0
    assert head.double().pack_convolutions((3, 4)) == 0
    assert all(isinstance(cell.input_conv, torch.nn.Conv2d) for cell in head.cells)


def test_convlstm_cell_fold_tanh_keeps_both_states():
    torch.manual_seed(3)
    cell = ConvLSTMCell(2, 3, 3)
    x = torch.randn(1, 2, 4, 5)
    state = torch.randn(1, 3, 4, 5), 3 * torch.randn(1, 3, 4, 5)  # c beyond tanh's linear part
    with torch.inference_mode():
        want = cell.step(cell.input_conv(x), state), cell.step(cell.input_conv(x), None)
        cell.fold_tanh()
        got = cell.step(cell.input_conv(x), state), cell.step(cell.input_conv(x), None)
    assert cell.tanh_folded
    for got_state, want_state in zip(got, want):
        for got_map, want_map in zip(got_state, want_state):
            torch.testing.assert_close(got_map, want_map, atol=1e-6, rtol=1e-5)


def test_convlstm_head_fold_tanh_refuses_a_second_fold_and_a_packed_head():
    head = _head()
    head.fold_tanh()
    with pytest.raises(ValueError, match='folded already'):
        head.fold_tanh()
    packed = _head()
    if packed.pack_convolutions((3, 4)):
        with pytest.raises(ValueError, match='before packing'):
            packed.fold_tanh()


def test_convlstm_head_rejects_pool_below_one():
    with pytest.raises(ValueError, match='pool'):
        ConvLSTMHead(6, hidden=(4,), pool=0)


def test_convlstm_cell_matches_lstm_equations():
    torch.manual_seed(1)
    cell = ConvLSTMCell(2, 3, 1)
    x = torch.randn(1, 2, 2, 2)
    h0, c0 = torch.randn(1, 3, 2, 2), torch.randn(1, 3, 2, 2)
    h1, c1 = cell.step(cell.input_conv(x), (h0, c0))
    gates = cell.input_conv(x) + cell.hidden_conv(h0)
    i, f, o, g = gates.chunk(4, 1)
    c_want = torch.sigmoid(f) * c0 + torch.sigmoid(i) * torch.tanh(g)
    torch.testing.assert_close(c1, c_want)
    torch.testing.assert_close(h1, torch.sigmoid(o) * torch.tanh(c_want))


def test_convlstm_cell_zero_state_equals_explicit_zeros():
    torch.manual_seed(2)
    cell = ConvLSTMCell(2, 3, 3)
    x_gates = cell.input_conv(torch.randn(2, 2, 4, 5))
    zeros = torch.zeros(2, 3, 4, 5)
    for got, want in zip(cell.step(x_gates, None), cell.step(x_gates, (zeros, zeros))):
        torch.testing.assert_close(got, want, rtol=0, atol=0)


@pytest.mark.parametrize('kernel,input_kernel', [(2, None), (3, 2)])
def test_convlstm_cell_rejects_even_kernel(kernel, input_kernel):
    with pytest.raises(ValueError, match='odd'):
        ConvLSTMCell(2, 3, kernel, input_kernel)


def test_convlstm_head_input_kernel_shapes_the_first_input_convolution_only():
    torch.manual_seed(0)
    head = ConvLSTMHead(6, hidden=(4, 5), kernel=3, input_kernel=1).eval()
    assert head.cells[0].input_conv.kernel_size == (1, 1)
    assert head.cells[0].hidden_conv.kernel_size == (3, 3)
    assert head.cells[1].input_conv.kernel_size == (3, 3)
    seq = torch.randn(1, 4, 6, 3, 4)
    # a 1x1 projection of each frame sees only its own cell
    changed = seq.clone()
    changed[:, -1, :, 0, 0] += 1.0
    gates, moved = head.input_gates(seq[:, -1]), head.input_gates(changed[:, -1])
    assert (gates - moved).abs().amax(dim=1).nonzero().tolist() == [[0, 0, 0]]
    n, t = seq.shape[:2]
    window = head.input_gates(seq.flatten(0, 1)).view(n, t, -1, 3, 4)
    torch.testing.assert_close(head.forward_gates(window), head(seq))


def test_convlstm_head_deep_input_kernel_shapes_the_deeper_input_convolutions_only():
    torch.manual_seed(0)
    head = ConvLSTMHead(6, hidden=(4, 5, 3), kernel=3, input_kernel=1,
                        deep_input_kernel=1).eval()
    kernels = [(c.input_conv.kernel_size, c.hidden_conv.kernel_size) for c in head.cells]
    assert kernels == [((1, 1), (3, 3))] * 3
    assert ConvLSTMHead(6, hidden=(4, 5), kernel=3, deep_input_kernel=1).cells[0] \
        .input_conv.kernel_size == (3, 3)
    # one step from zero state: every convolution 1x1, so a change at one cell stays there
    seq = torch.randn(1, 1, 6, 3, 4)
    changed = seq.clone()
    changed[..., 1, 2] += 1.0
    moved = (head(changed) - head(seq)).abs().amax(dim=(1, 2))[0]
    assert moved.nonzero().tolist() == [[1, 2]]
    # two steps: the 3x3 hidden convolutions carry it to the neighbours
    seq2 = torch.randn(1, 2, 6, 3, 4)
    changed2 = seq2.clone()
    changed2[:, 0, :, 1, 2] += 1.0
    moved2 = (head(changed2) - head(seq2)).abs().amax(dim=(1, 2))[0]
    assert (moved2 > 0).sum() > 1


def test_transfer_head_copies_equal_shapes_and_recentres_kernels():
    torch.manual_seed(0)
    source = ConvLSTMHead(6, hidden=(4, 5), kernel=3)
    small = ConvLSTMHead(6, hidden=(4, 5), kernel=3, input_kernel=1)
    taken = transfer_head(source, small)
    assert sorted(taken) == sorted(small.state_dict())
    have, want = source.state_dict(), small.state_dict()
    for name, tensor in want.items():
        if name != 'cells.0.input_conv.weight':
            assert torch.equal(tensor, have[name]), name
    centre = have['cells.0.input_conv.weight'][..., 1:2, 1:2]
    assert torch.equal(want['cells.0.input_conv.weight'], centre)
    # back to 3x3: the centre taps, zeros around them
    large = ConvLSTMHead(6, hidden=(4, 5), kernel=3)
    transfer_head(small, large)
    padded = large.state_dict()['cells.0.input_conv.weight']
    assert torch.equal(padded[..., 1:2, 1:2], centre)
    padded[..., 1, 1] = 0
    assert not padded.any()


def test_transfer_head_leaves_tensors_of_other_widths_fresh():
    torch.manual_seed(0)
    source = ConvLSTMHead(6, hidden=(4, 5), kernel=3)
    target = ConvLSTMHead(6, hidden=(4, 7), kernel=3)
    fresh = {k: v.clone() for k, v in target.state_dict().items()}
    taken = transfer_head(source, target)
    # the first layer, and the output's bias (one per anchor and intent, whatever the width)
    assert set(taken) == {'cells.0.input_conv.weight', 'cells.0.input_conv.bias',
                          'cells.0.hidden_conv.weight', 'out.bias'}
    for name, tensor in target.state_dict().items():
        assert torch.equal(tensor, source.state_dict()[name] if name in taken else fresh[name])
