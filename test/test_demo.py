"""`pedmtl demo`: node + player + planner subscriber + summary, on a small generated bag."""

import json
from pathlib import Path

from conftest import tiny_config
from pedmtl_ros.checkpoint import save_checkpoint
from pedmtl_ros.data.bags import make_pie_bag
from pedmtl_ros.data.synthetic import generate, SynthConfig
from pedmtl_ros.model.multitask import MultitaskNet
from pedmtl_ros.ros.demo import node_environment, run_demo, summarize
from pedmtl_ros.schema import intent_table
import pytest
from ros_harness import next_domain
import torch


def test_demo_runs_node_and_scores_against_truth(tmp_path, monkeypatch):
    monkeypatch.setenv('ROS_DOMAIN_ID', str(next_domain()))
    root = tmp_path / 'mini'
    generate(root, SynthConfig(videos=1, seconds=2.0, width=640, height=360, seed=8,
                               sets=('set03',)))
    bag = tmp_path / 'bag'
    make_pie_bag(root, bag, compressed=True, progress=False)
    torch.manual_seed(0)
    checkpoint = tmp_path / 'tiny.safetensors'
    save_checkpoint(checkpoint, MultitaskNet(tiny_config()), fps=10.0)
    summary = run_demo(bag, tmp_path / 'out', checkpoint, quiet=True)
    assert summary['node_exit_code'] == 0
    assert summary['frames_sent'] == 60
    assert 10 <= summary['frames_out'] <= 21  # sampled at the checkpoint's 10 fps
    saved = json.loads((tmp_path / 'out' / 'demo_summary.json').read_text())
    assert saved['frames_out'] == summary['frames_out']


def test_demo_summarize_counts_matches_and_intention():
    truth = intent_table(2)
    truth['u_min'], truth['v_min'], truth['u_max'], truth['v_max'] = [0, 50], [0, 0], [10, 60], \
        [30, 30]
    truth['track_id'], truth['intent'] = [1, 2], [1, 0]
    out = intent_table(2)
    out['u_min'], out['v_min'], out['u_max'], out['v_max'] = [0, 100], [0, 0], [10, 110], \
        [30, 30]
    out['track_id'], out['intent'] = [7, 8], [1, 1]
    summary = summarize({0.0: (out, 1.05)}, {0.0: truth}, {0.0: 1.0}, {'dropped': '3'})
    assert summary['matched_to_truth'] == 1 and summary['detections'] == 2
    assert summary['intention_accuracy'] == 1.0 and summary['recall_at_iou50'] == 0.5
    assert summary['latency_ms_p50'] == pytest.approx(50.0)
    assert summary['node_dropped'] == '3'


def test_demo_summarize_lists_each_frame_latency_and_the_slowest():
    # stamps in nanoseconds, one a second
    outputs = {t * 10**9: (intent_table(0), 10.0 + t + delay)
               for t, delay in zip(range(8), [0.05, 0.06, 0.9, 0.05, 0.3, 0.05, 0.05, 0.07])}
    sent = {t * 10**9: 10.0 + t for t in range(8)}
    summary = summarize(outputs, {}, sent, {})
    assert [round(ms) for _, ms in summary['latency_ms_per_frame']] == \
        [50, 60, 900, 50, 300, 50, 50, 70]
    slowest = summary['slowest_frames']
    assert [(s['output'], s['stamp']) for s in slowest[:3]] == [(2, 2.0), (4, 4.0), (7, 7.0)]
    assert len(slowest) == 5 and slowest[0]['latency_ms'] == pytest.approx(900.0)


def test_demo_node_environment_adds_the_large_images_profile_unless_set():
    env = node_environment({'PATH': '/bin'})
    assert env['PATH'] == '/bin'
    assert Path(env['FASTRTPS_DEFAULT_PROFILES_FILE']).is_file()
    assert env['FASTRTPS_DEFAULT_PROFILES_FILE'].endswith('fastdds_large_images.xml')
    mine = {'FASTDDS_DEFAULT_PROFILES_FILE': '/mine.xml'}
    assert node_environment(mine) == mine and node_environment(mine) is not mine
