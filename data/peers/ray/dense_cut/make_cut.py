"""Cuts the dense office (office_dense.ply of the peers' dense-mesh folder) to the
triangles one image patch sees, with Embree's depth for that patch.

  python make_cut.py DENSE_DIR     (needs numpy, trimesh, embreex; run from this folder)

DENSE_DIR holds office_dense.ply and poses.json (ICL-NUIM office, CC BY 3.0, Handa et
al., ICRA 2014, subdivided to 437 824 triangles and jittered by 3 mm). For pose 1 at
256 x 256, 90 degree HFOV, the 64 x 64 patch of rows and columns 96..160 is traced with
Embree; the cut keeps every triangle a patch ray hits and every triangle within two
vertex rings of one, so any triangle that could be a patch ray's first hit is kept. Writes
  office_cut.ply      binary PLY, Y up, metres
  depth_patch.npy     Embree's planar depth over the patch on the whole mesh
                      (float32, 64 x 64, 0 = no hit)
  patch.json          pose, image size, patch window, triangle counts
"""
import json, math, sys
import numpy as np, trimesh
from embreex import rtcore_scene, mesh_construction

src = sys.argv[1]
m = trimesh.load(src + "/office_dense.ply", force="mesh", process=False)
V = np.asarray(m.vertices, np.float32); F = np.asarray(m.faces, np.int32)
sc = rtcore_scene.EmbreeScene(); mesh_construction.TriangleMesh(scene=sc, vertices=V, indices=F)
pose = json.load(open(src + "/poses.json"))["poses"][1]
W = H = 256; P0, P1 = 96, 160
f = (W / 2) / math.tan(math.radians(45))
v, u = np.mgrid[P0:P1, P0:P1]
yaw = pose["yaw"]
fwd = np.array([-math.sin(yaw), 0, -math.cos(yaw)]); right = np.array([math.cos(yaw), 0, -math.sin(yaw)])
d = fwd + ((u + 0.5 - W / 2) / f).reshape(-1, 1) * right + ((v + 0.5 - H / 2) / f).reshape(-1, 1) * np.array([0, -1.0, 0])
n = np.linalg.norm(d, axis=1, keepdims=True)
o = np.tile(np.array([pose["x"], pose["y"], pose["z"]], np.float32), (len(d), 1))
res = sc.run(o, (d / n).astype(np.float32), output=1)
prim = res["primID"]
depth = np.where(prim >= 0, res["tfar"] / n[:, 0], 0.0).reshape(P1 - P0, P1 - P0).astype(np.float32)
keep = np.zeros(len(F), bool); keep[prim[prim >= 0]] = True
for _ in range(2):  # two vertex rings
    vmask = np.zeros(len(V), bool); vmask[F[keep].ravel()] = True
    keep |= vmask[F].any(axis=1)
used = np.unique(F[keep]); remap = -np.ones(len(V), np.int64); remap[used] = np.arange(len(used))
cut = trimesh.Trimesh(V[used], remap[F[keep]], process=False)
cut.export("office_cut.ply")
np.save("depth_patch.npy", depth)
json.dump({"pose": pose, "size": [W, H], "hfov_deg": 90.0, "patch": {"rows": [P0, P1], "cols": [P0, P1]},
           "triangles": int(keep.sum()), "source_triangles": int(len(F)), "patch_hits": int((prim >= 0).sum())},
          open("patch.json", "w"), indent=1)
print(int(keep.sum()), "triangles kept of", len(F), ";", int((prim >= 0).sum()), "patch pixels hit")
