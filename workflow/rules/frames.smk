# Stage 'frames': each video -> stride-sampled frame images (the images/ folder), the endoscope's
# field-stop mask (mask.png) and the frame table (frames.parquet: frame, t_s, file, sharpness,
# brightness; fps, size and the field-of-view shape in its metadata). See calyxcheck/frames.py.


rule frames:
    input:
        video=video_file,
        given_mask=given_mask,  # sheet mask_path or calibration.scopes.<id>.mask; none: detect
    output:
        # Only frame images go in images/ (it is COLMAP's image folder later on); as a
        # directory() output it is removed whole when the job fails or is rerun.
        images=directory(f"{RESULTS}/frames/{{video}}/images"),
        mask=f"{RESULTS}/frames/{{video}}/mask.png",
        table=f"{RESULTS}/frames/{{video}}/frames.parquet",
    log:
        f"{RESULTS}/logs/frames/{{video}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/frames/{{video}}.tsv"
    params:
        stride=config["frames"]["stride"],
        image_format=config["frames"]["image_format"],
        jpeg_quality=config["frames"]["jpeg_quality"],
        mask_erode_px=config["frames"]["mask_erode_px"],
        max_size=config["frames"]["max_size"],
    threads: 1
    resources:
        mem_mb=1000,
        runtime=30,
    conda:
        CONDA_ENV
    script:
        str(SCRIPTS / "frames.py")
