"""Evaluation: protocol windows, honest metrics, JSON keys, layer sweep."""

from dataclasses import replace
import json
import math

from conftest import needs_bf16, tiny_config
from pedmtl_ros.checkpoint import save_checkpoint
from pedmtl_ros.cli import main
from pedmtl_ros.data import pie
from pedmtl_ros.data.frames import (frame_step, split_videos, video_targets,
                                    window_samples)
from pedmtl_ros.data.synthetic import generate, SynthConfig
from pedmtl_ros.evaluate import (AP_IOUS, evaluate, format_result, HEIGHT_BINS,
                                 parse_layers)
from pedmtl_ros.metrics import auc
from pedmtl_ros.model.box_coding import encode_targets
from pedmtl_ros.model.convlstm import ConvLSTMHead
from pedmtl_ros.model.multitask import MultitaskNet
from pedmtl_ros.train import assignment_order
import pytest
import torch


@pytest.fixture(scope='module')
def setup(tmp_path_factory):
    base = tmp_path_factory.mktemp('eval')
    root = base / 'mini'
    generate(root, SynthConfig(videos=3, seconds=4.0, width=192, height=128, seed=23,
                               sets=('set03', 'set01', 'set05'), pedestrians=(4, 6)))
    torch.manual_seed(0)
    checkpoints = {}
    for layer in (4, 5):
        path = base / f'tiny_L{layer}.safetensors'
        save_checkpoint(path, MultitaskNet(tiny_config(tap_layer=layer)), fps=10.0)
        checkpoints[layer] = path
    return root, checkpoints, base / 'cache'


def _window_labels(root, split):
    """List the label of every protocol window of a split (start every 1 or 7 samples)."""
    tracks = pie.PieDataset(root).intention_tracks(split)
    step, seq, stride = frame_step(10.0), 4, {'test': 1, 'val': 7}[split]
    return [t.label for t in tracks
            for _ in [f for f in t.frames.tolist() if f % step == 0][seq - 1::stride]]


def test_evaluate_trivial_baseline_is_positive_rate(setup):
    root, checkpoints, cache = setup
    result = evaluate(root, checkpoints[4], cache_dir=cache, progress=False)
    step = frame_step(10.0)
    labels = _window_labels(root, 'test')
    row = result['rows']['all peds']
    assert row['count'] == len(labels) > 0
    assert result['trivial_accuracy'] == pytest.approx(sum(labels) / len(labels))
    assert row['trivial_accuracy'] == row['positive_rate']
    for key in ('accuracy', 'f1', 'auc', 'balanced_accuracy', 'trivial_accuracy', 'trivial_f1',
                'rows', 'map50'):
        assert key in result
    assert set(result['rows']) == {'all peds', 'peds > 120 px'}
    assert set(result['map50']) == {'pedestrian', 'crosswalk', 'vehicle', 'traffic_light',
                                    'mean'}
    assert result['rows']['peds > 120 px']['count'] <= row['count']
    # every fully occluded pedestrian on an evaluated frame is an ignored box
    dataset = pie.PieDataset(root)
    videos = [video_targets(dataset, *sv) for sv in split_videos(dataset, 'test')]
    hidden = sum(int(v.hidden[f].sum()) for v in videos for f in v.hidden if f % step == 0)
    assert result['map50_ignored_boxes'] == hidden > 0
    # the height ranges split the visible pedestrians between them
    visible = sum(int(((v.labels[f] == 0) & ~v.hidden[f]).sum())
                  for v in videos for f in v.boxes if f % step == 0)
    bins = result['pedestrian_ap50_by_height']
    assert list(bins) == [name for name, _, _ in HEIGHT_BINS]
    assert sum(m['boxes'] for m in bins.values()) == visible > 0
    # the AP table at 0.5 is the pedestrian AP and the by-height AP again
    by_iou = result['pedestrian_ap_by_iou']
    assert list(by_iou) == [f'{iou:g}' for iou in AP_IOUS] and '0.5' in by_iou
    assert [by_iou['0.5'][name] for name in ['all', *bins]] == pytest.approx(
        [result['map50']['pedestrian']] + [m['ap50'] for m in bins.values()], nan_ok=True)
    text = format_result(result)
    assert 'always-cross acc' in text and 'AUC' in text
    assert 'pedestrian AP by IoU (all / < 25 px / 25-50 px / >= 50 px): 0.3 ' in text
    # the intervals resample the row's pedestrians, one label each
    pedestrians = {(v, ped) for v, _, ped, _ in window_samples(
        dataset, videos, 'test', step, result['seq_len'])}
    assert row['ci95']['groups'] == len(pedestrians) > 1
    low, high = row['ci95']['auc']
    assert math.isnan(row['auc']) or low <= row['auc'] <= high
    assert f'({len(pedestrians)} pedestrians) AUC' in text
    # every window's key, label and score, for pedmtl compare: the row's own figures again
    windows = row['windows']
    assert len(windows['keys']) == len(windows['labels']) == len(windows['scores']) == \
        row['count']
    assert sorted(windows['labels']) == sorted(labels)
    assert math.isnan(row['auc']) or \
        auc(windows['labels'], windows['scores']) == pytest.approx(row['auc'])
    assert {(k[0], k[2]) for k in windows['keys']} == {
        (f'{videos[v].set_id}/{videos[v].video_id}', ped) for v, ped in pedestrians}


