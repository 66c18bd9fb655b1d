"""Transform files in ITK's resampling convention: a translation by +t is stored as -t, SimpleITK resampling with
the file moves image content by +t, and the transform read back moves landmarks by +t (.h5, .nrrd, affine .tfm)."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import SimpleITK as sitk  # noqa: N813
from scipy.spatial.transform import Rotation

from RobotSlicer.Logic import io
from RobotSlicer.Logic.transforms import AffineTransform

T = np.array([6.0, -4.0, 10.0])  # mm: whole voxels of the 2 mm grid below
GRID = io.ImageGeometry((24, 20, 28), (2.0, 2.0, 2.0), (-24.0, -20.0, -28.0))
BLOB = np.array([-4.0, 2.0, -6.0])  # moving-image position of a bright blob, mm LPS


def _translation_field() -> io.DisplacementField:
    return io.DisplacementField.from_inverse(lambda y: y - T, GRID)


def _moving_image() -> sitk.Image:
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in GRID.size], indexing="ij"), -1).reshape(-1, 3)
    world = GRID.index_to_world(idx)
    values = np.exp(-np.sum((world - BLOB) ** 2, axis=1) / (2 * 3.0**2))
    array = values.reshape(GRID.size).transpose(2, 1, 0)
    return io.Volume(array, GRID).to_sitk()


def _centroid(image: sitk.Image) -> np.ndarray:
    array = sitk.GetArrayFromImage(image)
    k, j, i = np.nonzero(array > 0.05)
    w = array[k, j, i]
    return GRID.index_to_world(np.stack([i, j, k], 1)).T @ w / w.sum()


def _resampled(itk_transform) -> sitk.Image:
    moving = _moving_image()
    return sitk.Resample(moving, moving, itk_transform, sitk.sitkLinear, 0.0, sitk.sitkFloat64)


@pytest.mark.parametrize("suffix", [".h5", ".nrrd"])
def test_translation_field_holds_minus_t_moves_images_and_landmarks_by_plus_t(tmp_path, suffix):
    path = io.write_transform(tmp_path / f"transform{suffix}", _translation_field())
    if suffix == ".nrrd":
        raw = sitk.ReadImage(str(path))
        header = path.read_bytes()[:1000].split(b"\n\n")[0].decode()
        assert "space: left-posterior-superior" in header and "kinds: vector domain domain domain" in header
        assert raw.GetMetaData("intent_code") == "1006"
        assert raw.GetMetaData("displacement field type") == "resampling"
        itk = sitk.DisplacementFieldTransform(sitk.Cast(raw, sitk.sitkVectorFloat64))
    else:
        itk = sitk.ReadTransform(str(path))
        assert itk.GetName() == "DisplacementFieldTransform"
        raw = sitk.DisplacementFieldTransform(itk).GetDisplacementField()
    np.testing.assert_array_equal(sitk.GetArrayFromImage(raw).reshape(-1, 3), np.tile(-T, (np.prod(GRID.size), 1)))
    assert np.allclose(raw.GetOrigin(), GRID.origin) and np.allclose(raw.GetSpacing(), GRID.spacing)

    np.testing.assert_allclose(_centroid(_resampled(itk)), BLOB + T, atol=1e-6)  # image content moves by +t

    back = io.read_transform(path)
    assert isinstance(back, io.DisplacementField)
    landmarks = np.array([[0.0, 0.0, 0.0], [-4.0, 2.0, -6.0], [3.3, -1.7, 5.1]])
    np.testing.assert_allclose(back.transform_points(landmarks), landmarks + T, atol=1e-9)
    np.testing.assert_allclose(back.inverse_points(landmarks + T), landmarks, atol=1e-9)


def test_affine_tfm_holds_the_inverse_and_moves_images_and_landmarks_forward(tmp_path):
    path = io.write_transform(tmp_path / "affine.tfm", AffineTransform(np.eye(3), T))
    itk = sitk.ReadTransform(str(path))
    np.testing.assert_allclose(itk.GetParameters(), [1, 0, 0, 0, 1, 0, 0, 0, 1, *(-T)])
    np.testing.assert_allclose(_centroid(_resampled(itk)), BLOB + T, atol=1e-6)
    back = io.read_transform(path)
    assert isinstance(back, AffineTransform)
    np.testing.assert_allclose(back.transform_points(np.array([BLOB])), [BLOB + T])


@pytest.mark.parametrize("suffix", [".tfm", ".h5", ".txt", ".mat"])
def test_general_affine_round_trip_and_itk_point_mapping(tmp_path, suffix):
    rot = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    phi = AffineTransform(rot @ np.diag([1.1, 0.9, 1.05]), np.array([5.0, -3.0, 12.0]))
    path = io.write_transform(tmp_path / f"a{suffix}", phi)
    itk = sitk.ReadTransform(str(path))
    x = np.array([[10.0, -20.0, 30.0], [-5.0, 7.0, 1.0]])
    y = np.asarray(phi.transform_points(x))
    np.testing.assert_allclose([itk.TransformPoint(tuple(p)) for p in y], x, atol=1e-9)  # ITK maps fixed -> moving
    back = io.read_transform(path)
    np.testing.assert_allclose(back.matrix.numpy(), phi.matrix.numpy(), atol=1e-12)
    np.testing.assert_allclose(back.translation.numpy(), phi.translation.numpy(), atol=1e-12)


def test_points_without_preimage_in_the_field_are_reported(caplog):
    """Near the grid's +t edge, x + t leaves the grid where u = 0: no fixed point; the closest iterate and a warning."""
    field = _translation_field()
    edge = GRID.index_to_world(np.array([[23.0, 10.0, 27.0], [10.0, 10.0, 10.0]]))
    with caplog.at_level(logging.WARNING):
        mapped = field.transform_points(edge)
    assert "1 of 2 points have no exact preimage" in caplog.text
    np.testing.assert_allclose(mapped[1], edge[1] + T)


