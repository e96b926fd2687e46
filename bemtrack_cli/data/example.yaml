# bemtrack example configuration: every key, with its meaning, units and default.
#
# Coordinates: points are (x, y) in pixels, x to the right, y down (image convention).
# Pose convention: r' = X + S * R(theta) * (r + u), where r is a reference point, u its elastic
# displacement, theta = init.rotation_deg, S = init.scale and X = (init.x, init.y).
# Any key can be overridden on the command line: --set material.E=1e6 --set error.measure=lse
# Relative paths (template.contour_file, template.mask, template.roi, classifier.model) are resolved against this file's folder.

template:
  # The object's outline in reference coordinates (px): a list of [x, y] vertices, at least 3.
  # Either orientation is accepted (the mesher makes it counter-clockwise). REQUIRED: give
  # exactly one of `contour`, `contour_file`, `mask` or `roi`.
  contour: [[-60, -30], [60, -30], [60, 30], [-60, 30]]
  # contour_file: outline.csv     # CSV `x,y` (optional header) or whitespace `x y` lines,
  #                               # or a napari Shapes CSV (layer.save; image coordinates).
  # Or trace the template on the first frame, in image coordinates (then `init` defaults to the
  # identity and fiducials are written where they are on that frame):
  # mask: first.png               # mask / label image (PNG, TIFF): non-zero = object
  # label: null                   # with a label image: the label to outline (integer >= 1)
  # roi: RoiSet.zip               # ImageJ/Fiji .roi or RoiSet.zip (polygon, freehand, traced)
  # roi_index: null               # which ROI of a RoiSet (0-based index or name), or which
  #                               # shape of a napari Shapes CSV; needed when there are several
  # Traced outlines (masks, freehand/traced ROIs) are pixel staircases: they are smoothed and
  # reduced to true corners plus smooth arcs. auto = masks and traced/freehand ROIs only;
  # true = also a contour / contour_file (a dense traced point list); false = never.
  simplify: auto
  # Gaussian smoothing of a traced outline along its length, px (0..20). Default 1.5.
  smoothing: 1.5
  # reference (drawn around its own origin, placed by init) | image (traced on the first frame).
  # Default: image for mask, roi and napari shapes, reference otherwise.
  coordinates: reference
  # Which parts of the contour are matched to image edges: a list of inclusive [first, last]
  # vertex-index ranges; first > last wraps past the last vertex back to vertex 0.
  # Default null = the whole contour. Example: [[0, 1], [3, 0]] skips the right-hand side.
  match: null
  # A vertex whose turning angle exceeds this (degrees, 0..180) is a corner. Default 30.
  corner_angle_deg: 30
  # Distance between template points along the matched contour, px (0.05..100). Default 1.
  spacing: 1.0

mesh:
  # Number of boundary nodes, 2 per quadratic boundary element (even, 6..1024). REQUIRED.
  nodes: 40

material:
  # Young's modulus, Pa (1e-12..1e15). REQUIRED. Tractions are reported in the same units as E.
  E: 1.0e6
  # Poisson's ratio, strictly inside (-1, 0.5). REQUIRED.
  nu: 0.45
  # Plane elasticity model: stress (thin plate) | strain (long prism). Default stress.
  plane: stress
  # Out-of-plane thickness, mm (> 0), used to turn tractions into forces. Default null (unknown).
  thickness: null
  # Image scale, mm per pixel (> 0), used to report physical forces. Default null (unknown).
  pixel_size: null
  # Equilibrium constraints on the tractions: full (both forces and the moment) | force (the
  # paper's two force constraints only). Default full.
  equilibrium: full

init:
  # Pose of the template on the first tracked frame.
  x: 0.0              # translation X, px (|x| <= 1e6). Default 0.
  y: 0.0              # translation Y, px (|y| <= 1e6). Default 0.
  rotation_deg: 0.0   # rotation theta, degrees (|theta| <= 3600). Default 0.
  scale: 1.0          # scale S (0 < S <= 100). Default 1.

