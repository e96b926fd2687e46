"""Prototypes measured on Sunnybrook SC-HF-I-1 and NOT adopted (docs/cardiac.md section 5).

    python scripts/sunnybrook_experiments.py ring [--epi-weight 0.3] [--modes 157] [--nu 0.45]
    python scripts/sunnybrook_experiments.py learned-offset [--model ridge|gbr] [--beta 1]
    python scripts/sunnybrook_experiments.py one-sided-gate [--inside 2.0]

Each tracks slices 3-10 (2-10 where possible) backward 18, 17 .. 7 from the expert ED endocardium
with configs/lv-sunnybrook.yaml (auto-points edge offsets) and prints the ES mean contour distance,
Hausdorff, Dice and the hold-still floor per slice, like `bemtrack cardiac eval`.

* ring: the myocardium as a body with a hole -- the expert ED epicardium as the outer loop
  (counter-clockwise), the endocardium as the hole (clockwise), meshed by
  ``core.mesh.build_mesh_with_holes``. The per-point edge offsets are smoothed along the template
  points of both loops as one sequence (a prototype shortcut: 4 points mix at each junction).
  Slice 2 is skipped (its expert endocardium touches the epicardium).
* learned-offset: the experts' drawing offset per point and frame = the ED offset + the change a
  regressor (trained leave-one-slice-out on the other slices' ED and ES expert contours) predicts
  from the intensity profile across the edge; the frame is refitted once with it.
* one-sided-gate: edges more than --inside px inside the template are left unmatched (papillary
  muscles and trabeculae lie inside the experts' boundary, by the challenge's convention).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from bemtrack_cli import build, cardiac, readers
from bemtrack_cli.config import load_config
from bemtrack_cli.core import track as T
from bemtrack_cli.core.bem import Material
from bemtrack_cli.core.evaluate import contour_metrics, polygon_area
from bemtrack_cli.core.geometry import points_in_polygon, rotation
from bemtrack_cli.core.mesh import build_mesh_with_holes
from bemtrack_cli.core.model import build_model
from bemtrack_cli.core.optimize import Pose, TemplateProblem

REPO = Path(__file__).resolve().parents[1]
DATA = cardiac.default_data_root(REPO) / "SC-HF-I-1"      # $BEMTRACK_SUNNYBROOK/SC-HF-I-1
CONFIG = REPO / "configs" / "lv-sunnybrook.yaml"
PATIENT = cardiac.load_patient(DATA)
EXPERTS = PATIENT.experts
PIXEL_SIZE_MM = PATIENT.pixel_size_mm
BACKWARD = PATIENT.frames(5, "bwd")          # 18, 17, .. 7 (ED -> ES, the same on every slice)


def slice_setup(s: int):
    """The slice's config (template = its expert ED contour) and its backward frames."""
    config = load_config(CONFIG, cardiac.patient_overrides(PATIENT, s))
    source = readers.open_sequence(DATA / "dicom", slice_index=s)
    images = {label: source.read(source.labels.index(label)) for label in BACKWARD}
    return config, images


def report(rows) -> None:
    r = np.array(rows)
    mid = np.isin(r[:, 0], [3, 4, 5, 6, 7])
    print(f"3-7: {r[mid, 1].mean():.2f} mm, Dice {r[mid, 3].mean():.3f}, HD {r[mid, 2].mean():.2f}; "
          f"all: {r[:, 1].mean():.2f} mm / {r[:, 3].mean():.3f}; under hold-still on "
          f"{int((r[:, 1] < r[:, 4]).sum())} of {len(r)} slices")


def score(s: int, es_contour: np.ndarray, ed_contour: np.ndarray, rows: list) -> None:
    ed = cardiac.read_expert_contour(EXPERTS.endo_path(s, 18))
    es = cardiac.read_expert_contour(EXPERTS.endo_path(s, 7))
    m = contour_metrics(es_contour, es, PIXEL_SIZE_MM)
    hold = cardiac.hold_still(ed, es, PIXEL_SIZE_MM)["mean_mm"]
    ratio = abs(polygon_area(es_contour)) / abs(polygon_area(ed_contour))
    rows.append((s, m["mean_distance_mm"], m["hausdorff_mm"], m["dice"], hold))
    print(f"slice {s}: ES {m['mean_distance_mm']:.2f} mm, HD {m['hausdorff_mm']:.2f}, Dice "
          f"{m['dice']:.3f} (hold-still {hold:.2f}), ES/ED area {ratio:.3f}", flush=True)


