"""The streaming engine: ring-buffer order, unknown intention, parallel heads."""

from concurrent.futures import Future, ThreadPoolExecutor
import copy
import math
import os
import threading
import time

from conftest import needs_bf16, randomize_bn, tiny_config
import numpy as np
from pedmtl_ros.config import INTENT_UNKNOWN
from pedmtl_ros.engine import available_cores, BACKGROUND_NICE, background_thread, \
    BATCH_MALLOC, FeatureRing, pin_malloc, RollingWindows, StreamingEngine
from pedmtl_ros.model.convlstm import ConvLSTMHead
from pedmtl_ros.model.multitask import MultitaskNet
import pytest
import torch


def test_feature_ring_returns_oldest_first_after_wrap():
    ring = FeatureRing(3, (1, 2, 2))
    for value in range(5):
        ring.push(torch.full((1, 2, 2), float(value)))
    assert ring.full and len(ring) == 3
    assert ring.ordered()[:, 0, 0, 0].tolist() == [2.0, 3.0, 4.0]


def test_feature_ring_partial_fill_and_reset():
    ring = FeatureRing(4, (1, 1, 1))
    ring.push(torch.ones(1, 1, 1))
    ring.push(torch.full((1, 1, 1), 2.0))
    assert not ring.full
    assert ring.ordered().flatten().tolist() == [1.0, 2.0]
    ring.reset()
    assert len(ring) == 0 and ring.ordered().shape[0] == 0


def test_feature_ring_rejects_wrong_shape():
    with pytest.raises(ValueError, match='differs from the ring buffer'):
        FeatureRing(2, (1, 2, 2)).push(torch.zeros(1, 3, 3))


def test_feature_ring_newest_is_a_copy_in_order():
    ring = FeatureRing(3, (1, 1, 1))
    for value in range(4):  # wrapped: holds 1, 2, 3
        ring.push(torch.full((1, 1, 1), float(value)))
    newest = ring.newest(2)
    assert newest.flatten().tolist() == [2.0, 3.0]
    assert ring.newest_slots(2).tolist() == [2, 0]  # where 2 and 3 lie
    ring.push(torch.full((1, 1, 1), 9.0))  # overwrites 1 in place; the copy keeps its values
    assert newest.flatten().tolist() == [2.0, 3.0] and ring.newest(1).item() == 9.0
    with pytest.raises(ValueError, match='4 frames asked of a ring holding 3'):
        ring.newest(4)


def test_feature_ring_views_are_its_slots_in_the_order_named():
    ring = FeatureRing(3, (1, 1, 1))
    for value in range(4):  # wrapped: holds 1, 2, 3 in slots 1, 2, 0
        ring.push(torch.full((1, 1, 1), float(value)))
    views = ring.views(ring.newest_slots(3))
    assert [v.shape for v in views] == [(1, 1, 1, 1)] * 3
    assert [v.item() for v in views] == [1.0, 2.0, 3.0]
    assert [v.data_ptr() for v in views] == [ring.data[s].data_ptr() for s in (1, 2, 0)]
    ring.push(torch.full((1, 1, 1), 9.0))  # over slot 1: its view sees it, no copy was made
    assert [v.item() for v in views] == [9.0, 2.0, 3.0]
    assert ring.views([]) == []


def test_feature_ring_latest_is_a_view_of_the_newest_slot():
    ring = FeatureRing(2, (1, 1, 1))
    with pytest.raises(ValueError, match='empty ring'):
        ring.latest()
    for value in range(3):  # wrapped: the newest, 2, lies in slot 0
        ring.push(torch.full((1, 1, 1), float(value)))
        assert ring.latest().item() == value
    latest = ring.latest()
    assert latest.data_ptr() == ring.data[0].data_ptr()
    ring.push(torch.full((1, 1, 1), 7.0))
    assert latest.item() == 2.0  # the next push went to the other slot
    ring.push(torch.full((1, 1, 1), 8.0))
    assert latest.item() == 8.0  # capacity pushes later, the slot is reused


def test_feature_ring_keeps_its_layout_and_values_through_pushes_and_relayout():
    ring = FeatureRing(3, (2, 2, 3), memory_format=torch.channels_last)
    maps = torch.arange(5 * 12, dtype=torch.float32).view(5, 2, 2, 3)
    for index, value in enumerate(maps):  # NCHW and channels-last maps alike; wraps
        if index % 2:
            value = value[None].contiguous(memory_format=torch.channels_last)[0]
        ring.push(value)
    assert ring.data.is_contiguous(memory_format=torch.channels_last)
    assert not ring.data.is_contiguous()
    ordered = ring.ordered()
    assert ordered.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(ordered, maps[2:])
    assert ring.latest()[None].is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(ring.newest(2), maps[3:])
    ring.set_memory_format(torch.contiguous_format)
    assert ring.data.is_contiguous() and torch.equal(ring.ordered(), maps[2:])
    with pytest.raises(ValueError, match=r'channels-last ring holds \(C, H, W\) maps, got \(4,\)'):
        FeatureRing(2, (4,), memory_format=torch.channels_last)


def _rolling_case(seed=0, frames=13):
    # a small head (3 layers, hidden 3, 4, 5) and a stream of first-layer projections
    torch.manual_seed(seed)
    head = ConvLSTMHead(6, hidden=(3, 4, 5), num_anchors=2).eval()
    with torch.inference_mode():
        gates = head.input_gates(torch.randn(frames, 6, 5, 7))  # [frames, 12, 5, 7]
    return head, [g[None] for g in gates]


@pytest.mark.parametrize('batch', [1, 2, 3, 8])
def test_rolling_windows_finish_each_window_as_the_whole_window(batch):
    head, stream = _rolling_case()
    t = 4
    rolling = RollingWindows(head, t, batch)
    with torch.inference_mode():
        for frame, x_gates in enumerate(stream, start=1):
            assert rolling.ready(frame) == (frame >= t)
            if frame >= t:
                got = head.readout(rolling.finish(x_gates, frame))
                want = head.forward_gates(torch.cat(stream[frame - t:frame])[None])
                torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-5)
            rolling.roll(x_gates, frame)
    # T - 1 windows under way, in batches of at most ``batch``
    assert sum(states[0][0].shape[0] for states in rolling.states) == t - 1
    assert len(rolling.states) == rolling.batches == math.ceil((t - 1) / batch)
    assert all(states[0][0].shape[0] <= batch for states in rolling.states)


def test_rolling_windows_roll_batches_on_an_executor_as_on_one_thread():
    head, stream = _rolling_case()
    serial, split = RollingWindows(head, 6, 2), RollingWindows(head, 6, 2)  # batches 2, 2, 1
    on, advance = [], split._advance_batch

    def recorded(x_gates, states):
        on.append(threading.current_thread().name)
        return advance(x_gates, states)
    split._advance_batch = recorded
    with ThreadPoolExecutor(2, thread_name_prefix='helper') as pool, torch.inference_mode():
        for frame, x_gates in enumerate(stream, start=1):
            assert split.ready(frame) == serial.ready(frame) == (frame >= 6)
            if frame >= 6:
                got = head.readout(split.finish(x_gates, frame))
                torch.testing.assert_close(got, head.readout(serial.finish(x_gates, frame)),
                                           atol=1e-6, rtol=1e-5)
            serial.roll(x_gates, frame)
            split.roll(x_gates, frame, pool)
            assert (split.frame, split.count) == (serial.frame, serial.count)
            for ours, theirs in zip(split.states, serial.states):
                for got, want in zip(ours, theirs):
                    torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-5)
    # the batches after the first, on the executor's threads; the first on the caller's
    assert len(on) == 2 * len(stream) and all(name.startswith('helper') for name in on)


