"""`pedmtl soak`: the memory and latency judgements, and a short run of the real node."""

import json
import math
import os
import subprocess

from conftest import tiny_config
import cv2
import numpy as np
from pedmtl_ros.checkpoint import save_checkpoint
from pedmtl_ros.data.bags import write_frames_bag
from pedmtl_ros.model.multitask import MultitaskNet
from pedmtl_ros.ros.demo import node_environment
from pedmtl_ros.ros.soak import (cpu_steal_s, latency_drift, parse_node_params, per_second,
                                 plot_soak, raw_images, resize_images, rss_growth, rss_mb,
                                 summarize)
import pytest
from ros_harness import INSTALL, next_domain, ros_env
import torch

PEDMTL = INSTALL / 'lib' / 'pedmtl_ros' / 'pedmtl'


def test_rss_growth_ignores_warmup_and_compares_tenths():
    times = np.arange(100.0)
    rss = np.where(times < 10, 50.0, 100.0)
    rss[-10:] = 104.0
    baseline, final, growth = rss_growth(times, rss, warmup_s=10)
    assert (baseline, final) == (100.0, 104.0)
    assert growth == pytest.approx(0.04)
    with pytest.raises(ValueError, match='memory samples after'):
        rss_growth([0.0, 1.0], [1.0, 1.0], warmup_s=5)


def test_latency_drift_compares_first_and_last_thirds():
    times = np.linspace(0.0, 30.0, 301)
    steady = latency_drift(times, np.full(301, 20.0), warmup_s=0)
    assert steady == (20.0, 20.0, 1.0)
    growing = latency_drift(times, 10.0 + times, warmup_s=0)  # a queue building up
    assert growing[2] > 2.0
    # three seconds of outside load at the end are not a drift
    spiked = np.where(times >= 27.0, 200.0, 20.0)
    assert latency_drift(times, spiked, warmup_s=0) == (20.0, 20.0, 1.0)
    with pytest.raises(ValueError, match='no output after'):
        latency_drift([1.0], [5.0], warmup_s=10)


def test_per_second_bins_and_marks_empty_seconds():
    out = per_second([0.1, 0.5, 2.2], [1.0, 3.0, 7.0], 4, np.max)
    assert out[0] == 3.0 and out[2] == 7.0
    assert math.isnan(out[1]) and math.isnan(out[3])


def test_summarize_flags_memory_growth():
    samples = {'t': list(range(20)), 'rss_mb': [100.0] * 10 + [120.0] * 10, 'sent': [0] * 20}
    arrivals = np.linspace(0, 19, 100)
    summary = summarize(samples, arrivals, np.full(100, 30.0), 600, 20, 30.0, 0.0,
                        {'received': '200', 'dropped': '20', 'overhead_ms_p50': '1.50'})
    assert summary['rss_growth'] == pytest.approx(0.2)
    assert summary['node_overhead_ms_p50'] == 1.5 and math.isnan(summary['node_engine_ms_p50'])
    # the engine's stages only as the node reported them; its counts 0 when it reported none
    assert 'node_engine_trunk_ms_p50' not in summary
    assert summary['node_frames_rolled_inline'] == 0
    assert summary['node_frames_waited_for_steps_ahead'] == 0
    stages = summarize(samples, arrivals, np.full(100, 30.0), 600, 20, 30.0, 0.0,
                       {'engine_trunk_ms_p50': '21.50', 'engine_ahead_ms_p50': 'nan',
                        'frames_rolled_inline': '7', 'frames_waited_for_steps_ahead': '3'})
    assert stages['node_engine_trunk_ms_p50'] == 21.5
    assert math.isnan(stages['node_engine_ahead_ms_p50'])
    assert stages['node_frames_rolled_inline'] == 7
    assert stages['node_frames_waited_for_steps_ahead'] == 3
    assert not summary['rss_ok'] and summary['latency_ok']
    assert summary['drop_rate_busy'] == pytest.approx(0.1)
    assert summary['output_fraction'] == pytest.approx(100 / 600)


