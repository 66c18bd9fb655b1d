"""The reference data of the tests: ``$ROBOTSLICER_SHARED/data`` first, else the copies in ``tests/data``."""

from __future__ import annotations

import filecmp

import pytest
from conftest import TEST_DATA, data_folder, find_data, shared_root

COPIED = ("synthetic_vessel_pair", "dirlab_copd")


@pytest.mark.parametrize("name", COPIED)
def test_the_copies_in_the_repository_are_found_without_shared_data(name, monkeypatch, tmp_path):
    monkeypatch.setenv("ROBOTSLICER_SHARED", str(tmp_path))  # no data/ there
    assert find_data(name) == TEST_DATA / name


@pytest.mark.parametrize("name", COPIED)
def test_the_shared_copy_is_preferred_and_equals_the_repository_copy(name):
    shared = shared_root() / "data" / name
    if not shared.is_dir():
        pytest.skip(f"{shared} not present")
    assert find_data(name) == shared
    compare = filecmp.dircmp(shared, TEST_DATA / name)
    pending = [compare]
    while pending:
        node = pending.pop()
        assert not (node.left_only or node.right_only or node.diff_files or node.funny_files), node.report()
        _, mismatch, errors = filecmp.cmpfiles(node.left, node.right, node.common_files, shallow=False)
        assert not (mismatch or errors), (node.left, mismatch, errors)
        pending.extend(node.subdirs.values())


def test_the_non_commercial_pair_is_not_in_the_repository():
    assert not (TEST_DATA / "copd1_vessels").exists()


def test_missing_data_skips_naming_the_folder(monkeypatch, tmp_path):
    monkeypatch.setenv("ROBOTSLICER_SHARED", str(tmp_path))
    with pytest.raises(pytest.skip.Exception, match="copd1_vessels/ not found"):
        data_folder("copd1_vessels")