@pytest.mark.parametrize('failing', ['caller', 'helper'])
def test_rolling_windows_fail_unadvanced_after_every_batch_is_done(failing, monkeypatch):
    head, stream = _rolling_case()
    rolling = RollingWindows(head, 4, 2)  # batches of 2 and 1
    advance, done = head.advance, []

    def advance_or_fail(gates, states=None, h_gates=None):
        mine = 'caller' if threading.current_thread() is threading.main_thread() else 'helper'
        if mine == 'helper':
            threading.Event().wait(0.2)  # the caller's batch ends first
        if mine == failing:
            raise RuntimeError(f'{mine} batch failed')
        done.append(mine)
        return advance(gates, states, h_gates)
    with ThreadPoolExecutor(1) as pool, torch.inference_mode():
        rolling.roll(stream[0], 1, pool)
        before = rolling.states
        monkeypatch.setattr(head, 'advance', advance_or_fail)
        with pytest.raises(RuntimeError, match=f'{failing} batch failed'):
            rolling.roll(stream[1], 2, pool)
        # raised only after the other batch had taken its step, and nothing advanced
        assert done == ['caller' if failing == 'helper' else 'helper']
        assert rolling.states is before and (rolling.frame, rolling.count) == (1, 1)


def test_rolling_windows_start_anew_after_a_gap_or_reset():
    head, stream = _rolling_case(frames=16)
    t = 4
    rolling = RollingWindows(head, t, 2)
    with torch.inference_mode():
        for frame in range(1, 6):
            rolling.roll(stream[frame - 1], frame)
        assert rolling.ready(6) and not rolling.ready(7)
        # frame 6 skipped: frame 7's windows start with it, and the first to end is 10's
        for frame in range(7, 13):
            assert rolling.ready(frame) == (frame >= 10), frame
            if rolling.ready(frame):
                got = head.readout(rolling.finish(stream[frame - 1], frame))
                want = head.forward_gates(torch.cat(stream[frame - t:frame])[None])
                torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-5)
            rolling.roll(stream[frame - 1], frame)
        rolling.reset()
        assert rolling.states is None and not rolling.ready(13)
        with pytest.raises(ValueError, match='frame 13 is not under way'):
            rolling.finish(stream[12], 13)


def test_rolling_windows_keep_the_given_layout_and_reject_bad_sizes():
    head, stream = _rolling_case()
    rolling = RollingWindows(head, 3, memory_format=torch.channels_last)
    with torch.inference_mode():
        rolling.roll(stream[0].contiguous(memory_format=torch.channels_last), 1)
    h = rolling.states[0][0][0]
    assert h.is_contiguous(memory_format=torch.channels_last) and not h.is_contiguous()
    for length, batch, match in ((1, 5, 'length of at least 2'), (3, 0, 'batch')):
        with pytest.raises(ValueError, match=match):
            RollingWindows(head, length, batch)


def _variant(tiny_model, overrides):
    # the tiny model, or one of another config with random batch-norm statistics
    if not overrides:
        return tiny_model
    torch.manual_seed(0)
    model = MultitaskNet(tiny_config(**overrides))
    randomize_bn(model)
    if model.intent.coords:  # trained coordinate weights (a fresh head's are zero)
        with torch.no_grad():
            model.intent.cells[0].coord_conv.weight.normal_()
    return model.eval()


@pytest.fixture
def two_batches(monkeypatch):
    """Roll the tiny model's windows under way (T = 4) in two batches: a helper for the second."""
    import pedmtl_ros.engine as engine_module
    monkeypatch.setattr(engine_module, 'ROLL_BATCH', 2)


@pytest.fixture
def background_steps(monkeypatch):
    """Keep lookahead's steps in the background, however fast the frames come."""
    import pedmtl_ros.engine as engine_module
    monkeypatch.setattr(engine_module, 'SWITCH_AFTER', 10 ** 9)


def _frames(n, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (120, 200, 3), dtype=np.uint8) for _ in range(n)]


def test_engine_intention_unknown_until_window_full(tiny_model):
    with StreamingEngine(tiny_model, conf_threshold=0.0, nms_threshold=1.0) as engine:
        results = [engine.process(f) for f in _frames(5)]
    t = tiny_model.config.seq_len
    assert [r.intent_ready for r in results] == [i + 1 >= t for i in range(5)]
    assert [r.buffer_fill for r in results] == [min(i + 1, t) for i in range(5)]
    early, late = results[0].pedestrians, results[-1].pedestrians
    assert early and all(math.isnan(p.p_cross) and p.intent == INTENT_UNKNOWN for p in early)
    assert late and all(0.0 <= p.p_cross <= 1.0 and p.intent in (0, 1) for p in late)


def test_engine_matches_offline_window(tiny_model):
    frames = _frames(6)
    with StreamingEngine(tiny_model, conf_threshold=0.0, nms_threshold=1.0,
                         max_detections=1000) as engine:
        result = [engine.process(f) for f in frames][-1]
    from pedmtl_ros.inference import preprocess
    from pedmtl_ros.model.multitask import intention_probs
    clip = torch.cat([preprocess(f, (64, 96)) for f in frames[-4:]]).unsqueeze(0)
    with torch.no_grad():
        _, intent = tiny_model(clip)
    p = intention_probs(intent)[0]
    for record in result.pedestrians:
        i, j, k = record.cell
        assert record.p_cross == pytest.approx(p[k, i, j].item(), abs=1e-5)
    # conf 0 and no NMS: every cell and anchor is reported, pedestrians among them
    assert len(result.detections.scores) == 5 * 8 * 12
    assert len(result.pedestrians) == int((result.detections.labels == 0).sum()) > 0


def test_engine_boxes_in_source_pixels(tiny_model):
    with StreamingEngine(tiny_model, conf_threshold=0.0, nms_threshold=1.0) as engine:
        result = engine.process(_frames(1)[0])
    centres = (result.detections.boxes[:, :2] + result.detections.boxes[:, 2:]) / 2
    assert centres[:, 0].min() >= 0 and centres[:, 0].max() <= 200
    assert centres[:, 1].min() >= 0 and centres[:, 1].max() <= 120


def test_engine_heads_run_concurrently(tiny_model):
    engine = StreamingEngine(tiny_model, conf_threshold=0.0, nms_threshold=1.0)
    barrier = threading.Barrier(2, timeout=10)
    rest, intent = engine.detector.rest, engine._intent_head
    ran_on = {'detector': set(), 'intent': set()}

    def rest_waits(cache):
        ran_on['detector'].add(threading.current_thread().name)
        barrier.wait()  # returns only while the other head is in flight too
        return rest(cache)

    def intent_waits(window):
        ran_on['intent'].add(threading.current_thread().name)
        barrier.wait()
        return intent(window)

    try:
        for frame in _frames(tiny_model.config.seq_len - 1):
            engine.process(frame)  # fill the window: from now on both heads run every frame
        engine.detector.rest, engine._intent_head = rest_waits, intent_waits
        results = [engine.process(f) for f in _frames(8)]
    finally:
        engine.close()
    det, aux = results[-1].timings['detector'], results[-1].timings['intent']
    assert max(det[0], aux[0]) < min(det[1], aux[1])  # the intervals overlap
    # each head on one thread of its own, every frame (where it allocates stays put)
    assert ran_on == {'detector': {'pedmtl-head-detector_0'}, 'intent': {'pedmtl-head-intent_0'}}


