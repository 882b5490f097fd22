"""Training samples: frame cache, targets, protocol windows at the training rate."""

import errno
import os

import numpy as np
from pedmtl_ros.data import pie
from pedmtl_ros.data.frames import (cache_files, clear_cache, default_cache_dir,
                                    detection_samples, frame_step, FrameCache, split_videos,
                                    video_targets, window_frames, window_samples)
from pedmtl_ros.data.image import resize_frame
from pedmtl_ros.data.synthetic import generate, SynthConfig
from pedmtl_ros.errors import InputError
import pytest


@pytest.fixture(scope='module')
def mini(tmp_path_factory):
    root = tmp_path_factory.mktemp('frames') / 'mini'
    generate(root, SynthConfig(videos=2, seconds=3.0, width=192, height=128, seed=2,
                               sets=('set01', 'set03')))
    return pie.PieDataset(root)


def test_frame_step_divides_pie_rate():
    assert frame_step(30) == 1 and frame_step(10) == 3
    with pytest.raises(ValueError, match='must divide'):
        frame_step(8)


def test_frame_cache_samples_and_resizes(mini, tmp_path):
    cache = FrameCache(mini, tmp_path, (64, 96), fps=10)
    frames = cache.frames('set01', 'video_0001')
    assert frames.shape == (30, 64, 96, 3) and frames.dtype == np.uint8
    assert np.array_equal(cache.frame('set01', 'video_0001', 6), frames[2])
    with pytest.raises(ValueError, match='not a sampled frame'):
        cache.frame('set01', 'video_0001', 7)
    again = FrameCache(mini, tmp_path, (64, 96), fps=10).frames('set01', 'video_0001')
    assert np.array_equal(again, frames) and len(list(tmp_path.glob('*.npy'))) == 1


def _failing_after(calls, error, real):
    count = {'n': 0}

    def wrapper(*args, **kwargs):
        count['n'] += 1
        if count['n'] > calls:
            raise error
        return real(*args, **kwargs)
    return wrapper


@pytest.mark.parametrize('error, raised, message', [
    (OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)), InputError,
     r'cannot write the frame cache \(No space left on device\); free space there'),
    (InputError('clip.mp4', 'not a readable video'), InputError, 'not a readable video'),
    (KeyboardInterrupt(), KeyboardInterrupt, '^$'),
])
def test_frame_cache_failed_write_leaves_no_file(mini, tmp_path, monkeypatch, error, raised,
                                                 message):
    monkeypatch.setattr('pedmtl_ros.data.frames.resize_frame',
                        _failing_after(3, error, resize_frame))
    cache = FrameCache(mini, tmp_path, (64, 96), fps=10)
    with pytest.raises(raised, match=message):
        cache.frames('set01', 'video_0001')
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    assert cache.frames('set01', 'video_0001').shape == (30, 64, 96, 3)
    assert [p.suffix for p in tmp_path.iterdir()] == ['.npy']


def test_frame_cache_unwritable_directory_names_it(mini, tmp_path):
    blocker = tmp_path / 'file'
    blocker.write_text('')
    with pytest.raises(InputError, match=r'file/cache: cannot write the frame cache'):
        FrameCache(mini, blocker / 'cache', (64, 96), fps=10).frames('set01', 'video_0001')


def test_cache_files_and_clear_cache_touch_only_the_caches_files(mini, tmp_path):
    clip = FrameCache(mini, tmp_path, (64, 96), fps=10)._path('set01', 'video_0001')
    FrameCache(mini, tmp_path, (64, 96), fps=10).frames('set01', 'video_0001')
    killed = [tmp_path / f'.{clip.name}.k2j4x9ab.tmp', clip.with_suffix('.4242.tmp')]
    others = [tmp_path / 'notes.txt', tmp_path / 'set01_video_0001.npy']
    for path in killed + others:
        path.write_bytes(b'x' * 10)
    (tmp_path / 'sub_64x96_s3_0123456789.npy').mkdir()  # a directory is never the cache's
    assert cache_files(tmp_path) == ([clip], sorted(killed))
    size = clip.stat().st_size + 20
    assert clear_cache(tmp_path) == (3, size)
    kept = others + [tmp_path / 'sub_64x96_s3_0123456789.npy']
    assert sorted(tmp_path.iterdir()) == sorted(kept)
    assert cache_files(tmp_path / 'none') == ([], []) and clear_cache(tmp_path / 'none') == (0, 0)


def test_default_cache_dir_follows_xdg_cache_home(tmp_path, monkeypatch):
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path))
    assert default_cache_dir() == tmp_path / 'pedmtl_ros'
    monkeypatch.delenv('XDG_CACHE_HOME')
    monkeypatch.setenv('HOME', str(tmp_path / 'home'))
    assert default_cache_dir() == tmp_path / 'home' / '.cache' / 'pedmtl_ros'


def test_video_targets_normalised_with_intent(mini):
    targets = video_targets(mini, 'set01', 'video_0001')
    attributes = mini.attributes('set01', 'video_0001')
    frame = max(targets.boxes, key=lambda f: len(targets.boxes[f]))
    boxes = targets.boxes[frame]
    assert boxes.min() >= 0 and boxes.max() <= 1
    for cls, label, ped_id in zip(targets.labels[frame], targets.intent[frame],
                                  targets.ped_ids[frame]):
        if cls == 0 and ped_id in attributes:
            assert label == int(attributes[ped_id].intends_to_cross)
        else:
            assert label == -1


