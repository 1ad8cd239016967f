# Default configuration (the demo cohort written by `calyxcheck synth --out data/demo`).
# Every key is described, with its default, in workflow/schemas/config.schema.yaml.
# Relative paths are relative to Snakemake's working directory (the repository root).

samples: data/demo/videos.tsv       # video sheet (TSV)
phantoms: data/demo/phantoms.tsv    # phantom sheet (TSV)
results: results/demo               # every output, log and benchmark goes under here
annotations: null                   # optional TSV: video_id, calyx_label, calyx_name, visited, intent
ground_truth: null                  # optional folder with synthetic ground truth

calibration:
  board: {squares_x: 5, squares_y: 5, square_mm: 4.0, marker_mm: 3.0, dictionary: DICT_4X4_50}
  scopes: {scope-A: data/demo/calibration/scope-A}   # scope_id -> folder of ChArUco images
  min_views: 8          # fewest images with the board found
  max_rms_px: 1.0       # largest accepted RMS reprojection error (px)

frames:
  stride: 2             # keep every n-th source frame
  image_format: jpg     # jpg | png
  jpeg_quality: 95      # 0-100
  mask_erode_px: 3      # shrink the field-stop circle by this many px for the mask
  max_size: 640         # working resolution (longest side, px): larger videos are cropped to the field and resized; 0: own size