def test_engine_serial_heads_do_not_overlap_and_agree(tiny_model):
    frames = _frames(5)
    with StreamingEngine(tiny_model, conf_threshold=0.0, nms_threshold=1.0) as parallel:
        want = [parallel.process(f) for f in frames][-1]
    serial = StreamingEngine(tiny_model, conf_threshold=0.0, nms_threshold=1.0, parallel=False)
    got = [serial.process(f) for f in frames][-1]
    det, aux = got.timings['detector'], got.timings['intent']
    assert det[1] <= aux[0]
    assert [p.p_cross for p in got.pedestrians] == pytest.approx(
        [p.p_cross for p in want.pedestrians], abs=1e-6)


def test_engine_reset_makes_intention_unknown(tiny_model):
    with StreamingEngine(tiny_model) as engine:
        for f in _frames(4):
            engine.process(f)
        engine.reset()
        result = engine.process(_frames(1)[0])
    assert not result.intent_ready and result.buffer_fill == 1


def test_engine_rejects_bad_image_and_device(tiny_model):
    with StreamingEngine(tiny_model) as engine:
        with pytest.raises(ValueError, match='uint8 image'):
            engine.process(np.zeros((10, 10), np.uint8))
        assert engine.ring.count == 0
    with pytest.raises(ValueError, match='device'):
        StreamingEngine(tiny_model, device='tpu')


@pytest.mark.parametrize('optimize', [False, True])
def test_engine_motion_head_takes_each_change_from_the_frame_before(tiny_model, optimize,
                                                                    monkeypatch):
    from pedmtl_ros.inference import preprocess
    from pedmtl_ros.model.convlstm import ConvLSTMHead
    from pedmtl_ros.model.multitask import intention_probs
    model = _variant(tiny_model, {'lstm_motion': True})
    frames, t = _frames(11), model.config.seq_len
    # what the head is given: optimized, each frame's tap and the one it takes the change
    # from; on the reference path, each window and the tap of the frame before its first
    seen = []
    method = 'input_gates' if optimize else 'forward'
    original = getattr(ConvLSTMHead, method)

    def spy(head, x, previous=None):
        seen.append((x.clone(), None if previous is None else previous.clone()))
        return original(head, x, previous)

    monkeypatch.setattr(ConvLSTMHead, method, spy)
    with StreamingEngine(model, conf_threshold=0.0, nms_threshold=1.0, max_detections=1000,
                         optimize=optimize) as engine:
        results = []
        for index, frame in enumerate(frames):
            if index == 6:  # a gap: the stream starts again, with no frame before
                engine.reset()
            results.append(engine.process(frame))
    if optimize:  # a call a frame
        assert len(seen) == len(frames)
        for index, (tap, before) in enumerate(seen):
            if index in (0, 6):
                assert before is None
            else:
                torch.testing.assert_close(before, seen[index - 1][0], atol=0, rtol=0)
    else:  # a call a full window: frames t-1..5, and 6+t-1..10 after the reset
        ends = [i for i in range(len(frames)) if i >= t - 1 and not (6 <= i < 6 + t - 1)]
        assert len(seen) == len(ends)
        for call, (end, (window, before)) in enumerate(zip(ends, seen)):
            if end in (t - 1, 6 + t - 1):  # the stream began with the window
                assert before is None
            else:  # the first frame of the window one frame before
                torch.testing.assert_close(before, seen[call - 1][0][:, 0], atol=0, rtol=0)
    # and the intention is the model's over the window and the frame before it
    images = [preprocess(f, (64, 96)) for f in frames]  # each [1, 3, H_in, W_in]
    for last, before in [(t - 1, None), (t, 0), (5, 1), (6 + t - 1, None), (10, 6)]:
        clip = torch.cat(images[last - t + 1:last + 1]).unsqueeze(0)
        with torch.no_grad():
            _, intent = model(clip, None if before is None else images[before])
        p = intention_probs(intent)[0]
        assert results[last].intent_ready and results[last].pedestrians
        for record in results[last].pedestrians:
            i, j, k = record.cell
            assert record.p_cross == pytest.approx(p[k, i, j].item(), abs=1e-4), last


@pytest.mark.parametrize('overrides,batch', [({}, None), ({}, 2), ({'intent_pool': 2}, None),
                                             ({'lstm_input_kernel': 1}, None),
                                             ({'lstm_input_kernel': 1,
                                               'lstm_deep_input_kernel': 1}, None),
                                             ({'lstm_motion': True}, None),
                                             ({'lstm_coords': True}, None)])
def test_engine_optimized_path_equals_reference(tiny_model, overrides, batch, monkeypatch):
    import pedmtl_ros.engine as engine_module
    if batch is not None:  # the windows under way in batches of 2 (of 2 and 1 for T = 4)
        monkeypatch.setattr(engine_module, 'ROLL_BATCH', batch)
    tiny_model = _variant(tiny_model, overrides)
    frames = _frames(9)
    kwargs = {'conf_threshold': 0.0, 'nms_threshold': 1.0, 'max_detections': 1000}
    with StreamingEngine(tiny_model, **kwargs) as ref, \
            StreamingEngine(tiny_model, optimize=True, **kwargs) as fast:
        for index, frame in enumerate(frames):
            a, b = ref.process(frame), fast.process(frame)
            assert (a.intent_ready, a.buffer_fill) == (b.intent_ready, b.buffer_fill)
            # near-equal scores may swap places: compare cell by cell
            oa, ob = (r.detections.cells @ torch.tensor([10000, 10, 1]) for r in (a, b))
            oa, ob = oa.argsort(), ob.argsort()
            torch.testing.assert_close(b.detections.scores[ob], a.detections.scores[oa],
                                       atol=1e-4, rtol=0)
            torch.testing.assert_close(b.detections.boxes[ob], a.detections.boxes[oa],
                                       atol=1e-3, rtol=1e-4)
            if a.intent_ready:
                got = {p.cell: p.p_cross for p in b.pedestrians}
                want = {p.cell: p.p_cross for p in a.pedestrians}
                assert got.keys() == want.keys()
                assert max(abs(got[c] - want[c]) for c in want) < 1e-4, index
    assert all(layer.bn is None for layer in fast.model.modules()
               if hasattr(layer, 'bn'))
    # the reference's ring holds the taps; the optimized one keeps only their projections
    cells = fast.model.intent.cells
    assert ref.ring.data.shape[1] == tiny_model.detector.tap_channels and ref.gates is None
    assert fast.ring is fast.gates
    assert fast.rolling.batch == (batch or engine_module.ROLL_BATCH) and ref.rolling is None
    assert fast.ring.data.shape[1] == cells[0].input_conv.out_channels
    # the detector in NHWC and the ConvLSTM cells, their convolutions packed for oneDNN where
    # it is there; the ConvLSTM, whose gates are channel slices, in NCHW
    # (a head's coordinate convolution stays plain: it runs on a 2-channel map)
    convs = {part: [m.weight for name, m in getattr(fast.model, part).named_modules()
                    if isinstance(m, torch.nn.Conv2d) and m.kernel_size != (1, 1)
                    and not name.endswith('coord_conv')]
             for part in ('detector', 'intent')}
    if torch.backends.mkldnn.is_available():
        assert fast.packed_layers == len(fast.detector.net.conv_layers)
        assert fast.packed_intent_layers == 2 * len(cells) + 1  # and the readout
        assert not convs['detector'] and not convs['intent']
        assert not isinstance(fast.model.intent.out, torch.nn.Conv2d)
        # the gates ring laid out as the packed cells' maps come: channels-last
        assert fast.intent_layout == 'packed'
        assert fast.gates.data.is_contiguous(memory_format=torch.channels_last)
        assert not fast.gates.data.is_contiguous()
    else:
        assert fast.packed_layers == fast.packed_intent_layers == 0 and convs['detector']
        assert convs['intent'] and all(w.is_contiguous() for w in convs['intent'])
        assert fast.intent_layout == 'nchw' and fast.gates.data.is_contiguous()
        assert isinstance(fast.model.intent.out, torch.nn.Conv2d)
    assert all(w.is_contiguous(memory_format=torch.channels_last) for w in convs['detector'])
    # on the CPU each cell's tanh runs as a sigmoid (fold_tanh), the reference's as it is
    assert all(cell.tanh_folded for cell in cells)
    assert not any(cell.tanh_folded for cell in ref.model.intent.cells + tiny_model.intent.cells)
    assert any(getattr(layer, 'bn', None) is not None for layer in tiny_model.modules())


