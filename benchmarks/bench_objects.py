"""Object geometry benchmark: seconds per step on one core, and how far cloud geometry's
distances are from mesh geometry's on the validation objects.

    python benchmarks/bench_objects.py [--objects N] [--json]

Steps timed: for a 5000-face mesh (a validation blob, subdivided) — load + watertight check,
coacd convex decomposition (cache miss), surface samples, farthest point sampling of 2048
points, a 50-point distance query, a partial view; for a 2048-point cloud — ObjectGeometry.
from_cloud by stage. Distance error: 4000 query points in the bounding box grown by 2 cm; error
of the cloud geometry's signed distance against the mesh geometry's, for points within 2 cm of
the surface; and how often a point inside the mesh (deeper than 1 mm) reads inside.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, as the figures claim
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import sys
import tempfile
import time

import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--objects", type=int, default=65, help="how many validation objects for the distance error")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    os.environ["OPTIGRASP_CACHE_DIR"] = tempfile.mkdtemp(prefix="bench-objects-")  # a real cache miss

    from optigrasp.convex import decompose
    from optigrasp.geometry import ObjectGeometry, load_mesh
    from optigrasp.objects import load_object, object_names, object_path
    from optigrasp.provenance import provenance
    from optigrasp.views import partial_view

    # --- a 5000-face mesh
    mesh = load_mesh(object_path("blob_524"))  # 1948 faces
    while len(mesh.faces) < 5000:
        mesh = mesh.subdivide()
    steps = {}
    t = time.perf_counter()
    m = load_mesh(mesh)
    m.is_watertight
    steps["mesh_load_check_s"] = time.perf_counter() - t
    t = time.perf_counter()
    decompose(m)
    steps["mesh_convex_decomposition_s"] = time.perf_counter() - t
    t = time.perf_counter()
    g = ObjectGeometry.from_mesh(m)  # pieces now cached
    steps["mesh_geometry_cached_s"] = time.perf_counter() - t
    steps["mesh_surface_samples_s"] = g.timings["surface_samples"]
    t = time.perf_counter()
    cloud = g.sample(2048)
    steps["fps_2048_s"] = time.perf_counter() - t
    q = np.random.default_rng(0).uniform(g.bounds[0], g.bounds[1], size=(50, 3))
    t = time.perf_counter()
    for _ in range(100):
        g.query(q)
    steps["query_50_points_s"] = (time.perf_counter() - t) / 100
    t = time.perf_counter()
    partial_view(m, seed=0)
    steps["partial_view_320x240_s"] = time.perf_counter() - t
    t = time.perf_counter()
    c = ObjectGeometry.from_cloud(cloud)
    steps["cloud_geometry_2048_s"] = time.perf_counter() - t
    steps.update({f"cloud_{k}_s": v for k, v in c.timings.items()})

    # --- cloud vs mesh distances on validation objects
    rows = []
    for name in object_names("validation")[: args.objects]:
        try:
            g = load_object(name)
        except Exception as e:  # pieces not precomputed yet would run coacd: report and go on
            print(f"{name}: skipped ({e})", file=sys.stderr)
            continue
        c = ObjectGeometry.from_cloud(g.sample(2048))
        p = np.random.default_rng(1).uniform(g.bounds[0] - 0.02, g.bounds[1] + 0.02, size=(4000, 3))
        dm, dc = g.query(p).distance, c.query(p).distance
        near = np.abs(dm) < 0.02
        err = np.abs(dc - dm)[near]
        inside = dm < -1e-3
        rows.append(
            {
                "object": name,
                "cloud_s": sum(c.timings.values()),
                "err_median_mm": 1e3 * float(np.median(err)),
                "err_p90_mm": 1e3 * float(np.percentile(err, 90)),
                "inside_read_inside": float((dc[inside] < 0).mean()) if inside.any() else float("nan"),
            }
        )
    summary = {
        "steps": steps,
        "mesh_faces": int(len(m.faces)),
        "cloud_vs_mesh": {
            "objects": len(rows),
            "err_median_mm": float(np.median([r["err_median_mm"] for r in rows])),
            "err_p90_mm_median": float(np.median([r["err_p90_mm"] for r in rows])),
            "err_p90_mm_worst": float(np.max([r["err_p90_mm"] for r in rows])),
            "inside_read_inside_min": float(np.nanmin([r["inside_read_inside"] for r in rows])),
            "cloud_s_max": float(np.max([r["cloud_s"] for r in rows])),
        },
        "provenance": provenance(),
    }
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"mesh of {summary['mesh_faces']} faces, cloud of 2048 points, one core:")
    for k, v in steps.items():
        print(f"  {k:34s} {v * 1e3:10.2f} ms")
    s = summary["cloud_vs_mesh"]
    print(f"cloud vs mesh distances on {s['objects']} validation objects (points within 2 cm of the surface):")
    print(f"  median error {s['err_median_mm']:.2f} mm; 90th percentile {s['err_p90_mm_median']:.2f} mm (median object), {s['err_p90_mm_worst']:.2f} mm (worst)")
    print(f"  points >1 mm inside the mesh that read inside: at least {100 * s['inside_read_inside_min']:.1f} % per object")
    print(f"  cloud geometry time, worst object: {s['cloud_s_max'] * 1e3:.0f} ms")
    print(f"commit {summary['provenance']['commit']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
