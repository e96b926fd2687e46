"""Templates from masks, ImageJ ROIs and napari Shapes: outline simplification (core/outline.py),
the readers and the config keys template.mask / label / roi / roi_index / simplify, and tracks
from them matching the hand-written config."""

from __future__ import annotations

import copy
import functools
from pathlib import Path

import numpy as np
import pytest
import roifile
import yaml
from click.testing import CliRunner

from bemtrack_cli import files, pipeline, scoring
from bemtrack_cli.cli import main
from bemtrack_cli.config import config_digest, parse_config
from bemtrack_cli.core import outline
from bemtrack_cli.core.geometry import distance_to_polygon, points_in_polygon, turning_angles_deg
from bemtrack_cli.core.mesh import build_mesh
from bemtrack_cli.errors import ConfigError
from bemtrack_cli.validate import Loader

REPO = Path(__file__).resolve().parents[1]
CONTROL = REPO / "sample_data" / "gripper" / "control"
GRIPPER_YAML = REPO / "configs" / "gripper.yaml"
GRIPPER_INIT = np.array([320.0, 240.0])      # configs/gripper.yaml init.x, init.y


def rasterise(polygon: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Pixels whose centre is inside ``polygon``; centres exactly on an edge (coverage 1/2) are
    dithered in a checkerboard, the unbiased binary image of an edge through pixel centres."""
    rows, cols = np.mgrid[:shape[0], :shape[1]]
    centres = np.column_stack([cols.ravel(), rows.ravel()]).astype(float)
    inside = points_in_polygon(centres, polygon).reshape(shape)
    # only pixels next to a change of inside/outside can sit on an edge
    band = np.zeros(shape, dtype=bool)
    band[:-1] |= inside[:-1] != inside[1:]
    band[1:] |= inside[:-1] != inside[1:]
    band[:, :-1] |= inside[:, :-1] != inside[:, 1:]
    band[:, 1:] |= inside[:, :-1] != inside[:, 1:]
    on_edge = np.zeros(shape, dtype=bool)
    on_edge[band] = distance_to_polygon(centres[band.ravel()], polygon) < 1e-6
    return (inside & ~on_edge) | (on_edge & ((rows + cols) % 2 == 0))


def outline_error(simplified: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Mean and max distance between two closed outlines, both ways, on 0.2 px samples."""
    a = distance_to_polygon(outline.resample_closed(simplified, 0.2), truth)
    b = distance_to_polygon(outline.resample_closed(truth, 0.2), simplified)
    return float(np.r_[a, b].mean()), float(np.r_[a, b].max())


def ellipse(cx, cy, a, b, n=720):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([cx + a * np.cos(t), cy + b * np.sin(t)])


def rotated_rectangle(cx, cy, w, h, degrees):
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    corners = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2
    return corners @ np.array([[c, -s], [s, c]]).T + [cx, cy]


@functools.lru_cache(maxsize=1)
def gripper_mask() -> np.ndarray:
    """The first control frame's truth outline rasterised (computed once: ~5 s)."""
    mask = rasterise(truth_contour(0), (480, 640))
    mask.setflags(write=False)
    return mask


def truth_contour(frame: int = 0) -> np.ndarray:
    table = files.read_csv_columns(CONTROL / "contour.csv", ["frame", "x", "y"])
    keep = table["frame"] == frame
    return np.column_stack([table["x"][keep], table["y"][keep]]).astype(float)


# ---------------------------------------------------------------------------- core maths

@pytest.mark.parametrize("a, b", [(30, 15), (60, 30), (16, 8)])
def test_ellipse_mask_outline_is_smooth_and_within_a_tenth_of_a_pixel(a, b):
    truth = ellipse(100.3, 80.7, a, b)
    polygon, corner = outline.outline_of_mask(rasterise(truth, (170, 230)))
    mean, worst = outline_error(polygon, truth)
    # the boundary-pixel chain itself is ~0.45 px inside; simplified it is < 0.15 px on average
    assert mean < 0.15 and worst < 0.4
    assert not corner.any()
    assert turning_angles_deg(polygon).max() < 15     # no vertex the mesher takes for a corner


def test_rotated_rectangle_keeps_exactly_its_four_corners():
    truth = rotated_rectangle(100.2, 90.6, 80, 30, 20)
    polygon, corner = outline.outline_of_mask(rasterise(truth, (180, 220)))
    assert corner.sum() == 4
    gaps = np.linalg.norm(polygon[corner][:, None] - truth[None], axis=2).min(axis=0)
    assert gaps.max() < 0.4                          # each true corner found within 0.4 px
    mean, _ = outline_error(polygon, truth)
    assert mean < 0.08
    assert outline.max_turning_deg(polygon, corner) < 15


def test_staircase_is_not_a_corner_list_and_meshes():
    """The issue's example: a traced filled ellipse as template.contour has 210 'corners'."""
    mask = rasterise(ellipse(120, 90, 70, 40), (200, 260))
    chain = outline.mask_objects(mask).outlines[0]
    assert (turning_angles_deg(chain) > 30).sum() > 100      # the raw staircase
    polygon, _ = outline.outline_of_mask(mask)
    mesh = build_mesh(polygon, 60)                           # 30 elements are now enough
    assert mesh.corner.sum() == 0


@pytest.mark.slow
def test_gripper_mask_gives_the_six_corners_of_the_jaw():
    truth = truth_contour(0)
    polygon, corner = outline.outline_of_mask(gripper_mask())
    reference = np.array(yaml.load(GRIPPER_YAML.read_text(), Loader=Loader)["template"]["contour"],
                         dtype=float) + GRIPPER_INIT
    assert corner.sum() == 6
    gaps = np.linalg.norm(polygon[corner][:, None] - reference[None], axis=2).min(axis=0)
    assert gaps.max() < 0.6
    assert outline_error(polygon, truth)[0] < 0.03


@pytest.mark.slow
def test_pixel_centre_correction_moves_the_outline_onto_the_edge():
    truth = truth_contour(0)
    objects = outline.mask_objects(gripper_mask())
    chain, area = objects.outlines[0], float(objects.areas[0])
    without, _ = outline.simplify_outline(chain)
    corrected, _ = outline.simplify_outline(chain, pixel_centres=True, area=area)
    assert outline_error(without, truth)[0] > 0.4        # boundary-pixel centres: inside the edge
    assert outline_error(corrected, truth)[0] < 0.03
    assert abs(abs(np.sum(corrected[:, 0] * np.roll(corrected[:, 1], -1)
                          - np.roll(corrected[:, 0], -1) * corrected[:, 1])) / 2 - area) < 1e-6


def test_mask_objects_counts_and_orders_objects():
    mask = np.zeros((40, 60), dtype=np.uint8)
    mask[5:10, 5:10] = 1
    mask[20:35, 20:50] = 1
    objects = outline.mask_objects(mask)
    assert objects.count == 2 and objects.areas.tolist() == [450, 25]
    assert all(np.sum(o[:, 0] * np.roll(o[:, 1], -1) - np.roll(o[:, 0], -1) * o[:, 1]) > 0
               for o in objects.outlines)            # counter-clockwise


# ---------------------------------------------------------------------------- config keys

MINIMAL = {"mesh": {"nodes": 60}, "material": {"E": 1.0e6, "nu": 0.3}}


def config_with(template: dict, **extra) -> dict:
    data = copy.deepcopy(MINIMAL)
    data["template"] = template
    data.update(extra)
    return data


def problems_of(data, tmp_path) -> list[str]:
    with pytest.raises(ConfigError) as caught:
        parse_config(data, base_dir=tmp_path)
    return caught.value.problems


def write_mask(path: Path, mask: np.ndarray) -> Path:
    files.write_png(path, np.asarray(mask).astype(np.uint8))
    return path


def test_mask_template_is_in_image_coordinates_with_identity_init(tmp_path):
    truth = ellipse(100, 70, 30, 18)
    write_mask(tmp_path / "first.png", rasterise(truth, (150, 200)) * 255)
    config = parse_config(config_with({"mask": "first.png"}), base_dir=tmp_path)
    assert config.template.coordinates == "image"
    assert config.template.mask == str(tmp_path / "first.png")
    assert (config.init.x, config.init.y, config.init.rotation_deg, config.init.scale) == (0, 0, 0, 1)
    assert outline_error(config.template.contour, truth)[0] < 0.15
    # digests follow the outline, not the path: a moved project keeps its artifacts
    moved = tmp_path / "moved"
    moved.mkdir()
    write_mask(moved / "first.png", rasterise(truth, (150, 200)) * 255)
    again = parse_config(config_with({"mask": "first.png"}), base_dir=moved)
    assert config_digest(config, ["template"]) == config_digest(again, ["template"])


def test_label_image_picks_the_label(tmp_path):
    labels = np.zeros((120, 160), dtype=np.uint8)
    labels[rasterise(ellipse(40, 60, 20, 12), labels.shape)] = 3
    labels[rasterise(ellipse(115, 60, 25, 30), labels.shape)] = 7
    write_mask(tmp_path / "labels.png", labels)
    config = parse_config(config_with({"mask": "labels.png", "label": 7}), base_dir=tmp_path)
    assert abs(config.template.contour[:, 0].mean() - 115) < 1
    problems = problems_of(config_with({"mask": "labels.png"}), tmp_path)
    assert problems == [f"template.mask: {tmp_path / 'labels.png'}: a label image with 2 labels "
                        f"(3, 7); set template.label to the one to track"]
    problems = problems_of(config_with({"mask": "labels.png", "label": 5}), tmp_path)
    assert problems == [f"template.mask: {tmp_path / 'labels.png'}: no pixel has label 5 "
                        f"(labels present: 3, 7)"]


def test_mask_errors_name_the_file_and_what_to_do(tmp_path):
    write_mask(tmp_path / "empty.png", np.zeros((30, 40)))
    assert problems_of(config_with({"mask": "empty.png"}), tmp_path) == [
        f"template.mask: {tmp_path / 'empty.png'}: the mask is empty (no non-zero pixels); paint "
        f"the object non-zero on a zero background"]
    two = np.zeros((40, 60))
    two[5:15, 5:15] = 255
    two[20:35, 20:50] = 255
    write_mask(tmp_path / "two.png", two)
    assert problems_of(config_with({"mask": "two.png"}), tmp_path) == [
        f"template.mask: {tmp_path / 'two.png'}: the mask holds 2 separate objects (areas 450, 100 "
        f"px); keep one object, or give each its own label and set template.label"]
    assert problems_of(config_with({"mask": "missing.png"}), tmp_path) == [
        f"template.mask: {tmp_path / 'missing.png'}: mask image not found"]
    assert problems_of(config_with({"mask": "two.png", "contour": [[0, 0], [1, 0], [0, 1]]}),
                       tmp_path) == ["template: give only one of contour, contour_file, mask and "
                                     "roi (got contour, mask)"]
    assert problems_of(config_with({"contour": [[0, 0], [9, 0], [0, 9]], "label": 2}), tmp_path) \
        == ["template.label: applies only to template.mask (a label image)"]


def test_cli_prints_one_error_line_for_an_empty_mask(tmp_path):
    write_mask(tmp_path / "empty.png", np.zeros((30, 40)))
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(config_with({"mask": "empty.png"})))
    result = CliRunner().invoke(main, ["mesh", "--config", str(tmp_path / "c.yaml"),
                                       "-o", str(tmp_path / "m.json")])
    assert result.exit_code == 1
    assert "Traceback" not in result.output
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("Error: ") and "empty.png" in lines[0]


