"""Darknet cfg parsing."""

from conftest import shared_file
from pedmtl_ros.errors import ConfigError
from pedmtl_ros.model.darknet_cfg import parse_cfg_text, read_cfg
import pytest


def test_parse_cfg_text_reads_sections_options_and_comments():
    sections = parse_cfg_text('# c\n[net]\nwidth = 64 ; x\nheight=32\n\n[maxpool]\nsize=2\n',
                              'x.cfg')
    assert [s.kind for s in sections] == ['net', 'maxpool']
    assert sections[0].get_int('width') == 64
    assert sections[1].line == 6
    assert sections[1].get_int('stride', 1) == 1


def test_parse_cfg_text_counts_layers_of_shared_yolov2_voc():
    text, sections = read_cfg(shared_file('data', 'darknet', 'yolov2-voc.cfg'))
    want = sum(1 for line in text.splitlines() if line.strip() == '[convolutional]')
    assert sum(s.kind == 'convolutional' for s in sections) == want
    region = sections[-1]
    assert region.kind == 'region'
    assert len(region.get_floats('anchors')) == 2 * region.get_int('num')


@pytest.mark.parametrize('text,message', [
    ('[convolutional]\nfilters=1\n', 'first section must be'),
    ('width=3\n[net]\n', 'option before'),
    ('[net\nwidth=3\n', 'malformed section header'),
    ('[net]\nwidth\n', 'expected key=value'),
    ('[net]\n[yolo]\n', 'unsupported layer type'),
])
def test_parse_cfg_text_rejects_malformed(text, message):
    with pytest.raises(ConfigError, match=message) as info:
        parse_cfg_text(text, 'bad.cfg')
    assert str(info.value).startswith('bad.cfg')
    assert '\n' not in str(info.value)


def test_section_get_int_names_bad_value():
    section = parse_cfg_text('[net]\nwidth=abc\n', 'w.cfg')[0]
    with pytest.raises(ConfigError, match=r"w.cfg:1 \[net\]: option width='abc'"):
        section.get_int('width')
    with pytest.raises(ConfigError, match="missing required option 'height'"):
        section.get_int('height')


def test_read_cfg_reports_missing_file(tmp_path):
    with pytest.raises(ConfigError, match='cannot read cfg'):
        read_cfg(tmp_path / 'absent.cfg')
