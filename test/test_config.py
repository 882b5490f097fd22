"""Model configuration: presets, validation, JSON round trip, config lookup."""

import dataclasses

from conftest import REPO, tiny_config
from pedmtl_ros.config import config_dir, dds_profile_set, ModelConfig, preset, read_names
from pedmtl_ros.errors import ConfigError
from pedmtl_ros.model.multitask import MultitaskNet
import pytest


def test_model_config_json_round_trip():
    config = tiny_config(lstm_hidden=[4, 5, 6])
    again = ModelConfig.from_json(config.to_json())
    assert again == config and again.lstm_hidden == (4, 5, 6)


def test_model_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        tiny_config().tap_layer = 3


@pytest.mark.parametrize('change,message', [
    ({'class_names': ('car',)}, 'pedestrian'), ({'seq_len': 0}, 'seq_len'),
    ({'lstm_kernel': 2}, 'odd'), ({'lstm_hidden': ()}, 'lstm_hidden'),
    ({'intent_pool': 0}, 'intent_pool'), ({'lstm_input_kernel': 2}, 'lstm_input_kernel'),
    ({'lstm_input_kernel': -1}, 'lstm_input_kernel'),
    ({'lstm_deep_input_kernel': 4}, 'lstm_deep_input_kernel'),
    ({'lstm_deep_input_kernel': -3}, 'lstm_deep_input_kernel'),
    ({'anchor_assignment': 'nearest'}, 'anchor_assignment'),
    ({'lstm_motion': 1}, 'lstm_motion'), ({'lstm_motion': 'yes'}, 'lstm_motion'),
    ({'lstm_coords': 0}, 'lstm_coords'),
])
def test_model_config_rejects_bad_values(change, message):
    with pytest.raises(ValueError, match=message):
        tiny_config(**change)


def test_model_config_from_json_without_intent_pool_means_no_pooling():
    # checkpoints written before the field existed
    text = tiny_config(intent_pool=2).to_json().replace('"intent_pool": 2, ', '')
    assert 'intent_pool' not in text
    assert ModelConfig.from_json(text).intent_pool == 1


def test_model_config_from_json_without_lstm_input_kernel_means_lstm_kernel():
    text = tiny_config(lstm_input_kernel=1).to_json().replace('"lstm_input_kernel": 1, ', '')
    assert 'lstm_input_kernel' not in text
    config = ModelConfig.from_json(text)
    assert config.lstm_input_kernel == 0
    assert MultitaskNet(config).intent.cells[0].input_conv.kernel_size == (3, 3)
    assert MultitaskNet(tiny_config(lstm_input_kernel=1)).intent.cells[0].input_conv.kernel_size \
        == (1, 1)


def test_model_config_from_json_without_lstm_deep_input_kernel_means_lstm_kernel():
    text = tiny_config(lstm_deep_input_kernel=1).to_json()
    assert '"lstm_deep_input_kernel": 1, ' in text
    config = ModelConfig.from_json(text.replace('"lstm_deep_input_kernel": 1, ', ''))
    assert config.lstm_deep_input_kernel == 0
    assert [c.input_conv.kernel_size for c in MultitaskNet(config).intent.cells[1:]] == \
        [(3, 3)] * (len(config.lstm_hidden) - 1)
    deep = MultitaskNet(tiny_config(lstm_deep_input_kernel=1)).intent.cells
    assert [c.input_conv.kernel_size for c in deep] == \
        [(3, 3)] + [(1, 1)] * (len(deep) - 1)


def test_model_config_from_json_without_anchor_assignment_means_darknets():
    text = tiny_config(anchor_assignment='free').to_json()
    assert ModelConfig.from_json(text).anchor_assignment == 'free'
    text = text.replace('"anchor_assignment": "free", ', '')
    assert 'anchor_assignment' not in text
    assert ModelConfig.from_json(text).anchor_assignment == 'best'


def test_model_config_from_json_without_lstm_motion_means_the_maps_alone():
    text = tiny_config(lstm_motion=True).to_json()
    assert ModelConfig.from_json(text).lstm_motion is True
    text = text.replace('"lstm_motion": true, ', '')
    assert 'lstm_motion' not in text
    config = ModelConfig.from_json(text)
    assert config.lstm_motion is False and not MultitaskNet(config).intent.motion


def test_model_config_from_json_without_lstm_coords_means_no_coordinates():
    text = tiny_config(lstm_coords=True).to_json()
    assert ModelConfig.from_json(text).lstm_coords is True
    assert MultitaskNet(ModelConfig.from_json(text)).intent.coords
    text = text.replace('"lstm_coords": true, ', '')
    assert 'lstm_coords' not in text
    config = ModelConfig.from_json(text)
    assert config.lstm_coords is False and not MultitaskNet(config).intent.coords


def test_model_config_from_json_rejects_unknown_keys():
    with pytest.raises(ValueError, match='unknown model config keys'):
        ModelConfig.from_json('{"cfg_text": "", "colour": 1}')


def test_preset_paper_and_edge():
    paper, edge = preset('paper'), preset('edge', tap_layer=17)
    assert 'width=640' in paper.cfg_text and 'height=360' in paper.cfg_text
    assert paper.class_names == ('pedestrian', 'crosswalk', 'vehicle', 'traffic_light')
    assert (paper.tap_layer, paper.seq_len, len(paper.lstm_hidden)) == (18, 15, 3)
    assert edge.tap_layer == 17 and edge.name == 'edge'
    edge16 = preset('edge16')
    assert paper.intent_pool == edge.intent_pool == edge16.intent_pool == 1
    assert edge16.lstm_hidden == (20, 20, 20) and 'width=640' in edge16.cfg_text
    with pytest.raises(ValueError, match='unknown preset'):
        preset('huge')


def test_config_dir_prefers_environment(tmp_path, monkeypatch):
    assert config_dir() == REPO / 'config'
    (tmp_path / 'pedmtl-yolov2.cfg').write_text('[net]\n')
    monkeypatch.setenv('PEDMTL_CONFIG_DIR', str(tmp_path))
    assert config_dir() == tmp_path


def test_read_names_skips_blank_lines(tmp_path):
    path = tmp_path / 'x.names'
    path.write_text('a\n\n b \n')
    assert read_names(path) == ('a', 'b')
    with pytest.raises(ConfigError, match='cannot read class names'):
        read_names(tmp_path / 'absent.names')


def test_shipped_names_match_paper_classes():
    names = read_names(config_dir() / 'pedmtl-yolov2.names')
    assert names == preset('paper').class_names
    assert read_names(config_dir() / 'pedmtl-yolov2-edge.names') == names


def test_dds_profile_set_reads_either_fast_dds_variable():
    assert not dds_profile_set({}) and not dds_profile_set({'FASTRTPS_DEFAULT_PROFILES_FILE': ''})
    assert dds_profile_set({'FASTRTPS_DEFAULT_PROFILES_FILE': '/a.xml'})
    assert dds_profile_set({'FASTDDS_DEFAULT_PROFILES_FILE': '/b.xml'})