def test_evaluate_reads_intention_where_the_anchor_assignment_puts_each_pedestrian(tmp_path):
    # a crowded test video, so that pedestrians share cells and anchors
    root, cache = tmp_path / 'crowd', tmp_path / 'cache'
    generate(root, SynthConfig(videos=1, seconds=4.0, width=192, height=128, seed=29,
                               sets=('set03',), pedestrians=(12, 14)))
    torch.manual_seed(0)
    model = MultitaskNet(tiny_config(tap_layer=4))
    a = model.detector.num_anchors
    with torch.no_grad():
        # a crossing logit of k at anchor k: each window's score names the anchor it read
        model.intent.out.weight.zero_()
        model.intent.out.bias.copy_(torch.stack([torch.zeros(a), torch.arange(a * 1.0)],
                                                1).flatten())
    read = {}
    for rule in ('best', 'free'):
        model.config = replace(model.config, anchor_assignment=rule)
        path = tmp_path / f'{rule}.safetensors'
        save_checkpoint(path, model, fps=10.0)
        result = evaluate(root, path, cache_dir=cache, progress=False)
        assert result['anchor_assignment'] == rule
        table = result['rows']['all peds']['windows']
        read[rule] = [round(math.log(p / (1 - p))) for p in table['scores']]
    dataset = pie.PieDataset(root)
    videos = {f'{s}/{v}': video_targets(dataset, s, v) for s, v in split_videos(dataset, 'test')}
    want = {'best': [], 'free': []}
    for video, frame, ped in table['keys']:
        targets = videos[video]
        row = targets.ped_ids[frame].index(ped)
        boxes = torch.from_numpy(targets.boxes[frame])
        want['best'].append(int(encode_targets(boxes, model.detector.grid,
                                               model.detector.anchors)['anchor'][row]))
        order = assignment_order(targets.hidden[frame])
        free = encode_targets(boxes[order], model.detector.grid, model.detector.anchors, True)
        want['free'].append(int(free['anchor'][list(order).index(row)]))
    assert read == want
    assert read['best'] != read['free']  # the set has pedestrians that share a slot


