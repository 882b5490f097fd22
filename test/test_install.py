"""The colcon install the node tests run is the source as it is now."""

import pytest
from ros_harness import INSTALL, NODE, REPO


@pytest.mark.skipif(not NODE.exists(), reason='no colcon install (make install)')
def test_install_matches_the_source_files():
    site = next((INSTALL / 'lib').glob('python3*/site-packages'))
    stale = []
    for source in (REPO / 'pedmtl_ros').rglob('*'):
        if source.is_file() and source.suffix in ('.py', '.safetensors'):
            installed = site / source.relative_to(REPO)
            if not installed.is_file() or installed.read_bytes() != source.read_bytes():
                stale.append(str(source.relative_to(REPO)))
    for folder in ('config', 'launch'):
        for source in (REPO / folder).iterdir():
            installed = INSTALL / 'share' / 'pedmtl_ros' / folder / source.name
            if not installed.is_file() or installed.read_bytes() != source.read_bytes():
                stale.append(str(source.relative_to(REPO)))
    assert not stale, ('the colcon install is stale (run make install, or make test, which '
                       f'rebuilds first): {", ".join(sorted(stale))}')
