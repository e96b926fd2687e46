# Deformation fidelity (issue 11): the synthetic block, cell-push, cell-aspiration and beam sets,
# FEM truth with applied loads. Generate the data, then run the suite:
#     python scripts/make_fidelity_data.py --out data/fidelity
#     bemtrack evaluate --suite configs/fidelity.yaml -o results/fidelity --check
# Each set is tracked with its body's own config (sets[].config); loads.contact/support are
# declared there (the support clamped, loads.clamp), so optimizer.prior 'auto' is 'unobserved'.
# Thresholds are set only where the current prior meets the issue's targets (measured; see
# README "Forces"): block control and spurious, beam control and spurious, cell-push control's
# mean and max, cell-aspiration spurious, the cells' contours and forces. The spurious sets are tracked
# with the interior gate of the body configs (classifier.kind interior, threshold 0.1,
# core/polarity.py): without it block 0.341, cell-push 1.136, cell-aspiration 0.567, beam
# 1.648 px; with it 0.224, 0.875, 0.554, 0.256 (controls unchanged; 0.820 on cell-push with the
# first-frame hold of the unseen turn, core/prior.py init_pose_factor). cell-push spurious
# carries no limit: its error is the round cell's rotation about its centre (0.5-1.9 deg; with
# that rotation removed 0.17 px), which its outline does not fix, not clutter left in the fit. The
# occlusion sets: the points an occluder covers are found in the image (optimizer.occlusion,
# core/occlusion.py) and left out of the fit; where they hold no declared contact their part
# follows from the visible loads, otherwise the per-frame hold keeps it (core/prior.py
# FrameHold). Beam and both cells' occlusion meet the issue's 0.6 px (cell-aspiration 0.608 ->
# 0.504 px with the first-frame hold, 0.406 with the restart under an occluder, core/prior.py
# weak_restart; cell-push 0.565 -> 0.265); block not yet (0.951 px with the hold following the
# modes' last change, core/track.py Tracker.trend; 1.197 before), and its limit is a regression
# guard above that (before the covered-point test block 1.64, cell-push 0.90,
# cell-aspiration 1.93, beam 0.76).
# The beam's config sets optimizer.load_prior (core/prior.py load_prior, the smallest tip load
# that explains the outline), and forces.csv is in the clamped support's axes (core/forces.py
# support_rotation): its tip force at the last frame 0.014 / 0.157 / 0.087 of the truth off on
# control / occlusion / spurious (0.619 without the prior; 0.116 / 0.180 / 0.181 in the pose's
# axes); control meets the issue's 5 % / 10 %, the others' limits are guards just above
# (beam-occlusion's Hausdorff 1.339 -> 1.671 px with the prior, its guard 1.8).
# fiducial_shape_px (the error left after the best similarity per frame, core/evaluate.py
# shape_errors) guards the shape where the mean is the body's placement: measured 0.336, 0.074,
# 0.041, 0.069 on the occlusion sets, 0.080 on cell-push spurious, 0.021 / 0.017 on the cells'
# controls.

config: block.yaml                  # base config (each set names its own)

sets:
  - {name: block-control, path: ../data/fidelity/block/control, config: block.yaml}
  - {name: block-occlusion, path: ../data/fidelity/block/occlusion, config: block.yaml}
  - {name: block-spurious, path: ../data/fidelity/block/spurious, config: block.yaml}
  - {name: cell-push-control, path: ../data/fidelity/cell-push/control, config: cell-push.yaml}
  - {name: cell-push-occlusion, path: ../data/fidelity/cell-push/occlusion, config: cell-push.yaml}
  - {name: cell-push-spurious, path: ../data/fidelity/cell-push/spurious, config: cell-push.yaml}
  - {name: cell-aspiration-control, path: ../data/fidelity/cell-aspiration/control, config: cell-aspiration.yaml}
  - {name: cell-aspiration-occlusion, path: ../data/fidelity/cell-aspiration/occlusion, config: cell-aspiration.yaml}
  - {name: cell-aspiration-spurious, path: ../data/fidelity/cell-aspiration/spurious, config: cell-aspiration.yaml}
  - {name: beam-control, path: ../data/fidelity/beam/control, config: beam.yaml}
  - {name: beam-occlusion, path: ../data/fidelity/beam/occlusion, config: beam.yaml}
  - {name: beam-spurious, path: ../data/fidelity/beam/spurious, config: beam.yaml}

variants:
  - {name: default, label: "defaults + declared loads", set: {}}

thresholds:                         # metric limits (evaluate summary keys) per set
  default:
    block-control: {fiducial_mean_px: 0.3, fiducial_max_px: 1.0, hausdorff_max_px: 1.5,
                    force_error_contact_last: 0.05, force_error_contact_loaded_max: 0.10,
                    force_unloaded_max_frac: 0.05}
    cell-push-control: {fiducial_mean_px: 0.3, fiducial_max_px: 1.0, fiducial_shape_px: 0.05,
                        hausdorff_max_px: 1.5,
                        force_error_contact_last: 0.05,
                        force_error_contact_loaded_max: 0.10, force_error_support_last: 0.05}
    cell-aspiration-control: {fiducial_shape_px: 0.05, hausdorff_max_px: 1.5, force_error_contact_last: 0.05,
                              force_error_contact_loaded_max: 0.10, force_error_support_last: 0.05}
    block-spurious: {fiducial_mean_px: 0.6}
    cell-aspiration-spurious: {fiducial_mean_px: 0.6}
    beam-control: {fiducial_mean_px: 0.3, fiducial_max_px: 1.0, hausdorff_max_px: 1.5,
                   force_error_contact_last: 0.05, force_error_contact_loaded_max: 0.10}
    beam-spurious: {fiducial_mean_px: 0.6, force_error_contact_last: 0.12}
    cell-push-spurious: {fiducial_shape_px: 0.15}
    block-occlusion: {fiducial_mean_px: 1.05, fiducial_shape_px: 0.4}
    cell-push-occlusion: {fiducial_mean_px: 0.6, fiducial_shape_px: 0.1, force_error_contact_last: 0.05}
    cell-aspiration-occlusion: {fiducial_mean_px: 0.6, fiducial_shape_px: 0.1,
                                force_error_contact_last: 0.05}
    beam-occlusion: {fiducial_mean_px: 0.3, fiducial_shape_px: 0.1, hausdorff_max_px: 1.8,
                     force_error_contact_last: 0.18}