def test_rotated_grid_field_interpolates_like_itk_and_inverts(tmp_path):
    """Non-identity direction, a smooth non-linear field: our u and phi^-1 equal SimpleITK's, phi inverts it."""
    direction = Rotation.from_rotvec([0.2, 0.4, -0.3]).as_matrix()
    grid = io.ImageGeometry((12, 10, 14), (3.0, 2.5, 2.0), (5.0, -10.0, 20.0), direction.ravel())
    center = grid.index_to_world(np.array([[5.5, 4.5, 6.5]]))[0]
    field = io.DisplacementField.from_inverse(
        lambda y: y + 2.0 * np.sin((y - center) / 9.0) + np.array([1.0, -0.5, 0.25]), grid)
    path = io.write_transform(tmp_path / "field.h5", field)
    itk = sitk.ReadTransform(str(path))
    rng = np.random.default_rng(0)
    y = grid.index_to_world(rng.uniform(-0.4, np.array(grid.size) - 0.6, size=(200, 3)))
    expected = np.array([itk.TransformPoint(tuple(p)) for p in y])
    np.testing.assert_allclose(field.inverse_points(y), expected, atol=1e-9)
    np.testing.assert_allclose(io.read_transform(path).inverse_points(y), expected, atol=1e-9)
    inner = grid.index_to_world(rng.uniform(3, np.array(grid.size) - 4, size=(200, 3)))  # |u| < 3.3 mm from edges
    np.testing.assert_allclose(field.transform_points(field.inverse_points(inner)), inner, atol=1e-5)
    far = np.array([[1e4, 1e4, 1e4]])
    np.testing.assert_allclose(field.inverse_points(far), far)  # zero displacement off the grid, as ITK
    assert np.allclose(itk.TransformPoint(tuple(far[0])), far[0])


def _raw_nrrd(path, extra_lines: str) -> None:
    header = (f"NRRD0004\ntype: double\ndimension: 4\n{extra_lines}\nsizes: 3 2 2 2\n"
              "space directions: none (1,0,0) (0,1,0) (0,0,1)\nkinds: vector domain domain domain\n"
              "endian: little\nencoding: raw\nspace origin: (0,0,0)\n\n")
    vectors = np.tile([1.0, 2.0, 3.0], 8)
    path.write_bytes(header.encode() + vectors.astype("<f8").tobytes())


def test_nrrd_header_space_frame_and_type_are_checked(tmp_path):
    _raw_nrrd(tmp_path / "lps.nrrd", "space: left-posterior-superior")
    np.testing.assert_array_equal(io.read_transform(tmp_path / "lps.nrrd").vectors[0, 0, 0], [1, 2, 3])
    _raw_nrrd(tmp_path / "ras.nrrd", "space: right-anterior-superior")
    np.testing.assert_array_equal(io.read_transform(tmp_path / "ras.nrrd").vectors[0, 0, 0], [-1, -2, 3])
    _raw_nrrd(tmp_path / "frame.nrrd", "space: left-posterior-superior\nmeasurement frame: (0,1,0) (1,0,0) (0,0,1)")
    with pytest.raises(ValueError, match=r"^tf: .*frame\.nrrd has a measurement frame .* not the identity"):
        io.read_transform(tmp_path / "frame.nrrd", "tf")
    _raw_nrrd(tmp_path / "eye.nrrd", "space: left-posterior-superior\nmeasurement frame: (1,0,0) (0,1,0) (0,0,1)")
    assert io.read_transform(tmp_path / "eye.nrrd").vectors.shape == (2, 2, 2, 3)
    _raw_nrrd(tmp_path / "model.nrrd", "space: left-posterior-superior\ndisplacement field type:=modeling")
    with pytest.raises(ValueError, match="model.nrrd is a 'modeling' displacement field"):
        io.read_transform(tmp_path / "model.nrrd")


def test_bad_transform_files_raise_naming_the_file_and_failed_writes_leave_nothing(tmp_path):
    with pytest.raises(FileNotFoundError, match="^tf: no such file"):
        io.read_transform(tmp_path / "none.h5", "tf")
    (tmp_path / "empty.h5").write_bytes(b"")
    with pytest.raises(ValueError, match=r"^tf: cannot read .*empty\.h5"):
        io.read_transform(tmp_path / "empty.h5", "tf")
    path = io.write_transform(tmp_path / "f.nrrd", _translation_field())
    truncated = tmp_path / "truncated.nrrd"
    truncated.write_bytes(path.read_bytes()[:-200])
    with pytest.raises(ValueError, match=r"^tf: cannot read .*truncated\.nrrd"):
        io.read_transform(truncated, "tf")
    with pytest.raises(ValueError, match="unsupported transform format '.xyz'"):
        io.read_transform(path.rename(tmp_path / "f.xyz"))
    sub = tmp_path / "out"
    with pytest.raises(ValueError, match="cannot write a displacement field as '.tfm'"):
        io.write_transform(sub / "f.tfm", _translation_field())
    with pytest.raises(ValueError, match="vectors: NaN"):
        io.DisplacementField(GRID, np.full((*reversed(GRID.size), 3), np.nan))
    sub.mkdir(exist_ok=True)
    with pytest.raises(RuntimeError), io.atomic_output(sub / "g.nrrd") as tmp:  # crash after SimpleITK wrote
        sitk.WriteImage(sitk.Image([2, 2, 2], sitk.sitkFloat32), str(tmp))
        raise RuntimeError("disk full")
    assert list(sub.iterdir()) == []