def test_summarize_judges_drift_with_the_machine_speed_taken_out():
    samples = {'t': list(range(30)), 'rss_mb': [100.0] * 30, 'sent': [0] * 30}
    arrivals = np.linspace(0, 29.9, 300)
    seconds = np.arange(30.0)

    def judge(latencies, processing_ms):
        processing = {'t': list(seconds), 'ms': list(processing_ms)}
        return summarize(samples, arrivals, latencies, 900, 30, 30.0, 0.0, {}, processing)

    # the machine slows down: every frame's work and its latency double together
    slower = judge(np.where(arrivals < 15, 60.0, 120.0), np.where(seconds < 15, 40.0, 80.0))
    assert slower['latency_drift'] == pytest.approx(2.0)
    assert slower['processing_drift'] == pytest.approx(2.0)
    assert slower['queue_drift'] == pytest.approx(1.0) and slower['latency_ok']
    # a queue: the latency grows while each frame's work stays the same
    queue = judge(60.0 + 4.0 * arrivals, np.full(30, 40.0))
    assert queue['processing_drift'] == 1.0
    assert queue['queue_drift'] == queue['latency_drift'] > 1.2 and not queue['latency_ok']
    # without the node's processing times the raw drift is judged
    bare = summarize(samples, arrivals, 60.0 + 4.0 * arrivals, 900, 30, 30.0, 0.0, {},
                     {'t': list(seconds), 'ms': [math.nan] * 30})
    assert math.isnan(bare['processing_drift'])
    assert bare['queue_drift'] == bare['latency_drift'] and not bare['latency_ok']


def test_summarize_allows_one_input_period_of_wait_past_the_frame_budget():
    samples = {'t': list(range(30)), 'rss_mb': [100.0] * 30, 'sent': [0] * 30}
    arrivals = np.linspace(0, 29.9, 300)
    seconds = np.arange(30.0)
    work = {'t': list(seconds), 'ms': list(np.where(seconds < 15, 90.0, 110.0))}

    def judge(late_ms, rate_hz):
        latencies = np.where(arrivals < 15, 95.0, late_ms)
        return summarize(samples, arrivals, latencies, 900, 30, rate_hz, 0.0, {}, work)

    # past the 100 ms budget each due image waits up to one input period (33 ms at 30 Hz)
    # for the busy worker: 95 -> 150 ms is 1.2 x 95 x 110 / 90 + 33.3 = 172.7 at most
    waited = judge(150.0, 30.0)
    assert waited['queue_drift'] > 1.2 and waited['latency_ok']
    assert waited['wait_allowance_ms'] == pytest.approx(1e3 / 30)
    assert waited['latency_bound_ms'] == pytest.approx(1.2 * 95 * 110 / 90 + 1e3 / 30)
    # a longer wait than an input period is a queue
    assert not judge(180.0, 30.0)['latency_ok']
    # the allowance is the input period: a slower camera leaves an image waiting longer
    assert judge(180.0, 10.0)['latency_ok']


def test_rss_mb_reads_this_process():
    assert rss_mb(os.getpid()) > 1.0
    assert math.isnan(rss_mb(2 ** 22 + 12345))  # above pid_max: no such process


def test_cpu_steal_s_reads_the_all_cpu_line(tmp_path):
    stat = tmp_path / 'stat'
    stat.write_text('cpu  10 0 5 100 0 0 0 250 0 0\ncpu0 5 0 2 50 0 0 0 125 0 0\n')
    assert cpu_steal_s(stat) == 250 / os.sysconf('SC_CLK_TCK')
    stat.write_text('cpu  10 0 5 100\n')  # a kernel without the field
    assert cpu_steal_s(stat) is None
    stat.write_text('intr 12 3\n')
    assert cpu_steal_s(stat) is None
    assert cpu_steal_s(tmp_path / 'missing') is None
    here = cpu_steal_s()  # this machine's, when it is Linux
    assert here is None or here >= 0


