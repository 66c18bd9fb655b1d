"""Cloud and landmark files: formats, coordinate systems (LPS inside, RAS converted), arrays kept, atomic writes."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import vtk
from vtk.util.numpy_support import numpy_to_vtk, vtk_to_numpy

from RobotSlicer.Logic import VesselCloud, io
from RobotSlicer.Logic.io.files import full_suffix

CLOUD_FORMATS = [".vtk", ".vtp", ".csv", ".npz"]
LANDMARK_FORMATS = [".csv", ".fcsv", ".mrk.json"]


@pytest.fixture
def cloud():
    rng = np.random.default_rng(0)
    n = 50
    return VesselCloud(rng.normal(size=(n, 3)) * 40, radius=rng.uniform(0.5, 5, n), weights=rng.uniform(0, 1, n),
                       arrays={"val": rng.normal(size=n), "hevec0": rng.normal(size=(n, 3)),
                               "ChestRegionChestType": rng.integers(0, 1000, n).astype(np.uint16)})


def _raw_points(path):
    """Coordinates exactly as stored in the file, with the system it states."""
    suffix = full_suffix(path)
    if suffix == ".npz":
        data = np.load(path)
        return data["points"], str(data["coordinate_system"])
    if suffix == ".csv":
        header = path.read_text().splitlines()[0].split(",")
        table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        return table[:, :3], "".join(header[:3]).upper()
    reader = vtk.vtkPolyDataReader() if suffix == ".vtk" else vtk.vtkXMLPolyDataReader()
    reader.SetFileName(str(path))
    reader.Update()
    out = reader.GetOutput()
    system = (reader.GetHeader().split("SPACE=")[1][:3] if suffix == ".vtk"
              else out.GetFieldData().GetAbstractArray("SPACE").GetValue(0))
    return vtk_to_numpy(out.GetPoints().GetData()), system


@pytest.mark.parametrize("suffix", CLOUD_FORMATS)
@pytest.mark.parametrize("system", ["LPS", "RAS"])
def test_cloud_round_trip_is_exact_states_its_system_and_keeps_every_array(cloud, tmp_path, suffix, system):
    path = io.write_cloud(tmp_path / f"c{suffix}", cloud, coordinate_system=system)
    raw, stated = _raw_points(path)
    assert stated == system
    np.testing.assert_array_equal(raw, cloud.points * ([-1, -1, 1] if system == "RAS" else 1))
    back = io.read_cloud(path)
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_array_equal(back.radius, cloud.radius)
    np.testing.assert_array_equal(back.weights, cloud.weights)
    assert set(back.arrays) == set(cloud.arrays)
    for key, values in cloud.arrays.items():
        np.testing.assert_array_equal(back.arrays[key], values)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary left


def test_vtk_written_by_slicer_in_ras_is_converted_to_lps(tmp_path):
    pts = np.array([[10.0, 20.0, 30.0], [-1.0, 2.0, -3.0]])
    poly = vtk.vtkPolyData()
    points = vtk.vtkPoints()
    points.SetData(numpy_to_vtk(pts, deep=True))
    poly.SetPoints(points)
    writer = vtk.vtkPolyDataWriter()
    writer.SetFileName(str(tmp_path / "ras.vtk"))
    writer.SetInputData(poly)
    writer.SetHeader("3D Slicer output. SPACE=RAS")
    writer.Write()
    np.testing.assert_array_equal(io.read_cloud(tmp_path / "ras.vtk").points, pts * [-1, -1, 1])


def test_csv_and_npz_clouds_in_both_systems(cloud, tmp_path):
    (tmp_path / "ras.csv").write_text("r,a,s,radius\n1,2,3,0.5\n-4,5,6,1.5\n")
    c = io.read_cloud(tmp_path / "ras.csv")
    np.testing.assert_allclose(c.points, [[-1, -2, 3], [4, -5, 6]])
    np.testing.assert_allclose(c.radius, [0.5, 1.5])
    np.savez(tmp_path / "ras.npz", points=cloud.points, coordinate_system="RAS")
    np.testing.assert_array_equal(io.read_cloud(tmp_path / "ras.npz").points, cloud.points * [-1, -1, 1])


def _cip_particles(path, spacing=(0.6, 0.6, 0.8)):
    """A particles file as the Chest Imaging Platform writes it (no SPACE header, a 'spacing' field)."""
    rng = np.random.default_rng(1)
    n = 40
    arrays = {"scale": np.r_[2.0, 20.0, rng.uniform(0.5, 4, n - 2)].astype(np.float32),
              "val": rng.normal(size=n).astype(np.float32),
              "ChestRegionChestType": np.full(n, (3 << 8) + 2, dtype=np.uint16)}
    for k in range(3):
        arrays[f"hevec{k}"] = rng.normal(size=(n, 3)).astype(np.float32)
        arrays[f"h{k}"] = rng.normal(size=n).astype(np.float32)
    poly = vtk.vtkPolyData()
    points = vtk.vtkPoints()
    points.SetData(numpy_to_vtk(rng.normal(size=(n, 3)) * 50, deep=True))
    poly.SetPoints(points)
    for key, values in arrays.items():
        arr = numpy_to_vtk(values, deep=True)
        arr.SetName(key)
        poly.GetPointData().AddArray(arr)
    if spacing is not None:
        field = numpy_to_vtk(np.array([spacing], dtype=np.float64), deep=True)
        field.SetName("spacing")
        poly.GetFieldData().AddArray(field)
    writer = vtk.vtkPolyDataWriter()
    writer.SetFileName(str(path))
    writer.SetInputData(poly)
    writer.SetFileTypeToBinary()
    writer.Write()
    return arrays


def test_cip_particles_radius_from_scale_and_arrays_kept(tmp_path, caplog):
    arrays = _cip_particles(tmp_path / "particles.vtk", spacing=(0.625, 0.625, 0.625))
    with caplog.at_level(logging.WARNING):
        c = io.read_cloud(tmp_path / "particles.vtk")
    assert "does not state its coordinate system; reading it as LPS" in caplog.text
    # CIP vessel_radius_from_sigma: sqrt(2) (sqrt((s h)^2 + (s0 h)^2) - s0 h / 2), s0 = 1/(2 sqrt 2); s = 2, h = 0.625
    assert c.radius[0] == pytest.approx(1.6389258270431342, rel=1e-7)
    assert c.radius[1] / (np.sqrt(2) * 20 * 0.625) == pytest.approx(1.0, abs=0.01)  # large scales: sqrt(2) s h
    assert set(c.arrays) == set(arrays)
    assert c.arrays["hevec0"].shape == (40, 3) and c.arrays["ChestRegionChestType"].dtype == np.uint16
    for suffix in CLOUD_FORMATS:
        back = io.read_cloud(io.write_cloud(tmp_path / f"out{suffix}", c))
        np.testing.assert_array_equal(back.radius, c.radius)
        for key, values in arrays.items():
            np.testing.assert_array_equal(back.arrays[key], values)


def test_cip_spacing_enters_through_its_geometric_mean_and_has_a_default(tmp_path, caplog):
    _cip_particles(tmp_path / "aniso.vtk", spacing=(0.6, 0.6, 0.8))
    _cip_particles(tmp_path / "none.vtk", spacing=None)
    h = (0.6 * 0.6 * 0.8) ** (1 / 3)
    scale = io.read_cloud(tmp_path / "aniso.vtk").arrays["scale"]
    np.testing.assert_allclose(io.read_cloud(tmp_path / "aniso.vtk").radius, io.cip_vessel_radius(scale, h))
    with caplog.at_level(logging.WARNING):
        radius = io.read_cloud(tmp_path / "none.vtk").radius
    assert "without a 'spacing' field" in caplog.text
    np.testing.assert_allclose(radius, io.cip_vessel_radius(scale, 0.625))


@pytest.mark.parametrize("suffix", CLOUD_FORMATS)
def test_shared_synthetic_clouds_load_with_arrays_and_round_trip(data, tmp_path, suffix, caplog):
    folder = data("synthetic_vessel_pair")
    for name in ("synth_source.vtk", "synth_target.vtk"):
        with caplog.at_level(logging.WARNING):
            c = io.read_cloud(folder / name)
        assert "does not state its coordinate system" in caplog.text
        assert len(c) == 30000 and c.weights is not None and set(c.arrays) == {"pointfea"}
        back = io.read_cloud(io.write_cloud(tmp_path / f"{name}{suffix}", c, coordinate_system="RAS"))
        np.testing.assert_array_equal(back.points, c.points)
        np.testing.assert_array_equal(back.weights, c.weights)
        np.testing.assert_array_equal(back.arrays["pointfea"], c.arrays["pointfea"])


@pytest.mark.parametrize("suffix", LANDMARK_FORMATS)
@pytest.mark.parametrize("system", ["LPS", "RAS"])
def test_landmarks_round_trip_exact_with_labels_and_stated_system(tmp_path, suffix, system):
    rng = np.random.default_rng(2)
    labels = ["A", "left, upper lobe", "P 3"]
    pts = rng.normal(size=(3, 3)) * 100
    path = io.write_landmarks(tmp_path / f"lm{suffix}", labels, pts, coordinate_system=system)
    text = path.read_text()
    stated = {".csv": f"label,{','.join(system.lower())}\n", ".fcsv": f"# CoordinateSystem = {system}\n",
              ".mrk.json": f'"coordinateSystem": "{system}"'}[suffix]
    assert stated in text
    assert repr(float(pts[1, 0] * (-1 if system == "RAS" else 1))) in text
    back_labels, back = io.read_landmarks(path)
    assert back_labels == labels
    np.testing.assert_array_equal(back, pts)


def test_fcsv_numeric_codes_and_slicer_legacy_files(tmp_path, caplog):
    body = ("# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n"
            "vtkMRMLMarkupsFiducialNode_0,1.29,-40.18,60.15,0,0,0,1,1,1,0,F-1,,\n")
    for code, sign in (("0", [-1, -1, 1]), ("1", [1, 1, 1]), ("RAS", [-1, -1, 1]), ("LPS", [1, 1, 1])):
        (tmp_path / "f.fcsv").write_text(f"# Markups fiducial file version = 4.6\n# CoordinateSystem = {code}\n{body}")
        labels, pts = io.read_landmarks(tmp_path / "f.fcsv")
        assert labels == ["F-1"]
        np.testing.assert_array_equal(pts, [np.array([1.29, -40.18, 60.15]) * sign])
    (tmp_path / "old.fcsv").write_text(body)
    with caplog.at_level(logging.WARNING):
        _, pts = io.read_landmarks(tmp_path / "old.fcsv")
    assert "old.fcsv does not state its coordinate system; reading it as RAS" in caplog.text
    np.testing.assert_array_equal(pts, [[-1.29, 40.18, 60.15]])
    (tmp_path / "ijk.fcsv").write_text(f"# CoordinateSystem = 2\n{body}")
    with pytest.raises(ValueError, match="^lm: cannot read .*unknown CoordinateSystem '2'"):
        io.read_landmarks(tmp_path / "ijk.fcsv", "lm")


def _markups(coordinate_system=None, position_status="defined"):
    markup = {"type": "Fiducial", "name": "F", "coordinateUnits": "mm",
              "controlPoints": [{"id": "1", "label": "F-1", "description": "", "associatedNodeID": "",
                                 "position": [-9.9, 1.1, 12.3], "orientation": [-1, 0, 0, 0, -1, 0, 0, 0, 1],
                                 "selected": True, "locked": False, "visibility": True,
                                 "positionStatus": position_status}],
              "measurements": [], "display": {"visibility": True}}
    if coordinate_system:
        markup["coordinateSystem"] = coordinate_system
    return {"@schema": io.landmarks.MARKUPS_SCHEMA, "markups": [markup]}


def test_markups_json_as_slicer_writes_it(tmp_path, caplog):
    for system, expected in (("LPS", [-9.9, 1.1, 12.3]), ("RAS", [9.9, -1.1, 12.3])):
        (tmp_path / "m.mrk.json").write_text(json.dumps(_markups(system)))
        labels, pts = io.read_landmarks(tmp_path / "m.mrk.json")
        assert labels == ["F-1"]
        np.testing.assert_array_equal(pts, [expected])
    (tmp_path / "none.mrk.json").write_text(json.dumps(_markups()))
    with caplog.at_level(logging.WARNING):
        _, pts = io.read_landmarks(tmp_path / "none.mrk.json")
    assert "none.mrk.json does not state its coordinate system; reading it as LPS" in caplog.text
    np.testing.assert_array_equal(pts, [[-9.9, 1.1, 12.3]])
    (tmp_path / "undef.mrk.json").write_text(json.dumps(_markups("LPS", "undefined")))
    with pytest.raises(ValueError, match=r"controlPoints\[0\] has no defined position"):
        io.read_landmarks(tmp_path / "undef.mrk.json")
    written = json.loads(io.write_landmarks(tmp_path / "w.mrk.json", ["a"], [[1.0, 2.0, 3.0]]).read_text())
    assert written["@schema"].endswith("markups-schema-v1.0.3.json#")
    assert written["markups"][0]["type"] == "Fiducial" and written["markups"][0]["coordinateSystem"] == "LPS"


BAD_FILES = {
    "empty.csv": "", "empty.fcsv": "", "empty.mrk.json": "", "empty.txt": "",
    "nan.csv": "label,l,p,s\nA,1,nan,3\n", "nan.fcsv": "# CoordinateSystem = LPS\n1,1,nan,3,0,0,0,1,1,1,0,A,,\n",
    "nan.mrk.json": json.dumps({"markups": [{"coordinateSystem": "LPS", "controlPoints": [
        {"label": "A", "position": [1, float("nan"), 3]}]}]}),
    "nan.txt": "1\tnan\t3\n", "short.txt": "1\t2\n", "text.csv": "l,p,s\n1,two,3\n", "noxyz.csv": "x,y,z\n1,2,3\n",
    "truncated.mrk.json": json.dumps(_markups("LPS"))[:80], "header.csv": "label,l,p,s\n",
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_bad_landmark_files_raise_naming_argument_and_file(tmp_path, name):
    (tmp_path / name).write_text(BAD_FILES[name])
    with pytest.raises(ValueError, match=f"^lm: .*{name.replace('.', '[.]')}"):
        io.read_landmarks(tmp_path / name, "lm", geometry=io.dirlab_geometry("copd1"))


def test_bad_cloud_files_raise_naming_argument_and_file(cloud, tmp_path):
    with pytest.raises(FileNotFoundError, match="^--moving: no such file"):
        io.read_cloud(tmp_path / "nope.vtk", "--moving")
    (tmp_path / "c.ply").write_text("ply")
    with pytest.raises(ValueError, match="^cloud: unsupported cloud format '.ply'"):
        io.read_cloud(tmp_path / "c.ply", "cloud")
    with pytest.raises(ValueError, match="^lm: unsupported landmark format '.json'"):
        (tmp_path / "lm.json").write_text("{}")
        io.read_landmarks(tmp_path / "lm.json", "lm")
    full = {s: io.write_cloud(tmp_path / f"full{s}", cloud).read_bytes() for s in (".vtk", ".vtp", ".npz")}
    for bad, content in {"empty.vtk": b"", "truncated.vtk": full[".vtk"][:300], "empty.vtp": b"",
                         "truncated.vtp": full[".vtp"][:-300], "empty.npz": b"", "truncated.npz": full[".npz"][:500],
                         "empty.csv": b"", "nan.csv": b"l,p,s\n1,nan,2\n"}.items():
        (tmp_path / bad).write_bytes(content)
        with pytest.raises(ValueError, match=f"^cloud: cannot read .*{bad.replace('.', '[.]')}"):
            io.read_cloud(tmp_path / bad, "cloud")


def test_failed_write_leaves_no_file(tmp_path, cloud):
    with pytest.raises(RuntimeError), io.atomic_output(tmp_path / "report.json") as tmp:
        tmp.write_text("{partial")
        raise RuntimeError("crash")
    with pytest.raises(ValueError, match="^labels"):
        io.write_landmarks(tmp_path / "lm.csv", ["a"], np.zeros((2, 3)))
    with pytest.raises(ValueError, match="^points: NaN"):
        io.write_landmarks(tmp_path / "lm.fcsv", ["a"], [[0.0, np.nan, 0.0]])
    with pytest.raises(ValueError, match="^geometry: DIR-Lab"):
        io.write_landmarks(tmp_path / "lm.txt", ["a"], np.zeros((1, 3)))
    with pytest.raises(ValueError, match="coordinate system must be 'LPS' or 'RAS'"):
        io.write_cloud(tmp_path / "c.vtk", cloud, coordinate_system="IJK")
    assert list(tmp_path.iterdir()) == []