def imagej_polygon(points: np.ndarray, name: str, kind=roifile.ROI_TYPE.POLYGON):
    roi = roifile.ImagejRoi.frompoints(np.asarray(points) + files.IMAGEJ_PIXEL_OFFSET, name=name)
    roi.roitype = kind
    return roi


def test_imagej_roi_coordinates_are_shifted_half_a_pixel(tmp_path):
    square = np.array([[10.0, 10.0], [30.0, 10.0], [30.0, 25.0], [10.0, 25.0]])
    # a traced (wand) ROI of the pixels 10..29 x 10..24 runs along their outer pixel corners
    wand = roifile.ImagejRoi.frompoints([[10, 10], [30, 10], [30, 25], [10, 25]], name="wand")
    wand.roitype = roifile.ROI_TYPE.TRACED
    wand.tofile(tmp_path / "wand.roi")
    points, kind = files.read_imagej_roi(tmp_path / "wand.roi")
    assert kind == "traced"
    np.testing.assert_allclose(points, square - 0.5)    # the boundary between pixel centres
    imagej_polygon(square, "p").tofile(tmp_path / "p.roi")
    np.testing.assert_allclose(files.read_imagej_roi(tmp_path / "p.roi")[0], square, atol=1e-4)


def test_roi_errors(tmp_path):
    oval = roifile.ImagejRoi.frompoints([[0, 0], [20, 0], [20, 10]], name="cell")
    oval.roitype = roifile.ROI_TYPE.OVAL
    oval.tofile(tmp_path / "oval.roi")
    assert problems_of(config_with({"roi": "oval.roi"}), tmp_path) == [
        f"template.roi: {tmp_path / 'oval.roi'}: ROI 'cell' is a oval, not a polygon; convert it "
        f"in Fiji (Edit > Selection > Interpolate, or draw it with the polygon, freehand or wand "
        f"tool) and save it again"]
    tri = np.array([[5.0, 5.0], [40.0, 5.0], [20.0, 30.0]])
    roifile.roiwrite(tmp_path / "RoiSet.zip", [imagej_polygon(tri, "a"), imagej_polygon(tri + 50, "b")])
    assert problems_of(config_with({"roi": "RoiSet.zip"}), tmp_path) == [
        f"template.roi: {tmp_path / 'RoiSet.zip'}: holds 2 ROIs (0: a, 1: b); set "
        f"template.roi_index to the index or name of the one to use"]
    assert problems_of(config_with({"roi": "RoiSet.zip", "roi_index": 2}), tmp_path) == [
        f"template.roi: {tmp_path / 'RoiSet.zip'}: template.roi_index 2 is out of range; it holds "
        f"2 ROI(s), valid: 0-1"]
    picked = parse_config(config_with({"roi": "RoiSet.zip", "roi_index": "b"}), base_dir=tmp_path)
    np.testing.assert_allclose(picked.template.contour, tri + 50, atol=1e-4)
    (tmp_path / "junk.roi").write_bytes(b"not a roi")
    problem, = problems_of(config_with({"roi": "junk.roi"}), tmp_path)
    assert problem.startswith(f"template.roi: {tmp_path / 'junk.roi'}: not a readable ImageJ ROI")


