# The paper's Table 1 (Greminger & Nelson, IJCV 2008): mean fiducial error, px, of four
# tracker variants (rows) on three 8-frame image sets (columns).  Run it with
#     bemtrack evaluate --suite configs/table1.yaml -o results/table1
# Paths are relative to this file.  Re-running reuses finished runs unless --force.

config: gripper.yaml                # base tracker config; variants override parts of it

sets:                               # columns, in order; each folder holds images + truth CSVs
  - {name: control,   path: ../sample_data/gripper/control}
  - {name: occlusion, path: ../sample_data/gripper/occlusion}
  - {name: spurious,  path: ../sample_data/gripper/spurious}

training:                           # for the nn classifier (CE-C+NNC)
  path: ../sample_data/gripper/training     # images; solutions default to its contour.csv
  frames: null                              # all frames

variants:                           # rows, in order; `set` holds config overrides (dotted keys)
  # The paper's least squares: Eq. 2 point distances, no gates.
  - {name: LSE-C,     label: LSE-C,     set: {error.measure: lse, error.distance: point,
                                              error.max_angle_deg: null, classifier.kind: none}}
  # bemtrack's Cauchy rows use its default distance model (edge tangent line, tangential and
  # orientation gates); the last row is the paper's Cauchy measure on Eq. 2 distances.
  - {name: CE-C,      label: CE-C,      set: {error.measure: cauchy, classifier.kind: none}}
  - {name: CE-C+IntC, label: CE-C+IntC, set: {error.measure: cauchy, classifier.kind: intensity}}
  - {name: CE-C+NNC,  label: CE-C+NNC,  set: {error.measure: cauchy, classifier.kind: nn},
     needs_classifier: true}
  - {name: CE-C-Eq2,  label: "CE-C, Eq. 2 distances (paper)",
     set: {error.measure: cauchy, error.distance: point, error.max_angle_deg: null,
           classifier.kind: none}}
  - {name: CE-C+NNC-Eq2, label: "CE-C+NNC, Eq. 2 distances (paper)",
     set: {error.measure: cauchy, error.distance: point, error.max_angle_deg: null,
           classifier.kind: nn}, needs_classifier: true}

paper:                              # the paper's Table 1, px, one value per set in set order
  LSE-C:     [1.011, 164.690, 32.965]
  CE-C:      [1.006, 1.067, 2.985]
  CE-C+IntC: [1.033, 1.158, 1.088]
  CE-C+NNC:  [1.028, 1.096, 1.065]

thresholds:                         # CI regression limits: variant -> set -> max mean error, px
  CE-C:      {control: 1.0, occlusion: 1.0}
  CE-C+IntC: {spurious: 1.5}
