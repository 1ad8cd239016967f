# Stage 'calibration': each scope's ChArUco images -> intrinsics.json (OpenCV/COLMAP "OPENCV"
# model, RMS reprojection error, views used). See calyxcheck/calibration.py.


rule calibrate:
    input:
        images=calibration_images,
    output:
        intrinsics=f"{RESULTS}/calibration/{{scope}}/intrinsics.json",
    log:
        f"{RESULTS}/logs/calibrate/{{scope}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/calibrate/{{scope}}.tsv"
    params:
        board=config["calibration"]["board"],
        min_views=config["calibration"]["min_views"],
        max_rms_px=config["calibration"]["max_rms_px"],
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    conda:
        CONDA_ENV
    script:
        str(SCRIPTS / "calibrate.py")
