# Stage 'mesh' (segmentation): each phantom's CT segmentation (label volume or closed surface
# mesh) -> the lumen wall as a labelled triangle mesh in millimetres (ct_mesh.ply), the calyx
# label of every vertex (vertex_labels.parquet) and one row per calyx (calyces.parquet). A
# segmentation without per-calyx labels is labelled from its centreline (calyxlabels.py). For
# review: the labels as a 3D Slicer .seg.nrrd, the calyx table and a QA picture. See
# calyxcheck/segmentation.py; the input functions live in common.smk.


rule mesh:
    input:
        ct=ct_volume,
        calyx_table=calyx_table,
    output:
        ply=f"{RESULTS}/reference/{{phantom}}/ct_mesh.ply",
        vertex_labels=f"{RESULTS}/reference/{{phantom}}/vertex_labels.parquet",
        calyces=f"{RESULTS}/reference/{{phantom}}/calyces.parquet",
        segmentation=f"{RESULTS}/reference/{{phantom}}/calyx_labels.seg.nrrd",
        calyx_tsv=f"{RESULTS}/reference/{{phantom}}/calyx_table.tsv",
        qa=f"{RESULTS}/reference/{{phantom}}/calyx_labels_qa.png",
    log:
        f"{RESULTS}/logs/mesh/{{phantom}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/mesh/{{phantom}}.tsv"
    params:
        conf=config["mesh"],
        labels=calyx_labels_mode,
        space=ct_space,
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