def test_evaluate_reads_each_window_at_its_own_row_column_and_anchor(setup, monkeypatch):
    # every (anchor, row, column) of the crossing map gets a value of its own, so the score
    # a window gets names the slot evaluation read; it must be the slot the pedestrian's box
    # is coded to (encode_targets), not a neighbour's
    from pedmtl_ros import evaluate as evaluation
    root, checkpoints, cache = setup

    def coded(intent_logits):
        n, a, _, h, w = intent_logits.shape
        slots = torch.arange(a * h * w, dtype=torch.float32).reshape(1, a, h, w)
        return ((slots + 1) / (a * h * w + 1)).expand(n, a, h, w)

    monkeypatch.setattr(evaluation, 'intention_probs', coded)
    result = evaluate(root, checkpoints[4], cache_dir=cache, progress=False)
    model = MultitaskNet(tiny_config(tap_layer=4))
    height, width = model.detector.grid
    total = model.detector.num_anchors * height * width
    table = result['rows']['all peds']['windows']
    dataset = pie.PieDataset(root)
    videos = {f'{s}/{v}': video_targets(dataset, s, v) for s, v in split_videos(dataset, 'test')}
    read, want = [], []
    for (video, frame, ped), score in zip(table['keys'], table['scores']):
        slot = round(score * (total + 1)) - 1
        read.append((slot // (height * width), slot // width % height, slot % width))
        targets = videos[video]
        codes = encode_targets(torch.from_numpy(targets.boxes[frame]), model.detector.grid,
                               model.detector.anchors)
        row = targets.ped_ids[frame].index(ped)
        want.append((int(codes['anchor'][row]), int(codes['row'][row]), int(codes['col'][row])))
    assert read and read == want
    assert len({slot[2] for slot in want}) > 1  # the pedestrians are in several columns


def test_evaluate_gives_a_motion_head_the_frame_before_each_window(setup, tmp_path,
                                                                   monkeypatch):
    root, _, cache = setup
    torch.manual_seed(0)
    path = tmp_path / 'motion.safetensors'
    save_checkpoint(path, MultitaskNet(tiny_config(tap_layer=4, lstm_motion=True)), fps=10.0)
    seen = []  # each window's taps [T, C, H, W] and those of the frame before it
    forward = ConvLSTMHead.forward

    def recording(head, sequence, previous=None):
        assert previous is not None and previous.shape == sequence[:, 0].shape
        seen.extend(zip(sequence, previous))
        return forward(head, sequence, previous)

    monkeypatch.setattr(ConvLSTMHead, 'forward', recording)
    result = evaluate(root, path, cache_dir=cache, progress=False)
    assert result['rows']['all peds']['count'] > 0
    # a window ending a sample after the one before it (the test split's windows start at
    # every sample) takes that window's first frame as its frame before
    follows = [(a, b) for a, b in zip(seen, seen[1:]) if torch.equal(a[0][1:], b[0][:-1])]
    assert follows
    for (window, _), (_, before) in follows:
        assert torch.equal(before, window[0])
        assert not torch.equal(before, window[1])


def test_eval_cli_json_and_layer_sweep(setup, capsys, tmp_path):
    root, checkpoints, cache = setup
    pattern = str(checkpoints[4]).replace('L4', 'L{layer}')
    code = main(['eval', str(root), '--checkpoint', pattern, '--layer', '4..5', '--json',
                 '--cache', str(cache), '--out', str(tmp_path)])
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    assert [r['tap_layer'] for r in data['layers']] == [4, 5]
    assert {r['anchor_assignment'] for r in data['layers']} == {'best'}
    assert (tmp_path / 'layer4_roc.png').is_file() and (tmp_path / 'layer5_eval.json').is_file()
    code = main(['eval', str(root), '--checkpoint', str(checkpoints[4]), '--layer', '5',
                 '--cache', str(cache)])
    assert code == 2 and 'taps conv 4, not 5' in capsys.readouterr().err


def test_eval_cli_split_val_scores_the_validation_videos(setup, capsys):
    root, checkpoints, cache = setup
    code = main(['eval', str(root), '--checkpoint', str(checkpoints[4]), '--split', 'val',
                 '--json', '--cache', str(cache)])
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    labels = _window_labels(root, 'val')
    assert data['split'] == 'val'
    assert data['rows']['all peds']['count'] == len(labels) > 0
    assert labels != _window_labels(root, 'test')


def test_eval_cli_nms_threshold_is_recorded_and_checked(setup, capsys):
    root, checkpoints, cache = setup
    args = ['eval', str(root), '--checkpoint', str(checkpoints[4]), '--cache', str(cache)]
    assert main(args + ['--nms', '0.6']) == 0
    assert 'detection AP@0.5 (NMS 0.6): pedestrian' in capsys.readouterr().out
    with pytest.raises(SystemExit) as exited:
        main(args + ['--nms', '1.5'])
    assert exited.value.code == 2
    assert '--nms must lie in [0, 1], got 1.5' in capsys.readouterr().err


@needs_bf16
def test_eval_cli_precision_bf16_scores_as_fp32_within_its_rounding(setup, capsys):
    root, checkpoints, cache = setup
    args = ['eval', str(root), '--checkpoint', str(checkpoints[4]), '--json', '--cache',
            str(cache)]
    results = {}
    for precision in ('fp32', 'bf16'):
        assert main(args + ['--precision', precision]) == 0
        results[precision] = json.loads(capsys.readouterr().out)
    assert [r['precision'] for r in results.values()] == ['fp32', 'bf16']
    fp32, bf16 = (r['rows']['all peds']['windows'] for r in results.values())
    assert fp32['keys'] == bf16['keys'] and fp32['labels'] == bf16['labels'] and fp32['keys']
    gaps = [abs(a - b) for a, b in zip(fp32['scores'], bf16['scores'])]
    assert 0 < max(gaps) < 0.02  # bfloat16 changed the arithmetic, by little
    with pytest.raises(SystemExit):
        main(args + ['--precision', 'fp16'])
    assert "invalid choice: 'fp16'" in capsys.readouterr().err


def test_eval_cli_precision_bf16_without_onednn_bfloat16_stops_with_one_line(setup, capsys,
                                                                             monkeypatch):
    from pedmtl_ros.model import onednn
    root, checkpoints, cache = setup
    monkeypatch.setattr(onednn, 'bf16_supported', lambda: False)
    assert main(['eval', str(root), '--checkpoint', str(checkpoints[4]), '--json', '--cache',
                 str(cache), '--precision', 'bf16']) == 2
    out, err = capsys.readouterr()
    assert out == ''
    assert err.startswith("pedmtl: error: precision 'bf16' needs a CPU on which oneDNN runs "
                          'bfloat16') and err.count('\n') == 1


def test_parse_layers():
    assert parse_layers('17..20') == [17, 18, 19, 20] and parse_layers('18') == [18]
    with pytest.raises(ValueError, match='N or A..B'):
        parse_layers('17-20')
