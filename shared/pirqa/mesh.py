"""Poisson meshing of a completed structure, with provenance kept on the vertices.

Open3D is imported lazily: only meshing needs it.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from pirqa.errors import PirqaInputError


@dataclass
class Mesh:
    """A triangle mesh around a local origin.

    Attributes
    ----------
    vertices : (V, 3) float32, local coordinates (world = vertices + origin)
    faces : (F, 3) int32
    colors : (V, 3) float32 in [0, 1]
    synthesised : (V,) uint8 -- 1 where the nearest input point was synthesised
    origin : (3,) float64
    crs : str or None
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    synthesised: np.ndarray
    origin: np.ndarray
    crs: str | None = None

    @property
    def watertight_edges(self) -> bool:
        """True if every edge is shared by exactly two faces (closed manifold surface)."""
        if not len(self.faces):
            return False
        edges = np.sort(np.concatenate([self.faces[:, [0, 1]], self.faces[:, [1, 2]],
                                        self.faces[:, [2, 0]]]), axis=1).astype(np.int64)
        # each edge as one int64 (two vertex indices): a 1-D unique, not one over rows
        _, counts = np.unique((edges[:, 0] << 32) | edges[:, 1], return_counts=True)
        return bool(np.all(counts == 2))


def poisson_mesh(xyz: np.ndarray, normals: np.ndarray, colors: np.ndarray,
                 synthesised: np.ndarray, *, origin: np.ndarray, crs: str | None = None,
                 depth: int = 9, density_quantile: float = 0.03, max_gap: float = 0.06
                 ) -> Mesh:
    """Screened Poisson reconstruction (Open3D), trimmed to the data.

    Parameters
    ----------
    xyz, normals, colors : (N, 3) float arrays (local coordinates, unit normals, 0..1)
    synthesised : (N,) bool/uint8 provenance of each point
    depth : int
        Octree depth of the reconstruction.
    density_quantile : float
        Vertices whose Poisson density is below this quantile are removed: they are where
        the surface was extrapolated with little support.
    max_gap : float
        Vertices farther than this from every input point are removed too, so the mesh does
        not balloon past the data. The trimmed mesh is therefore open where the data is.
    """
    try:
        import open3d as o3d
    except ImportError as exc:  # pragma: no cover - depends on the machine
        raise PirqaInputError(f"meshing needs Open3D, which cannot be imported here ({exc}); "
                              "install open3d==0.20.0 and Debian's libusb-1.0-0") from None
    if len(xyz) < 100:
        raise PirqaInputError(f"too few points to mesh ({len(xyz)})")
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.asarray(xyz, dtype=np.float64))
    pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    pcd.colors = o3d.utility.Vector3dVector(np.clip(colors, 0, 1).astype(np.float64))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, vertex_density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=depth, linear_fit=True)
    dens = np.asarray(vertex_density)
    verts = np.asarray(mesh.vertices)
    tree = cKDTree(xyz)
    gap, nearest = tree.query(verts, workers=-1)
    drop = (dens < np.quantile(dens, density_quantile)) | (gap > max_gap)
    mesh.remove_vertices_by_mask(drop)
    mesh.remove_unreferenced_vertices()
    verts = np.asarray(mesh.vertices)
    _, nearest = tree.query(verts, workers=-1)
    return Mesh(vertices=verts.astype(np.float32), faces=np.asarray(mesh.triangles, np.int32),
                colors=np.asarray(mesh.vertex_colors, np.float32),
                synthesised=np.asarray(synthesised, np.uint8)[nearest],
                origin=np.asarray(origin, np.float64), crs=crs)


