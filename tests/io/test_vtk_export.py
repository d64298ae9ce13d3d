"""VTK PolyData export re-read: counts, connectivity and values survive exactly (capabilities X4)."""

import xml.etree.ElementTree as ET

import numpy as np
import pytest

from granjax.io.vtk import read_vtp, write_contacts, write_grains, write_vtp


def outlines(n_grains=5, m=12, rng=None):
    t = 2 * np.pi * np.arange(m) / m
    ring = np.stack([np.cos(t), 0.5 * np.sin(t)], 1)
    centres = np.stack([np.arange(n_grains) * 2.5, np.zeros(n_grains)], 1)
    return centres[:, None, :] + ring[None], centres


@pytest.mark.parametrize("encoding", ["ascii", "raw"])
def test_grains_2d_round_trip(tmp_path, encoding):
    nodes, _ = outlines()
    mask = np.ones(nodes.shape[:2], bool)
    mask[1, 9:] = False  # a grain with fewer (padded) nodes
    template = np.array([0, 1, 0, 1, 2], np.int32)
    path = write_grains(tmp_path / "g.vtp", nodes, mask, grain_data={"template": template},
                        encoding=encoding)
    back = read_vtp(path)
    assert back["points"].shape == (mask.sum(), 3)
    assert len(back["polys"]) == 5 and [len(c) for c in back["polys"]] == mask.sum(1).tolist()
    np.testing.assert_array_equal(back["points"][:, :2], nodes[mask])  # exact: repr / raw bytes
    np.testing.assert_array_equal(back["points"][:, 2], 0.0)
    np.testing.assert_array_equal(back["cell_data"]["template"], template)
    assert back["cell_data"]["template"].dtype == np.int32
    np.testing.assert_array_equal(back["cell_data"]["grain"], np.arange(5))
    # polygon i uses exactly grain i's nodes, in outline order
    np.testing.assert_array_equal(back["points"][back["polys"][1], :2], nodes[1, :9])


def test_ascii_file_is_well_formed_vtk_xml(tmp_path):
    nodes, _ = outlines(2, 6)
    root = ET.parse(write_grains(tmp_path / "g.vtp", nodes)).getroot()
    assert root.tag == "VTKFile" and root.get("type") == "PolyData"
    piece = root.find("PolyData/Piece")
    assert piece.get("NumberOfPoints") == "12" and piece.get("NumberOfPolys") == "2"
    offsets = piece.find("Polys/DataArray[@Name='offsets']").text.split()
    assert offsets == ["6", "12"]


@pytest.mark.parametrize("encoding", ["ascii", "raw"])
def test_grains_3d_clouds_and_meshes(tmp_path, encoding, rng):
    nodes = rng.normal(size=(4, 8, 3))
    back = read_vtp(write_grains(tmp_path / "c.vtp", nodes, encoding=encoding))
    assert len(back["verts"]) == 4 and back["points"].shape == (32, 3)
    np.testing.assert_array_equal(back["points"], nodes.reshape(-1, 3))
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]])
    back = read_vtp(write_grains(tmp_path / "m.vtp", nodes, faces=faces,
                                 grain_data={"fn": np.arange(4.0)}, encoding=encoding))
    assert len(back["polys"]) == 12
    np.testing.assert_array_equal(back["polys"][3], [8, 9, 10])  # grain 1, first face
    np.testing.assert_array_equal(back["cell_data"]["fn"], np.repeat(np.arange(4.0), 3))


@pytest.mark.parametrize("encoding", ["ascii", "raw"])
def test_contacts_skip_walls_and_keep_forces(tmp_path, encoding):
    _, centres = outlines()
    pairs = np.array([[0, 1], [1, 2], [2, -1], [3, 4], [4, 0]])
    force = np.array([[3.0, 4.0], [0.0, 1.0], [9.0, 9.0], [1.0, 0.0], [7.0, 7.0]])
    valid = np.array([True, True, True, True, False])
    back = read_vtp(write_contacts(tmp_path / "f.vtp", centres, pairs, force, pair_mask=valid,
                                   encoding=encoding))
    assert len(back["lines"]) == 3  # the wall contact and the stale row are dropped
    np.testing.assert_array_equal(np.stack(back["lines"]), [[0, 1], [1, 2], [3, 4]])
    np.testing.assert_array_equal(back["cell_data"]["force"], [5.0, 1.0, 1.0])
    np.testing.assert_array_equal(back["cell_data"]["force_vector"][0], [3.0, 4.0, 0.0])


def test_vtp_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="point indices"):
        write_vtp(tmp_path / "x.vtp", np.zeros((3, 2)), lines=[[0, 5]])
    with pytest.raises(ValueError, match="encoding"):
        write_vtp(tmp_path / "x.vtp", np.zeros((3, 2)), encoding="base64")
    with pytest.raises(ValueError, match="CellData 'f'"):
        write_vtp(tmp_path / "x.vtp", np.zeros((3, 2)), lines=[[0, 1]], cell_data={"f": [1.0, 2.0]})
    assert not (tmp_path / "x.vtp").exists()