def test_napari_shapes_csv_is_read_as_y_x_in_image_coordinates(tmp_path):
    tri = np.array([[5.0, 6.0], [40.0, 7.0], [20.0, 30.0]])        # (x, y)
    rows = ["index,shape-type,vertex-index,axis-0,axis-1,axis-2"]
    rows += [f"0,rectangle,{v},0,{y},{x}" for v, (x, y) in enumerate([[0, 0], [9, 0], [9, 9], [0, 9]])]
    rows += [f"1,polygon,{v},0,{y},{x}" for v, (x, y) in enumerate(tri)]
    rows += ["2,ellipse,0,0,1,1", "2,ellipse,1,0,1,5", "2,ellipse,2,0,5,5", "2,ellipse,3,0,5,1"]
    (tmp_path / "shapes.csv").write_text("\n".join(rows) + "\n")
    config = parse_config(config_with({"contour_file": "shapes.csv", "roi_index": 1}),
                          base_dir=tmp_path)
    np.testing.assert_allclose(config.template.contour, tri)
    assert config.template.coordinates == "image"
    problem, = problems_of(config_with({"contour_file": "shapes.csv", "roi_index": 2}), tmp_path)
    assert "shape 2 is a napari ellipse, not a polygon" in problem
    problem, = problems_of(config_with({"contour_file": "shapes.csv"}), tmp_path)
    assert "holds 3 shapes" in problem and "template.roi_index" in problem


