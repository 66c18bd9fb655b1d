"""CT volumes: SimpleITK formats and DICOM series with their geometry, a non-identity direction matrix honoured,
NRRD written in LPS, bad files refused naming the file."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk  # noqa: N813
from scipy.spatial.transform import Rotation

from RobotSlicer.Logic import io

UID = "1.2.826.0.1.3680043.2.1125"
DIRECTION = Rotation.from_rotvec([0.1, -0.25, 0.4]).as_matrix()


def _image() -> sitk.Image:
    array = (np.arange(5 * 6 * 7).reshape(7, 6, 5) - 1000).astype(np.int16)
    image = sitk.GetImageFromArray(array)
    image.SetSpacing((0.7, 0.8, 2.5))
    image.SetOrigin((-100.0, 50.0, 20.0))
    image.SetDirection(DIRECTION.ravel())
    return image


@pytest.mark.parametrize("suffix", [".nrrd", ".nii.gz", ".mha"])
def test_volume_files_keep_array_and_oriented_geometry(tmp_path, suffix):
    path = tmp_path / f"ct{suffix}"
    sitk.WriteImage(_image(), str(path))
    volume = io.read_volume(path)
    np.testing.assert_array_equal(volume.array, sitk.GetArrayFromImage(_image()))
    assert volume.geometry.size == (5, 6, 7)
    ijk = np.array([[0, 0, 0], [4, 5, 6], [1.5, 0.25, 3.0]])
    reference = _image()
    expected = [reference.TransformContinuousIndexToPhysicalPoint(tuple(map(float, r))) for r in ijk]
    np.testing.assert_allclose(volume.geometry.index_to_world(ijk), expected, atol=1e-4)
    np.testing.assert_allclose(volume.geometry.world_to_index(expected), ijk, atol=1e-4)
    assert io.read_volume_geometry(path) == volume.geometry


def test_write_volume_states_lps_and_round_trips(tmp_path):
    volume = io.Volume.from_sitk(_image())
    path = io.write_volume(tmp_path / "out.nrrd", volume)
    assert b"space: left-posterior-superior" in path.read_bytes()[:600]
    back = io.read_volume(path)
    np.testing.assert_array_equal(back.array, volume.array)
    np.testing.assert_allclose(back.geometry.direction, volume.geometry.direction, atol=1e-12)
    assert list(tmp_path.iterdir()) == [path]


def test_dicom_series_folder(tmp_path):
    """A 4-slice CT series written slice by slice with its position and orientation tags reads back as one volume."""
    image = _image()
    d = np.asarray(image.GetDirection()).reshape(3, 3)
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    for k in range(4):
        slice_ = image[:, :, k]
        origin = image.TransformIndexToPhysicalPoint((0, 0, k))
        tags = {"0008|0060": "CT", "0020|000d": f"{UID}.1", "0020|000e": f"{UID}.2",
                "0020|0032": "\\".join(f"{v:.6f}" for v in origin),
                "0020|0037": "\\".join(f"{v:.6f}" for v in (*d[:, 0], *d[:, 1])),
                "0020|0013": str(k + 1), "0028|0030": "0.8\\0.7", "0018|0050": "2.5",
                "0008|0018": f"{UID}.3.{k + 1}"}
        for key, value in tags.items():
            slice_.SetMetaData(key, value)
        writer.SetFileName(str(tmp_path / f"slice{k}.dcm"))
        writer.Execute(slice_)
    volume = io.read_volume(tmp_path)
    np.testing.assert_array_equal(volume.array, sitk.GetArrayFromImage(image)[:4])
    np.testing.assert_allclose(volume.geometry.origin, image.GetOrigin(), atol=1e-4)
    np.testing.assert_allclose(np.reshape(volume.geometry.direction, (3, 3)), d, atol=1e-4)
    np.testing.assert_allclose(volume.geometry.spacing, (0.7, 0.8, 2.5), atol=1e-4)


def test_bad_volume_input_raises_naming_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="^--fixed-image: no such file"):
        io.read_volume(tmp_path / "none.nrrd", "--fixed-image")
    (tmp_path / "empty.nrrd").write_bytes(b"")
    with pytest.raises(ValueError, match=r"^ct: cannot read .*empty\.nrrd"):
        io.read_volume(tmp_path / "empty.nrrd", "ct")
    sitk.WriteImage(_image(), str(tmp_path / "full.nrrd"), False)
    (tmp_path / "cut.nrrd").write_bytes((tmp_path / "full.nrrd").read_bytes()[:-100])
    with pytest.raises(ValueError, match=r"^ct: cannot read .*cut\.nrrd"):
        io.read_volume(tmp_path / "cut.nrrd", "ct")
    with pytest.raises(ValueError, match=r"unsupported volume format '\.png'"):
        (tmp_path / "x.png").write_bytes(b"png")
        io.read_volume(tmp_path / "x.png")
    with pytest.raises(ValueError, match="headerless raw volume"):
        (tmp_path / "x.img").write_bytes(b"00")
        io.read_volume(tmp_path / "x.img")
    (tmp_path / "dicom").mkdir()
    with pytest.raises(ValueError, match="no DICOM series in folder"):
        io.read_volume(tmp_path / "dicom")
    with pytest.raises(ValueError, match="direction: expected an orthonormal"):
        io.ImageGeometry((2, 2, 2), (1, 1, 1), (0, 0, 0), (1, 0, 0, 0, 2, 0, 0, 0, 1))
    with pytest.raises(ValueError, match="cannot write a volume as '.vtk'"):
        io.write_volume(tmp_path / "v.vtk", io.Volume.from_sitk(_image()))