def estimate_normals(xyz: np.ndarray, cameras: np.ndarray, *, radius: float = 0.08,
                     max_nn: int = 30) -> np.ndarray:
    """PCA normals (Open3D), each flipped to face the camera that imaged its point."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.asarray(xyz, dtype=np.float64))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    normals = np.asarray(pcd.normals)
    flip = np.einsum("ij,ij->i", normals, cameras - xyz) < 0
    normals[flip] *= -1
    return normals


def write_mesh_ply(path: str | Path, mesh: Mesh) -> None:
    """Binary PLY: double x, y, z in the CRS, uchar RGB, uchar ``synthesised``, faces."""
    vdt = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1"), ("green", "u1"),
                    ("blue", "u1"), ("synthesised", "u1")])
    v = np.empty(len(mesh.vertices), dtype=vdt)
    world = mesh.vertices.astype(np.float64) + mesh.origin
    v["x"], v["y"], v["z"] = world.T
    rgb = np.clip(np.rint(mesh.colors * 255), 0, 255).astype(np.uint8)
    v["red"], v["green"], v["blue"] = rgb.T
    v["synthesised"] = mesh.synthesised
    fdt = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
    f = np.empty(len(mesh.faces), dtype=fdt)
    f["n"] = 3
    f["i"] = mesh.faces
    header = ["ply", "format binary_little_endian 1.0", "comment written by pirqa",
              "comment synthesised=1 marks vertices restored by the model, not observed"]
    if mesh.crs:
        header.append("comment crs " + " ".join(str(mesh.crs).split()))
    header += [f"element vertex {len(v)}", "property double x", "property double y",
               "property double z", "property uchar red", "property uchar green",
               "property uchar blue", "property uchar synthesised",
               f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(v.tobytes())
        fh.write(f.tobytes())


# the provenance-coloured GLB: evidence light grey, restored parts orange
OBSERVED_COLOUR = (0.78, 0.78, 0.78)
RESTORED_COLOUR = (1.0, 0.45, 0.05)


def provenance_colours(synthesised: np.ndarray) -> np.ndarray:
    """(V, 3) float32 colours that show provenance: grey where observed, orange where restored."""
    restored = np.asarray(synthesised) != 0
    return np.where(restored[:, None], np.asarray(RESTORED_COLOUR, dtype=np.float32),
                    np.asarray(OBSERVED_COLOUR, dtype=np.float32)).astype(np.float32)


def write_glb(path: str | Path, mesh: Mesh, *, provenance: bool = False) -> None:
    """Binary glTF 2.0 for web viewers: positions (local, metres, z up turned to glTF's y up),
    vertex colours, and a custom ``_SYNTHESISED`` attribute (1.0 = restored by the model).

    With ``provenance`` the vertex colours show provenance instead of the real colours
    (:func:`provenance_colours`), so any glTF viewer shows what was restored. The local origin,
    the CRS and the colouring go into the asset's ``extras`` so the model can be placed back.
    """
    pos = mesh.vertices[:, [0, 2, 1]].astype(np.float32)
    pos[:, 2] *= -1  # right-handed: (x, z, -y)
    col = (provenance_colours(mesh.synthesised) if provenance
           else np.clip(mesh.colors, 0, 1).astype(np.float32))
    syn = mesh.synthesised.astype(np.float32)
    idx = mesh.faces.astype(np.uint32).ravel()
    blobs = [pos.tobytes(), col.tobytes(), syn.tobytes(), idx.tobytes()]
    views, offset = [], 0
    for i, blob in enumerate(blobs):
        view = {"buffer": 0, "byteOffset": offset, "byteLength": len(blob)}
        view["target"] = 34963 if i == 3 else 34962
        views.append(view)
        offset += (len(blob) + 3) // 4 * 4
    n = len(pos)
    accessors = [
        {"bufferView": 0, "componentType": 5126, "count": n, "type": "VEC3",
         "min": pos.min(axis=0).tolist() if n else [0, 0, 0],
         "max": pos.max(axis=0).tolist() if n else [0, 0, 0]},
        {"bufferView": 1, "componentType": 5126, "count": n, "type": "VEC3"},
        {"bufferView": 2, "componentType": 5126, "count": n, "type": "SCALAR"},
        {"bufferView": 3, "componentType": 5125, "count": int(idx.size), "type": "SCALAR"},
    ]
    gltf = {
        "asset": {"version": "2.0", "generator": "pirqa",
                  "extras": {"origin": mesh.origin.tolist(), "crs": mesh.crs,
                             "axes": "glTF (x, y, z) = local (x, z, -y) metres",
                             "colours": "provenance" if provenance else "true"}},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0, "name": "structure"}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "COLOR_0": 1,
                                                   "_SYNTHESISED": 2},
                                    "indices": 3, "mode": 4}]}],
        "buffers": [{"byteLength": offset}], "bufferViews": views, "accessors": accessors,
    }
    js = json.dumps(gltf, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    binary = b"".join(b + b"\0" * (-len(b) % 4) for b in blobs)
    total = 12 + 8 + len(js) + 8 + len(binary)
    with open(path, "wb") as fh:
        fh.write(struct.pack("<III", 0x46546C67, 2, total))
        fh.write(struct.pack("<II", len(js), 0x4E4F534A) + js)
        fh.write(struct.pack("<II", len(binary), 0x004E4942) + binary)


def read_glb_json(path: str | Path) -> dict:
    """The JSON chunk of a GLB file (for checks)."""
    data = Path(path).read_bytes()
    magic, version, total = struct.unpack_from("<III", data, 0)
    if magic != 0x46546C67 or version != 2 or total != len(data):
        raise PirqaInputError("not a glTF 2.0 binary file", source=str(path))
    length, kind = struct.unpack_from("<II", data, 12)
    return json.loads(data[20:20 + length])
