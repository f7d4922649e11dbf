"""Reading point clouds from files: ``.npy``, ``.ply``, ``.pcd``, ``.xyz``, or a mesh file's surface.

``read_cloud(path)`` returns an (N, 3) float array in the file's units (metres expected; the
caller validates it with :class:`~optigrasp.cloud.PointCloud`). ``.npy`` is read without pickle;
``.ply`` and ``.xyz`` through trimesh (a ``.ply`` holding a mesh gives its vertices); ``.pcd``
(the Point Cloud Library's format, ASCII or uncompressed binary) by the small reader below, as
no light, well-kept library reads it (Open3D would bring hundreds of MB); mesh files (``.obj``,
``.stl``, ``.off``, ``.glb``, ``.gltf``) give ``mesh_samples`` surface samples drawn with
``seed``. Every failure is an :class:`~optigrasp.errors.InvalidPointCloud` naming the file.
"""

from __future__ import annotations

import pathlib

import numpy as np

from optigrasp.errors import InvalidPointCloud

__all__ = ["read_cloud", "CLOUD_SUFFIXES", "MESH_SUFFIXES"]

CLOUD_SUFFIXES = (".npy", ".ply", ".pcd", ".xyz")
MESH_SUFFIXES = (".obj", ".stl", ".off", ".glb", ".gltf")


def read_cloud(path, mesh_samples: int = 2048, seed: int = 0) -> np.ndarray:
    """(N, 3) points of the cloud file ``path`` (see the module docstring)."""
    path = pathlib.Path(path)
    suffix = path.suffix.lower()
    if suffix not in CLOUD_SUFFIXES + MESH_SUFFIXES:
        raise InvalidPointCloud(
            f"{path}: unknown file type {path.suffix!r}; clouds: {', '.join(CLOUD_SUFFIXES)}; meshes (surface samples): {', '.join(MESH_SUFFIXES)}"
        )
    if not path.is_file():
        raise InvalidPointCloud(f"{path}: no such file")
    try:
        if suffix == ".npy":
            points = np.load(path, allow_pickle=False)
        elif suffix == ".pcd":
            points = _read_pcd(path)
        elif suffix in (".ply", ".xyz"):
            points = _read_trimesh_points(path)
        else:
            points = _mesh_samples(path, mesh_samples, seed)
    except InvalidPointCloud:
        raise
    except ValueError as e:  # numpy refusing a pickled .npy, trimesh parse errors
        raise InvalidPointCloud(f"{path}: cannot read a point cloud ({e})") from None
    except Exception as e:  # readers raise many types on damaged files
        raise InvalidPointCloud(f"{path}: cannot read a point cloud ({type(e).__name__}: {e})") from None
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InvalidPointCloud(f"{path}: holds an array of shape {points.shape}, not (N, 3) points")
    return points


def _read_trimesh_points(path: pathlib.Path) -> np.ndarray:
    import trimesh

    loaded = trimesh.load(path, process=False)
    if isinstance(loaded, trimesh.Scene):
        loaded = loaded.to_geometry() if hasattr(loaded, "to_geometry") else loaded.dump(concatenate=True)
    vertices = getattr(loaded, "vertices", None)
    if vertices is None or len(vertices) == 0:
        raise InvalidPointCloud(f"{path}: no points in the file")
    return np.asarray(vertices, dtype=float)


def _mesh_samples(path: pathlib.Path, n: int, seed: int) -> np.ndarray:
    import trimesh

    mesh = trimesh.load(path, force="mesh", process=False)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InvalidPointCloud(f"{path}: a mesh file with no faces to sample")
    points, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(points, dtype=float)


_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "<i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8",
              ("U", 1): "<u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}


def _read_pcd(path: pathlib.Path) -> np.ndarray:
    """x, y, z of a PCD file (version 0.7; DATA ascii or binary; binary_compressed is refused)."""
    raw = path.read_bytes()
    header, offset = {}, 0
    while True:
        end = raw.find(b"\n", offset)
        if end < 0:
            raise InvalidPointCloud(f"{path}: PCD header has no DATA line")
        line = raw[offset:end].decode("ascii", errors="replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, _, value = line.partition(" ")
        header[key.upper()] = value.split()
        if key.upper() == "DATA":
            break
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        n = int(header["POINTS"][0]) if "POINTS" in header else int(header["WIDTH"][0]) * int(header["HEIGHT"][0])
        data = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as e:
        raise InvalidPointCloud(f"{path}: malformed PCD header ({e})") from None
    missing = [f for f in "xyz" if f not in fields]
    if missing:
        raise InvalidPointCloud(f"{path}: PCD file has no field(s) {', '.join(missing)}")
    if data == "ascii":
        rows = np.loadtxt(raw[offset:].decode("ascii").splitlines(), ndmin=2)
        columns = np.cumsum([0] + counts)
        return np.stack([rows[:, columns[fields.index(f)]] for f in "xyz"], axis=1)[:n]
    if data != "binary":
        raise InvalidPointCloud(f"{path}: PCD DATA {data!r} is not supported (ascii or binary)")
    try:
        dtype = np.dtype([(f, _PCD_TYPES[(t, s)], (c,)) for f, t, s, c in zip(fields, types, sizes, counts)])
    except KeyError as e:
        raise InvalidPointCloud(f"{path}: PCD field type {e} is not supported") from None
    if len(raw) - offset < n * dtype.itemsize:
        raise InvalidPointCloud(f"{path}: PCD file is shorter than its {n} points")
    records = np.frombuffer(raw, dtype=dtype, count=n, offset=offset)
    return np.stack([records[f][:, 0].astype(float) for f in "xyz"], axis=1)