@needs_bf16
def test_engine_bf16_detector_stays_within_its_rounding_of_the_reference(tiny_model):
    kwargs = {'conf_threshold': 0.0, 'nms_threshold': 1.0, 'max_detections': 1000}
    with StreamingEngine(tiny_model, **kwargs) as ref, \
            StreamingEngine(tiny_model, optimize=True, lookahead=True, precision='bf16',
                            **kwargs) as half:
        assert half.precision == 'bf16'
        from pedmtl_ros.model.darknet import PackedConvLayer
        dtypes = {p.dtype for p in half.model.detector.parameters()} | {
            layer.bias.dtype for layer in half.detector.net.layers
            if isinstance(layer, PackedConvLayer)}
        assert dtypes == {torch.bfloat16}
        from pedmtl_ros.model.onednn import PackedConv2d
        intent = {p.dtype for p in half.model.intent.parameters()} | {
            m.bias.dtype for m in half.model.intent.modules()
            if isinstance(m, PackedConv2d) and m.bias is not None}
        assert intent == {torch.float32}
        if torch.backends.mkldnn.is_available():
            assert half.packed_layers == len(half.detector.net.conv_layers)
        gaps = []
        for frame in _frames(6):
            a, b = ref.process(frame), half.process(frame)
            half.wait_ahead()
            scores = {p.cell: p.score for p in b.pedestrians}
            gaps += [abs(p.score - scores[p.cell]) for p in a.pedestrians if p.cell in scores]
            if a.intent_ready:
                p_cross = {p.cell: p.p_cross for p in b.pedestrians}
                gaps += [abs(p.p_cross - p_cross[p.cell]) for p in a.pedestrians
                         if p.cell in p_cross]
        assert b.intent_ready and len(gaps) > 100
        assert 0 < max(gaps) < 0.05  # not the reference, but near it


def test_engine_rejects_an_unknown_precision_and_bf16_unoptimized(tiny_model):
    with pytest.raises(ValueError, match="precision must be one of \\['bf16', 'fp32'\\]"):
        StreamingEngine(tiny_model, optimize=True, precision='fp16')
    with pytest.raises(ValueError, match="precision 'bf16' needs optimize=True"):
        StreamingEngine(tiny_model, precision='bf16')


def test_engine_refuses_bf16_on_a_cpu_without_onednn_bfloat16(tiny_model, monkeypatch):
    from pedmtl_ros.engine import prepare_detector
    from pedmtl_ros.model import onednn
    monkeypatch.setattr(onednn, 'bf16_supported', lambda: False)
    message = "precision 'bf16' needs a CPU on which oneDNN runs bfloat16"
    with pytest.raises(ValueError, match=message):
        StreamingEngine(tiny_model, optimize=True, precision='bf16')
    detector = copy.deepcopy(tiny_model.detector).eval()
    before = {k: v.clone() for k, v in detector.state_dict().items()}
    with pytest.raises(ValueError, match=message):
        prepare_detector(detector, torch.bfloat16, (1, 3, 64, 96), 'cpu')
    after = detector.state_dict()  # refused before anything was folded or cast
    assert before.keys() == after.keys()
    assert all(torch.equal(before[k], after[k]) for k in before)
    with StreamingEngine(tiny_model, optimize=True) as fast:  # float32 is unaffected
        assert fast.precision == 'fp32'


def test_check_precision_warns_where_bfloat16_is_emulated(monkeypatch, recwarn):
    from pedmtl_ros.engine import check_precision
    from pedmtl_ros.model import onednn
    monkeypatch.setattr(onednn, 'bf16_supported', lambda: True)
    for native in (True, False):
        monkeypatch.setattr(onednn, 'bf16_native', lambda native=native: native)
        for dtype, device in ((torch.bfloat16, 'cpu'), (torch.float32, 'cpu'),
                              (torch.bfloat16, 'cuda')):
            recwarn.clear()
            check_precision(dtype, device)
            warned = [str(w.message) for w in recwarn if w.category is RuntimeWarning]
            if not native and dtype == torch.bfloat16 and device == 'cpu':
                assert len(warned) == 1 and 'oneDNN emulates it here' in warned[0]
            else:
                assert not warned


@pytest.mark.parametrize('overrides,batch', [({}, None), ({}, 2),
                                             ({'lstm_input_kernel': 1,
                                               'lstm_deep_input_kernel': 1}, None),
                                             ({'lstm_motion': True}, 2),
                                             ({'lstm_coords': True}, None)])
def test_engine_lookahead_equals_the_whole_window_and_survives_reset(tiny_model, overrides, batch,
                                                                     background_steps,
                                                                     monkeypatch):
    import pedmtl_ros.engine as engine_module
    if batch is not None:  # the windows under way in batches of 2 and 1 (T = 4)
        monkeypatch.setattr(engine_module, 'ROLL_BATCH', batch)
    tiny_model = _variant(tiny_model, overrides)
    frames = _frames(12)
    kwargs = {'conf_threshold': 0.0, 'nms_threshold': 1.0, 'max_detections': 1000,
              'optimize': True}
    t = tiny_model.config.seq_len
    with StreamingEngine(tiny_model, **kwargs) as whole, \
            StreamingEngine(tiny_model, lookahead=True, **kwargs) as ahead:
        for index, frame in enumerate(frames):
            if index == 7:  # a gap in the stream: both windows start again
                whole.reset()
                ahead.reset()
                assert ahead._ahead is None
            a, b = whole.process(frame), ahead.process(frame)
            assert a.intent_ready == b.intent_ready
            # after every frame, the windows under way take its step in the background
            assert ahead._ahead is not None and whole._ahead is None
            assert whole.rolling.frame == whole.ring.count  # without, in the intent stage
            got = {p.cell: p.p_cross for p in b.pedestrians}
            want = {p.cell: p.p_cross for p in a.pedestrians}
            assert got.keys() == want.keys() and want
            if a.intent_ready:
                assert max(abs(got[c] - want[c]) for c in want) < 1e-5, index
            else:
                assert all(math.isnan(v) for v in got.values())
        # the steps ahead also projected the next window's last states: the frame's step
        # does not (a hidden convolution per layer for each batch of windows, and for that)
        threads = []
        for cell in ahead.model.intent.cells:
            cell.hidden_conv.register_forward_hook(
                lambda *_: threads.append(threading.current_thread().name))
        ahead.wait_ahead()
        threads.clear()
        ahead.process(frames[-1])
        ahead.wait_ahead()
        batches = len(ahead.rolling.states)
        assert batches == math.ceil((t - 1) / ahead.rolling.batch)
        assert len(threads) == len(ahead.model.intent.cells) * (batches + 1)
        assert all(name.startswith('pedmtl-ahead') for name in threads)
        # each batch after the first on a helper thread of its own, up to one per core
        # besides the first
        helpers = min(batches - 1, available_cores() - 1)
        assert ahead.ahead_helpers is None if helpers == 0 else \
            ahead.ahead_helpers._max_workers == helpers
        on_helpers = sum(name.startswith('pedmtl-ahead-batch') for name in threads)
        assert on_helpers == (len(ahead.model.intent.cells) * (batches - 1) if helpers else 0)
    assert ahead.ahead_pool is None and ahead.ahead_helpers is None and ahead._ahead is None
    with pytest.raises(ValueError, match='lookahead needs optimize'):
        StreamingEngine(tiny_model, lookahead=True)


