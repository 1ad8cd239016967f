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
      CT label volume of the phantom (NIfTI .nii/.nii.gz or NRRD .nrrd/.seg.nrrd; 0 =
      background, one label per calyx, one for pelvis/ureter).
    type: string
    minLength: 1
  calyx_table:
    description: TSV with columns label (integer label in the CT volume) and name.
    type: string
    minLength: 1

required: [phantom_id, ct_path, calyx_table]
