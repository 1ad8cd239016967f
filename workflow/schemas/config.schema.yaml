$schema: "https://json-schema.org/draft/2020-12/schema"
description: >-
  Configuration of the calyxcheck workflow. Relative paths are relative to Snakemake's working
  directory (the repository root unless -d is given). Each stage owns one top-level object named
  after it; a new stage adds its object under `properties` (with `default: {}` so that its inner
  defaults are filled in) and nothing else changes.
type: object
additionalProperties: false

$defs:
  id:
    description: >-
      Identifier used in output paths: a letter or digit, then letters, digits, '_', '.' or '-',
      with no '..'; at most 128 characters.
    type: string
    pattern: "^(?!.*\\.\\.)[A-Za-z0-9][A-Za-z0-9_.-]*$"
    maxLength: 128
  path:
    description: A file or folder path; relative paths are relative to the working directory.
    type: string
    minLength: 1
  optional_path:
    description: An optional file or folder path; null when absent.
    type: [string, "null"]
    minLength: 1

properties:
  samples:
    $ref: "#/$defs/path"
    description: >-
      Video sheet (TSV): video_id, phantom_id, role, operator_id, speed, guidance, session_date,
      scope_id, path, optional em_path. See workflow/schemas/samples.schema.yaml.
  phantoms:
    $ref: "#/$defs/path"
    description: >-
      Phantom sheet (TSV): phantom_id, ct_path, calyx_table. See
      workflow/schemas/phantoms.schema.yaml.
  results:
    $ref: "#/$defs/path"
    description: Folder under which every output (and every log and benchmark) is written.
  annotations:
    $ref: "#/$defs/optional_path"
    description: >-
      Optional expert annotations (TSV): video_id, calyx_label, calyx_name, visited (0/1), intent.
    default: null
  ground_truth:
    $ref: "#/$defs/optional_path"
    description: Optional folder with synthetic ground truth (poses, meshes), used by evaluation only.
    default: null

  calibration:
    description: Endoscope calibration from ChArUco board images, one image folder per scope.
    type: object
    additionalProperties: false
    required: [scopes]
    properties:
      board:
        description: The printed ChArUco board.
        type: object
        additionalProperties: false
        default: {}
        properties:
          squares_x:
            description: Number of chessboard squares along x.
            type: integer
            minimum: 3
            default: 5
          squares_y:
            description: Number of chessboard squares along y.
            type: integer
            minimum: 3
            default: 5
          square_mm:
            description: Side of one chessboard square, in millimetres.
            type: number
            exclusiveMinimum: 0
            default: 4.0
          marker_mm:
            description: Side of one ArUco marker, in millimetres (smaller than square_mm).
            type: number
            exclusiveMinimum: 0
            default: 3.0
          dictionary:
            description: OpenCV predefined ArUco dictionary of the markers (cv2.aruco.<name>).
            type: string
            enum: [DICT_4X4_50, DICT_4X4_100, DICT_4X4_250, DICT_4X4_1000,
                   DICT_5X5_50, DICT_5X5_100, DICT_5X5_250, DICT_5X5_1000,
                   DICT_6X6_50, DICT_6X6_100, DICT_6X6_250, DICT_6X6_1000,
                   DICT_7X7_50, DICT_7X7_100, DICT_7X7_250, DICT_7X7_1000,
                   DICT_ARUCO_ORIGINAL, DICT_APRILTAG_16h5, DICT_APRILTAG_25h9,
                   DICT_APRILTAG_36h10, DICT_APRILTAG_36h11, DICT_ARUCO_MIP_36h12]
            default: DICT_4X4_50
      scopes:
        description: >-
          Map scope_id -> folder of ChArUco calibration images taken with that scope. Every
          scope_id in the video sheet needs an entry.
        type: object
        minProperties: 1
        propertyNames:
          $ref: "#/$defs/id"
        additionalProperties:
          $ref: "#/$defs/path"
      min_views:
        description: Fewest images in which the board must be found for a calibration to count.
        type: integer
        minimum: 3
        default: 8
      max_rms_px:
        description: Largest accepted RMS reprojection error of the calibration, in pixels.
        type: number
        exclusiveMinimum: 0
        default: 1.0

  frames:
    description: Stage 'frames' -- video to stride-sampled frames, field-stop mask, sharpness.
    type: object
    additionalProperties: false
    default: {}
    properties:
      stride:
        description: Keep every n-th source frame (frame indices 0, n, 2n, ...).
        type: integer
        minimum: 1
        default: 2
      image_format:
        description: File format of the extracted frames.
        type: string
        enum: [jpg, png]
        default: jpg
      jpeg_quality:
        description: JPEG quality (0-100) when image_format is jpg; ignored for png.
        type: integer
        minimum: 0
        maximum: 100
        default: 95
      mask_erode_px:
        description: >-
          Pixels by which the detected field-stop circle is shrunk for the mask, so that the
          blurred rim of the field stop yields no features.
        type: integer
        minimum: 0
        default: 3

  mesh:
    description: >-
      Stage 'mesh' (segmentation) -- each phantom's CT label volume to the lumen wall as a
      triangle mesh in millimetres (marching cubes), with the CT label of every vertex.
    type: object
    additionalProperties: false
    default: {}
    properties:
      face_budget:
        description: >-
          Most triangles kept in the mesh; a larger marching-cubes surface is decimated
          (quadric error, open3d) down to this many.
        type: integer
        minimum: 1000
        default: 60000
      smooth_sigma_vox:
        description: >-
          Gaussian sigma, in voxels of the volume's mean voxel size (cube root of the voxel
          volume), with which the binary lumen mask is blurred before marching cubes at 0.5;
          the blur is isotropic in mm. Removes the voxel staircase; 0 disables it.
        type: number
        minimum: 0
        maximum: 3
        default: 0.7
      pelvis_label:
        description: >-
          CT label of the renal pelvis and ureter: part of the lumen but not a calyx. 0 when
          the volume has no such label (every label is then a calyx).
        type: integer
        minimum: 0
        default: 1

required: [samples, phantoms, results, calibration]