def test_engine_lookahead_rolls_inline_while_frames_leave_no_idle_time(tiny_model, monkeypatch):
    import pedmtl_ros.engine as engine_module
    switch = engine_module.SWITCH_AFTER
    kwargs = {'conf_threshold': 0.0, 'nms_threshold': 1.0, 'max_detections': 1000,
              'optimize': True}
    t = tiny_model.config.seq_len
    frames = _frames(t + 2 * switch + 2)
    with StreamingEngine(tiny_model, **kwargs) as whole, \
            StreamingEngine(tiny_model, lookahead=True, **kwargs) as ahead:
        roll, rolled_in = ahead.rolling.roll, []

        def slow_roll(x_gates, frame, executor=None):
            rolled_in.append(threading.current_thread().name)
            if rolled_in[-1].startswith('pedmtl-ahead'):
                threading.Event().wait(0.1)  # the steps ahead outlast the next frame's wait
            return roll(x_gates, frame, executor)
        monkeypatch.setattr(ahead.rolling, 'roll', slow_roll)

        def both(frame):
            a, b = whole.process(frame), ahead.process(frame)
            got = {p.cell: p.p_cross for p in b.pedestrians}
            want = {p.cell: p.p_cross for p in a.pedestrians}
            assert got.keys() == want.keys() and want
            if a.intent_ready:
                assert max(abs(got[c] - want[c]) for c in want) < 1e-5
            # the frame's timings say where its windows rolled: inside its intention stage
            # (without lookahead always), or not at all (in the background)
            for result, inline in ((a, True), (b, ahead.inline_rolls)):
                assert ('roll_inline' in result.timings) == inline
                if inline:
                    (begin, end), (start, stop) = (result.timings['intent'],
                                                   result.timings['roll_inline'])
                    assert begin <= start <= stop <= end
            return ahead.inline_rolls
        # back to back: the first frame had no steps ahead; each after it came while they ran,
        # and from the switch-th of those the windows roll inline, in no background thread
        modes = [both(frame) for frame in frames[:t + switch]]
        assert modes == [False] * switch + [True] * t
        assert ahead._ahead is None and not rolled_in[-1].startswith('pedmtl-ahead')
        assert rolled_in.count('pedmtl-ahead_0') == switch
        assert 0 < ahead.costs['roll_inline'] < ahead.costs['ahead']  # inline: no 0.1 s wait
        # frames after an idle time longer than the steps took: back to the background
        modes = []
        for frame in frames[t + switch:t + 2 * switch]:
            threading.Event().wait(2 * ahead.costs['ahead'])
            modes.append(both(frame))
        assert modes == [True] * (switch - 1) + [False] and ahead._ahead is not None
        ahead.wait_ahead()
        assert rolled_in[-1] == 'pedmtl-ahead_0'
        # warm-up starts the camera's frames in the background, whatever came before
        ahead.inline_rolls = True
        ahead.warm_up()
        assert not ahead.inline_rolls and ahead._last_end is None


def test_engine_source_size_gives_boxes_in_the_source_pixels(tiny_model):
    frame = _frames(1)[0]
    kwargs = {'conf_threshold': 0.0, 'nms_threshold': 1.0, 'max_detections': 1000}
    with StreamingEngine(tiny_model, **kwargs) as engine:
        own = engine.process(frame)
        engine.reset()
        # decoded at a quarter of a 480x800 frame: the same network input, boxes 4x
        big = engine.process(frame, (480, 800))
        assert own.detections.boxes.shape[0] > 0
        torch.testing.assert_close(big.detections.boxes, 4 * own.detections.boxes)
        assert [p.box for p in big.pedestrians] == [
            pytest.approx(tuple(4 * v for v in p.box)) for p in own.pedestrians]
        for bad in ((480,), (0, 800)):
            with pytest.raises(ValueError, match='source_size'):
                engine.process(frame, bad)


def test_engine_lookahead_tries_the_background_again_and_backs_off(tiny_model, monkeypatch):
    # the way back from inline rolls weighs a running mean nothing times while inline: a
    # stale, high one is made here, and the engine still tries the background now and then
    import pedmtl_ros.engine as engine_module
    monkeypatch.setattr(engine_module, 'TRIAL_AFTER', 4)
    monkeypatch.setattr(engine_module, 'TRIAL_MAX', 16)
    switch, trial = engine_module.SWITCH_AFTER, engine_module.TRIAL_FRAMES
    with StreamingEngine(tiny_model, optimize=True, lookahead=True) as engine:
        engine.costs['ahead'] = 1e9  # no idle time argues for the background
        engine.inline_rolls, engine._last_end = True, time.perf_counter()
        running = Future()  # steps ahead still under way at every frame: the trial fails

        def inline_frames(ahead):
            # frames until the engine leaves inline rolls, the steps ahead as given
            engine._ahead, frames = ahead, 0
            while engine.inline_rolls and frames < 100:
                engine._choose_rolls()
                frames += 1
            return frames - 1  # the frame that switched rolls in the background
        waits = []
        for _ in range(4):
            waits.append(inline_frames(None))
            engine._ahead = running
            for _ in range(switch):  # the trial's frames came while the steps still ran
                engine._choose_rolls()
            assert engine.inline_rolls
        assert waits == [4, 8, 16, 16]  # each failed trial doubles the wait, up to TRIAL_MAX
        waits.append(inline_frames(None))  # a trial that holds: the steps have their time
        for _ in range(trial + 1):
            engine._choose_rolls()
        assert not engine.inline_rolls and engine._trial is None
        assert waits[-1] == 16 and engine._trial_after == 4  # the waits start over
        running.set_result(None)
        engine._ahead = None


