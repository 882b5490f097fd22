"""`pedmtl bench`: every variant measured, the JSON shape of the issue, a plot."""

import json

from conftest import needs_bf16, tiny_config
import numpy as np
from pedmtl_ros.bench import (count_flops, format_stages, format_table, run_bench, scene_region,
                              write_plot)
from pedmtl_ros.checkpoint import save_checkpoint
from pedmtl_ros.cli import main
from pedmtl_ros.model.multitask import MultitaskNet
import pytest
import torch


def _checkpoint(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / 'tiny.safetensors'
    save_checkpoint(path, MultitaskNet(tiny_config()), fps=10.0)
    return path


def test_bench_measures_every_variant(tmp_path):
    result = run_bench(peds=(0, 3), repeats=2, warmup=1, vgg_divisor=16,
                       checkpoint=_checkpoint(tmp_path), log=lambda _: None)
    assert [r['peds'] for r in result['results']] == [0, 3]
    for row in result['results']:
        for name in ('detector', 'single_shot', 'single_shot_serial', 'detector_optimized',
                     'single_shot_optimized', 'single_shot_lookahead', 'sequential'):
            assert row[f'{name}_ms'] > 0 and row[f'{name}_p95_ms'] >= row[f'{name}_ms']
        assert 0 < row['postprocess_ms'] < row['single_shot_optimized_ms']
        rounds = row['rounds_ms']
        assert all(len(v) == 2 for v in rounds.values()) and 'postprocess' in rounds
        assert abs(np.median(rounds['single_shot']) - row['single_shot_ms']) < 1e-2
    assert set(result) >= {'config', 'device', 'threads', 'results', 'param_mb', 'peak_rss_mb'}
    from pedmtl_ros.model.sequential import SequentialIntent
    detector = MultitaskNet(tiny_config()).detector
    want = sum(p.numel() * 4 for m in (detector, SequentialIntent(width_divisor=16))
               for p in m.parameters()) / 2**20
    assert result['param_mb']['sequential'] == want
    assert write_plot(result, tmp_path / 'b.png').is_file()
    table = format_table(result)
    assert table.count('\n') == 8
    for name in ('optimized', 'lookahead'):  # both optimized engines chose their heads
        heads = result[f'{name}_heads']
        assert heads['parallel'] == (heads['parallel_ms'] <= heads['serial_ms'])
        assert isinstance(heads['parallel_at_end'], bool)
        assert table.splitlines()[-3 if name == 'optimized' else -2] == (
            f'{name} heads {"in parallel" if heads["parallel"] else "in series"} after '
            f'warm-up (the heads {heads["parallel_ms"]:.1f} ms a frame in parallel, '
            f'{heads["serial_ms"]:.1f} in series)')
    # both optimized engines timed their ConvLSTM each way and kept the faster
    layouts = result['intent_layout']
    assert layouts.keys() == {'single_shot_optimized', 'single_shot_lookahead'}
    packed = torch.backends.mkldnn.is_available()  # the cells packed: no layout to choose
    for chosen in layouts.values():
        assert chosen == {'layout': 'packed'} if packed else (
            chosen['layout'] == min(('nchw', 'channels_last'), key=chosen.get))
    shown = {'nchw': 'NCHW', 'channels_last': 'channels-last',
             'packed': 'packed for oneDNN (no layout to choose)'}
    assert table.splitlines()[-1] == (
        'ConvLSTM layout after warm-up (a frame of intention work, NCHW / channels-last): '
        + ', '.join(f'{name} {shown[layouts[f"single_shot_{name}"]["layout"]]}' + (
                    '' if packed else f' ({layouts[f"single_shot_{name}"]["nchw"]:.1f} / '
                    f'{layouts[f"single_shot_{name}"]["channels_last"]:.1f} ms)')
                    for name in ('optimized', 'lookahead')))
    # throughput with frames back to back: three alternating blocks of two windows each
    stream = result['stream_fps']
    assert stream['frames'] == 2 * tiny_config().seq_len
    for name in ('single_shot_optimized', 'single_shot_lookahead'):
        blocks = stream['rounds_fps'][name]
        assert len(blocks) == 3 and min(blocks) > 0 and stream[name] == np.median(blocks)
    assert table.splitlines()[-4] == (
        f'back to back (median of 3 blocks of {stream["frames"]} frames): optimized single '
        f'shot {stream["single_shot_optimized"]:.1f} fps, lookahead '
        f'{stream["single_shot_lookahead"]:.1f} fps')
    row = result['results'][1]
    ratio = row['single_shot_optimized_ms'] / row['detector_optimized_ms']
    assert table.splitlines()[3].split(' | ')[6] == f'{ratio:.2f}'
    # stage medians of every single-shot engine: the trunk and detector always run
    for engine, found in result['stages_ms'].items():
        assert {'trunk', 'detector', 'associate'} <= set(found)
        assert all(v > 0 for v in found.values())
    assert 'intent' in result['stages_ms']['single_shot_optimized']
    # the lookahead engine's window steps ran before each timed frame, in the background
    assert result['stages_ms']['single_shot_lookahead']['ahead'] > 0
    assert 'ahead' not in result['stages_ms']['single_shot_optimized']
    ahead = row['single_shot_lookahead_ms'] / row['detector_optimized_ms']
    assert table.splitlines()[3].split(' | ')[8] == f'{ahead:.2f}'
    stages = format_stages(result)
    assert stages.count('\n') == 9
    first, last = result['results'][0], result['results'][-1]
    growth = (last['postprocess_ms'] - first['postprocess_ms']) / first['single_shot_optimized_ms']
    assert f'{100 * growth:+.2f}% of the optimized single shot at 0' in stages
    worst = max(result['results'], key=lambda r: r['postprocess_ms'])
    assert f'largest {worst["postprocess_ms"]:.2f} ms at {worst["peds"]}' in stages
    assert result['flops'] == count_flops(MultitaskNet(tiny_config()))


@pytest.mark.parametrize('input_kernel,deep_kernel', [(0, 0), (1, 0), (1, 1)])
def test_count_flops_runs_the_recurrence_over_the_whole_window(input_kernel, deep_kernel):
    config = tiny_config(seq_len=5, lstm_input_kernel=input_kernel,
                         lstm_deep_input_kernel=deep_kernel)
    model = MultitaskNet(config)
    flops = count_flops(model)
    (h, w), k = model.detector.grid, config.lstm_kernel

    def conv(c_in, c_out, kernel):
        return 2 * h * w * c_in * c_out * kernel * kernel

    hidden = config.lstm_hidden
    inputs = (model.detector.tap_channels,) + hidden[:-1]
    # the new frame's first projection once; every step: the deeper layers' input
    # convolutions, and the hidden ones after the first step (zero state); then the 1x1 out
    want = conv(inputs[0], 4 * hidden[0], input_kernel or k)
    want += config.seq_len * sum(conv(c, 4 * n, deep_kernel or k)
                                 for c, n in zip(inputs[1:], hidden[1:]))
    want += (config.seq_len - 1) * sum(conv(n, 4 * n, k) for n in hidden)
    want += conv(hidden[-1], 2 * model.detector.num_anchors, 1)
    assert flops['intent_gflop'] * 1e9 == pytest.approx(want, rel=1e-12)
    assert flops['detector_gflop'] > 0
    assert flops['intent_share'] == flops['intent_gflop'] / flops['detector_gflop']


def test_bench_cli_json(tmp_path, capsys):
    code = main(['bench', '--checkpoint', str(_checkpoint(tmp_path)), '--peds', '0,1',
                 '--repeats', '1', '--warmup', '0', '--vgg-divisor', '16', '--json'])
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    assert list(data['results'][0])[:5] == ['peds', 'detector_ms', 'detector_p95_ms',
                                            'single_shot_ms', 'single_shot_p95_ms']
    assert data['malloc_pinned'] is True  # glibc here: the node's thresholds, as in the node
    assert data['precision'] == 'fp32'
    assert main(['bench', '--peds', 'a,b']) == 2


def _bench_bf16(tmp_path):
    return main(['bench', '--checkpoint', str(_checkpoint(tmp_path)), '--peds', '1',
                 '--repeats', '1', '--warmup', '0', '--vgg-divisor', '16', '--json',
                 '--precision', 'bf16'])


@needs_bf16
def test_bench_cli_bf16_runs_every_variant(tmp_path, capsys):
    # the bf16 engines run every variant too (their detections near the float32 ones: the
    # scene's count is checked in each variant)
    assert _bench_bf16(tmp_path) == 0
    data = json.loads(capsys.readouterr().out)
    assert data['precision'] == 'bf16' and data['results'][0]['detector_optimized_ms'] > 0


def test_bench_cli_bf16_without_onednn_bfloat16_stops_with_one_line(tmp_path, capsys,
                                                                    monkeypatch):
    from pedmtl_ros.model import onednn
    monkeypatch.setattr(onednn, 'bf16_supported', lambda: False)
    assert _bench_bf16(tmp_path) == 2
    out, err = capsys.readouterr()
    assert out == ''
    assert err.startswith("pedmtl: error: precision 'bf16' needs a CPU on which oneDNN runs "
                          'bfloat16') and err.count('\n') == 1


def test_scene_region_holds_count_separate_pedestrians():
    from pedmtl_ros.inference import detections_from_raw
    model = MultitaskNet(tiny_config()).eval()
    detector = model.detector
    h, w = detector.grid
    raw = torch.zeros(1, detector.num_anchors * (5 + detector.num_classes), h, w)
    ped = model.config.pedestrian_class
    for count in (0, 1, 3):
        found = detections_from_raw(scene_region(raw, detector.num_anchors, ped, count),
                                    detector, (360, 640), 0.25, 0.45)
        assert len(found.boxes) == count and (found.labels == ped).all()
        assert (found.scores > 0.99).all()
        cells = {tuple(c) for c in found.cells.tolist()}
        assert len(cells) == count and all(i % 2 == 0 and j % 2 == 0 and k == 0
                                           for i, j, k in cells)
    # the same seed places the same cells
    a = scene_region(raw, detector.num_anchors, ped, 2, seed=4)
    assert torch.equal(a, scene_region(raw, detector.num_anchors, ped, 2, seed=4))
    fits = ((h + 1) // 2) * ((w + 1) // 2)
    with pytest.raises(ValueError, match='do not fit'):
        scene_region(raw, detector.num_anchors, ped, fits + 1)