def test_dense_contour_file_is_simplified_on_request(tmp_path):
    chain = outline.mask_objects(rasterise(ellipse(60, 50, 30, 20), (100, 120))).outlines[0]
    np.savetxt(tmp_path / "traced.csv", chain, delimiter=",", header="x,y", comments="")
    raw = parse_config(config_with({"contour_file": "traced.csv"}), base_dir=tmp_path)
    assert len(raw.template.contour) == len(chain)          # default: used as given
    simplified = parse_config(config_with({"contour_file": "traced.csv", "simplify": True}),
                              base_dir=tmp_path)
    assert (turning_angles_deg(simplified.template.contour) > 30).sum() == 0
    assert problems_of(config_with({"contour_file": "traced.csv", "simplify": "yes"}), tmp_path) \
        == ["template.simplify: must be true, false or 'auto', got 'yes'"]


# ---------------------------------------------------------------------------- tracking

def gripper_data() -> dict:
    return yaml.load(GRIPPER_YAML.read_text(), Loader=Loader)


def image_coordinate_config(template: dict, base_dir: Path):
    """configs/gripper.yaml with the template traced in the image: no init, no contour, the
    fiducials written where they are on the first frame."""
    data = gripper_data()
    data.pop("init")
    data["template"] = template
    data["fiducials"] = (np.array(data["fiducials"], dtype=float) + GRIPPER_INIT).tolist()
    return parse_config(data, base_dir=base_dir)


