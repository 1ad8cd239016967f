"""The reference a query video is localized against: a phantom's COLMAP model in CT mm, its
keyframes' local features, 3D points and global descriptors, loaded once
(:class:`ReferenceIndex`) from ``sfm_ct/``, ``database.db`` (read-only) and
``keyframes.parquet``.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..camera import Camera, camera_center
from ..features import decode_descriptors, Features, make_conf as feature_conf
from ..retrieval import Vocabulary
from .settings import LocalizationError, make_conf

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------- the reference
def open_database_readonly(database: Path):
    """A COLMAP database opened read-only with sqlite3 (the file is never written).

    Returns ``(ids, read_keypoints, read_descriptors, close)``: image name -> image_id, and
    functions image_id -> (n, cols) float32 keypoints (COLMAP pixels) and (n, d) uint8
    descriptors.
    """
    import sqlite3

    try:
        con = sqlite3.connect(f"{Path(database).resolve().as_uri()}?mode=ro", uri=True)
        ids = {name: int(iid) for iid, name in con.execute("SELECT image_id, name FROM images")}
    except sqlite3.Error as e:
        raise LocalizationError(f"{database}: not a readable COLMAP database: {e}") from None

    def _blob(table: str, iid: int, dtype) -> np.ndarray:
        row = con.execute(f"SELECT rows, cols, data FROM {table} WHERE image_id = ?",
                          (iid,)).fetchone()
        if row is None or row[0] == 0:
            return np.zeros((0, row[1] if row else 0), dtype)
        rows, cols, data = row
        arr = np.frombuffer(data, dtype)
        if arr.size != rows * cols:
            raise LocalizationError(f"{database}: {table} of image {iid} hold {len(data)} bytes, "
                                    f"not {rows} x {cols} {np.dtype(dtype).name}")
        return arr.reshape(rows, cols)

    return (ids, lambda iid: _blob("keypoints", iid, np.float32),
            lambda iid: _blob("descriptors", iid, np.uint8), con.close)


@dataclass(eq=False)
class ReferenceIndex:
    """What localization needs of a registered reference model, loaded once per phantom.

    Built by :meth:`from_files` (or :meth:`from_dir`) from the registered COLMAP model
    (``sfm_ct/``, CT mm), its ``database.db`` (keypoints and descriptors of every keyframe) and
    ``keyframes.parquet``. Only registered images are kept. Descriptors stay in COLMAP's uint8
    form (128 B per feature instead of 512) and are converted per match.

    The VLAD vocabulary is trained here on a sample of the reference descriptors. It is
    deterministic: the sample is drawn and k-means is seeded from ``seed`` alone, so the same
    reference and settings always give the same vocabulary and hence the same retrieval. With
    ``netvlad_checkpoint`` set there is no vocabulary: the global descriptors are the NetVLAD
    ones stage 1 stored in ``keyframes.parquet`` (column ``global_descriptor``).

    Attributes
    ----------
    names : list of str, (n,)
        COLMAP image names of the registered reference images.
    image_ids : (n,) int64
        Their COLMAP image ids.
    video_ids : list of str, (n,)
        Reference video of each image (``keyframes.parquet``).
    frames : (n,) int64
        Source-frame index of each image in its video.
    keypoints : list of (m_i, 2) float32
        Keypoints, OpenCV pixel convention.
    descriptors : list of (m_i, d) uint8
        Descriptor rows as the database stores them (see :func:`~calyxcheck.features.encode_descriptors`).
    point3D_ids : list of (m_i,) int64
        The model's 3D point observed by each keypoint, -1 when none.
    point_ids : (p,) int64, sorted
        Ids of the model's 3D points; ``point_xyz[k]`` is the position of ``point_ids[k]``.
    point_xyz : (p, 3) float64
        3D point positions, CT mm.
    R : (n, 3, 3) float64, t : (n, 3) float64
        Camera-from-CT poses of the reference images (mm).
    centres : (n, 3) float64
        Camera centres, CT mm.
    camera : Camera
        The model's (first) camera, for a consistency check against the query intrinsics.
    features_conf : dict
        The feature-extractor settings queries must use.
    vocabulary : Vocabulary or None
        None with NetVLAD.
    vlad : (n, D) float32
        Global descriptors of the reference images, L2-normalised: VLAD (D = k * d) or NetVLAD.
    source : str
        The model folder it was built from.
    retrieval : str
        ``"vlad"`` or ``"netvlad"``: what ``vlad`` holds.
    """

    names: list[str]
    image_ids: np.ndarray
    video_ids: list[str]
    frames: np.ndarray
    keypoints: list[np.ndarray]
    descriptors: list[np.ndarray]
    point3D_ids: list[np.ndarray]
    point_ids: np.ndarray
    point_xyz: np.ndarray
    R: np.ndarray
    t: np.ndarray
    centres: np.ndarray
    camera: Camera
    features_conf: dict
    vocabulary: Vocabulary | None
    vlad: np.ndarray
    source: str = ""
    retrieval: str = "vlad"

    def __len__(self) -> int:
        return len(self.names)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_dir(cls, reference_dir: str | Path, conf: dict | None = None) -> ReferenceIndex:
        """The index of a stage-1 output folder ``reference/{phantom}/``.

        Reads ``sfm_ct/``, ``database.db``, ``keyframes.parquet`` and, when present,
        ``reconstruction.json`` (for the feature settings the reference was built with, and
        to warn when its NetVLAD settings differ from ``conf``'s).
        """
        d = Path(reference_dir)
        features_conf = None
        rj = d / "reconstruction.json"
        if rj.is_file():
            try:
                ref_conf = json.loads(rj.read_text()).get("conf", {})
                features_conf = ref_conf.get("features")
            except (json.JSONDecodeError, AttributeError) as e:
                raise LocalizationError(f"{rj}: not a reconstruction summary ({e})") from e
            _check_netvlad_settings(make_conf(conf), ref_conf, rj)
        return cls.from_files(d / "sfm_ct", d / "database.db", d / "keyframes.parquet", conf,
                              reference_features=features_conf)

    @classmethod
    def from_files(cls, model_dir: str | Path, database: str | Path, keyframes: str | Path,
                   conf: dict | None = None, reference_features: dict | None = None) -> ReferenceIndex:
        """Build the index from explicit paths.

        Parameters
        ----------
        model_dir : the registered COLMAP model (``sfm_ct/``), CT mm.
        database : its COLMAP ``database.db`` (keypoints +0.5 px, uint8 descriptors).
        keyframes : ``keyframes.parquet`` of the reconstruction (``video_id, frame, name``).
        conf : localization settings (:data:`DEFAULT_CONF`; ``features``, ``vocabulary_size``,
            ``vocabulary_samples``, ``seed`` and ``netvlad_checkpoint`` are used here).
        reference_features : the extractor settings the reference was built with; used when
            ``conf['features']`` is None.

        Raises
        ------
        LocalizationError
            A file is missing or unreadable, the model has no registered image or 3D point, or
            the database or keyframe table does not belong to the model; with
            ``netvlad_checkpoint``, the keyframe table has no usable ``global_descriptor``
            column (the reference was built without NetVLAD).
        """
        import pycolmap

        conf = make_conf(conf)
        model_dir, database, keyframes = Path(model_dir), Path(database), Path(keyframes)
        if not model_dir.is_dir():
            raise LocalizationError(f"{model_dir}: registered reference model (sfm_ct/) not found")
        if not database.is_file():
            raise LocalizationError(f"{database}: COLMAP database of the reference not found")
        if not keyframes.is_file():
            raise LocalizationError(f"{keyframes}: keyframe table of the reference not found")
        try:
            rec = pycolmap.Reconstruction(model_dir)
        except Exception as e:  # pycolmap raises plain RuntimeErrors / ValueErrors
            raise LocalizationError(f"{model_dir}: cannot read the COLMAP model ({e})") from e
        images = sorted((img for img in rec.images.values() if img.has_pose), key=lambda i: i.name)
        if not images:
            raise LocalizationError(f"{model_dir}: the model has no registered image")
        if rec.num_points3D() == 0:
            raise LocalizationError(f"{model_dir}: the model has no 3D points")

        kf = pq.read_table(keyframes)
        missing_cols = {"video_id", "frame", "name"} - set(kf.column_names)
        if missing_cols:
            raise LocalizationError(f"{keyframes}: missing column(s) {', '.join(sorted(missing_cols))}")
        kf_rows = {r["name"]: r for r in kf.select(["video_id", "frame", "name"]).to_pylist()}
        unknown = [img.name for img in images if img.name not in kf_rows]
        if unknown:
            raise LocalizationError(f"{keyframes}: {len(unknown)} registered images of {model_dir} "
                                    f"are not listed, e.g. {unknown[0]!r}; the files come from "
                                    "different reconstructions")

        # 3D points: sorted ids for a searchsorted lookup instead of a dict of objects
        pids = np.array(sorted(rec.point3D_ids()), np.int64)
        xyz = np.array([rec.points3D[int(p)].xyz for p in pids], np.float64).reshape(-1, 3)

        # read-only, straight from SQLite: pycolmap's Database.open writes to the file, and a
        # new mtime on database.db would make Snakemake rerun every other localization
        db_ids, read_keypoints, read_descriptors, close = open_database_readonly(database)
        try:
            keypoints, descriptors, point3D_ids = [], [], []
            for img in images:
                if img.name not in db_ids:
                    raise LocalizationError(f"{database}: image {img.name!r} of {model_dir} is not in "
                                            "the database")
                iid = db_ids[img.name]
                kp = read_keypoints(iid)
                desc = read_descriptors(iid)
                n2d = img.num_points2D()
                if len(kp) != n2d or len(desc) != n2d:
                    raise LocalizationError(
                        f"{database}: image {img.name!r} has {len(kp)} keypoints and {len(desc)} "
                        f"descriptors but {n2d} points in {model_dir}; the database does not "
                        "belong to the model")
                ids = np.full(n2d, -1, np.int64)
                obs = img.get_observation_point2D_idxs()
                if obs:
                    pts = img.points2D
                    ids[obs] = [pts[i].point3D_id for i in obs]
                keypoints.append(np.ascontiguousarray(kp[:, :2] - 0.5))  # COLMAP -> OpenCV pixels
                descriptors.append(desc)
                point3D_ids.append(ids)
        finally:
            close()

        R = np.stack([img.cam_from_world().rotation.matrix() for img in images])
        t = np.stack([np.asarray(img.cam_from_world().translation, np.float64) for img in images])
        cam = rec.cameras[images[0].camera_id]
        p = list(cam.params)
        dist = (p[4], p[5], p[6], p[7], 0.0) if cam.model.name == "OPENCV" else (0.0,) * 5
        model_camera = Camera(int(cam.width), int(cam.height), cam.focal_length_x, cam.focal_length_y,
                              cam.principal_point_x - 0.5, cam.principal_point_y - 0.5, dist)

        fconf = conf["features"] if conf["features"] is not None else (reference_features or {})
        if conf["features"] is not None and reference_features is not None \
                and feature_conf(conf["features"]) != feature_conf(reference_features):
            log.warning("localize.features %s differ from the reference's %s; matching suffers",
                        conf["features"], reference_features)
        ftype = feature_conf(fconf)["type"]
        if reference_features is not None and feature_conf(reference_features)["type"] != ftype:
            raise LocalizationError(f"{database}: the reference holds {feature_conf(reference_features)['type']} "
                                    f"descriptors; localize.features cannot switch them to {ftype}")

        if conf["netvlad_checkpoint"] is not None:
            # NetVLAD: the descriptors stage 1 computed with the network, nothing to train
            vocab = None
            vlad = _stored_global_descriptors(kf, [img.name for img in images], keyframes)
        else:
            # vocabulary: a fixed-seed sample (memory stays bounded whatever the model's size)
            rng = np.random.default_rng(int(conf["seed"]))
            per_image = max(1, math.ceil(conf["vocabulary_samples"] / len(images)))
            try:
                sample = [decode_descriptors(d[rng.choice(len(d), min(per_image, len(d)), replace=False)], ftype)
                          for d in descriptors if len(d)]
            except ValueError as e:
                raise LocalizationError(f"{database}: {e}") from e
            try:
                vocab = Vocabulary.train(sample, k=int(conf["vocabulary_size"]),
                                         max_samples=int(conf["vocabulary_samples"]), seed=int(conf["seed"]))
            except ValueError as e:
                raise LocalizationError(f"{database}: {e}") from e
            vlad = np.stack([vocab.vlad(decode_descriptors(d, ftype)) for d in descriptors]).astype(np.float32)
        index = cls(
            names=[img.name for img in images],
            image_ids=np.array([db_ids[img.name] for img in images], np.int64),
            video_ids=[str(kf_rows[img.name]["video_id"]) for img in images],
            frames=np.array([int(kf_rows[img.name]["frame"]) for img in images], np.int64),
            keypoints=keypoints, descriptors=descriptors, point3D_ids=point3D_ids,
            point_ids=pids, point_xyz=xyz, R=R, t=t, centres=camera_center(R, t),
            camera=model_camera, features_conf=dict(fconf), vocabulary=vocab, vlad=vlad,
            source=str(model_dir), retrieval="vlad" if vocab is not None else "netvlad",
        )
        log.info("reference %s: %d registered images, %d 3D points, %d features (median %d / image)",
                 model_dir, len(images), len(pids), sum(len(k) for k in keypoints),
                 int(np.median([len(k) for k in keypoints])))
        return index

    # ------------------------------------------------------------------ queries
    def features(self, i: int, triangulated_only: bool = False) -> tuple[Features, np.ndarray]:
        """Features of reference image ``i`` (float descriptors, L2-normalised) and the
        (n,) indices of its keypoints they are; ``triangulated_only``: only the keypoints that
        are observations of a 3D point (the only ones PnP can use)."""
        sel = np.nonzero(self.point3D_ids[i] >= 0)[0] if triangulated_only else \
            np.arange(len(self.keypoints[i]))
        return Features(self.keypoints[i][sel], np.zeros(len(sel), np.float32),
                        decode_descriptors(self.descriptors[i][sel], self.features_conf.get("type", "sift")),
                        (self.camera.width, self.camera.height)), sel

    def points(self, ids: np.ndarray) -> np.ndarray:
        """(k,) 3D point ids (all present in the model) -> (k, 3) positions, CT mm."""
        return self.point_xyz[np.searchsorted(self.point_ids, ids)]

    def nearest(self, centre_mm: np.ndarray, k: int) -> np.ndarray:
        """Indices (<= k,) of the reference images whose camera centres are nearest ``centre_mm``."""
        if k <= 0:
            return np.zeros(0, np.int64)
        d = np.linalg.norm(self.centres - np.asarray(centre_mm, float), axis=1)
        k = min(k, len(d))
        idx = np.argpartition(d, k - 1)[:k]
        return idx[np.argsort(d[idx])]


def _stored_global_descriptors(kf: pa.Table, names: list[str], keyframes: Path) -> np.ndarray:
    """(n, D) float32 NetVLAD descriptors of the images ``names`` from the keyframe table's
    ``global_descriptor`` column (rows matched by name), as stage 1 wrote them."""
    col = "global_descriptor"
    if col not in kf.column_names:
        raise LocalizationError(
            f"{keyframes}: no '{col}' column: the reference was built without NetVLAD, but "
            "localize.netvlad_checkpoint is set; set reconstruct.netvlad_checkpoint (the same "
            "checkpoint) and rebuild the reference, or set localize.netvlad_checkpoint to null "
            "for VLAD")
    row_of = {name: i for i, name in enumerate(kf["name"].to_pylist())}
    rows = kf[col].take(pa.array([row_of[n] for n in names], pa.int64())).combine_chunks()
    if not (pa.types.is_list(rows.type) or pa.types.is_large_list(rows.type)) or rows.null_count:
        raise LocalizationError(f"{keyframes}: '{col}' is not a list of numbers per image "
                                f"({rows.type}, {rows.null_count} null)")
    lengths = rows.value_lengths().to_numpy(zero_copy_only=False)
    if len(set(lengths.tolist())) != 1 or lengths[0] == 0:
        raise LocalizationError(f"{keyframes}: the images' '{col}' have different or no lengths "
                                f"({sorted(set(lengths.tolist()))[:5]})")
    try:
        values = rows.flatten().to_numpy(zero_copy_only=False).astype(np.float32)
    except (pa.ArrowInvalid, TypeError, ValueError) as e:
        raise LocalizationError(f"{keyframes}: '{col}' does not hold numbers ({e})") from e
    out = values.reshape(len(names), int(lengths[0]))
    if not np.isfinite(out).all():
        raise LocalizationError(f"{keyframes}: '{col}' holds non-finite values")
    return np.ascontiguousarray(out)


def _check_netvlad_settings(conf: dict, ref_conf: dict, summary: Path) -> None:
    """Warn when localization's NetVLAD settings differ from those the reference was built with
    (its ``reconstruction.json`` ``conf``): query and reference descriptors must come from the
    same network on the same input size."""
    ckpt = conf["netvlad_checkpoint"]
    ref_ckpt = ref_conf.get("netvlad_checkpoint") if isinstance(ref_conf, dict) else None
    if ckpt is None or ref_ckpt is None:
        return                           # VLAD; or NetVLAD without a reference to compare
    if Path(ckpt).expanduser().resolve() != Path(ref_ckpt).expanduser().resolve():
        log.warning("localize.netvlad_checkpoint %s is not the checkpoint the reference was "
                    "built with (%s, %s); retrieval needs the same network", ckpt, ref_ckpt, summary)
    if conf["netvlad_resize_px"] != ref_conf.get("netvlad_resize_px"):
        log.warning("localize.netvlad_resize_px %s differs from the reference's %s (%s); "
                    "retrieval suffers", conf["netvlad_resize_px"],
                    ref_conf.get("netvlad_resize_px"), summary)