def test_engine_lookahead_failure_is_raised_once(tiny_model, monkeypatch, background_steps):
    kwargs = {'conf_threshold': 0.0, 'nms_threshold': 1.0, 'optimize': True, 'lookahead': True}
    frames = _frames(6)
    with StreamingEngine(tiny_model, **kwargs) as engine:
        for frame in frames[:3]:  # T - 1 frames: the next window's steps are scheduled
            engine.process(frame)

        def broken(x_gates, frame):
            raise RuntimeError('steps ahead failed')
        engine._drop_ahead()
        monkeypatch.setattr(engine, '_advance', broken)
        engine._schedule_ahead()
        with pytest.raises(RuntimeError, match='steps ahead failed'):
            engine.process(frames[3])
        monkeypatch.undo()
        # the failed steps are gone: the windows under way start anew, and until they have
        # caught up, the next frames compute their whole window
        assert not engine.rolling.ready(engine.ring.count + 1)
        assert engine.process(frames[4]).intent_ready
        engine.wait_ahead()
        assert engine.rolling.count == 1


@pytest.mark.parametrize('case,parallel,series', [('beside', True, False),
                                                  ('beside', False, True),
                                                  ('beside', True, True),
                                                  ('almost_done', True, True)])
def test_engine_lookahead_runs_the_trunk_beside_steps_with_long_to_run(tiny_model, monkeypatch,
                                                                       case, parallel, series,
                                                                       background_steps):
    kwargs = {'conf_threshold': 0.0, 'nms_threshold': 1.0, 'max_detections': 1000,
              'optimize': True, 'parallel': parallel}
    t = tiny_model.config.seq_len
    frames = _frames(t + 2)
    with StreamingEngine(tiny_model, **kwargs) as whole, \
            StreamingEngine(tiny_model, lookahead=True, **kwargs) as ahead:
        for frame in frames[:t - 1]:
            whole.process(frame)
            ahead.process(frame)
            ahead.wait_ahead()
        assert None not in (ahead.costs['trunk'], ahead.costs['ahead'])
        assert ahead.costs['trunk_beside'] is None  # every frame came after the steps
        roll, trunk, rest = ahead.rolling.roll, ahead.detector.trunk, ahead.detector.rest

        def slow_roll(x_gates, frame, executor=None):
            if frame == t:  # the steps of the frame before the timed one's, slow
                threading.Event().wait(0.5)
            return roll(x_gates, frame, executor)
        monkeypatch.setattr(ahead.rolling, 'roll', slow_roll)
        whole.process(frames[t - 1])
        ahead.process(frames[t - 1])  # its slow steps ahead, under way when the frame comes
        ahead.heads_parallel = not series  # as warm_up(choose_heads=True) may set it
        threads, rest_threads = [], []

        def named_rest(cache):
            rest_threads.append(threading.current_thread().name)
            return rest(cache)
        monkeypatch.setattr(ahead.detector, 'rest', named_rest)

        def named_trunk(x):
            threads.append(threading.current_thread().name)
            return trunk(x)
        monkeypatch.setattr(ahead.detector, 'trunk', named_trunk)
        # the steps usually take 10 s (beside pays) or as long as they have already run
        ahead.costs['ahead'] = 10.0 if case == 'beside' else 0.0
        assert not ahead._ahead.done()
        b = ahead.process(frames[t])
        a = whole.process(frames[t])
        steps_end = b.timings['ahead'][1]
        if case == 'beside':
            # the trunk ran in its own thread while the steps ran; the intention stage waited
            assert threads == ['pedmtl-trunk_0'] and b.timings['trunk'][1] < steps_end
            assert b.timings['ahead_wait'][0] < steps_end <= b.timings['ahead_wait'][1]
            assert b.timings['ahead_wait'][1] <= b.timings['intent'][1]
            assert ahead.costs['trunk_beside'] == b.timings['trunk'][1] - b.timings['trunk'][0]
            # the heads then ran as chosen: in head threads, or in series in the caller's
            assert rest_threads[0].startswith('pedmtl-head') if not series else \
                rest_threads[0] == threading.current_thread().name
        else:
            # the steps were about done: the trunk waited for them, in the caller's thread,
            # and the heads ran in series there, as chosen
            assert threads == [threading.current_thread().name] == rest_threads
            assert steps_end <= b.timings['ahead_wait'][1] <= b.timings['trunk'][0]
            assert ahead.costs['trunk_beside'] is None
        got = {p.cell: p.p_cross for p in b.pedestrians}
        want = {p.cell: p.p_cross for p in a.pedestrians}
        assert got.keys() == want.keys() and want
        assert max(abs(got[c] - want[c]) for c in want) < 1e-5
        # a frame after finished steps runs its trunk in the caller's thread, with no wait
        ahead.wait_ahead()
        whole.process(frames[t + 1])
        c = ahead.process(frames[t + 1])
        assert threads[-1] == threading.current_thread().name and 'ahead_wait' not in c.timings


def test_engine_warm_up_runs_every_path_and_changes_nothing(tiny_model, monkeypatch):
    kwargs = {'conf_threshold': 0.0, 'nms_threshold': 1.0, 'max_detections': 1000,
              'optimize': True, 'lookahead': True}
    frames = _frames(tiny_model.config.seq_len + 1)
    with StreamingEngine(tiny_model, **kwargs) as cold, \
            StreamingEngine(tiny_model, **kwargs) as warm:
        trunk, threads = warm.detector.trunk, set()

        def named_trunk(x):
            threads.add(threading.current_thread().name)
            return trunk(x)
        monkeypatch.setattr(warm.detector, 'trunk', named_trunk)
        roll, rolled_in = warm.rolling.roll, []

        def named_roll(x_gates, frame, executor=None):
            rolled_in.append(threading.current_thread().name)
            return roll(x_gates, frame, executor)
        monkeypatch.setattr(warm.rolling, 'roll', named_roll)
        warm.heads_parallel = parallel = False  # heads in series, as warm-up chooses here
        warm.warm_up()
        # the caller's thread and the trunk's own thread ran it; the ring is empty again
        assert threads == {threading.current_thread().name, 'pedmtl-trunk_0'}
        assert len(warm.ring) == 0 and len(warm.gates) == 0 and warm._ahead is None
        assert None not in (warm.costs['trunk'], warm.costs['ahead'], warm.costs['roll_inline'])
        # the windows rolled in the background, and inline with the heads in series (the
        # caller's thread) and in parallel (a head's thread); the camera's frames start in the
        # background, the heads as they were
        assert {threading.current_thread().name, 'pedmtl-ahead_0'} < set(rolled_in)
        assert any(name.startswith('pedmtl-head') for name in rolled_in)
        assert not warm.inline_rolls and warm.heads_parallel == parallel
        # the last inline rolls ran the heads' kept way: the inline roll's mean is theirs
        assert rolled_in[-1].startswith('pedmtl-head') == parallel
        for frame in frames:
            a, b = cold.process(frame), warm.process(frame)
            assert a.buffer_fill == b.buffer_fill and a.intent_ready == b.intent_ready
            got = sorted((p.cell, p.p_cross) for p in b.pedestrians)
            want = sorted((p.cell, p.p_cross) for p in a.pedestrians)
            assert [c for c, _ in got] == [c for c, _ in want]
            assert np.allclose([v for _, v in got], [v for _, v in want], atol=1e-6,
                               equal_nan=True)


def _same_intention_after_reset(plain, chosen, frames):
    # both engines from an empty window: the same pedestrians, p_cross within 1e-5
    chosen.reset()
    plain.reset()
    for frame in frames:
        a, b = plain.process(frame), chosen.process(frame)
        chosen.wait_ahead()
        got = {p.cell: p.p_cross for p in b.pedestrians}
        want = {p.cell: p.p_cross for p in a.pedestrians}
        assert got.keys() == want.keys() and want
        if a.intent_ready:
            assert max(abs(got[c] - want[c]) for c in want) < 1e-5
    return b


