"""ObjectGeometry: convex pieces cover the mesh; distances against closed forms; clouds as objects."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from optigrasp.errors import InvalidConfig, InvalidMesh
from optigrasp.geometry import ObjectGeometry
from optigrasp.rotations import pose_to_matrix, random_quat


def l_shape():
    a = trimesh.creation.box([0.08, 0.03, 0.03])
    b = trimesh.creation.box([0.03, 0.03, 0.08])
    b.apply_translation([0.025, 0, 0.025])
    return trimesh.boolean.union([a, b], engine="manifold")


def box_sdf(p, half):
    q = np.abs(p) - half
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)


def cylinder_sdf(p, r, h):
    q = np.c_[np.hypot(p[:, 0], p[:, 1]) - r, np.abs(p[:, 2]) - h]
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)


def coverage(mesh, geometry, rng, n=20000):
    p = rng.uniform(mesh.bounds[0], mesh.bounds[1], size=(n, 3))
    in_mesh, in_pieces = mesh.contains(p), geometry.contains(p)
    return (in_mesh & in_pieces).sum() / in_mesh.sum(), in_pieces.sum() / in_mesh.sum()


def test_pieces_cover_a_nonconvex_mesh(rng):
    mesh = l_shape()
    g = ObjectGeometry.from_mesh(mesh)
    covered, union_ratio = coverage(mesh, g, rng)
    assert covered > 0.999
    assert abs(union_ratio - 1) < 0.01
    assert abs(g.pieces_volume / mesh.volume - 1) < 0.01


@pytest.mark.slow
def test_pieces_of_a_torus_are_within_a_few_percent(rng):
    mesh = trimesh.creation.torus(0.04, 0.012, major_sections=48, minor_sections=20)
    g = ObjectGeometry.from_mesh(mesh)
    covered, union_ratio = coverage(mesh, g, rng)
    assert covered > 0.999
    assert 1.0 <= union_ratio < 1.06


def test_pieces_are_the_same_computed_or_read_from_the_cache(monkeypatch, tmp_path):
    """A mesh's first geometry (pieces computed) equals the later ones (pieces read from the
    cache, stored in float32) bit for bit: what is refined on it does not depend on the cache."""
    monkeypatch.setenv("OPTIGRASP_CACHE_DIR", str(tmp_path))
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.031)
    computed, loaded = ObjectGeometry.from_mesh(mesh), ObjectGeometry.from_mesh(mesh)
    assert list((tmp_path / "convex").glob("*.npz"))  # the second was read from the cache
    assert len(computed.pieces) == len(loaded.pieces) == 1
    np.testing.assert_array_equal(computed.pieces[0].vertices, loaded.pieces[0].vertices)
    np.testing.assert_array_equal(computed.pieces[0].equations, loaded.pieces[0].equations)


def test_convex_mesh_is_one_piece():
    g = ObjectGeometry.from_mesh(trimesh.creation.box([0.04, 0.06, 0.1]))
    assert len(g.pieces) == 1
    assert g.pieces_volume == pytest.approx(0.04 * 0.06 * 0.1, rel=1e-6)  # vertices kept in float32


@pytest.mark.parametrize(
    "mesh,sdf",
    [
        (trimesh.creation.icosphere(4, radius=0.03), lambda p: np.linalg.norm(p, axis=1) - 0.03),
        (trimesh.creation.box([0.04, 0.06, 0.1]), lambda p: box_sdf(p, np.array([0.02, 0.03, 0.05]))),
        (trimesh.creation.cylinder(radius=0.03, height=0.1, sections=128), lambda p: cylinder_sdf(p, 0.03, 0.05)),
    ],
    ids=["sphere", "box", "cylinder"],
)
def test_signed_distance_against_closed_form(mesh, sdf, rng):
    g = ObjectGeometry.from_mesh(mesh)
    p = rng.uniform(-0.06, 0.06, size=(4000, 3))
    true = sdf(p)
    q = g.query(p)
    err = np.abs(q.distance - true)
    assert err.max() < 2.0e-3  # within the documented ~h (1.3 mm here) near edges
    assert np.percentile(err, 90) < 1.0e-3
    clear = np.abs(true) > 2e-3
    assert np.all(np.sign(q.distance[clear]) == np.sign(true[clear]))  # the sign under penetration
    # nearest points lie on the surface, and normals are unit
    assert np.abs(sdf(q.nearest)).max() < 2.0e-3
    np.testing.assert_allclose(np.linalg.norm(q.normal, axis=1), 1.0, atol=1e-9)


def test_sphere_normals_point_outward(rng):
    g = ObjectGeometry.from_mesh(trimesh.creation.icosphere(4, radius=0.03))
    p = rng.normal(size=(500, 3))
    p = 0.03 * p / np.linalg.norm(p, axis=1, keepdims=True) * rng.uniform(0.5, 1.5, size=(500, 1))
    q = g.query(p)
    radial = q.nearest / np.linalg.norm(q.nearest, axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", q.normal, radial) > 0.99)


def test_mass_properties_of_a_box():
    g = ObjectGeometry.from_mesh(trimesh.creation.box([0.04, 0.06, 0.1]))
    mp = g.mass_properties(mass=0.1)
    assert mp.volume == pytest.approx(2.4e-4)
    np.testing.assert_allclose(mp.center_of_mass, 0, atol=1e-12)
    expected = 0.1 / 12 * np.diag([0.06**2 + 0.1**2, 0.04**2 + 0.1**2, 0.04**2 + 0.06**2])
    np.testing.assert_allclose(mp.inertia, expected, rtol=1e-9, atol=1e-12)


def test_sample_is_deterministic_farthest_points():
    g = ObjectGeometry.from_mesh(trimesh.creation.icosphere(4, radius=0.03))
    a, b = g.sample(2048), g.sample(2048)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (2048, 3)
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 0.03, atol=2e-4)


def test_unrepairable_mesh_is_refused():
    mesh = trimesh.creation.box([0.04, 0.04, 0.04])
    open_box = trimesh.Trimesh(mesh.vertices, mesh.faces[:-4])  # two faces gone
    with pytest.raises(InvalidMesh):
        ObjectGeometry.from_mesh(trimesh.Trimesh(open_box.vertices, open_box.faces[::2]))
    with pytest.raises(InvalidMesh, match="no such"):
        ObjectGeometry.from_mesh("/nonexistent/mesh.obj")


def test_moved_mesh_geometry_is_moved(rng):
    mesh = l_shape()
    g = ObjectGeometry.from_mesh(mesh)
    T = pose_to_matrix(rng.normal(scale=0.1, size=3), random_quat(rng))
    moved = g.transformed(T)
    p = rng.uniform(-0.06, 0.06, size=(500, 3))
    p_moved = p @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(moved.query(p_moved).distance, g.query(p).distance, atol=1e-12)
    np.testing.assert_array_equal(moved.contains(p_moved), g.contains(p))


def test_scaled_geometry_is_scaled(rng):
    g = ObjectGeometry.from_mesh(l_shape())
    big = g.scaled(1.5)
    p = rng.uniform(-0.06, 0.06, size=(500, 3))
    np.testing.assert_allclose(big.query(1.5 * p).distance, 1.5 * g.query(p).distance, atol=1e-12)
    np.testing.assert_array_equal(big.contains(1.5 * p), g.contains(p))
    assert big.pieces_volume == pytest.approx(1.5**3 * g.pieces_volume)
    np.testing.assert_allclose(big.mesh.extents, 1.5 * g.mesh.extents)
    with pytest.raises(InvalidConfig, match="scale factor"):
        g.scaled(0)


# ---------------------------------------------------------------------- geometry from clouds


@pytest.fixture(scope="module")
def mug():
    from optigrasp.objects import load_object

    g = load_object("mug_v00")  # a thin-walled mug whose convex pieces ship with optigrasp
    return g.mesh, g


def test_cloud_geometry_is_fast_and_conservative(mug, rng):
    cup, g = mug
    cloud = g.sample(2048)
    c = ObjectGeometry.from_cloud(cloud)
    assert sum(c.timings.values()) < 1.0
    p = rng.uniform(g.bounds[0] - 0.02, g.bounds[1] + 0.02, size=(4000, 3))
    d_mesh, d_cloud = g.query(p).distance, c.query(p).distance
    inside = d_mesh < -1e-3
    assert inside.sum() > 50 and np.all(d_cloud[inside] < 0)  # inside the volume reads negative
    near = np.abs(d_mesh) < 0.02
    assert np.median(np.abs(d_cloud - d_mesh)[near]) < 1e-3
    outside = d_mesh > 0.01
    assert (d_cloud[outside] > 0).mean() > 0.95  # and the cavity stays free


def test_cloud_normals_point_out_of_the_solid(rng):
    g = ObjectGeometry.from_mesh(trimesh.creation.icosphere(4, radius=0.04))
    c = ObjectGeometry.from_cloud(g.sample(2048))
    radial = c.surface_points / np.linalg.norm(c.surface_points, axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", c.surface_normals, radial) > 0.9)
    # cloud_normals gives the same points and normals without the convex pieces (duplicates dropped too)
    from optigrasp.geometry import cloud_normals

    cloud = g.sample(2048)
    pts, normals = cloud_normals(np.concatenate([cloud, cloud[:10]]))
    np.testing.assert_array_equal(pts, c.surface_points)
    np.testing.assert_array_equal(normals, c.surface_normals)


@pytest.mark.parametrize("shape", ["box", "sphere", "cylinder"])
def test_normals_of_randomly_sampled_clouds_point_outward(shape):
    """Uniform random samples (a real scan's spacing, not the even one of ``sample``) leave holes
    in the voxel shell wider than the points' neighbour distances: the shell closed by two
    dilations orients the normals out of the object everywhere (by the solid's own, the default,
    20-45 % point in)."""
    from optigrasp.errors import InvalidConfig
    from optigrasp.geometry import CloudGeometryConfig

    mesh = {"box": trimesh.creation.box((0.12, 0.07, 0.055)), "sphere": trimesh.creation.icosphere(4, radius=0.04),
            "cylinder": trimesh.creation.cylinder(radius=0.03, height=0.12, sections=64)}[shape]
    pts = np.asarray(trimesh.sample.sample_surface(mesh, 2048, seed=0)[0])
    c = ObjectGeometry.from_cloud(pts, config=CloudGeometryConfig(orientation_dilations=2))
    _, _, tri = trimesh.proximity.closest_point(mesh, c.surface_points)
    outward = np.einsum("ij,ij->i", c.surface_normals, mesh.face_normals[tri]) > 0
    assert outward.mean() > 0.99
    with pytest.raises(InvalidConfig, match="orientation_dilations"):
        CloudGeometryConfig(orientation_dilations=0)


def test_moved_cloud_gives_moved_geometry(rng):
    """Exactly so for an object without symmetric inertia (a blob); for a body of revolution
    the principal axes in its symmetry plane are arbitrary, and the pieces differ by ~a voxel."""
    from optigrasp.objects import load_object

    g = load_object("blob_500")
    cloud = g.sample(2048)
    T = pose_to_matrix(rng.normal(scale=0.2, size=3), random_quat(rng))
    a = ObjectGeometry.from_cloud(cloud)
    b = ObjectGeometry.from_cloud(cloud @ T[:3, :3].T + T[:3, 3])
    p = rng.uniform(g.bounds[0] - 0.02, g.bounds[1] + 0.02, size=(2000, 3))
    np.testing.assert_allclose(b.query(p @ T[:3, :3].T + T[:3, 3]).distance, a.query(p).distance, atol=1e-9)
    assert len(a.pieces) == len(b.pieces)
    np.testing.assert_allclose(sorted(x.volume for x in b.pieces), sorted(x.volume for x in a.pieces), rtol=1e-6)


def test_shape_distance_is_the_nearest_piece(mug, rng):
    """The pruned search (nearest bounding boxes first) returns the brute-force minimum over the
    pieces, and the box and face distances are lower bounds of the piece distances."""
    import coal

    from optigrasp.collision import IDENTITY, signed_distance

    _, g = mug
    assert len(g.pieces) > 3
    shape, reach = coal.Capsule(0.008, 0.03), 0.008 + 0.015
    for _ in range(30):
        T = pose_to_matrix(rng.uniform(g.bounds[0] - 0.03, g.bounds[1] + 0.03), random_quat(rng))
        brute = [signed_distance(shape, T, p.shape, IDENTITY)[0] for p in g.pieces]
        d, _, _, _, k = g.shape_distance(shape, T, reach)
        assert d == pytest.approx(min(brute), abs=1e-9) and brute[k] == pytest.approx(d, abs=1e-9)
        assert np.all(g.piece_box_distances(T[:3, 3]) - reach <= np.array(brute) + 1e-9)
        faces = g.piece_face_bounds(T[:3, 3])[0] - reach  # the faces' planes bound them too
        assert np.all(faces <= np.array(brute) + 1e-9)
        d_cut = g.shape_distance(shape, T, reach, cutoff=0.005)[0]
        assert d_cut == pytest.approx(min(brute), abs=1e-9) if min(brute) <= 0.005 else d_cut > 0.005


def test_bad_meshes_are_refused_with_the_file_named(tmp_path):
    from optigrasp.errors import InvalidMesh

    big = trimesh.creation.box([100.0, 100.0, 100.0])  # a 10 cm box written in millimetres
    with pytest.raises(InvalidMesh, match=r"spans 100 m.*millimetres"):
        ObjectGeometry.from_mesh(big)
    path = tmp_path / "box_mm.obj"
    big.export(path)
    with pytest.raises(InvalidMesh, match=rf"{path}: mesh spans 100 m"):
        ObjectGeometry.from_mesh(path)
    noise = tmp_path / "random.stl"
    noise.write_bytes(np.random.default_rng(0).bytes(2000))
    with pytest.raises(InvalidMesh, match=rf"{noise}: (not a mesh file|cannot read)"):
        ObjectGeometry.from_mesh(noise)
    text = tmp_path / "notamesh.obj"
    text.write_text("hello\n")
    with pytest.raises(InvalidMesh, match=rf"{text}: mesh has no faces"):
        ObjectGeometry.from_mesh(text)
    open_box = trimesh.creation.icosphere(subdivisions=2, radius=0.03)
    open_box.update_faces(np.arange(len(open_box.faces)) >= 40)  # a patch gone: a hole trimesh cannot fill
    leaky = tmp_path / "leaky.obj"
    open_box.export(leaky)
    with pytest.raises(InvalidMesh, match=rf"{leaky}: mesh is not watertight"):
        ObjectGeometry.from_mesh(leaky)


def test_convex_decomposition_after_torch_has_run(tmp_path):
    """coacd runs in a fresh interpreter: after a network has run (torch's OpenMP pool is up) a
    decomposition neither hangs (as in a forked child) nor needs the caller's main-module guard
    (as in a spawned one). The script below has no such guard."""
    import os
    import subprocess
    import sys

    script = tmp_path / "script.py"
    script.write_text(
        "import torch, trimesh\n"
        "x = torch.randn(256, 256); (x @ x).sum()\n"
        "from optigrasp.geometry import ObjectGeometry\n"
        "print(len(ObjectGeometry.from_mesh(trimesh.creation.annulus(0.02, 0.04, 0.03)).pieces))\n"
    )
    env = {**os.environ, "OPTIGRASP_CACHE_DIR": str(tmp_path / "cache")}
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr
    assert int(done.stdout.split()[-1]) > 1


def test_contains_answers_the_same_for_few_points_and_many(mug, rng):
    """A few points are tested against every piece's halfspaces at once, many piece by piece
    within the pieces' boxes: the same answer, on and off the surface, with and without a
    tolerance."""
    cup, g = mug
    c = ObjectGeometry.from_cloud(g.sample(2048))
    for geometry in (g, c):
        surface = geometry.sample(400)
        few = np.concatenate([surface + rng.normal(scale=0.003, size=surface.shape), rng.uniform(geometry.bounds[0], geometry.bounds[1], size=(100, 3))])
        far = np.full((2000, 3), 1.0)  # enough points for the piece-by-piece path
        for tol in (0.0, 0.002):
            inside = geometry.contains(few, tol)
            assert 0.1 < inside.mean() < 0.9
            assert np.array_equal(inside, geometry.contains(np.concatenate([few, far]), tol)[: len(few)])
            assert np.array_equal(inside, [any(piece.contains(p[None], tol)[0] for piece in geometry.pieces) for p in few])
    assert geometry.contains(np.zeros((0, 3))).shape == (0,)
