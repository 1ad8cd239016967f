# Cohort level: what a training lab reads the next morning. The per-video results of every
# query video become one DuckDB database (cohort), a picture per video and an HTML page
# (video_report, cohort_report) and, where truth exists, the evaluation summary (summary).
# With visitation.vs_thd auto the threshold is learned from the annotations first (thresholds).
# See calyxcheck/cohort.py, thresholds.py, summary.py and report/.


rule thresholds:
    input:
        unpack(threshold_inputs),
        annotations=annotations_file,
    output:
        thresholds=THRESHOLDS_JSON,
    log:
        f"{RESULTS}/logs/thresholds.log",
    params:
        videos=lambda wc: annotated_videos(),
        visitation=config["visitation"],
        conf=config["thresholds"],
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        CONDA_ENV
    script:
        str(SCRIPTS / "thresholds.py")


rule cohort:
    input:
        visitation=lambda wc: [f"{RESULTS}/visitation/{v}.parquet" for v in query_videos()],
        poses=lambda wc: [f"{RESULTS}/poses/{v}.parquet" for v in query_videos()],
        calyces=lambda wc: [f"{RESULTS}/reference/{p}/calyces.parquet" for p in query_phantoms()],
        samples=SAMPLES_TSV,
        annotations=annotations_file,
    output:
        db=f"{RESULTS}/cohort.duckdb",
    log:
        f"{RESULTS}/logs/cohort.log",
    params:
        videos=lambda wc: query_videos(),
        phantoms=lambda wc: query_phantoms(),
        conf=config["cohort"],
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        CONDA_ENV
    script:
        str(SCRIPTS / "cohort.py")


rule summary:
    input:
        evaluation=lambda wc: [f"{RESULTS}/evaluation/{v}.json" for v in query_videos()],
        poses=lambda wc: [f"{RESULTS}/poses/{v}.parquet" for v in query_videos() if gt_poses_of(v)],
        gt=lambda wc: [gt_poses_of(v) for v in query_videos() if gt_poses_of(v)],
        accuracy=lambda wc: [accuracy_json(p) for p in query_phantoms()],
        thresholds=THRESHOLDS_JSON if AUTO_THRESHOLD else [],
    output:
        json=f"{RESULTS}/evaluation/summary.json",
        md=f"{RESULTS}/evaluation/summary.md",
    log:
        f"{RESULTS}/logs/summary.log",
    params:
        videos=lambda wc: query_videos(),
        gt_videos=lambda wc: [v for v in query_videos() if gt_poses_of(v)],
        phantoms=lambda wc: query_phantoms(),
        phantom_of=lambda wc: {v: VIDEOS[v]["phantom_id"] for v in query_videos()},
        vs_thd=config["visitation"]["vs_thd"],
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        CONDA_ENV
    script:
        str(SCRIPTS / "summary.py")


rule video_report:
    input:
        poses=f"{RESULTS}/poses/{{video}}.parquet",
        visitation=f"{RESULTS}/visitation/{{video}}.parquet",
        visibility=f"{RESULTS}/visibility/{{video}}.parquet",
        mesh=reference_file("ct_mesh.ply"),
        labels=reference_file("vertex_labels.parquet"),
        calyces=reference_file("calyces.parquet"),
    output:
        png=report(
            f"{RESULTS}/reports/{{video}}.png",
            caption="../report/video.rst",
            category="Per video",
            labels={"video": "{video}"},
        ),
    log:
        f"{RESULTS}/logs/video_report/{{video}}.log",
    params:
        operator=lambda wc: VIDEOS[wc.video]["operator_id"],
        conf=config["report"],
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        CONDA_ENV
    script:
        str(SCRIPTS / "video_report.py")


rule cohort_report:
    input:
        db=f"{RESULTS}/cohort.duckdb",
        pictures=lambda wc: [f"{RESULTS}/reports/{v}.png" for v in query_videos()],
        summary=lambda wc: (f"{RESULTS}/evaluation/summary.json" if has_ground_truth() else []),
    output:
        html=report(
            f"{RESULTS}/reports/cohort.html",
            caption="../report/cohort.rst",
            category="Cohort",
        ),
    log:
        f"{RESULTS}/logs/cohort_report.log",
    params:
        videos=lambda wc: query_videos(),
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        CONDA_ENV
    script:
        str(SCRIPTS / "cohort_report.py")
