"""DIR-Lab COPDGene: landmark loader against the published initial TRE, original file forms, raw .img volumes,
orientation of the grid, and the ``robotslicer evaluate`` command."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import SimpleITK as sitk  # noqa: N813

from RobotSlicer.Logic import io
from RobotSlicer.Logic.app.cli import main
from RobotSlicer.Logic.outputs.evaluation import tre_stats

CASES = list(io.DIRLAB_COPD)


def _pair(folder, case, **geometry_options):
    grid = io.dirlab_geometry(case, **geometry_options)
    _, inhale = io.read_landmarks(folder / f"{case}_300_iBH_xyz_r1.txt", geometry=grid)
    _, exhale = io.read_landmarks(folder / f"{case}_300_eBH_xyz_r1.txt", geometry=grid)
    return exhale, inhale


@pytest.mark.parametrize("case", CASES)
def test_loader_reproduces_the_published_initial_tre(dirlab_folder, case):
    """Castillo et al. 2013, Table 1: mean (sd) of the 300 pair distances before registration, to 0.01 mm."""
    exhale, inhale = _pair(dirlab_folder, case)
    assert exhale.shape == inhale.shape == (300, 3)
    stats = tre_stats(exhale, inhale)
    published = io.DIRLAB_COPD[case]
    assert abs(stats["mean"] - published.initial_tre_mean) < 0.005 + 1e-9
    assert abs(stats["std"] - published.initial_tre_std) < 0.005 + 1e-9


def test_the_published_table_uses_dirlab_three_decimal_spacing(dirlab_folder):
    """With the scanners' exact pixel spacing (0.644531 mm), copd2's mean misses the published 21.79 mm."""
    exhale, inhale = _pair(dirlab_folder, "copd2", dicom_spacing=True)
    assert abs(tre_stats(exhale, inhale)["mean"] - 21.79) > 0.01


def test_original_format_files_give_the_integer_files_points(dirlab_folder):
    folder = dirlab_folder
    grid = io.dirlab_geometry("copd1")
    original = folder / "original_format" / "copd1_300_eBH_xyz_r1.txt"
    assert original.read_text().startswith(" 194.000000\t 257.000000\t 7.000000\t")
    for phase in ("eBH", "iBH"):
        a = io.read_landmarks(folder / "original_format" / f"copd1_300_{phase}_xyz_r1.txt", geometry=grid)
        b = io.read_landmarks(folder / f"copd1_300_{phase}_xyz_r1.txt", geometry=grid)
        assert a[0] == b[0]
        np.testing.assert_array_equal(a[1], b[1])


def test_dirlab_indices_are_one_based_and_the_slice_axis_points_to_the_feet(tmp_path):
    grid = io.dirlab_geometry("copd1")
    (tmp_path / "lm.txt").write_text("1\t1\t1\n512\t512\t121\n11\t21\t2\n")
    _, pts = io.read_landmarks(tmp_path / "lm.txt", geometry=grid)
    # first voxel: patient right, anterior, most cranial slice; +i -> Left, +j -> Posterior, +k -> Inferior (LPS)
    np.testing.assert_allclose(pts, [[0, 0, 300.0], [511 * 0.625, 511 * 0.625, 0.0], [6.25, 12.5, 297.5]])
    out = io.write_landmarks(tmp_path / "back.txt", ["a", "b", "c"], pts, geometry=grid)
    assert out.read_text() == "1\t1\t1\n512\t512\t121\n11\t21\t2\n"


def test_raw_image_layout_and_geometry_match_simpleitk(tmp_path):
    """i fastest, then j, then k, int16 little endian; the grid's index -> world map is SimpleITK's."""
    grid = io.dirlab_like_geometry(5, (0.7, 0.7, 2.5), in_plane=6)
    values = np.arange(6 * 6 * 5, dtype="<i2") - 100
    values.tofile(tmp_path / "small.img")
    volume = io.read_dirlab_image(tmp_path / "small.img", geometry=grid)
    assert volume.array.dtype == np.int16 and volume.array.shape == (5, 6, 6)
    assert volume.array[2, 3, 4] == values[4 + 6 * 3 + 36 * 2]
    image = volume.to_sitk()
    assert image.GetPixel(4, 3, 2) == volume.array[2, 3, 4]
    ijk = np.array([[0, 0, 0], [5, 4, 3], [1.5, 2.25, 0.5]])
    expected = [image.TransformContinuousIndexToPhysicalPoint(tuple(map(float, r))) for r in ijk]
    np.testing.assert_allclose(grid.index_to_world(ijk), expected)
    np.testing.assert_allclose(grid.world_to_index(grid.index_to_world(ijk)), ijk)


def test_raw_image_with_the_wrong_size_is_refused_naming_the_file(tmp_path):
    path = tmp_path / "copd1_eBHCT.img"
    with open(path, "wb") as fh:  # a sparse file one slice short of copd1
        fh.truncate(2 * 512 * 512 * 120)
    with pytest.raises(ValueError, match=r"copd1_eBHCT\.img has 62914560 bytes, but a 512 x 512 x 121"):
        io.read_dirlab_image(path, "copd1")
    with pytest.raises(ValueError, match="unknown DIR-Lab COPD case 'copd11'"):
        io.read_dirlab_image(path, "copd11")
    with open(path, "wb") as fh:
        fh.truncate(2 * 512 * 512 * 121)
    volume = io.read_dirlab_image(path, "copd1")
    assert volume.array.shape == (121, 512, 512) and volume.geometry == io.dirlab_geometry("copd1")


def test_dirlab_landmarks_need_a_geometry(dirlab_folder, tmp_path, capsys):
    """The library names its argument and how to get the grid; the command names its flags."""
    from RobotSlicer.Logic.app.cli import main

    path = dirlab_folder / "copd1_300_iBH_xyz_r1.txt"
    with pytest.raises(ValueError, match=r"^lm: .*DIR-Lab voxel indices.*dirlab_geometry\('copdN'\)"):
        io.read_landmarks(path, "lm")
    other = dirlab_folder / "copd1_300_eBH_xyz_r1.txt"
    assert main(["evaluate", "--moving-landmarks", str(other), "--fixed-landmarks", str(path)]) == 2
    err = capsys.readouterr().err
    assert "--moving-landmarks:" in err and "(--dirlab-case copdN or --moving-image)" in err
    assert main(["evaluate", "--dirlab-folder", str(tmp_path)]) == 2
    assert "--dirlab-folder: no copdN_300_eBH_xyz_r1.txt" in capsys.readouterr().err


def test_evaluate_command_prints_the_initial_tre(dirlab_folder, capsys):
    folder = dirlab_folder
    args = ["evaluate", "--moving-landmarks", str(folder / "copd4_300_eBH_xyz_r1.txt"),
            "--fixed-landmarks", str(folder / "copd4_300_iBH_xyz_r1.txt"), "--dirlab-case", "copd4"]
    assert main(args) == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result["tre_mm"]) == {"mean", "std", "p25", "median", "p75", "max"}
    assert round(result["tre_mm"]["mean"], 2) == 29.58 and result["n_landmarks"] == 300
    assert main([*args, "--snap-to-voxel"]) == 0  # integer indices are voxel centres already
    assert json.loads(capsys.readouterr().out)["tre_mm"] == result["tre_mm"]


def test_evaluate_snaps_to_the_fixed_image_voxels(tmp_path, capsys):
    """--fixed-image gives the grid: 2 mm voxels, a 0.7 mm offset is rounded away, 1.2 mm becomes 2 mm."""
    image = sitk.Image([10, 10, 10], sitk.sitkInt16)
    image.SetSpacing((2.0, 2.0, 2.0))
    sitk.WriteImage(image, str(tmp_path / "fixed.nrrd"))
    io.write_landmarks(tmp_path / "fixed.csv", ["a", "b"], np.array([[4.0, 4.0, 4.0], [6.0, 6.0, 6.0]]))
    io.write_landmarks(tmp_path / "moving.fcsv", ["a", "b"], np.array([[4.7, 4.0, 4.0], [6.0, 7.2, 6.0]]))
    args = ["evaluate", "--moving-landmarks", str(tmp_path / "moving.fcsv"),
            "--fixed-landmarks", str(tmp_path / "fixed.csv"), "--fixed-image", str(tmp_path / "fixed.nrrd")]
    assert main(args) == 0
    assert json.loads(capsys.readouterr().out)["tre_mm"]["max"] == pytest.approx(1.2)
    assert main([*args, "--snap-to-voxel"]) == 0
    tre = json.loads(capsys.readouterr().out)["tre_mm"]
    assert tre["mean"] == pytest.approx(1.0) and tre["max"] == pytest.approx(2.0)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ([], "--moving-landmarks: .*DIR-Lab voxel indices"),
        (["--dirlab-case", "copd1", "--fixed-landmarks-short"], "--fixed-landmarks: 2 landmarks, but"),
        (["--snap-to-voxel", "--csv"], "--snap-to-voxel: needs the fixed image grid"),
        (["--dirlab-case", "copd99"], "--dirlab-case"),
        (["--dirlab-case", "copd1", "--moving-image", "ct.nrrd"], "--dirlab-case: give either"),
        (["--fixed-image", "missing.nrrd"], "--fixed-image: no such file"),
    ],
)
def test_evaluate_bad_input_exits_2_with_one_line(dirlab_folder, tmp_path, capsys, extra, message):
    folder = dirlab_folder
    moving, fixed = folder / "copd1_300_eBH_xyz_r1.txt", folder / "copd1_300_iBH_xyz_r1.txt"
    if "--fixed-landmarks-short" in extra:
        extra.remove("--fixed-landmarks-short")
        fixed = tmp_path / "short.txt"
        fixed.write_text("1\t2\t3\n4\t5\t6\n")
    if "--csv" in extra:
        extra.remove("--csv")
        moving = fixed = io.write_landmarks(tmp_path / "a.csv", ["a"], np.zeros((1, 3)))
    assert main(["evaluate", "--moving-landmarks", str(moving), "--fixed-landmarks", str(fixed), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert re.search(message, err[0]), err
