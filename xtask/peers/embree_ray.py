"""Embree 4's throughput on a mesh and camera poses, for `cargo xtask bench render --peer-ray`.

  python xtask/peers/embree_ray.py MESH.ply POSES.json > target/bench/embree_ray.json

Needs numpy, trimesh and embreex (pip install embreex trimesh). POSES.json is the format
of the dense-mesh peer folder: {"size": [W, H], "hfov_deg": 90, "poses": [{x, y, z, yaw}]}
in the Y-up frame (yaw 0 looks along -Z, positive turns left). Rays are built beforehand
and only intersection is timed (rtcIntersect1 over the array), as in data/peers; the
one-thread figure runs pinned to core 0. "threads 2" runs two processes, pinned to cores 0
and 1, each tracing every pose, and counts their rays together over the wall time of
both. "build_ms" times Embree's build (with its own threads) of the mesh's triangles
repeated to 0.1, 0.5 and 1 M, copy k shifted by 30 k m along x, as `bench render` does.
Prints one JSON object.
"""
import os
import json, math, multiprocessing as mp, sys, time
import numpy as np, trimesh
from embreex import rtcore_scene, mesh_construction


def load(path):
    m = trimesh.load(path, force="mesh", process=False)
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int32)


def repeated(v, f, n):
    """The first n triangles of the mesh repeated, copy k shifted by 30 k m along x."""
    copies = -(-n // len(f))
    vs = np.concatenate([v + np.array([30.0 * k, 0, 0], np.float32) for k in range(copies)])
    fs = np.concatenate([f + k * len(v) for k in range(copies)])[:n]
    return vs, fs.astype(np.int32)


def build(v, f):
    """Seconds to build (Embree builds lazily, on the first query)."""
    sc = rtcore_scene.EmbreeScene()
    t0 = time.perf_counter()
    mesh_construction.TriangleMesh(scene=sc, vertices=v, indices=f)
    sc.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32), output=1)
    return time.perf_counter() - t0


def scene(path):
    v, f = load(path)
    sc = rtcore_scene.EmbreeScene()
    t0 = time.perf_counter()
    mesh_construction.TriangleMesh(scene=sc, vertices=v, indices=f)
    # Embree builds lazily on the first query.
    sc.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32), output=1)
    return sc, len(f), time.perf_counter() - t0


def rays(p, w, h, hfov):
    f = (w / 2) / math.tan(math.radians(hfov) / 2)
    v, u = np.mgrid[0:h, 0:w]
    yaw = p["yaw"]
    fwd = np.array([-math.sin(yaw), 0, -math.cos(yaw)])
    right = np.array([math.cos(yaw), 0, -math.sin(yaw)])
    down = np.array([0, -1.0, 0])
    d = fwd + ((u + 0.5 - w / 2) / f).reshape(-1, 1) * right + ((v + 0.5 - h / 2) / f).reshape(-1, 1) * down
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    o = np.tile(np.array([p["x"], p["y"], p["z"]], np.float32), (w * h, 1))
    return o, d.astype(np.float32)


def frames(sc, rs, reps):
    """Seconds per pass over all poses, `reps` passes."""
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for o, d in rs:
            sc.run(o, d, output=1)
        out.append(time.perf_counter() - t0)
    return out


def worker(args):
    mesh, poses, reps, start, core = args
    os.sched_setaffinity(0, {core})
    sc, _, _ = scene(mesh)
    rs = [rays(p, *poses["size"], poses["hfov_deg"]) for p in poses["poses"]]
    frames(sc, rs, 1)
    start.wait()
    t0 = time.perf_counter()
    frames(sc, rs, reps)
    return time.perf_counter() - t0


def main():
    mesh, poses_path = sys.argv[1], sys.argv[2]
    reps = int(sys.argv[3]) if len(sys.argv) > 3 else 20
    poses = json.load(open(poses_path))
    w, h = poses["size"]
    cores = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {0})
    sc, tris, _ = scene(mesh)
    rs = [rays(p, w, h, poses["hfov_deg"]) for p in poses["poses"]]
    frames(sc, rs, 2)
    per = sorted(frames(sc, rs, reps))
    n = w * h * len(rs)
    one = n / per[len(per) // 2] / 1e6
    with mp.Manager() as man:
        start = man.Barrier(2)
        with mp.get_context("fork").Pool(2) as pool:
            walls = pool.map(worker, [(mesh, poses, reps, start, c) for c in (0, 1)])
    two = 2 * n * reps / max(walls) / 1e6
    os.sched_setaffinity(0, cores)
    v, f = load(mesh)
    builds = {}
    for k in (100_000, 500_000, 1_000_000):
        vs, fs = repeated(v, f, k)
        builds[str(k)] = round(1e3 * sorted(build(vs, fs) for _ in range(3))[1], 1)
    print(json.dumps({"tool": "embreex (Embree 4), rtcIntersect1 over prebuilt rays",
                      "mesh": mesh, "triangles": tris,
                      "mrays_per_s": {"1": round(one, 3), "2": round(two, 3)},
                      "build_ms": builds}))


if __name__ == "__main__":
    main()