edges:
  # Canny edge detector.
  # Thresholds are in Sobel-gradient units of the frame's raw grey levels: a 16-bit frame has
  # 256x the gradient of the same picture in 8 bits, so scale them with it (a warning says so
  # when the first frame has >= 10x more edge pixels than template points).
  low: 50             # lower hysteresis threshold on gradient magnitude (>= 0). Default 50.
  high: 150           # upper hysteresis threshold (> low). Default 150.
  sigma: 1.0          # Gaussian pre-blur, px (0..20; 0 = none). Default 1.
  subpixel: true      # refine edge positions to sub-pixel accuracy. Default true.
  # Nearest-edge search: grid (one distance-transform label map per frame, then O(1) lookups;
  # fastest) | kdtree (exact Euclidean nearest edge point). Default grid.
  nearest: grid
  # Template points closer than this to a contour corner are not fitted, px (>= 0; 0 = fit all):
  # blur rounds an imaged corner off, and those edge points would bias scale and shape. Default 1.
  corner_clearance: 1.0
  # Where the tracked boundary lies relative to the detected edge, px outward (a number), or auto:
  # measured on the first frame as the median offset between the fitted edge and the init template
  # (for a template drawn on that frame, e.g. expert contours drawn outside the bright edge), or
  # auto-points: one offset per template point (clipped to -1..4 px, smoothed over 9 points), for
  # drawings on the edge in one place and outside it in another. Default 0.
  offset: 0

error:
  # Error measure between template points and their nearest edges: lse (least squares) |
  # cauchy (robust to occlusion and spurious edges). Default cauchy.
  measure: cauchy
  # Residual scale of the Cauchy measure rho(r) = log(1 + (r/scale)^2 / 2), px (0 < scale <= 1000).
  # Default 1.
  scale: 1.0
  # Distance from a template point to its nearest edge: line (to the edge's tangent line at the
  # nearest edge point; converges in a few iterations) | point (to the edge pixel, the paper's
  # Eq. 2). Default line.
  distance: line
  # With distance: line, a point whose nearest edge point lies more than this far along the edge
  # (px, 0 < gate <= 1000) is beyond the end of that edge (occluded or missing) and is left unmatched at a
  # constant cost instead of dragging the template along the edge. Default 3.
  gate: 3.0
  # Orientation gate, degrees in [0, 90]: a point whose nearest edge runs across it (normals more
  # than this apart) is left unmatched; null = off (the paper). Default 45.
  max_angle_deg: 45
  # Optical-flow motion targets (beyond the paper): each frame, the dense Farneback flow from the
  # previous frame moves the previous solution's points, and the fit pulls every point towards
  # where the flow took it with this weight (>= 0, dimensionless, per point; the edge term of a
  # point weighs about 0.5 for small distances). Helps where edges do not say which boundary
  # point is which (a turning round body) or where the edge and the boundary drift apart; 0 = off
  # (the paper). In [0, 1e6]. Default 0. poses.csv's cost then includes this term.
  flow_weight: 0.0
  # Averaging window of that flow, px (integer 3..255). Default 5.
  flow_window: 5

classifier:
  # Edge classifier rejecting spurious edges: none | intensity | nn (neural network) | polarity |
  # profile | interior (gates learned from the first frame, core/polarity.py). Default none.
  kind: none
  # Intensity samples per side along the edge normal (integer 1..50). Default 5.
  samples: 5
  # Intensity classifier: the object's expected intensity C (gray level). Default null;
  # required when kind is intensity.
  intensity: null
  # Intensity classifier: tolerance H on |intensity - C| (> 0); profile/interior gates: the
  # largest RMS profile difference kept, in units of the first frame's contrast. Default null;
  # required when kind is intensity, profile or interior.
  threshold: null
  # NN classifier: path of the trained classifier (clf.npz), written by `bemtrack
  # train-classifier`. Default null.
  model: null
  # NN classifier: number of hidden units (integer 1..1000). Default 10.
  hidden: 10

