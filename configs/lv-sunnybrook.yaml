# Left-ventricle endocardium in short-axis cine MRI (Sunnybrook SC-HF-I-1), see docs/cardiac.md.
#
# As written this tracks slice 5 (images 101-120) from the expert ED endocardial contour on
# image 119 (phase 18) backward through the cycle to ES (phase 7; backward measured better than
# forward 18,19,0-7 on slices 3-7, see docs/cardiac.md):
#   bemtrack track ../shared/data/sunnybrook/SC-HF-I-1/dicom --config configs/lv-sunnybrook.yaml \
#       --slice 5 --frames 18-7 -o runs/lv-s5
# For another slice K, point template.contour_file at image 20*K+19 and move the fiducial to
# that contour's centroid (scripts/sunnybrook_eval.py does this with --set).
# Every value below was measured on slices 3-7 (ES mean contour distance); see docs/cardiac.md.
# Re-measured with edges.offset: auto: none of the alternatives noted below beat these values by
# more than the run-to-run scatter between neighbouring settings (~0.1-0.2 mm).

template:
  # The expert ED contour, as drawn (x = column, y = row, origin at the CORNER of pixel (0,0)).
  contour_file: ../../shared/data/sunnybrook/SC-HF-I-1/contours/IM-0001-0119-icontour-manual.txt
  # Expert contours are pixel staircases (45/90 degree turns every half pixel): no corners.
  corner_angle_deg: 179
  spacing: 1.0

mesh:
  nodes: 40              # 20 quadratic elements; 20 and 80 measured no better

material:
  E: 1.0e4               # does not change the fitted shape (only the reported tractions)
  nu: 0.45               # nu 0.49 + plane strain measured the same (+0.03 mm)
  plane: stress
  pixel_size: 1.367188   # mm/px (DICOM PixelSpacing): evaluate reports mm

init:
  # The expert file's coordinates are image coordinates + 0.5 px (measured: the intensity edge
  # is displaced by (-0.53, -0.37) px from the contour, median over the 18 expert contours),
  # so the first-frame pose is the pure translation (-0.5, -0.5): the template starts exactly
  # on the expert ED contour in image (pixel-centre) coordinates.
  x: -0.5
  y: -0.5
  rotation_deg: 0.0
  scale: 1.0

edges:
  # int16 images, blood pool ~250-340, myocardium ~90-140: Sobel magnitudes at the expert
  # contour are ~30-400 (median ~130-250, sigma 1). Thresholds of 8-bit habits (100/300 and
  # even the 50/150 default) drop the weak trabeculated edges.
  low: 30
  high: 100
  sigma: 0.7
  subpixel: true
  nearest: grid
  # The experts draw the endocardium 0.3-2 px outside the steepest bright-to-dark drop (around
  # trabeculae and papillary muscles), by different amounts around the wall. auto-points measures
  # it on the first frame (the ED frame the contour was drawn on) for every template point (signed
  # distance between the fitted edge and the template, clipped to -1..4 px, smoothed over 9 px),
  # records the median in run.json (edge_offset_px) and tracks the boundary that far outside the
  # edges. One median offset (auto) measured 1.41 mm / Dice 0.939 on slices 3-7 backward.
  offset: auto-points

error:
  measure: cauchy
  scale: 1.0             # 0.5 and 2 measured worse
  distance: line         # point measured worse (+0.3 mm)
  gate: 3.0              # 1.5 and 6 within the scatter
  max_angle_deg: 45      # 30 and 60 not better on 3-7 (30 helps slice 9 forward only)
  # Optical-flow motion targets (beyond the paper) measured as a trade, not a gain (docs/cardiac.md
  # section 5): flow_weight 50 -> slices 3-7 1.23 mm (Hausdorff 3.32 instead of 3.47), apical
  # slice 9 1.02 instead of 1.63 mm (hold-still 1.24), but slice 10 1.95 instead of 0.95 and the
  # ES/ED area ratio (the ejection-fraction analogue) further from the experts' (mean |error|
  # 0.058 instead of 0.037). Off.
  flow_weight: 0

classifier:
  kind: none             # NN (20 samples, 20 hidden, even/odd slices) measured mixed, see docs
  samples: 10
  hidden: 20

optimizer:
  method: gn
  max_iter: 50
  tol: 1.0e-3
  regularization: 0.5    # 0.1-20 within the scatter; stiffer does not rescue apical slice 9
  modes: 40

track:
  quality_radius: 2.0
  min_quality: 0.5
  on_bad_frame: error

overlay:
  show_edges: true

# The LV centre (centroid of the ED contour of slice 5), in the file's coordinates.
fiducials: [[127.424, 135.269]]