def track(images, model, settings, init, problem, refine=None):
    """Backward track; ``refine(label, result, settings)`` may return new settings to refit with."""
    pose, coeffs, results = init, np.zeros(model.n_modes), []
    for label in BACKWARD:
        result = T.track_one(images[label], label, model, problem, settings, pose, coeffs)
        if refine is not None:
            better = refine(label, result, settings)
            if better is not None:
                result = T.track_one(images[label], label, model, T.make_problem(model, better),
                                     better, pose, coeffs)
        if not result.lost:
            pose, coeffs = result.pose, result.coeffs
        results.append(result)
    return results


def with_point_offsets(images, model, settings, init):
    offsets = T.calibrate_edge_offset(images[BACKWARD[0]], model, settings, init, per_point=True)
    return dataclasses.replace(settings, edge_offset=offsets)


# --- ring -------------------------------------------------------------------------------------

def _dedupe(contour):
    """Drop repeated consecutive points (some expert files repeat their first point last)."""
    return contour[np.linalg.norm(contour - np.roll(contour, -1, axis=0), axis=1) > 1e-9]


def run_ring(args):
    rows = []
    for s in range(3, 11):
        config, images = slice_setup(s)
        endo = cardiac.read_expert_contour(EXPERTS.endo_path(s, 18))
        epi = cardiac.read_expert_contour(EXPERTS.epi[(s, 18)])
        mesh = build_mesh_with_holes(_dedupe(epi), [_dedupe(endo)], args.outer, [args.inner], 179.0)
        n_outer_elements = args.outer // 2
        model = build_model(mesh, Material(config.material.E, args.nu, args.plane), n_modes=args.modes)
        inner = model.template_element >= n_outer_elements
        settings = build.settings_from_config(config)
        init = Pose(0.0, 0.0, 0.0, 1.0)                  # the contours are in image coordinates
        settings = with_point_offsets(images, model, settings, init)
        problem = T.make_problem(model, settings)
        problem.point_weights = problem.point_weights * np.where(inner, 1.0, args.epi_weight)
        results = track(images, model, settings, init, problem)
        score(s, results[-1].template_xy[inner], results[0].template_xy[inner], rows)
    report(rows)


# --- learned offset change ----------------------------------------------------------------------

PROFILE = np.arange(-6.0, 6.01, 0.5)   # px along the outward normal, through the edge point


def profiles(image, edge_points, normals, contour):
    """Intensity across the edge at each point, divided by the blood pool's median."""
    import cv2
    q = edge_points[:, None, :] + PROFILE[None, :, None] * normals[:, None, :]
    prof = cv2.remap(np.asarray(image, np.float32), q[..., 0].astype(np.float32), q[..., 1].astype(np.float32),
                     cv2.INTER_LINEAR)
    ys, xs = np.mgrid[0:image.shape[0], 0:image.shape[1]]
    inside = points_in_polygon(np.column_stack([xs.ravel(), ys.ravel()]), contour).reshape(image.shape)
    return prof / np.median(image[inside])


def expert_training_rows(s, phase):
    """(profiles, offsets) of one expert contour: edges fitted nearly freely from it."""
    config = load_config(CONFIG, cardiac.slice_overrides(EXPERTS.endo_path(s, phase))
                         + [f"material.pixel_size={PIXEL_SIZE_MM}"])
    model = build.model_for_tracking(config, None)
    settings = build.settings_from_config(config)
    free = dataclasses.replace(settings, regularization=1e-3 * settings.regularization)
    source = readers.open_sequence(DATA / "dicom", slice_index=s)
    image = source.read(source.labels.index(phase))
    init = build.init_pose(config)
    fit = T.track_one(image, phase, model, T.make_problem(model, free), free, init, np.zeros(model.n_modes))
    drawn = init.scale * model.template_points @ rotation(init.theta).T + [init.x, init.y]
    normals = T.template_normals(model)
    offsets = np.einsum("ij,ij->i", drawn - fit.template_xy, normals)
    return profiles(image, fit.template_xy, normals, drawn), offsets


