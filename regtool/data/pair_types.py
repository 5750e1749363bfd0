"""The records shared by the pair renderer (``pairs.py``) and the BOP reader (``bop.py``): the
evaluation protocols, the Pair, and a pair's mesh file. Both modules import this one, so
neither imports the other at load time (``pairs.load_pairs`` reads a BOP folder through ``bop``).
"""
from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from regtool.data.asset import MeshAsset
from regtool.errors import InputError
from regtool.geometry import invert_transform
from regtool.observation import Observation


MASK_KINDS = ("gt", "dilate", "mild", "bleed")
SENSOR_KINDS = ("default", "real-like", "real-capture")
TURN_KINDS = ("random", "resting", "mixed")


@dataclass
class Protocol:
    """How a protocol's pairs are drawn. Angles in degrees (symmetry-reduced relative rotation),
    pixel sizes in pixels.

    query_mask / ref_mask: the mask each view is given ("gt": the visible mask; "dilate",
    "mild", "bleed": ``regtool.data.pairs.perturb_mask``). query_sensor / ref_sensor: "default"
    (the caller's SensorConfig), "real-like" (``SensorConfig.real_like()``) or "real-capture"
    (``SensorConfig.real_capture()``: real-like plus per-capture depth bias, scale and warp).
    turn: "random" (random-axis relative rotation), "resting" (the object rests on the table
    plane on one of its stable faces in both views and turns about the plane's normal, each
    camera at its own elevation) or "mixed" (the two in equal share over the pair indices).
    The defaults (gt reference mask, caller's reference sensor, random turns) are the behaviour
    of the protocols that predate these fields, so their pairs do not change."""

    name: str
    angle_range: tuple[float, float] = (0.0, 90.0)
    query_mask: str = "gt"          # one of MASK_KINDS
    fixed_reference: bool = False
    n_distractors: tuple[int, int] = (0, 3)
    touching_prob: float = 0.6
    dilation_fraction: tuple[float, float] = (0.05, 0.25)
    query_sensor: str = "default"   # one of SENSOR_KINDS
    bleed_px: tuple[int, int] = (1, 3)   # "bleed": dilation radius drawn in this range, pixels
    ref_mask: str = "gt"            # one of MASK_KINDS, the reference's
    ref_sensor: str = "default"     # one of SENSOR_KINDS, the reference's
    turn: str = "random"            # one of TURN_KINDS


PROTOCOLS = {
    "view-pairs": Protocol("view-pairs"),
    "challenging": Protocol("challenging", (60.0, 90.0), "dilate", n_distractors=(2, 4), touching_prob=0.9),
    "mild": Protocol("mild", query_mask="mild"),
    "first-frame": Protocol("first-frame", fixed_reference=True),
    "real-like": Protocol("real-like", query_mask="bleed", query_sensor="real-like"),
    "real-reference": Protocol("real-reference", (0.0, 180.0), query_mask="bleed", query_sensor="real-capture",
                               ref_mask="bleed", ref_sensor="real-capture", turn="mixed"),
}
# seeds of each protocol's pairs; fixed so that a new protocol never renumbers the others
_PROTOCOL_CODES = {"challenging": 0, "first-frame": 1, "mild": 2, "view-pairs": 3, "real-like": 4,
                   "real-reference": 5}
BIN_DEG = 10.0


def get_protocol(name: str) -> Protocol:
    if name not in PROTOCOLS:
        raise InputError(f"protocol: expected one of {sorted(PROTOCOLS)}, got {name!r}")
    return PROTOCOLS[name]


@dataclass
class Pair:
    """Query/reference views of one object (see ``regtool.data.pairs``). Poses (4, 4) float64 metres
    model -> camera; model_points (M, 3) metres model frame; symmetries (S, 4, 4) model frame,
    identity first; query_visib_mask (H, W) bool ground-truth visible mask of the query."""

    pair_id: str
    query: Observation
    ref: Observation
    T_query_m2c: np.ndarray
    T_ref_m2c: np.ndarray
    obj_id: str
    model_points: np.ndarray
    diameter: float
    symmetries: np.ndarray
    mesh_path: str | None
    protocol: str
    rotation_deg: float
    query_visib_mask: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    @property
    def T_ref_from_query(self) -> np.ndarray:
        """(4, 4) metres: maps query-camera points into the reference camera frame."""
        return self.T_ref_m2c @ invert_transform(self.T_query_m2c)


def mesh_file(asset: MeshAsset, folder: str | os.PathLike | None = None) -> str:
    """Write (once) the asset as a metres PLY with vertex colours; return its path."""
    from regtool._o3d import o3d

    import zlib

    folder = Path(folder or Path(tempfile.gettempdir()) / "regtool_meshes")
    folder.mkdir(parents=True, exist_ok=True)
    digest = zlib.crc32(np.ascontiguousarray(asset.vertices).tobytes()) ^ zlib.crc32(asset.triangles.tobytes())
    path = folder / f"{asset.obj_id}_{digest:08x}.ply"  # content-keyed: equal names, other meshes
    if not path.exists():
        tmp = folder / f".{asset.obj_id}.{os.getpid()}.ply"
        o3d.io.write_triangle_mesh(str(tmp), asset.to_open3d(), write_ascii=False)
        os.replace(tmp, path)
    return str(path)
