# A long thin beam (300 x 20 px, E 1 MPa, nu 0.3) clamped at its left end and bent by a shear
# load on its tip face until the tip deflects 30 px (the `beam` body of `bemtrack synth`).
#   bemtrack synth beam control -o data/beam/control
#   bemtrack track data/beam/control --config configs/beam.yaml -o runs/beam
# Vertices: 0 (-150, -10) top left, 1 (150, -10) top right, 2 bottom right, 3 bottom left.

template:
  contour: [[-150, -10], [150, -10], [150, 10], [-150, 10]]

mesh:
  nodes: 128               # 64 quadratic elements, 10 px each (half the thickness)

material:
  E: 1.0e6
  nu: 0.3
  plane: stress

init: {x: 320, y: 240, rotation_deg: 0, scale: 1}

edges: {low: 40, high: 120, sigma: 1.0}

error:
  measure: cauchy

classifier:                # only edges with the body's own interior on their inner side
  kind: interior           # (core/polarity.py): drops clutter lying along the boundary
  threshold: 0.1           # RMS / first-frame contrast; measured in configs/fidelity.yaml

loads:
  contact: [[1, 2]]        # the tip face
  support: [[3, 0]]        # the clamped end

optimizer:                 # the smallest tip load that explains the outline (core/prior.py
  load_prior: 1.0e-4       # load_prior): a thin beam's axial load barely moves it; tip force
                           # error at the last frame 0.619 -> 0.014 (README "Forces")

fiducials: [[-100, 0], [-50, 0], [0, 0], [50, 0], [100, 0], [145, 0], [150, 0]]