def fiducial_error(config, run_dir: Path) -> float:
    pipeline.run_track(CONTROL, config, run_dir, overlays=False)
    return scoring.evaluate_run(run_dir, CONTROL).summary["fiducial_mean_px"]


@pytest.fixture(scope="module")
def reference_error(tmp_path_factory) -> float:
    from bemtrack_cli.config import load_config
    return fiducial_error(load_config(GRIPPER_YAML), tmp_path_factory.mktemp("ref") / "run")


@pytest.mark.slow
def test_track_from_a_first_frame_mask_matches_the_hand_written_config(tmp_path, reference_error):
    write_mask(tmp_path / "first.png", gripper_mask() * 255)
    config = image_coordinate_config({"mask": "first.png"}, tmp_path)
    error = fiducial_error(config, tmp_path / "run")
    assert reference_error < 0.1
    assert abs(error - reference_error) < 0.05


@pytest.mark.slow
def test_track_from_an_imagej_roiset_matches_the_hand_written_config(tmp_path, reference_error):
    truth = truth_contour(0)
    other = rotated_rectangle(50, 50, 20, 10, 0)
    # the jaw as a freehand ROI through the truth outline (dense, simplified by default)
    roifile.roiwrite(tmp_path / "RoiSet.zip", [
        imagej_polygon(other, "dust"),
        imagej_polygon(truth, "jaw", kind=roifile.ROI_TYPE.FREEHAND)])
    config = image_coordinate_config({"roi": "RoiSet.zip", "roi_index": "jaw"}, tmp_path)
    assert config.template.coordinates == "image"
    error = fiducial_error(config, tmp_path / "run")
    assert abs(error - reference_error) < 0.05
