"""Cloud and landmark files: formats, coordinate systems (LPS inside, RAS converted), atomic writes."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import vtk
from vtk.util.numpy_support import numpy_to_vtk

from RobotSlicer.Logic import VesselCloud, io


@pytest.fixture
def cloud():
    rng = np.random.default_rng(0)
    return VesselCloud(rng.normal(size=(50, 3)) * 40, radius=rng.uniform(0.5, 5, 50))


def test_vtk_round_trip_states_lps(cloud, tmp_path):
    path = io.write_cloud(tmp_path / "c.vtk", cloud)
    assert b"SPACE=LPS" in path.read_bytes()[:200]
    back = io.read_cloud(path)
    np.testing.assert_allclose(back.points, cloud.points)
    np.testing.assert_allclose(back.radius, cloud.radius)
    assert not list(tmp_path.glob(".*tmp"))


def test_vtk_in_ras_is_converted_to_lps(tmp_path):
    pts = np.array([[10.0, 20.0, 30.0], [-1.0, 2.0, -3.0]])
    poly = vtk.vtkPolyData()
    points = vtk.vtkPoints()
    points.SetData(numpy_to_vtk(pts, deep=True))
    poly.SetPoints(points)
    writer = vtk.vtkPolyDataWriter()
    writer.SetFileName(str(tmp_path / "ras.vtk"))
    writer.SetInputData(poly)
    writer.SetHeader("model SPACE=RAS")
    writer.Write()
    np.testing.assert_allclose(io.read_cloud(tmp_path / "ras.vtk").points, pts * [-1, -1, 1])


def test_csv_and_npz_clouds_in_both_systems(cloud, tmp_path):
    (tmp_path / "ras.csv").write_text("r,a,s,radius\n1,2,3,0.5\n-4,5,6,1.5\n")
    c = io.read_cloud(tmp_path / "ras.csv")
    np.testing.assert_allclose(c.points, [[-1, -2, 3], [4, -5, 6]])
    np.testing.assert_allclose(c.radius, [0.5, 1.5])
    back = io.read_cloud(io.write_cloud(tmp_path / "c.npz", cloud))
    np.testing.assert_allclose(back.points, cloud.points)
    np.savez(tmp_path / "ras.npz", points=cloud.points, coordinate_system="RAS")
    np.testing.assert_allclose(io.read_cloud(tmp_path / "ras.npz").points, cloud.points * [-1, -1, 1])


def test_landmarks_csv_labels_and_ras(tmp_path):
    (tmp_path / "ras.csv").write_text("label,r,a,s\nA,1,2,3\nB,4,5,6\n")
    labels, pts = io.read_landmarks(tmp_path / "ras.csv")
    assert labels == ["A", "B"]
    np.testing.assert_allclose(pts, [[-1, -2, 3], [-4, -5, 6]])
    (tmp_path / "plain.csv").write_text("l,p,s\n1,2,3\n")
    assert io.read_landmarks(tmp_path / "plain.csv")[0] == ["1"]
    out = io.write_landmarks(tmp_path / "out.csv", labels, pts)
    assert out.read_text().splitlines()[0] == "label,l,p,s"
    np.testing.assert_allclose(io.read_landmarks(out)[1], pts)


def test_shared_authors_cloud_reads_with_a_warning(shared, caplog):
    with caplog.at_level(logging.WARNING):
        c = io.read_cloud(shared / "data" / "synthetic_vessel_pair" / "synth_source.vtk")
    assert len(c) == 30000 and c.weights is not None and "pointfea" in c.arrays
    assert "does not state its coordinate system" in caplog.text


def test_bad_files_raise_naming_the_argument(tmp_path):
    with pytest.raises(FileNotFoundError, match="^--moving: no such file"):
        io.read_cloud(tmp_path / "nope.vtk", "--moving")
    (tmp_path / "c.ply").write_text("ply")
    with pytest.raises(ValueError, match="^cloud: unsupported cloud format"):
        io.read_cloud(tmp_path / "c.ply", "cloud")
    (tmp_path / "bad.csv").write_text("x,y,z\n1,2,3\n")
    with pytest.raises(ValueError, match="^lm: cannot read .*l,p,s"):
        io.read_landmarks(tmp_path / "bad.csv", "lm")
    (tmp_path / "text.csv").write_text("l,p,s\n1,two,3\n")
    with pytest.raises(ValueError, match="non-numeric"):
        io.read_landmarks(tmp_path / "text.csv")


def test_failed_write_leaves_no_file(tmp_path):
    with pytest.raises(RuntimeError), io.atomic_output(tmp_path / "report.json") as tmp:
        tmp.write_text("{partial")
        raise RuntimeError("crash")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="^labels"):
        io.write_landmarks(tmp_path / "lm.csv", ["a"], np.zeros((2, 3)))
    assert list(tmp_path.iterdir()) == []