def test_plot_soak_writes_two_panels(tmp_path):
    path = plot_soak(tmp_path / 'soak.png', [0, 1, 2], [10.0, 11.0, 11.0],
                     np.array([5.0, math.nan, 6.0]))
    image = cv2.imread(str(path))
    assert image.shape[0] == 840 and image.shape[1] == 640
    both = cv2.imread(str(plot_soak(tmp_path / 'both.png', [0, 1, 2], [10.0, 11.0, 11.0],
                                    np.array([5.0, math.nan, 6.0]), np.array([3.0, 4.0, 4.0]))))
    assert both.shape == image.shape
    assert (both[420:] != image[420:]).any()  # the processing line is drawn
    stolen = cv2.imread(str(plot_soak(tmp_path / 'steal.png', [0, 1, 2], [10.0, 11.0, 11.0],
                                      np.array([5.0, math.nan, 6.0]), np.array([3.0, 4.0, 4.0]),
                                      [0.001, None, 0.02])))
    assert (stolen[420:] != both[420:]).any()  # the steal line is drawn
    unknown = cv2.imread(str(plot_soak(tmp_path / 'unknown.png', [0, 1, 2], [10.0, 11.0, 11.0],
                                       np.array([5.0, math.nan, 6.0]), np.array([3.0, 4.0, 4.0]),
                                       [None, None, None])))
    assert (unknown == both).all()  # no steal figures: no line, no legend entry


def test_run_soak_streams_through_the_node(tmp_path):
    frames = [np.random.default_rng(i).integers(0, 256, (96, 160, 3), dtype=np.uint8)
              for i in range(6)]
    bag = tmp_path / 'bag'
    write_frames_bag(bag, frames, progress=False)
    torch.manual_seed(0)
    checkpoint = tmp_path / 'tiny.safetensors'
    save_checkpoint(checkpoint, MultitaskNet(tiny_config()), fps=10.0)
    # raw images, resized to 640x360 in the bag (675 KiB): both the soak and the node run
    # under the shipped Fast DDS profile, as the demo's node does. Under Fast DDS's defaults
    # the soak's own 512 KiB segment loses about half of them before any subscriber (one day
    # 8 to 20 of the 60 clouds came back, in five runs). In a process of its own, because
    # Fast DDS reads the profile once, at the first participant of a process
    out = tmp_path / 'out'
    done = subprocess.run(
        [str(PEDMTL), 'soak', str(bag), '--seconds', '6', '--rate', '30', '--warmup', '1',
         '--checkpoint', str(checkpoint), '--out', str(out), '--annotated',
         '--param', 'lookahead:=false'],
        env=node_environment(ros_env(next_domain())), capture_output=True, text=True,
        timeout=180)
    assert (out / 'soak.json').is_file(), done.stdout + done.stderr
    record = json.loads((out / 'soak.json').read_text())
    summary = record['summary']
    assert done.returncode == (0 if summary['passed'] else 1), done.stdout + done.stderr
    assert summary['node_exit_code'] == 0 and summary['node_alive_at_end']
    assert summary['node_params'] == {'lookahead': 'false'}  # the node took it
    # the node's warm-up line, recorded: without lookahead it chose the order of heads too
    assert summary['node_warm_up'].startswith('engine warm in ')
    assert '; heads in ' in summary['node_warm_up']
    assert ' of the ConvLSTM (cells and readout)' in summary['node_warm_up']  # packed all the same
    assert 'remap rule' not in done.stderr  # nor did rcl read it off the soak's command line
    assert summary['images_sent'] == pytest.approx(180, abs=3)
    # what was sent: the bag's own size, 640x360 bgr8
    assert summary['transport'] == 'raw'
    assert (summary['image_width'], summary['image_height']) == (640, 360)
    assert summary['image_kib_mean'] == pytest.approx(640 * 360 * 3 / 1024)
    assert summary['clouds_received'] > 30  # sampled at 10 fps for 6 s
    # the viewer's subscription makes the node annotate and publish its frames too
    assert summary['annotated_images_received'] > 20
    assert 0 < summary['node_engine_ms_p50'] <= summary['node_latency_ms_p50']
    # the engine's stages: without lookahead its windows roll inline on every frame, and no
    # frame waits for steps ahead (the counts as of the node's last diagnostics, each second)
    for stage in ('trunk', 'heads', 'roll_inline'):
        assert 0 < summary[f'node_engine_{stage}_ms_p50'] < summary['node_engine_ms_p50']
    assert math.isnan(summary['node_engine_ahead_ms_p50'])
    assert math.isnan(summary['node_engine_ahead_wait_ms_p50'])
    assert summary['node_frames_waited_for_steps_ahead'] == 0
    assert 20 < summary['node_frames_rolled_inline'] <= summary['clouds_received']
    assert len(record['per_second']['rss_mb']) == 6
    assert len(record['per_second']['processing_ms']) == 6
    # the host's share, each second and in all
    steal = record['per_second']['steal_cpu_s']
    assert len(steal) == 6 and all(v is None or v >= 0 for v in steal)
    if None not in steal:
        assert summary['steal_cpu_s'] == pytest.approx(sum(steal))
        assert summary['steal_cpu_s_max_per_second'] == max(steal)
    assert any(v and v > 0 for v in record['per_second']['processing_ms'])
    assert all(v > 50 for v in record['per_second']['rss_mb'])
    assert (out / 'soak.png').is_file()


