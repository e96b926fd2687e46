# A soft block (160 x 110 px, E 10 kPa, nu 0.3) clamped on its bottom face and dented 16 px in
# the middle of its top face by a round indenter (the `block` body of `bemtrack synth`).
#   bemtrack synth block control -o data/block/control
#   bemtrack track data/block/control --config configs/block.yaml -o runs/block
#   bemtrack evaluate runs/block --truth data/block/control
# Vertices: 0 (-80, -55) top left, 1 top right, 2 bottom right, 3 bottom left.

template:
  contour: [[-80, -55], [80, -55], [80, 55], [-80, 55]]

mesh:
  nodes: 80                # 40 quadratic elements, 13.5 px each

material:
  E: 1.0e4                 # Pa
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
  contact: [[0, 1]]        # the indenter touches the top face
  support: [[2, 3]]        # clamped bottom face

fiducials: [[0, -55], [0, -40], [0, 0], [-50, 0], [50, 0], [0, 40], [-40, -40], [40, -40], [-80, 0],
            [80, 0]]