def test_video_targets_hide_fully_occluded_pedestrians(mini):
    targets = video_targets(mini, 'set03', 'video_0001')
    full = pie.CODES['occlusion']['full']
    want = {}
    for track in mini.annotations('set03', 'video_0001').tracks:
        if track.label == 'pedestrian':
            for frame, code in zip(track.frames.tolist(), track.codes['occlusion'].tolist()):
                want[(frame, track.object_id)] = code == full
    seen = set()
    for frame, hidden in targets.hidden.items():
        assert hidden.dtype == bool and hidden.shape == targets.labels[frame].shape
        assert not hidden[targets.labels[frame] != 0].any()
        for ped_id, flag in zip(targets.ped_ids[frame], hidden.tolist()):
            if ped_id:
                assert flag == want[(frame, ped_id)]
                seen.add(flag)
    assert seen == {True, False}


def test_window_samples_follow_protocol_counts(mini):
    targets = [video_targets(mini, *sv) for sv in split_videos(mini, 'test')]
    windows = window_samples(mini, targets, 'test', step=3, seq_len=4)
    tracks = mini.intention_tracks('test')
    want = sum(pie.window_count(len([f for f in t.frames if f % 3 == 0]), 1, 4) for t in tracks)
    assert len(windows) == want
    assert all(f % 3 == 0 and f - 9 >= 0 for _, f, _, _ in windows)
    frames = detection_samples(targets, 3)
    assert frames and all(f % 3 == 0 for _, f in frames)


def test_window_frames_are_the_samples_a_window_ends_with(mini):
    assert window_frames(30, 3, 4) == [21, 24, 27, 30]
    targets = [video_targets(mini, *sv) for sv in split_videos(mini, 'train')]
    samples = {(t.set_id, t.video_id, t.ped_id): [f for f in t.frames.tolist() if f % 3 == 0]
               for t in mini.intention_tracks('train')}
    windows = window_samples(mini, targets, 'train', step=3, seq_len=4)
    assert windows
    for v, last, ped, _ in windows:
        track = samples[(targets[v].set_id, targets[v].video_id, ped)]
        end = track.index(last)
        assert window_frames(last, 3, 4) == track[end - 3:end + 1]


def test_window_samples_stride_sets_the_window_starts(mini):
    targets = [video_targets(mini, *sv) for sv in split_videos(mini, 'train')]
    protocol = window_samples(mini, targets, 'train', step=3, seq_len=4)
    dense = window_samples(mini, targets, 'train', step=3, seq_len=4, stride=1)
    tracks = mini.intention_tracks('train')
    for stride, windows in ((pie.STRIDES['train'], protocol), (1, dense)):
        want = sum(pie.window_count(len([f for f in t.frames if f % 3 == 0]), stride, 4)
                   for t in tracks)
        assert len(windows) == want
    assert set(protocol) < set(dense)
    with pytest.raises(ValueError, match='stride must be >= 1'):
        window_samples(mini, targets, 'train', step=3, seq_len=4, stride=0)


def test_frame_cache_reads_an_h264_clip_as_real_pie_clips_are(mini, tmp_path):
    # PIE's clips are H.264 MP4s; mini-PIE writes mp4v. Re-encode one clip with H.264 (PyAV's
    # libx264) and read it through the same path: every frame, each close to the mp4v one
    av = pytest.importorskip('av')
    import shutil
    root = tmp_path / 'h264'
    shutil.copytree(mini.root, root)
    clip = root / 'PIE_clips' / 'set01' / 'video_0001.mp4'
    source = FrameCache(mini, tmp_path / 'a', (64, 96), fps=30).frames('set01', 'video_0001')
    import cv2
    capture = cv2.VideoCapture(str(mini.clip_path('set01', 'video_0001')))
    frames = []
    while True:
        ok, bgr = capture.read()
        if not ok:
            break
        frames.append(np.ascontiguousarray(bgr[..., ::-1]))
        frames[-1][:32, :32] = 20 + 2 * len(frames)  # the frame's number, as a grey corner
    capture.release()
    with av.open(str(clip), 'w') as out:
        stream = out.add_stream('libx264', rate=30)
        stream.width, stream.height, stream.pix_fmt = 192, 128, 'yuv420p'
        stream.options = {'crf': '10'}
        for rgb in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(
                    np.ascontiguousarray(rgb), format='rgb24')):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    dataset = pie.PieDataset(root)
    assert dataset.clip_frames('set01', 'video_0001') == len(frames) == 90
    decoded = FrameCache(dataset, tmp_path / 'b', (64, 96), fps=30).frames('set01', 'video_0001')
    assert decoded.shape == source.shape
    # every frame, in order: the corner, 16 x 16 at the cache's size, reads its number
    corners = decoded[:, 2:14, 2:14].mean(axis=(1, 2, 3))
    np.testing.assert_allclose(corners, 22 + 2 * np.arange(90), atol=2)
    # and the rest of the picture is the clip's, two lossy codecs apart
    error = np.abs(decoded[:, 20:].astype(np.int16) - source[:, 20:].astype(np.int16))
    assert error.mean(axis=(1, 2, 3)).max() < 6
