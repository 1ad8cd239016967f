$schema: "https://json-schema.org/draft/2020-12/schema"
description: >-
  One row of the video sheet (videos.tsv, tab-separated, with a header). Every cell is read as a
  string. Relative paths are relative to the sheet's folder. Extra columns are allowed and passed
  through unchanged.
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
  video_id:
    $ref: "#/$defs/id"
    description: Unique id of the video; names every output of the video.
  phantom_id:
    $ref: "#/$defs/id"
    description: Phantom explored in the video; must be a phantom_id of the phantom sheet.
  role:
    description: >-
      'reference' (expert exploration used to build the phantom's 3D model) or 'query' (a video
      to assess). Every phantom with a query video needs at least one reference video.
    type: string
    enum: [reference, query]
  operator_id:
    $ref: "#/$defs/id"
    description: Who held the scope (expert or trainee id).
  speed:
    description: Exploration speed as recorded by the study protocol.
    type: string
    enum: [slow, normal]
  guidance:
    description: Guidance the operator received, e.g. none, verbal, gaze.
    type: string
    minLength: 1
  session_date:
    description: Date of the recording session, YYYY-MM-DD.
    type: string
    pattern: "^[0-9]{4}-[0-9]{2}-[0-9]{2}$"
  scope_id:
    $ref: "#/$defs/id"
    description: Endoscope used; must be a key of config calibration.scopes.
  path:
    description: The video file (mp4).
    type: string
    minLength: 1
  em_path:
    description: Optional EM-tracker track (TSV); empty when the video has none.
    type: string
    default: ""
  mask_path:
    description: >-
      Optional field-of-view mask of this video (a PNG at the video's size, white inside), used
      instead of detecting the field; empty: the scope's mask (config calibration.scopes), else
      detection.
    type: string
    default: ""

required: [video_id, phantom_id, role, operator_id, speed, guidance, session_date, scope_id, path]
