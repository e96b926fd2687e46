# Left-ventricle endocardium in short-axis cine MRI (Sunnybrook Cardiac Data), see docs/cardiac.md.
#
# Tracker settings only: nothing here belongs to one patient. `bemtrack cardiac` supplies, per
# slice, what does: the template (the expert ED endocardial contour of that slice, started exactly
# on it with the files' -0.5 px pixel-corner convention), a fiducial at its centroid, the pixel
# size (DICOM PixelSpacing) and the ED/ES phases (from the DICOM headers and contour names):
#   bemtrack cardiac eval $BEMTRACK_SUNNYBROOK/SC-HF-I-1 -o runs/sunnybrook-I1
# To track one slice with plain `bemtrack track`, give the template from the command line, e.g.
#   D=$BEMTRACK_SUNNYBROOK/SC-HF-I-1
#   bemtrack track $D/dicom --config configs/lv-sunnybrook.yaml --slice 5 --frames 18-7 -o runs/lv-s5 \
#       --set template.contour_file=$D/contours/IM-0001-0119-icontour-manual.txt \
#       --set init.x=-0.5 --set init.y=-0.5 --set material.pixel_size=1.367188
# Chosen on SC-HF-I-1 (slices 3-7, ES mean contour distance); checked on SC-HF-I-4, see
# docs/cardiac.md. Re-measured with edges.offset: auto: none of the alternatives noted below beat
# these values by more than the run-to-run scatter between neighbouring settings (~0.1-0.2 mm).

template:
  # Placeholder (a 20 px circle mid-image) so the file is a complete config; `bemtrack cardiac`
  # and --set template.contour_file=... replace it with the expert ED contour of the slice.
  contour: [[148, 128], [147.02, 134.18], [144.18, 139.76], [139.76, 144.18], [134.18, 147.02],
            [128, 148], [121.82, 147.02], [116.24, 144.18], [111.82, 139.76], [108.98, 134.18],
            [108, 128], [108.98, 121.82], [111.82, 116.24], [116.24, 111.82], [121.82, 108.98],
            [128, 108], [134.18, 108.98], [139.76, 111.82], [144.18, 116.24], [147.02, 121.82]]
  # Expert contours are pixel staircases (45/90 degree turns every half pixel): no corners.
  corner_angle_deg: 179
  spacing: 1.0

mesh:
  nodes: 40              # 20 quadratic elements; 20 and 80 measured no better

material:
  E: 1.0e4               # does not change the fitted shape (only the reported tractions)
  nu: 0.45               # nu 0.49 + plane strain measured the same (+0.03 mm)
  plane: stress
  # pixel_size: from the DICOM PixelSpacing (`bemtrack cardiac` sets it; evaluate reports mm)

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
  # 0.7 with optimizer.regularization 0.4 (below): chosen on SC-HF-I-1 (slices 3-7 1.217 ->
  # 1.197 mm), checked on SC-HF-I-4 (0.903 -> 0.896 mm); neighbours 0.6-0.8 x 0.2-0.5 measured
  # 1.194-1.229 mm on I-1, i.e. within the scatter (docs/cardiac.md section 6). Without the
  # flow targets 0.5 and 2 measured worse than 1.
  scale: 0.7
  distance: line         # point measured worse (+0.3 mm)
  gate: 3.0              # 1.5 and 6 within the scatter
  max_angle_deg: 45      # 30 and 60 not better on 3-7 (30 helps slice 9 forward only)
  # Optical-flow motion targets (beyond the paper). Alone (no polarity gate) a trade on SC-HF-I-1
  # (docs/cardiac.md section 5: 100 -> slices 3-7 1.22 mm, slice 9 1.00, slice 10 1.98 mm).
  # With the polarity gate below they hold SC-HF-I-4, which the gate alone does not (slices 3-7
  # 1.26 -> 0.90 mm; slice 6 1.62 -> 0.82 mm, under its 1.53 mm hold-still floor). 100 was chosen
  # on SC-HF-I-1 (section 5) and checked on SC-HF-I-4; 50 and 200 measured the same within 0.01 mm.
  flow_weight: 100

classifier:
  # Edge polarity learned from the first frame: only edges whose bright side faces into the
  # current contour (the blood pool) are matched, so the template cannot jump onto the stronger
  # epicardial edge outside the wall (SC-HF-I-4 slice 6: 3.25 -> 1.62 mm; no parameter to tune).
  # kind: profile (also the ED bright/dark profile, threshold = tolerance) measured no better;
  # NN (20 samples, 20 hidden, even/odd slices) measured mixed, see docs/cardiac.md section 6.
  kind: polarity
  samples: 10
  hidden: 20

optimizer:
  method: gn
  max_iter: 50
  tol: 1.0e-3
  regularization: 0.4    # with error.scale 0.7, see there (was 0.5: 0.1-20 within the scatter)
  modes: 40

track:
  quality_radius: 2.0
  min_quality: 0.5
  on_bad_frame: error

overlay:
  show_edges: true

# The LV centre: `bemtrack cardiac` puts one fiducial at the centroid of the slice's ED contour.
fiducials: [[128, 128]]
