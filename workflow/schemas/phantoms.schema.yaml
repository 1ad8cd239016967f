$schema: "https://json-schema.org/draft/2020-12/schema"
description: >-
  One row of the phantom sheet (phantoms.tsv, tab-separated, with a header). Relative paths are
  relative to the sheet's folder. Extra columns are allowed and passed through unchanged.
type: object

$defs:
  id:
    description: >-
      Identifier used in output paths: a letter or digit, then letters, digits, '_', '.' or '-',
      with no '..'; at most 128 characters.
    type: string
    pattern: "^(?!.*\\.\\.)[A-Za-z0-9][A-Za-z0-9_.-]*(?!\\n)$"
    maxLength: 128

properties:
  phantom_id:
    $ref: "#/$defs/id"
    description: Unique id of the phantom; names its reference model and mesh outputs.
  ct_path:
    description: >-
      CT segmentation of the phantom: a label volume (NIfTI .nii/.nii.gz or NRRD
      .nrrd/.seg.nrrd; 0 = background, one label per calyx and one for pelvis/ureter, or one
      label for the whole collecting system) or a closed surface mesh of the collecting system
      (.stl, .ply, .obj, e.g. exported from 3D Slicer).
    type: string
    minLength: 1
  calyx_table:
    description: >-
      TSV with columns label (integer label in the CT volume) and name; or 'auto' to label the
      calyces from the lumen's centreline (a segmentation without per-calyx labels; the
      labelled .seg.nrrd, calyx table and QA picture are written next to the mesh for review).
    type: string
    minLength: 1
  space:
    description: >-
      Frame of a surface mesh's coordinates: LPS (3D Slicer's default for STL, and the default
      here) or RAS. A label volume's frame is the one its header declares; leave it empty.
    type: string
    enum: ["", "LPS", "RAS", "lps", "ras"]
    default: ""

required: [phantom_id, ct_path, calyx_table]