@pytest.mark.parametrize('lookahead', [True, False])
def test_engine_warm_up_chooses_the_faster_heads_and_keeps_the_outputs(tiny_model, lookahead):
    kwargs = {'conf_threshold': 0.0, 'nms_threshold': 1.0, 'max_detections': 1000,
              'optimize': True}
    frames = _frames(tiny_model.config.seq_len + 1)
    with StreamingEngine(tiny_model, **kwargs) as plain, \
            StreamingEngine(tiny_model, parallel=False, **kwargs) as serial, \
            StreamingEngine(tiny_model, lookahead=lookahead, **kwargs) as chosen:
        # heads built to run in series have no threads to choose
        assert serial.warm_up(choose_heads=True) is None and not serial.heads_parallel
        timed = chosen.warm_up(choose_heads=True, rounds=3)
        assert timed['parallel_ms'] > 0 and timed['serial_ms'] > 0
        # the running means start from the timed frames (not the untimed inline ones after)
        assert chosen.costs['heads_parallel'] == timed['parallel_ms'] / 1e3
        assert chosen.costs['heads_series'] == timed['serial_ms'] / 1e3
        assert chosen.heads_parallel == (timed['parallel_ms'] <= timed['serial_ms'])
        assert len(chosen.ring) == 0 and len(chosen.gates) == 0
        for want_parallel in (True, False):  # either way, the same outputs
            # the running choice keeps the faster way: make it the wanted one, or a warm-up
            # that found the other faster switches back to it at the first full window
            chosen.heads_parallel = want_parallel
            chosen.costs['heads_parallel'], chosen.costs['heads_series'] = \
                (0.0, 1.0) if want_parallel else (1.0, 0.0)
            b = _same_intention_after_reset(plain, chosen, frames)
            assert chosen.heads_parallel == want_parallel
            if not want_parallel:  # one head after the other, in the caller's thread
                assert b.timings['detector'][1] <= b.timings['intent'][0]


@pytest.mark.parametrize('lookahead', [True, False])
def test_engine_warm_up_chooses_the_faster_layout_and_keeps_the_outputs(
        tiny_model, lookahead, monkeypatch):
    kwargs = {'conf_threshold': 0.0, 'nms_threshold': 1.0, 'max_detections': 1000,
              'optimize': True, 'lookahead': lookahead}
    frames = _frames(tiny_model.config.seq_len + 1)
    with torch.backends.mkldnn.flags(enabled=False):  # unpacked cells have a layout to choose
        plain, chosen = (StreamingEngine(tiny_model, **kwargs) for _ in range(2))
    with plain, chosen:
        assert plain.intent_layout == 'nchw' and plain.layout_ms is None
        # channels-last made slow: timed, it loses
        step = type(chosen.model.intent.cells[0]).step
        slow = []

        def slow_step(cell, x_gates, state, h_gates=None):
            if cell.input_conv.weight.is_contiguous(memory_format=torch.channels_last):
                slow.append(threading.current_thread().name)
                threading.Event().wait(0.002)
            return step(cell, x_gates, state, h_gates)
        monkeypatch.setattr(type(chosen.model.intent.cells[0]), 'step', slow_step)
        chosen.warm_up(rounds=2, choose_layout=True)
        monkeypatch.undo()
        assert slow and chosen.layout_ms['channels_last'] > chosen.layout_ms['nchw']
        assert chosen.intent_layout == 'nchw'
        weights = [m.weight for m in chosen.model.intent.modules()
                   if isinstance(m, torch.nn.Conv2d) and m.kernel_size != (1, 1)]
        assert weights and all(w.is_contiguous() for w in weights)
        if lookahead:  # the steps ahead were timed in their own thread
            assert any(name.startswith('pedmtl-ahead') for name in slow)
        assert len(chosen.ring) == 0 and len(chosen.gates) == 0
        for layout in ('channels_last', 'nchw'):  # either way, the same outputs
            chosen._set_layout(layout)
            assert all(w.is_contiguous(memory_format=torch.channels_last) == (
                layout == 'channels_last') for w in weights)
            # the gates ring follows
            assert chosen.gates.data.is_contiguous(memory_format=torch.channels_last) == (
                layout == 'channels_last')
            _same_intention_after_reset(plain, chosen, frames)


@pytest.mark.skipif(not torch.backends.mkldnn.is_available(), reason='needs oneDNN')
def test_engine_with_packed_cells_has_no_layout_to_choose(tiny_model):
    with StreamingEngine(tiny_model, optimize=True, lookahead=True) as engine:
        assert engine.intent_layout == 'packed'
        assert engine.packed_intent_layers == 2 * len(engine.model.intent.cells) + 1
        engine.warm_up(rounds=1, choose_layout=True)
        assert engine.layout_ms is None and engine.intent_layout == 'packed'


def test_engine_heads_rechecks_back_off_while_the_choice_holds(tiny_model, monkeypatch):
    import pedmtl_ros.engine as engine_module
    monkeypatch.setattr(engine_module, 'RECHECK_EVERY', 2)
    monkeypatch.setattr(engine_module, 'RECHECK_MAX', 8)
    t = tiny_model.config.seq_len
    frames = iter(_frames(t - 1 + 22 + 14))
    with StreamingEngine(tiny_model, conf_threshold=0.0, nms_threshold=1.0, optimize=True,
                         lookahead=True) as engine:
        # delays far over the tiny model's own time, which a busy host makes jump by tens of ms
        rest, ways, delay = engine.detector.rest, [], {True: 0.2, False: 0.0}

        def slowed_rest(cache):  # the detector's rest, slowed the way (parallel or not) asked
            in_pool = threading.current_thread().name.startswith('pedmtl-head')
            ways.append(in_pool)
            threading.Event().wait(delay[in_pool])
            return rest(cache)
        monkeypatch.setattr(engine.detector, 'rest', slowed_rest)
        engine.warm_up(choose_heads=True, rounds=2)
        assert not engine.heads_parallel  # 200 ms slower in parallel

        def run(count):
            ways.clear()
            for _ in range(count):
                engine.process(next(frames))
                engine.wait_ahead()  # no frame waits for the steps ahead: each times the heads
            return list(ways)
        run(t - 1)  # a window filling times nothing
        # each recheck in parallel keeps series: the next comes 2, 4, then 8 frames later
        assert [i for i, way in enumerate(run(22)) if way] == [1, 5, 13, 21]
        # series turns 80 ms slower (its running mean stays under the 200 ms of parallel's
        # last recheck), parallel fast: 8 frames on, the recheck in parallel changes the
        # choice, and the other way is rechecked 2 frames on again; series is still slower
        # there, so the next is 4 frames later
        delay.update({True: 0.0, False: 0.08})
        assert run(14) == [False] * 7 + [True] * 2 + [False] + [True] * 3 + [False]
        assert engine.heads_parallel


