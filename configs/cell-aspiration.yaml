# A round cell (radius 70 px, E 10 kPa, nu 0.45) held on its left (vertices 43..53) and
# aspirated 12 px into a pipette on its right (suction on vertices 93..3)
# (the `cell-aspiration` body of `bemtrack synth`).
#   bemtrack synth cell-aspiration control -o data/cell-aspiration/control
#   bemtrack track data/cell-aspiration/control --config configs/cell-aspiration.yaml -o runs/cell-aspiration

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
  contact: [[93, 3]]
  support: [[43, 53]]

forces:                    # a round cell has no corners: name the loaded arcs (default: one region)
  regions: {contact: [93, 3], support: [43, 53]}

fiducials: [[0, 0], [35, 0], [-35, 0], [0, 35], [0, -35], [55, 0], [70, 0]]
