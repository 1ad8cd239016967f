"""A tiny phantom's CT mesh, camera, mask and a trainee trajectory with its ground-truth poses
table: the world that the visibility and visitation tests share (:func:`make_world`).

Units: millimetres; poses camera-from-CT.
"""

from __future__ import annotations

import cv2
import nibabel as nib
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from calyxcheck.camera import Camera, pose_to_qt
from calyxcheck.segmentation import mesh_main
from calyxcheck.synth.anatomy import AnatomyParams
from calyxcheck.synth.phantom import build_phantom
from calyxcheck.synth.trajectory import generate_trajectory

TINY = AnatomyParams(n_minor=(4, 4), n_major=(2, 2))
STRIDE = 2            # the frames stage keeps every 2nd source frame
NOT_LOCALIZED = 7     # every 7th kept frame is "not localized" in the GT poses table
INTERPOLATED = 5      # ... and every 5th of the others is "interpolated"


# ----------------------------------------------------------------------------- the world
def poses_table(traj, stride: int = STRIDE, not_localized: int = NOT_LOCALIZED,
                interpolated: int = INTERPOLATED) -> pa.Table:
    """The ground-truth trajectory as a 'localize' poses table (one row per kept frame)."""
    frame = np.arange(0, traj.n_frames, stride)
    n = len(frame)
    qt = pose_to_qt(traj.R[frame], traj.t[frame])
    k = np.arange(n)
    loc = (k % not_localized) != 3 if not_localized else np.ones(n, bool)
    interp = loc & ((k % interpolated) == 1) if interpolated else np.zeros(n, bool)
    qt[~loc] = np.nan
    cols = {"frame": pa.array(frame, pa.int64()), "t_s": pa.array(frame / traj.fps),
            "localized": pa.array(loc),
            "reason": pa.array([None if ok else "too few inliers" for ok in loc], pa.string())}
    for i, c in enumerate(["qw", "qx", "qy", "qz", "tx", "ty", "tz"]):
        cols[c] = pa.array(qt[:, i])
    cols["n_inliers"] = pa.array(np.where(loc, 120, 3).astype(np.int32))
    cols["interpolated"] = pa.array(interp)
    return pa.table(cols)


def make_world(d) -> dict:
    """Phantom, mesh files, camera, mask, a trainee trajectory and its poses, under ``d``."""
    ph = build_phantom(3, TINY)
    img = nib.Nifti1Image(ph.nifti_data(), ph.nifti_affine())
    img.header.set_xyzt_units("mm", "sec")
    img.set_sform(ph.nifti_affine(), code=1)
    img.set_qform(ph.nifti_affine(), code=1)
    nib.save(img, str(d / "P.nii.gz"))
    (d / "P_calyces.tsv").write_text("label\tname\n" + "".join(
        f"{r['label']}\t{r['name']}\n" for r in ph.anatomy.calyx_table()))
    mesh = {"ply": d / "ct_mesh.ply", "labels": d / "vertex_labels.parquet",
            "calyces": d / "calyces.parquet"}
    mesh_main(d / "P.nii.gz", d / "P_calyces.tsv", mesh["ply"], mesh["labels"],
              mesh["calyces"], conf={})
    cal = {c.label: c for c in ph.anatomy.calyces}
    by_major: dict[int, list[int]] = {}
    for lab, c in sorted(cal.items()):
        by_major.setdefault(c.parent, []).append(lab)
    (visit, glance), skips = list(by_major.values())
    intents = {visit: "visit", glance: "glance", **{s: "skip" for s in skips}}
    traj = generate_trajectory(ph, "trainee", np.random.default_rng(0), intents=intents)
    camera = Camera.endoscope(256)
    camera.save(d / "intrinsics.json")
    mask = camera.field_mask()
    cv2.imwrite(str(d / "mask.png"), np.where(mask, 255, 0).astype(np.uint8))
    poses = poses_table(traj)
    pq.write_table(poses, d / "poses.parquet")
    return {"ph": ph, "dir": d, "mesh": mesh, "traj": traj, "camera": camera, "mask": mask,
            "intents": intents, "visit": visit, "glance": glance, "skips": skips,
            "poses": poses, "poses_path": d / "poses.parquet",
            "intrinsics": d / "intrinsics.json", "mask_png": d / "mask.png"}