def test_parse_node_params_keeps_values_verbatim_and_rejects_bare_names():
    assert parse_node_params(['lookahead:=false', ' conf_threshold :=0.3']) == {
        'lookahead': 'false', 'conf_threshold': '0.3'}
    with pytest.raises(ValueError, match="'lookahead' is not NAME:=VALUE"):
        parse_node_params(['lookahead'])
    with pytest.raises(ValueError, match='is not NAME:=VALUE'):
        parse_node_params([':=1'])


def test_resize_images_rescales_compressed_and_raw_keeping_headers():
    from pedmtl_ros.ros.conversions import compressed_to_rgb, image_to_rgb
    from sensor_msgs.msg import CompressedImage, Image
    from std_msgs.msg import Header
    # a smooth gradient, so that a resize and a JPEG round trip keep it recognisable
    ramp = np.linspace(0, 255, 80, dtype=np.uint8)
    rgb = np.stack([np.tile(ramp, (60, 1)), np.tile(ramp[::-1], (60, 1)),
                    np.full((60, 80), 128, np.uint8)], axis=-1)
    header = Header(frame_id='camera')
    header.stamp.sec = 7
    jpeg = CompressedImage(header=header, format='jpeg',
                           data=cv2.imencode('.jpg', rgb[..., ::-1])[1].tobytes())
    png = CompressedImage(header=header, format='rgb8; png compressed',
                          data=cv2.imencode('.png', rgb[..., ::-1])[1].tobytes())
    raw = Image(header=header, height=60, width=80, encoding='rgb8', step=240,
                data=rgb.tobytes())
    out = resize_images([jpeg, png, raw], (160, 120))
    assert [type(m) for m in out] == [CompressedImage, CompressedImage, Image]
    assert all(m.header == header for m in out)
    assert [m.format for m in out[:2]] == ['jpeg', 'rgb8; png compressed']
    assert bytes(out[0].data[:2]) == b'\xff\xd8' and bytes(out[1].data[:4]) == b'\x89PNG'
    assert out[2].encoding == 'bgr8'
    want = cv2.resize(rgb, (160, 120), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_array_equal(compressed_to_rgb(out[1]), want)  # PNG is lossless
    np.testing.assert_array_equal(image_to_rgb(out[2]), want)
    assert np.abs(compressed_to_rgb(out[0]).astype(int) - want).mean() < 3
    assert resize_images([], (160, 120)) == []
    for size in ((0, 120), (160, 9000), (160,)):
        with pytest.raises(ValueError, match='width, height'):
            resize_images([raw], size)


def test_raw_images_decodes_compressed_and_passes_raw_ones():
    from pedmtl_ros.ros.conversions import image_to_rgb, rgb_to_image
    from sensor_msgs.msg import CompressedImage
    from std_msgs.msg import Header
    rgb = np.zeros((12, 20, 3), np.uint8)
    rgb[:, :10] = (200, 30, 60)
    header = Header(frame_id='camera')
    png = CompressedImage(header=header, format='png',
                          data=cv2.imencode('.png', rgb[..., ::-1])[1].tobytes())
    raw = rgb_to_image(rgb, header)
    out = raw_images([png, raw])
    assert out[1] is raw
    assert out[0].encoding == 'bgr8' and out[0].header == header
    np.testing.assert_array_equal(image_to_rgb(out[0]), rgb)
