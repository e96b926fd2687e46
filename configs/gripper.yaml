# Compliant micro-gripper jaw, after Greminger & Nelson (IJCV 2008), Fig. 9: a spring-steel
# arm 50 px wide, about 335 px long including its angled tip, in reference coordinates.
# The synthetic sample sequences in sample_data/gripper/ are rendered from this geometry,
# starting at the init pose below; track them with
#     bemtrack track sample_data/gripper/<set> --config configs/gripper.yaml
# Keys not given here take their defaults (see configs/example.yaml for every key).

template:
  # Reference outline, px; positive signed (shoelace) area in (x, y).
  contour: [[-160, -25], [110, -25], [150, -60], [175, -45], [135, 25], [-160, 25]]

mesh:
  nodes: 90           # 45 quadratic boundary elements

material:
  E: 2.0e11           # Pa, spring steel
  nu: 0.3
  plane: stress       # thin plate
  thickness: 0.1      # mm
  pixel_size: 0.002   # mm per pixel (2 um/px)

init:
  # Pose on the first frame: reference origin at (320, 240) px, unrotated, unit scale.
  x: 320
  y: 240
  rotation_deg: 0
  scale: 1

edges:
  low: 40             # Canny hysteresis thresholds
  high: 120
  sigma: 1.0          # Gaussian pre-blur, px

error:
  measure: cauchy     # robust to occlusion and spurious edges

classifier:
  kind: none          # switch to intensity (or nn) for the spurious-edge set
  samples: 5          # samples per side along the edge normal
  intensity: 60       # C: gray level of the jaw
  threshold: 40       # H: accepted |intensity - C|

# Tracked points along the jaw's mid-line and in the tip, reference px.
fiducials: [[-130, 0], [-60, 0], [0, 0], [60, 0], [110, 0], [150, -45]]