def test_engine_heads_choice_is_rechecked_and_heals(tiny_model, monkeypatch):
    import pedmtl_ros.engine as engine_module
    monkeypatch.setattr(engine_module, 'RECHECK_EVERY', 4)
    t = tiny_model.config.seq_len
    frames = _frames(t + 16)
    with StreamingEngine(tiny_model, conf_threshold=0.0, nms_threshold=1.0, optimize=True,
                         lookahead=True) as engine:
        engine.warm_up(choose_heads=True, rounds=2)
        for frame in frames[:t - 1]:  # a window filling times nothing: its intention is empty
            engine.process(frame)
            engine.wait_ahead()
        assert engine._since_other == 0
        frames = frames[t - 1:]
        # a busy start made the heads in parallel look 10 s a frame: series was chosen
        engine.costs['heads_parallel'], engine.heads_parallel = 10.0, False
        rest, ways = engine.detector.rest, []

        def named_rest(cache):
            ways.append(threading.current_thread().name.startswith('pedmtl-head'))
            return rest(cache)
        monkeypatch.setattr(engine.detector, 'rest', named_rest)
        for frame in frames[:4]:
            engine.process(frame)
            engine.wait_ahead()  # each frame comes after the steps ahead, as at 10 fps
        # three frames the chosen way, then the fourth the other way: its real time replaced
        # the wrong 10 s, and the faster way is kept from then on
        assert ways == [False, False, False, True]
        assert engine.costs['heads_parallel'] < 1.0
        assert engine.heads_parallel == (engine.costs['heads_parallel']
                                         <= engine.costs['heads_series'])
        for frame in frames[4:16]:
            engine.process(frame)
            engine.wait_ahead()
        # the way not chosen at the time ran again, 4 frames on or, where the recheck kept
        # the choice, 8: both ways keep being timed
        assert len(ways) == 16 and True in ways[4:] and False in ways[4:]


def test_engine_warns_once_when_frames_run_on_another_thread(tiny_model, recwarn):
    frame = _frames(1)[0]
    with StreamingEngine(tiny_model) as engine:
        engine.process(frame)  # the thread that built it: no warning
        assert not [w for w in recwarn if w.category is RuntimeWarning]
        for _ in range(2):
            thread = threading.Thread(target=engine.process, args=(frame,))
            thread.start()
            thread.join()
        warned = [str(w.message) for w in recwarn if w.category is RuntimeWarning]
    assert len(warned) == 1 and 'another thread than the one that built the engine' in warned[0]


def test_engine_helper_threads_run_on_one_intra_op_thread(tiny_model, two_batches):
    # one OpenMP team in the process, the caller's: a second throttles them all (BENCHMARKS.md)
    before = torch.get_num_threads()
    torch.set_num_threads(4)
    try:
        with StreamingEngine(tiny_model, optimize=True, lookahead=True) as engine:
            pools = [*engine.head_pools.values(), engine.ahead_pool, engine.trunk_pool,
                     engine.ahead_helpers]
            assert (engine.ahead_helpers is None) == (available_cores() == 1)
            inside = {pool.submit(torch.get_num_threads).result()
                      for pool in pools if pool is not None for _ in range(4)}
            assert engine.head_threads == 1 and inside == {1}
            assert torch.get_num_threads() == 4  # the caller's own count is untouched
    finally:
        torch.set_num_threads(before)


def _niceness():
    return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())


@pytest.mark.skipif(not hasattr(os, 'setpriority'), reason='no per-thread priorities here')
def test_background_thread_lowers_only_its_own_priority(tiny_model, two_batches):
    before, mine = torch.get_num_threads(), _niceness()
    seen = {}

    def worker():
        seen['set'] = background_thread(1, nice=mine + 3)
        seen['nice'], seen['threads'] = _niceness(), torch.get_num_threads()

    thread = threading.Thread(target=worker)
    thread.start()
    thread.join()
    assert seen == {'set': True, 'nice': min(19, mine + 3), 'threads': 1}
    assert (_niceness(), torch.get_num_threads()) == (mine, before)  # the caller's untouched
    with StreamingEngine(tiny_model, optimize=True, lookahead=True) as engine:
        # the steps ahead run at the lowest priority; the heads and the trunk beside them do not
        assert engine.ahead_pool.submit(_niceness).result() == max(mine, BACKGROUND_NICE)
        if engine.ahead_helpers is not None:  # so do the helpers for their batches
            assert engine.ahead_helpers.submit(_niceness).result() == max(mine, BACKGROUND_NICE)
        assert engine.trunk_pool.submit(_niceness).result() == mine
        assert all(pool.submit(_niceness).result() == mine
                   for pool in engine.head_pools.values())


def test_pin_malloc_sets_both_thresholds_or_says_it_could_not():
    class FakeLibc:
        def __init__(self, result):
            self.calls, self.result = [], result

        def mallopt(self, option, value):
            self.calls.append((option, value))
            return self.result

    libc = FakeLibc(1)
    assert pin_malloc(libc, 1 << 20, 2 << 20) is True
    assert libc.calls == [(-3, 1 << 20), (-1, 2 << 20)]  # M_MMAP_THRESHOLD, M_TRIM_THRESHOLD
    assert pin_malloc(FakeLibc(0)) is False  # glibc refused (a value over its maximum)
    libc = FakeLibc(1)
    assert pin_malloc(libc, **BATCH_MALLOC) is True
    assert [value for _, value in libc.calls] == [BATCH_MALLOC['mmap_threshold'],
                                                  BATCH_MALLOC['trim_threshold']]


@pytest.mark.parametrize('kwargs', [{'mmap_threshold': 4 << 30}, {'trim_threshold': 1 << 31},
                                    {'mmap_threshold': 0}])
def test_pin_malloc_refuses_a_threshold_that_is_not_a_c_int(kwargs):
    class Refuse:
        def mallopt(self, option, value):
            raise AssertionError('mallopt was called')

    with pytest.raises(ValueError, match='C int'):
        pin_malloc(Refuse(), **kwargs)


def test_engine_rolling_windows_of_the_shipped_weights_equal_the_reference():
    # the shipped model's windows (T = 15: 14 under way, in batches of ROLL_BATCH) through
    # every slot twice, the optimized and lookahead engines against the reference
    from pedmtl_ros.checkpoint import default_checkpoint, load_checkpoint
    model = load_checkpoint(default_checkpoint())['model']
    t = model.config.seq_len
    kwargs = {'conf_threshold': 0.0, 'nms_threshold': 1.0, 'max_detections': 300}
    rng = np.random.default_rng(3)
    frames = [rng.integers(0, 256, (360, 640, 3), dtype=np.uint8) for _ in range(2 * t + 2)]
    with StreamingEngine(model, **kwargs) as ref, \
            StreamingEngine(model, optimize=True, **kwargs) as fast, \
            StreamingEngine(model, optimize=True, lookahead=True, **kwargs) as ahead:
        compared = 0
        for frame in frames:
            a, b, c = ref.process(frame), fast.process(frame), ahead.process(frame)
            assert a.intent_ready == b.intent_ready == c.intent_ready
            if not a.intent_ready:
                continue
            want = {p.cell: p.p_cross for p in a.pedestrians}
            for result in (b, c):
                got = {p.cell: p.p_cross for p in result.pedestrians}
                common = want.keys() & got.keys()  # near-equal scores may cross the top 300
                assert len(common) > 0.9 * len(want)
                assert max(abs(got[cell] - want[cell]) for cell in common) < 1e-4
                compared += len(common)
        assert fast.rolling.frame == len(frames) and compared
        assert len(fast.rolling.states) == math.ceil((t - 1) / fast.rolling.batch) > 1
