"""Triangle meshes with vertex colours (PLY, via plyfile) as renderable scenes.

Vertex colours of scanned meshes are baked radiance (lighting included), so they are drawn
unlit. They are taken as sRGB-encoded (8-bit values as an image would store them), optionally
with an extra exponent ``gamma`` (``c ** gamma``, ``> 1`` restores contrast to washed-out
scans), and decoded to linear radiance for the sensor model.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from reloc.data.synth.scene import Geometry, Lighting, Material, Scene
from reloc.data.synth.sensor import srgb_decode

__all__ = ["load_ply_mesh", "mesh_scene"]

_COLOR_NAMES = (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"))
_FACE_NAMES = ("vertex_indices", "vertex_index")


def load_ply_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a PLY triangle mesh: ``(positions (N, 3) float64, colours (N, 3) in [0, 1], faces (M, 3) int64)``.

    Polygons with more than three corners are split into triangle fans. Raises
    ``FileNotFoundError`` or ``ValueError`` naming the file for a missing file, an unreadable PLY,
    missing vertex coordinates, missing vertex colours or missing faces.
    """
    from plyfile import PlyData

    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"mesh file {path} does not exist (expected a PLY triangle mesh with vertex colours)")
    try:
        ply = PlyData.read(str(path))
    except Exception as e:  # plyfile raises PlyParseError, ValueError, struct errors...
        raise ValueError(f"mesh file {path}: not a readable PLY file ({type(e).__name__}: {e})") from e
    names = [el.name for el in ply.elements]
    if "vertex" not in names:
        raise ValueError(f"mesh file {path}: no 'vertex' element (found elements {names})")
    v = ply["vertex"].data
    props = v.dtype.names or ()
    if not all(k in props for k in ("x", "y", "z")):
        raise ValueError(f"mesh file {path}: vertices need x, y, z properties (found {list(props)})")
    pos = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
    for rgb in _COLOR_NAMES:
        if all(k in props for k in rgb):
            cols = np.stack([v[k] for k in rgb], 1)
            break
    else:
        raise ValueError(
            f"mesh file {path}: no vertex colours (expected properties red, green, blue on element 'vertex'; "
            f"found {list(props)}); the renderer needs a coloured mesh"
        )
    if np.issubdtype(cols.dtype, np.integer):
        colors = cols.astype(np.float64) / float(np.iinfo(cols.dtype).max)
    else:
        colors = np.clip(cols.astype(np.float64), 0.0, 1.0)
    if "face" not in names or len(ply["face"].data) == 0:
        raise ValueError(f"mesh file {path}: no faces (a triangle mesh is needed; a point cloud cannot be rendered)")
    fdata = ply["face"].data
    key = next((k for k in _FACE_NAMES if k in (fdata.dtype.names or ())), None)
    if key is None:
        raise ValueError(f"mesh file {path}: faces need a 'vertex_indices' list property (found {list(fdata.dtype.names or ())})")
    faces = _triangulate(fdata[key], path)
    if faces.size and (faces.min() < 0 or faces.max() >= len(pos)):
        raise ValueError(f"mesh file {path}: face indices outside the {len(pos)} vertices")
    if not np.isfinite(pos).all():
        raise ValueError(f"mesh file {path}: vertex coordinates contain NaN or INF")
    return pos, colors, faces


def _triangulate(polys, path: Path) -> np.ndarray:
    lengths = np.fromiter((len(p) for p in polys), np.int64, count=len(polys))
    if (lengths < 3).any():
        raise ValueError(f"mesh file {path}: a face has fewer than 3 vertices")
    if (lengths == 3).all():
        return np.stack(list(polys)).astype(np.int64)
    tris = []
    for p in polys:
        p = np.asarray(p, np.int64)
        tris.extend((p[0], p[i], p[i + 1]) for i in range(1, len(p) - 1))
    return np.asarray(tris, np.int64)


def mesh_scene(
    path: str | Path,
    up: np.ndarray,
    gamma: float = 1.0,
    name: str = "mesh",
) -> Scene:
    """A :class:`Scene` of a vertex-coloured PLY mesh drawn unlit; ``up`` is the world up axis.

    The floor height (for people in the ``dynamic`` condition) is the 1st percentile of the
    vertices' heights along ``up``. Lit objects added later (people) get a soft ambient and sky light.
    """
    pos, colors, faces = load_ply_mesh(path)
    up = np.asarray(up, np.float64)
    up = up / np.linalg.norm(up)
    linear = srgb_decode(np.power(colors, gamma))
    white = Material("vertex-colour", np.full((1, 1, 3), 255, np.uint8), repeat=True, lit=False)
    geom = Geometry(
        white,
        pos.astype(np.float32),
        np.zeros((len(pos), 2), np.float32),
        linear.astype(np.float32),
        faces.astype(np.uint32),
    )
    heights = pos @ up
    return Scene(
        name=name,
        geometries=[geom],
        lighting=Lighting(ambient=(0.45, 0.45, 0.45), sky=0.5),
        up=up,
        floor_height=float(np.percentile(heights, 1.0)),
        info={"kind": "mesh", "mesh": str(Path(path).expanduser()), "vertices": len(pos), "faces": len(faces), "gamma": gamma},
    )
