# A round cell held on its left and indented from the right by a pipette (the synthetic "cell"
# body of `bemtrack synth cell SET`: plane-stress FEM truth, E 10 kPa, nu 0.45, 60 px radius).
#   bemtrack synth cell control -o data/cell/control
#   bemtrack track data/cell/control --config configs/cell.yaml -o runs/cell
#   bemtrack evaluate runs/cell --truth data/cell/control/contour.csv
#
# Limits (measured, see README): a round, untextured cell shows no rotation in its outline, so
# interior fiducials are only as good as the rotation the deformation pins down (0.5 px on the
# control set, ~1.7 px with the occluder or clutter); the dimple under the pipette has no edge
# (cell grey 60 against pipette grey 40), so its depth comes from the elastic model alone.

template:
  # 96-gon of radius 60 px, centred on the origin (x, y per line; the template's own frame).
  contour_file: cell_contour.csv
  corner_angle_deg: 30     # a 96-gon turns 3.75 deg per vertex: no corners

mesh:
  nodes: 64                # 32 quadratic elements, ~12 px each

material:
  E: 1.0e4                 # Pa: a soft cell (the fitted shape does not depend on E)
  nu: 0.45                 # nearly incompressible
  plane: stress
  thickness: 0.005         # mm (5 um)
  pixel_size: 0.0002       # mm per pixel (0.2 um/px)

init:
  x: 320
  y: 240
  rotation_deg: 0
  scale: 1

edges:
  low: 40
  high: 120
  sigma: 1.0

error:
  measure: cauchy

classifier:
  kind: none               # intensity or nn for the spurious set
  samples: 5
  intensity: 60            # C: grey level of the cell
  threshold: 40

optimizer:
  # Softer than the gripper's 0.5 (per template point): the indentation is a narrow dimple.
  # Measured on `bemtrack synth cell` sets (mean contour px control / occlusion / spurious):
  # 0.5 -> 0.58 / 0.75 / 0.91; 0.02 -> 0.21 / 0.56 / 0.41; 0.005 -> 0.11 / 1.51 / 0.34;
  # 0.001 -> 0.09 / 7.1 (lost under the occluder) / 0.39.
  regularization: 0.02

# Interior marks (template frame, px): centre, 30 px left/right/up/down, 45 px right.
fiducials: [[0, 0], [30, 0], [-30, 0], [0, 30], [0, -30], [45, 0]]
