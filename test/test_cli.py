"""The pedmtl command line: detect, arch, and one-line errors with exit code 2."""

import json
import os
import subprocess

from conftest import randomize_bn, REPO, TINY_CFG
import cv2
import numpy as np
from pedmtl_ros.checkpoint import save_checkpoint
from pedmtl_ros.cli import main
from pedmtl_ros.inference import detect
from pedmtl_ros.model.darknet_weights import save_darknet_weights
from pedmtl_ros.model.yolov2 import YOLOv2
import pytest
import torch


@pytest.fixture
def darknet_files(tmp_path):
    torch.manual_seed(0)
    detector = YOLOv2(TINY_CFG)
    randomize_bn(detector)
    cfg = tmp_path / 'tiny.cfg'
    cfg.write_text(TINY_CFG)
    (tmp_path / 'tiny.names').write_text('pedestrian\ncrosswalk\nvehicle\ntraffic_light\n')
    weights = tmp_path / 'tiny.weights'
    save_darknet_weights(detector.net, weights)
    image = tmp_path / 'frame.png'
    rng = np.random.default_rng(0)
    cv2.imwrite(str(image), rng.integers(0, 256, (90, 160, 3), dtype=np.uint8))
    return cfg, weights, image, detector.eval()


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_detect_json_matches_library(capsys, darknet_files):
    cfg, weights, image, detector = darknet_files
    code, out, _ = _run(capsys, 'detect', image, '--cfg', cfg, '--weights', weights,
                        '--conf', '0.01', '--json')
    assert code == 0
    rows = json.loads(out)
    rgb = cv2.cvtColor(cv2.imread(str(image)), cv2.COLOR_BGR2RGB)
    want = detect(detector, rgb, 0.01, 0.45)
    assert len(rows) == len(want.scores) > 0
    assert set(rows[0]) == {'box', 'score', 'class_id', 'class_name'}
    for row, box, label in zip(rows, want.boxes.tolist(), want.labels.tolist()):
        assert row['box'] == pytest.approx(box, abs=0.01)
        assert row['class_name'] == ('pedestrian', 'crosswalk', 'vehicle',
                                     'traffic_light')[label]


def test_detect_nms_one_keeps_every_box(capsys, darknet_files):
    cfg, weights, image, _ = darknet_files
    _, out, _ = _run(capsys, 'detect', image, '--cfg', cfg, '--weights', weights,
                     '--conf', '0', '--nms', '1.0', '--max-det', '1000', '--json')
    assert len(json.loads(out)) == 5 * 8 * 12  # every anchor of every cell
    _, out, _ = _run(capsys, 'detect', image, '--cfg', cfg, '--weights', weights,
                     '--conf', '0', '--nms', '0.45', '--max-det', '1000', '--json')
    assert len(json.loads(out)) < 5 * 8 * 12


def test_detect_with_checkpoint(capsys, tmp_path, darknet_files, tiny_model):
    _, _, image, _ = darknet_files
    ck = tmp_path / 'ck.safetensors'
    save_checkpoint(ck, tiny_model, fps=30.0)
    code, out, _ = _run(capsys, 'detect', image, '--checkpoint', ck, '--conf', '0.01')
    rgb = cv2.cvtColor(cv2.imread(str(image)), cv2.COLOR_BGR2RGB)
    want = detect(tiny_model.detector, rgb, 0.01, 0.45)
    assert code == 0
    assert out.splitlines()[0] == f'{len(want.scores)} detections in {image} (160x90)'
    assert len(out.splitlines()) == 1 + len(want.scores)


def test_detect_class_count_follows_cfg(capsys, tmp_path, darknet_files):
    _, _, image, _ = darknet_files
    text = TINY_CFG.replace('filters=45', 'filters=35').replace('classes=4', 'classes=2')
    cfg = tmp_path / 'two.cfg'
    cfg.write_text(text)
    weights = tmp_path / 'two.weights'
    save_darknet_weights(YOLOv2(text).net, weights)
    _, out, _ = _run(capsys, 'detect', image, '--cfg', cfg, '--weights', weights,
                     '--conf', '0', '--json')
    assert {r['class_name'] for r in json.loads(out)} <= {'class_0', 'class_1'}


@pytest.mark.parametrize('problem', ['no image', 'bad image', 'truncated weights',
                                     'bad checkpoint', 'missing checkpoint'])
def test_detect_errors_are_one_line_exit_2(capsys, tmp_path, darknet_files, problem):
    cfg, weights, image, _ = darknet_files
    argv = ['detect', image, '--cfg', cfg, '--weights', weights]
    if problem == 'no image':
        argv[1] = tmp_path / 'absent.png'
    elif problem == 'bad image':
        argv[1] = tmp_path / 'junk.png'
        argv[1].write_bytes(b'not an image')
    elif problem == 'truncated weights':
        weights.write_bytes(weights.read_bytes()[:1000])
    else:
        ck = tmp_path / 'ck.safetensors'
        if problem == 'bad checkpoint':
            ck.write_bytes(b'\x10\x00\x00\x00\x00\x00\x00\x00{"a": 1}')
        argv = ['detect', image, '--checkpoint', ck]
    code, out, err = _run(capsys, *argv)
    assert code == 2 and out == ''
    assert err.startswith('pedmtl: error: ') and err.count('\n') == 1


def test_arch_prints_paper_tap(capsys):
    code, out, _ = _run(capsys, 'arch', '--config', 'paper')
    assert code == 0
    assert '1024x11x20  conv 18  <- tap' in out
    assert 'grid 11x20, A=5, C=4' in out


def test_arch_prints_edge16_stride_16_grid(capsys):
    code, out, _ = _run(capsys, 'arch', '--config', 'edge16')
    assert code == 0
    assert 'grid 22x40, A=5, C=4' in out
    assert '(160x22x40)' in out and 'output 5x2x22x40' in out and 'pooled' not in out