optimizer:
  # Minimiser: gn (Gauss-Newton) | bfgs. Default gn.
  method: gn
  # Maximum iterations per frame (integer >= 1). Default 50.
  max_iter: 50
  # Convergence tolerance on the step, px (> 0). Default 0.001.
  tol: 1.0e-3
  # Weight of the elastic strain-energy penalty per template point (>= 0; 0 = none, the paper).
  # Without it the edges do not fix how template points slide along straight edges, and the
  # interior (fiducials) drifts. The fitted shape does not depend on E. Default 0.5.
  regularization: 0.5
  # Number of lowest-energy deformation modes kept (integer >= 1); null = all 4N-3. Default 40
  # (all when loads.contact/support are declared).
  modes: 40
  # Deformation prior the regularization weight applies to: energy (strain energy on every mode)
  # | unobserved (strain energy only on the directions the edges cannot see; no pull towards
  # the undeformed shape elsewhere) | auto (unobserved when loads are declared, else energy).
  prior: auto
  # Relative observability (0..1) below which a direction counts as unobserved. Default 0.01.
  prior_threshold: 0.01
  # With the unobserved prior, per frame: directions that this frame's matched edge points see
  # less than this share (0..1) of are held to the previous frame's deformation (an occluded
  # part stays where it was instead of running to the occluder). 0 = off. Default 0.25.
  hold: 0.25
  # With the hold: a template point whose band just inside the contour (on the previous frame)
  # differs from the first frame's interior by more than this share (0..1) of the first frame's
  # contrast is covered by an occluder and left out of the fit. A covered stretch holding none of
  # loads.contact follows from the visible loads (least strain energy); one where loads may act
  # is held to the previous frame. Runs under 5 % of the outline are ignored. 0 = off.
  # Default 0.25.
  occlusion: 0.25
  # With loads.contact declared: a prior on the contact traction itself, the smallest load that
  # explains the outline (0 <= load_prior <= 1). The softest way of loading the contact gets this
  # share of what the edges see of it, a load r times stiffer r times that: loads that barely
  # move the outline (a thin beam's axial pull) are held to zero. 0 = off. Chosen on the beam
  # (configs/beam.yaml sets 1e-4; tip force 62 % -> 1.4 % off); on round cells it did not help
  # (README "Forces"). Default 0.
  load_prior: 0
  # The fit's inner loop compiled with Numba: auto (when the run is long enough to pay the ~0.5 s
  # it takes to load, ~10 s the first time after an install: frames x template points >= 750 000)
  # | always | never (numpy). The results agree to ~1e-6 px on a well-posed fit. Default auto.
  compiled: auto

track:
  # A template point counts as supported if an edge lies within this distance, px (> 0). Default 2.
  quality_radius: 2.0
  # A frame whose fraction of supported template points is below this (0..1) is flagged.
  # Default 0.5.
  min_quality: 0.5
  # A tracked frame with fewer supported points than this (0..1) is marked poor_fit in
  # poses.csv: much of the outline is off its edges (deformation not followed). Default 0.9.
  min_fit: 0.9
  # What to do with an unreadable frame (a corrupt or missing image, a truncated video, a frame
  # of another size): error (stop with a message, exit 1) | skip (record it in poses.csv with
  # the reason and go on). --on-bad-frame overrides it. Default error.
  on_bad_frame: error
  # What to do with a lost frame (flagged by min_quality above, or with no edges near the
  # template): continue (record it, lost = true in poses.csv, and track the next frame from the
  # last good solution) | error (stop after writing its rows, exit 1; --resume continues).
  # A run in which no frame is tracked at all exits 1 either way. Default continue.
  on_lost: continue

overlay:
  # Length of drawn traction arrows, px per unit of E (> 0); null = automatic. Default null.
  traction_scale: null
  # Draw the detected edge pixels under the contour. Default true.
  show_edges: true
  # A box in the bottom-right corner naming the colour of each mark (contour, nodes,
  # fiducials, traction arrows, kept/rejected edges). Default true.
  legend: true

# Where loads may act: lists of [first, last] vertex-index ranges of the contour (first > last
# wraps past vertex 0). The rest of the boundary is traction-free; the deformation modes come
# from the tractions of these ranges only. Default null (anywhere).
loads:
  contact: null
  support: null
  # The support holds the body: its nodes move only rigidly with it (a clamp, as in an FEM
  # model's fixed boundary). false: it only carries reaction tractions and may deform. Default true.
  clamp: true

# Regions for forces.csv (resultant fx, fy, moment per frame): a list of [first, last] ranges or
# a mapping name: [first, last]. Default null (one region per edge between corners).
forces:
  regions: null

# Points followed through the sequence and written to fiducials.csv: a list of [x, y] in
# reference coordinates (interior or boundary). Default [] (none).
fiducials: [[0, 0], [-40, 0], [40, 0]]
