# Stage 2 (paper's stage 2a/2b): each query video is localized frame by frame against its
# phantom's registered reference (localize), ray cast into the CT mesh (visibility), scored per
# calyx (visitation), pictured for a visual check (qa) and, where truth exists, evaluated
# (evaluate). See calyxcheck/localization/, visibility.py, visitation.py, meshrender.py and
# evaluation.py.


rule localize:
    input:
        table=lambda wc: frames_table(wc.video),
        images=f"{RESULTS}/frames/{{video}}/images",
        mask=f"{RESULTS}/frames/{{video}}/mask.png",
        model=reference_file("sfm_ct"),
        database=reference_file("database.db"),
        keyframes=reference_file("keyframes.parquet"),
        summary=reference_file("reconstruction.json"),
        mesh=reference_file("ct_mesh.ply"),
        intrinsics=video_intrinsics,
    output:
        poses=f"{RESULTS}/poses/{{video}}.parquet",
    log:
        f"{RESULTS}/logs/localize/{{video}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/localize/{{video}}.tsv"
    params:
        conf=config["localize"],
    # one core a video: a cohort's videos then run side by side, which keeps both cores of a
    # two-core machine busy (the tracked frames leave a second thread of one video idle); a
    # video alone goes faster with `--set-threads localize=2` (its next frames' features
    # are then extracted while the current one is matched)
    threads: 1
    resources:
        mem_mb=3000,
        runtime=60,
        **({"gpu": 1} if LEARNED else {}),
    conda:
        CONDA_ENV
    script:
        str(SCRIPTS / "localize.py")


rule visibility:
    input:
        poses=f"{RESULTS}/poses/{{video}}.parquet",
        mesh=reference_file("ct_mesh.ply"),
        labels=reference_file("vertex_labels.parquet"),
        calyces=reference_file("calyces.parquet"),
        intrinsics=video_intrinsics,
        mask=f"{RESULTS}/frames/{{video}}/mask.png",
        table=lambda wc: frames_table(wc.video),  # the frames' crop and scale
    output:
        visibility=f"{RESULTS}/visibility/{{video}}.parquet",
    log:
        f"{RESULTS}/logs/visibility/{{video}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/visibility/{{video}}.tsv"
    params:
        conf=config["visibility"],
    threads: 1
    resources:
        mem_mb=2000,
        runtime=30,
    conda:
        CONDA_ENV
    script:
        str(SCRIPTS / "visibility.py")


rule visitation:
    input:
        unpack(visitation_threshold),
        visibility=f"{RESULTS}/visibility/{{video}}.parquet",
        poses=f"{RESULTS}/poses/{{video}}.parquet",
        calyces=reference_file("calyces.parquet"),
    output:
        visitation=f"{RESULTS}/visitation/{{video}}.parquet",
    log:
        f"{RESULTS}/logs/visitation/{{video}}.log",
    params:
        conf=config["visitation"],
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    conda:
        CONDA_ENV
    script:
        str(SCRIPTS / "visitation.py")


rule qa:
    input:
        poses=f"{RESULTS}/poses/{{video}}.parquet",
        table=lambda wc: frames_table(wc.video),
        images=f"{RESULTS}/frames/{{video}}/images",
        mask=f"{RESULTS}/frames/{{video}}/mask.png",
        mesh=reference_file("ct_mesh.ply"),
        labels=reference_file("vertex_labels.parquet"),
        calyces=reference_file("calyces.parquet"),
        intrinsics=video_intrinsics,
    output:
        qa=directory(f"{RESULTS}/qa/{{video}}"),
    log:
        f"{RESULTS}/logs/qa/{{video}}.log",
    params:
        n=config["qa"]["n"],
        seed=config["qa"]["seed"],
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    conda:
        CONDA_ENV
    script:
        str(SCRIPTS / "qa.py")


rule evaluate:
    input:
        poses=f"{RESULTS}/poses/{{video}}.parquet",
        visitation=f"{RESULTS}/visitation/{{video}}.parquet",
        gt=video_gt_poses,
        em=video_em_track,
        annotations=annotations_file,
    output:
        evaluation=f"{RESULTS}/evaluation/{{video}}.json",
    log:
        f"{RESULTS}/logs/evaluate/{{video}}.log",
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    conda:
        CONDA_ENV
    script:
        str(SCRIPTS / "evaluate.py")