def test_cache_reports_then_clears_only_its_files(capsys, tmp_path):
    cache = tmp_path / 'cache'
    cache.mkdir()
    (cache / 'set01_video_0001_640x360_s3_0123456789.npy').write_bytes(b'x' * 2_000_000)
    (cache / '.set01_video_0002_640x360_s3_0123456789.npy.a1b2c3d4.tmp').write_bytes(b'x')
    (cache / 'mine.txt').write_text('kept')
    code, out, _ = _run(capsys, 'cache', '--cache', cache)
    assert code == 0
    assert out == f'{cache}: 1 clip, 0.00 GB (1 temporary files of writes that did not finish)\n'
    code, out, _ = _run(capsys, 'cache', '--cache', cache, '--clear')
    assert code == 0 and out == f'{cache}: removed 2 files, 0.00 GB\n'
    assert [p.name for p in cache.iterdir()] == ['mine.txt']
    code, out, _ = _run(capsys, 'cache', '--cache', cache)
    assert out == f'{cache}: 0 clips, 0.00 GB\n'


def test_cache_refuses_a_file_for_its_directory(capsys, tmp_path):
    (tmp_path / 'f').write_text('')
    code, _, err = _run(capsys, 'cache', '--cache', tmp_path / 'f')
    assert code == 2 and err == f'pedmtl: error: {tmp_path / "f"}: not a directory\n'


def test_installed_console_script_runs(tmp_path):
    script = REPO / 'install' / 'pedmtl_ros' / 'lib' / 'pedmtl_ros' / 'pedmtl'
    if not script.exists():
        pytest.skip('no colcon install (run make install)')
    site = next((REPO / 'install' / 'pedmtl_ros' / 'lib').glob('python3*/site-packages'))
    env = dict(os.environ, PYTHONPATH=str(site))
    run = subprocess.run([str(script), 'arch', '--config', 'edge'], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert '256x11x20  conv 18  <- tap' in run.stdout


def test_anchors_fits_the_train_split(capsys, tmp_path):
    from pedmtl_ros.data.synthetic import generate, SynthConfig
    generate(tmp_path / 'mini', SynthConfig(videos=2, seconds=1.0, width=192, height=128,
                                            seed=5, sets=('set01',)))
    code, out, _ = _run(capsys, 'anchors', tmp_path / 'mini', '--k', 3)
    assert code == 0
    line = out.splitlines()[-1]
    assert line.startswith('anchors = ')
    pairs = [float(v) for v in line[len('anchors = '):].replace(' ', '').split(',')]
    assert len(pairs) == 6 and min(pairs) > 0
    areas = [pairs[i] * pairs[i + 1] for i in range(0, 6, 2)]
    assert areas == sorted(areas)
    assert 'share their cell and anchor on its 11x20 grid' in out
    code, _, err = _run(capsys, 'anchors', tmp_path / 'mini', '--split', 'val')
    assert code == 2 and 'no val boxes' in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize('argv, patience', [
    ((), 10), (('--boxes', 'detector'), None), (('--boxes', 'tracked'), None),
    (('--boxes', 'detector', '--patience', '4'), 4), (('--patience', '0'), None)])
def test_baseline_patience_follows_the_box_source(capsys, tmp_path, monkeypatch, argv,
                                                  patience):
    import pedmtl_ros.baseline as baseline
    seen = {}

    def fake_run(*args, **kwargs):
        seen.update(kwargs)
        raise ValueError('stopped before training')

    monkeypatch.setattr(baseline, 'run_baseline', fake_run)
    code, _, err = _run(capsys, 'baseline', tmp_path, *argv)
    assert code == 2 and 'stopped before training' in err
    assert seen['patience'] == patience


@pytest.fixture
def short_clip(tmp_path):
    # a set03 video of 60 annotated frames whose clip keeps only its first 30
    from pedmtl_ros.data.synthetic import generate, SynthConfig
    root = tmp_path / 'short'
    generate(root, SynthConfig(videos=1, seconds=2.0, width=192, height=128, seed=3,
                               sets=('set03',), pedestrians=(2, 3)))
    clip = root / 'PIE_clips' / 'set03' / 'video_0001.mp4'
    capture = cv2.VideoCapture(str(clip))
    frames = [capture.read()[1] for _ in range(30)]
    capture.release()
    writer = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*'mp4v'), 30.0, (192, 128))
    for frame in frames:
        writer.write(frame)
    writer.release()
    return root, clip


def test_a_clip_shorter_than_its_annotations_is_reported_and_refused(capsys, tmp_path,
                                                                     short_clip, tiny_model):
    root, clip = short_clip
    line = (f'{clip}: the clip has 30 frames, its annotations (video_0001_annt.xml) 60: a '
            'truncated download? fetch the clip again')
    code, out, _ = _run(capsys, 'info', root)
    assert code == 0
    assert 'warning: set03/video_0001: the clip has 30 frames, its annotations 60; train, eval ' \
           'and bag refuse it' in out
    out_bag = tmp_path / 'bag'
    assert _run(capsys, 'bag', root, out_bag) == (2, '', f'pedmtl: error: {line}\n')
    assert not out_bag.exists() and list(tmp_path.glob('.bag.*')) == []
    checkpoint = tmp_path / 'tiny.safetensors'
    save_checkpoint(checkpoint, tiny_model, fps=10.0)
    cache = tmp_path / 'cache'
    assert _run(capsys, 'eval', root, '--checkpoint', checkpoint, '--cache', cache) == \
        (2, '', f'pedmtl: error: {line}\n')
    assert not cache.exists() or list(cache.iterdir()) == []  # nothing decoded