def offset_refiner(regressor, images, model, ed_offsets, beta):
    """refine() for track(): ED offsets + beta x the predicted change since the ED frame."""
    reference_normals, ed_prediction = T.template_normals(model), {}

    def refine(label, result, current):
        normals = reference_normals @ rotation(result.pose.theta).T
        offsets = np.array(current.edge_offset)
        edges = result.template_xy - result.pose.scale * offsets[:, None] * normals
        profile = profiles(images[label], edges, normals, result.template_xy)
        predicted = T.smooth_closed(regressor.predict(profile), 9)
        if not ed_prediction:                        # the ED frame: its offsets are measured
            ed_prediction["value"] = predicted
            return None
        change = beta * (predicted - ed_prediction["value"])
        return dataclasses.replace(current, edge_offset=tuple(ed_offsets + change))
    return refine


def run_learned_offset(args):
    from sklearn.ensemble import GradientBoostingRegressor
    from sklearn.linear_model import Ridge
    slices = sorted(PATIENT.contoured)
    data = {(s, p): expert_training_rows(s, p) for s in slices for p in (18, 7)}
    rows, correlations = [], []
    for s in slices:
        X = np.vstack([data[k][0] for k in data if k[0] != s])
        y = np.clip(np.concatenate([data[k][1] for k in data if k[0] != s]), -1, 4)
        regressor = Ridge(1.0) if args.model == "ridge" else GradientBoostingRegressor(
            n_estimators=200, max_depth=3, random_state=0)
        regressor.fit(X, y)
        for phase in (18, 7):                       # how well it ranks the points of this slice
            profiles_sp, offsets_sp = data[(s, phase)]
            correlations.append(np.corrcoef(regressor.predict(profiles_sp), offsets_sp)[0, 1])
        config, images = slice_setup(s)
        model = build.model_for_tracking(config, None)
        init = build.init_pose(config)
        settings = with_point_offsets(images, model, build.settings_from_config(config), init)
        refine = offset_refiner(regressor, images, model, np.array(settings.edge_offset), args.beta)
        results = track(images, model, settings, init, T.make_problem(model, settings), refine)
        score(s, results[-1].template_xy, results[0].template_xy, rows)
    r = np.array(correlations)
    print(f"predicted vs measured offset within each held-out contour: r >= 0.39 in "
          f"{int((r >= 0.39).sum())} of {len(r)} (median r {np.median(r):.2f})")
    report(rows)


# --- one-sided gate ------------------------------------------------------------------------------

class OneSidedGate(TemplateProblem):
    """Edges more than ``inside`` px inside the template (along its normal) are unmatched."""
    inside = 2.0

    def _gate(self, z, r, frame, sq, normals):
        r, frame, sq = super()._gate(z, r, frame, sq, normals)
        moved = self.transform(z)
        normals_now = self.ref_normals @ rotation(z[0] / self.radius).T
        # r[:, 0] is along the edge normal; recover the offset to the edge from the query
        _, nearest, _ = self._edges.query(moved)
        inward = np.einsum("ij,ij->i", moved - nearest, normals_now)
        matched = frame[3] & (inward <= self.inside)
        return r * matched[:, None], (*frame[:3], matched), np.where(matched, sq, self.gate_sq)

    def residuals(self, z, edges):
        self._edges = edges
        return super().residuals(z, edges)


def run_one_sided_gate(args):
    OneSidedGate.inside = args.inside
    rows = []
    for s in sorted(PATIENT.contoured):
        config, images = slice_setup(s)
        model = build.model_for_tracking(config, None)
        init = build.init_pose(config)
        settings = with_point_offsets(images, model, build.settings_from_config(config), init)
        problem = T.make_problem(model, settings)
        problem.__class__ = OneSidedGate
        results = track(images, model, settings, init, problem)
        score(s, results[-1].template_xy, results[0].template_xy, rows)
    report(rows)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="experiment", required=True)
    ring = sub.add_parser("ring")
    ring.add_argument("--outer", type=int, default=40)
    ring.add_argument("--inner", type=int, default=40)
    ring.add_argument("--nu", type=float, default=0.45)
    ring.add_argument("--plane", default="stress")
    ring.add_argument("--modes", type=int, default=40)
    ring.add_argument("--epi-weight", type=float, default=1.0)
    learned = sub.add_parser("learned-offset")
    learned.add_argument("--model", choices=["ridge", "gbr"], default="ridge")
    learned.add_argument("--beta", type=float, default=1.0)
    gate = sub.add_parser("one-sided-gate")
    gate.add_argument("--inside", type=float, default=2.0)
    args = parser.parse_args(argv)
    {"ring": run_ring, "learned-offset": run_learned_offset,
     "one-sided-gate": run_one_sided_gate}[args.experiment](args)


if __name__ == "__main__":
    main()
