# Stage 'mesh' (segmentation): each phantom's CT label volume -> the lumen wall as a labelled
# triangle mesh in millimetres (ct_mesh.ply), the CT label of every vertex (vertex_labels.parquet)
# and one row per calyx (calyces.parquet). See calyxcheck/segmentation.py. The input functions
# ct_volume and calyx_table live in common.smk.


rule mesh:
    input:
        ct=ct_volume,
        calyx_table=calyx_table,
    output:
        ply=f"{RESULTS}/reference/{{phantom}}/ct_mesh.ply",
        vertex_labels=f"{RESULTS}/reference/{{phantom}}/vertex_labels.parquet",
        calyces=f"{RESULTS}/reference/{{phantom}}/calyces.parquet",
    log:
        f"{RESULTS}/logs/mesh/{{phantom}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/mesh/{{phantom}}.tsv"
    params:
        face_budget=config["mesh"]["face_budget"],
        smooth_sigma_vox=config["mesh"]["smooth_sigma_vox"],
        pelvis_label=config["mesh"]["pelvis_label"],
    threads: 1
    resources:
        # A 512 x 512 x 600 CT is ~160 M voxels; the lumen's bounding box, which is what the
        # stage works on, is a fraction of that.
        mem_mb=4000,
        runtime=20,
    conda:
        CONDA_ENV
    script:
        str(SCRIPTS / "mesh.py")
