# A round cell (radius 70 px, E 10 kPa, nu 0.45) held on its left (vertices 43..53) and
# pushed 12 px towards -x by a pipette on its right (vertices 94..2)
# (the `cell-push` body of `bemtrack synth`).
#   bemtrack synth cell-push control -o data/cell-push/control
#   bemtrack track data/cell-push/control --config configs/cell-push.yaml -o runs/cell-push

template:
  contour_file: cell70_contour.csv   # 96-gon, vertex i at angle 3.75 i deg

mesh:
  nodes: 96                # 48 quadratic elements, ~9 px each

material:
  E: 1.0e4
  nu: 0.45
  plane: stress

init: {x: 320, y: 240, rotation_deg: 0, scale: 1}

edges: {low: 40, high: 120, sigma: 1.0}

error:
  measure: cauchy

classifier:                # only edges with the body's own interior on their inner side
  kind: interior           # (core/polarity.py): drops clutter lying along the boundary
  threshold: 0.1           # RMS / first-frame contrast; measured in configs/fidelity.yaml

loads:
  contact: [[94, 2]]
  support: [[43, 53]]

forces:                    # a round cell has no corners: name the loaded arcs (default: one region)
  regions: {contact: [94, 2], support: [43, 53]}

fiducials: [[0, 0], [35, 0], [-35, 0], [0, 35], [0, -35], [55, 0], [70, 0]]
