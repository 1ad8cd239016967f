# Stage 'reference' (paper's stage 1): each phantom's reference videos -> a COLMAP model
# (reconstruct), registered to the CT mesh as a similarity transform then corrected piece by
# piece against the CT wall (register; calyxcheck/refine.py), and its
# accuracy against the CT and, where they exist, EM tracks and ground-truth poses (accuracy).
# See calyxcheck/reconstruction.py, calyxcheck/registration.py and calyxcheck/accuracy.py.


rule reconstruct:
    input:
        tables=reference_frame_tables,
        masks=reference_masks,
        images=reference_image_dirs,
        intrinsics=reference_intrinsics,
        # the EM-tracked reference videos' tracks: position priors for the mapper
        em=reference_em_tracks,
    output:
        model=directory(f"{RESULTS}/reference/{{phantom}}/sfm"),
        database=f"{RESULTS}/reference/{{phantom}}/database.db",
        keyframes=f"{RESULTS}/reference/{{phantom}}/keyframes.parquet",
        summary=f"{RESULTS}/reference/{{phantom}}/reconstruction.json",
    log:
        f"{RESULTS}/logs/reconstruct/{{phantom}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/reconstruct/{{phantom}}.tsv"
    params:
        videos=reference_videos,
        frames_root=f"{RESULTS}/frames",
        conf=config["reconstruct"],
        em=reference_em_track_map,
    threads: 2
    resources:
        mem_mb=6000,
        runtime=60,
        # ALIKED + LightGlue run on a GPU where there is one (a SLURM profile routes on it)
        **({"gpu": 1} if LEARNED else {}),
    conda:
        CONDA_ENV
    script:
        str(SCRIPTS / "reconstruct.py")


rule register:
    input:
        model=f"{RESULTS}/reference/{{phantom}}/sfm",
        mesh=f"{RESULTS}/reference/{{phantom}}/ct_mesh.ply",
        keyframes=f"{RESULTS}/reference/{{phantom}}/keyframes.parquet",
        # the EM-tracked reference videos' tracks: a check the CT wall cannot make
        em=reference_em_tracks,
        # for a new mapping when the images or an EM track contradict the registered model
        database=f"{RESULTS}/reference/{{phantom}}/database.db",
        summary=f"{RESULTS}/reference/{{phantom}}/reconstruction.json",
        images=reference_image_dirs,
    output:
        registration=f"{RESULTS}/reference/{{phantom}}/registration.json",
        model=directory(f"{RESULTS}/reference/{{phantom}}/sfm_ct"),
    log:
        f"{RESULTS}/logs/register/{{phantom}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/register/{{phantom}}.tsv"
    params:
        conf={k: v for k, v in config["register"].items() if k != "manual"},
        manual=manual_registration,
        em=reference_em_track_map,
        frames_root=f"{RESULTS}/frames",
    # one core, except in a new mapping (register.remap_attempts)
    threads: 2
    resources:
        mem_mb=4000,
        runtime=30,
    conda:
        CONDA_ENV
    script:
        str(SCRIPTS / "register.py")


rule accuracy:
    input:
        model=f"{RESULTS}/reference/{{phantom}}/sfm_ct",
        mesh=f"{RESULTS}/reference/{{phantom}}/ct_mesh.ply",
        summary=f"{RESULTS}/reference/{{phantom}}/reconstruction.json",
        registration=f"{RESULTS}/reference/{{phantom}}/registration.json",
        keyframes=f"{RESULTS}/reference/{{phantom}}/keyframes.parquet",
        em=reference_em_tracks,
        gt=reference_gt_poses,
    output:
        accuracy=f"{RESULTS}/reference/{{phantom}}/accuracy.json",
    log:
        f"{RESULTS}/logs/accuracy/{{phantom}}.log",
    params:
        em=reference_em_track_map,
        gt=reference_gt_pose_map,
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        CONDA_ENV
    script:
        str(SCRIPTS / "accuracy.py")
