"""Simplified camera meshes: OBJ reading, vertex clustering, and a rig whose physics is untouched."""

import mujoco
import numpy as np
import pytest

from hardware.mujoco_fr3.meshes import cluster_decimate, read_obj
from hardware.mujoco_fr3.rig import MujocoRig, MujocoRigConfig
from hardware.mujoco_fr3.scene import ARM_VISUAL_GROUP, SceneConfig


def test_read_obj_fans_polygons_and_resolves_indices(tmp_path):
    p = tmp_path / "quad.obj"
    p.write_text("# a quad and a relative triangle\nmtllib x.mtl\no part\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
                 "vn 0 0 1\nusemtl m\nf 1//1 2//1 3//1 4//1\nf -3/1/1 -2/1/1 -1/1/1\n")
    v, f = read_obj(p)
    np.testing.assert_array_equal(v, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    np.testing.assert_array_equal(f, [[0, 1, 2], [0, 2, 3], [1, 2, 3]])


def test_read_obj_names_file_and_line_of_bad_input(tmp_path):
    p = tmp_path / "bad.obj"
    p.write_text("v 0 0 0\nv 1 0\n")
    with pytest.raises(ValueError, match=r"bad\.obj:2: vertex: expected 3 coordinates"):
        read_obj(p)
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    with pytest.raises(ValueError, match=r"bad\.obj: face index out of range"):
        read_obj(p)


def test_cluster_decimate_exact_answer():
    # Vertices 1 and 2 share a cell: triangle (0, 1, 2) collapses, (0, 1, 3) and (0, 2, 3) become the same one.
    v = np.array([[0.05, 0.05, 0.05], [1.02, 0.05, 0.05], [1.08, 0.05, 0.05], [0.05, 1.05, 0.05], [3.5, 3.5, 3.5]])
    f = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [3, 4, 0]])
    v2, f2 = cluster_decimate(v, f, cell=1.0)
    np.testing.assert_allclose(v2, [[0.05, 0.05, 0.05], [0.05, 1.05, 0.05], [1.05, 0.05, 0.05], [3.5, 3.5, 3.5]])
    # kept in input order, orientation as given: (0, 1, 3) -> (0, merged, 3); (3, 4, 0) as is
    np.testing.assert_array_equal(v2[f2], v2[[[0, 2, 1], [1, 3, 0]]])
    # a grid finer than every spacing changes nothing but the vertex order
    v3, f3 = cluster_decimate(v, f, cell=1e-3)
    np.testing.assert_allclose(np.sort(v3[f3].reshape(-1, 9), axis=0), np.sort(v[f].reshape(-1, 9), axis=0))
    with pytest.raises(ValueError, match="cell: expected a grid size > 0 m"):
        cluster_decimate(v, f, 0.0)


def test_scene_rejects_a_negative_mesh_cell():
    with pytest.raises(ValueError, match="camera_mesh_cell: expected a grid size >= 0 m"):
        SceneConfig(camera_mesh_cell=-0.001)


def test_simplified_camera_meshes_leave_the_physics_bit_identical():
    runs = []
    for cell in (0.0, SceneConfig().camera_mesh_cell):
        rig = MujocoRig(MujocoRigConfig(cameras=[], scene=SceneConfig(camera_mesh_cell=cell)))
        with rig:
            m, d = rig.model, rig.data
            faces = sum(int(m.mesh_facenum[m.geom_dataid[g]]) for g in range(m.ngeom)
                        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and m.geom_group[g] == ARM_VISUAL_GROUP)
            rig.reset_posture(rig.postures.start, rig.postures.start)
            d.ctrl[:] = np.linspace(-1.0, 1.0, m.nu)
            for _ in range(300):
                mujoco.mj_step(m, d)
            runs.append((faces, m.body_mass.copy(), m.body_inertia.copy(), m.body_ipos.copy(), d.qpos.copy(), d.qvel.copy()))
    (faces0, *phys0), (faces1, *phys1) = runs
    assert faces1 < faces0 / 3  # the point: far fewer triangles to rasterize
    for a, b in zip(phys0, phys1, strict=True):
        np.testing.assert_array_equal(a, b)
