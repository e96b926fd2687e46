"""Tests for bemtrack_cli.config: YAML → validated dataclasses, messages, overrides, digests."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from bemtrack_cli.config import SECTIONS, Config, config_digest, load_config, parse_config
from bemtrack_cli.errors import ConfigError

CONFIGS_DIR = Path(__file__).resolve().parent.parent / "configs"
DELETE = object()   # marks a key to remove in with_changes()

# A 10-vertex contour so that match indices have a visible valid range 0..9.
DECAGON = [[round(10 * math.cos(k * math.pi / 5), 6), round(10 * math.sin(k * math.pi / 5), 6)]
           for k in range(10)]
MINIMAL = {
    "template": {"contour": DECAGON},
    "mesh": {"nodes": 40},
    "material": {"E": 1.0e6, "nu": 0.3},
}


def with_changes(changes: dict) -> dict:
    """A copy of MINIMAL with dotted keys set (or removed when the value is DELETE)."""
    data = copy.deepcopy(MINIMAL)
    for dotted, value in changes.items():
        *parents, last = dotted.split(".")
        node = data
        for part in parents:
            node = node.setdefault(part, {})
        if value is DELETE:
            node.pop(last, None)
        else:
            node[last] = value
    return data


def problems_of(data, **kwargs) -> list[str]:
    with pytest.raises(ConfigError) as caught:
        parse_config(data, **kwargs)
    return caught.value.problems


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


# ---------------------------------------------------------------------------- defaults

def test_minimal_config_fills_in_every_default():
    config = parse_config(MINIMAL)
    assert config.mesh.nodes == 40
    assert config.material.plane == "stress" and config.material.equilibrium == "full"
    assert config.material.thickness is None and config.material.pixel_size is None
    assert (config.init.x, config.init.y, config.init.rotation_deg, config.init.scale) == (
        0.0, 0.0, 0.0, 1.0)
    assert (config.edges.low, config.edges.high, config.edges.sigma, config.edges.subpixel,
            config.edges.nearest, config.edges.corner_clearance) == (50.0, 150.0, 1.0, True, "grid", 1.0)
    assert (config.error.measure, config.error.scale, config.error.distance, config.error.gate,
            config.error.max_angle_deg) == ("cauchy", 1.0, "line", 3.0, 45.0)
    assert config.classifier.kind == "none" and config.classifier.samples == 5
    assert config.classifier.hidden == 10 and config.classifier.model is None
    assert config.optimizer.method == "gn" and config.optimizer.max_iter == 50
    assert config.optimizer.tol == 1e-3 and config.optimizer.modes == 40
    assert config.optimizer.regularization == 0.5
    assert (config.track.quality_radius, config.track.min_quality,
            config.track.on_bad_frame) == (2.0, 0.5, "error")
    assert config.overlay.traction_scale is None and config.overlay.show_edges is True
    assert config.template.match is None and config.template.contour_file is None
    assert config.template.corner_angle_deg == 30.0 and config.template.spacing == 1.0
    assert config.fiducials.shape == (0, 2)
    assert config.source == "<config>" and config.base_dir == Path.cwd()


def test_contour_kept_as_given_and_read_only():
    clockwise = [[0, 0], [0, 10], [10, 10], [10, 0]]
    config = parse_config(with_changes({"template.contour": clockwise}))
    assert config.template.contour.dtype == np.float64
    np.testing.assert_array_equal(config.template.contour, clockwise)   # not reoriented
    with pytest.raises(ValueError):
        config.template.contour[0, 0] = 5.0


def test_numbers_are_floats_and_integers_stay_integers():
    config = parse_config(with_changes({"material.E": 200000000000, "mesh.nodes": 90.0}))
    assert isinstance(config.material.E, float) and config.material.E == 2e11
    assert isinstance(config.mesh.nodes, int) and config.mesh.nodes == 90


def test_valid_optional_values():
    config = parse_config(with_changes({
        "template.match": [[0, 3], [8, 1]], "classifier.kind": "intensity",
        "classifier.intensity": 60, "classifier.threshold": 40, "optimizer.modes": 12,
        "overlay.traction_scale": 0.5, "fiducials": [[0, 0], [1, 2]],
        "track.on_bad_frame": "skip", "material.equilibrium": "force"}))
    assert config.template.match == ((0, 3), (8, 1))
    assert config.classifier.intensity == 60.0 and config.classifier.threshold == 40.0
    assert config.optimizer.modes == 12
    assert config.fiducials.shape == (2, 2)


# ---------------------------------------------------------------------------- one bad key each

BAD_KEYS = [
    # unknown keys, with and without a close match
    ({"material.nuu": 0.3}, "material.nuu: unknown key (did you mean 'nu'?)"),
    ({"mesh_": {"nodes": 40}}, "mesh_: unknown key (did you mean 'mesh'?)"),
    ({"edges.zzz": 1}, "edges.zzz: unknown key"),
    ({"optimiser": {}}, "optimiser: unknown key (did you mean 'optimizer'?)"),
    # missing required keys
    ({"material.E": DELETE}, "material.E: required (Young's modulus in Pa, > 0)"),
    ({"material.nu": DELETE}, "material.nu: required (Poisson's ratio, in (-1, 0.5))"),
    ({"mesh.nodes": DELETE},
     "mesh.nodes: required (even number of boundary nodes, 2 per quadratic element)"),
    ({"template.contour": DELETE}, "template: give one of template.contour, contour_file, mask or roi"),
    ({"template": DELETE}, "template: give one of template.contour, contour_file, mask or roi"),
    ({"template.contour_file": "x.csv"},
     "template: give only one of contour, contour_file, mask and roi (got contour, contour_file)"),
    # types
    ({"mesh.nodes": "ninety"}, "mesh.nodes: expected an integer, got 'ninety'"),
    ({"mesh.nodes": 90.5}, "mesh.nodes: expected an integer, got 90.5"),
    ({"material.E": True}, "material.E: expected a number, got true"),
    ({"material.nu": [1, 2]}, "material.nu: expected a number, got [1, 2]"),
    ({"material.E": float("inf")}, "material.E: expected a finite number, got inf"),
    ({"init.x": None}, "init.x: expected a number, got null"),
    ({"edges.subpixel": "yes please"}, "edges.subpixel: expected true or false, got 'yes please'"),
    ({"overlay.show_edges": 1}, "overlay.show_edges: expected true or false, got 1"),
    ({"material": 5}, "material: expected a mapping of keys, got 5"),
    ({"template": [[0, 0], [1, 0], [0, 1]]},
     "template: expected a mapping of keys, got [[0, 0], [1, 0], [0, 1]]"),
    ({"classifier.model": 3}, "classifier.model: expected a file path, got 3"),
    # ranges
    ({"material.nu": 0.5}, "material.nu: must be in (-1, 0.5), got 0.5"),
    ({"material.nu": -1}, "material.nu: must be in (-1, 0.5), got -1"),
    ({"material.E": 0}, "material.E: must be in [1e-12, 1e15] Pa, got 0"),
    ({"material.thickness": -0.1}, "material.thickness: must be > 0, got -0.1"),
    ({"material.pixel_size": 0}, "material.pixel_size: must be > 0, got 0"),
    ({"mesh.nodes": 91},
     "mesh.nodes: must be an even integer in 6..1024 (2 nodes per quadratic element), got 91"),
    ({"mesh.nodes": 4},
     "mesh.nodes: must be an even integer in 6..1024 (2 nodes per quadratic element), got 4"),
    ({"edges.high": 40}, "edges.high: must be greater than edges.low (50), got 40"),
    ({"edges.low": -1}, "edges.low: must be >= 0, got -1"),
    ({"edges.sigma": -0.5}, "edges.sigma: must be in [0, 20], got -0.5"),
    ({"init.scale": 0}, "init.scale: must be in (0, 100], got 0"),
    ({"error.scale": -2}, "error.scale: must be in (0, 1000], got -2"),
    ({"mesh.nodes": 100000000},
     "mesh.nodes: must be an even integer in 6..1024 (2 nodes per quadratic element), got 100000000"),
    ({"material.E": 1e308}, "material.E: must be in [1e-12, 1e15] Pa, got 1e+308"),
    ({"init.rotation_deg": 1e308}, "init.rotation_deg: must be in [-3600, 3600], got 1e+308"),
    ({"init.x": -1e308}, "init.x: must be in [-1000000, 1000000], got -1e+308"),
    ({"edges.sigma": 1e9}, "edges.sigma: must be in [0, 20], got 1000000000"),
    ({"error.gate": 1e308}, "error.gate: must be in (0, 1000], got 1e+308"),
    ({"template.spacing": 1e-9}, "template.spacing: must be in [0.05, 100], got 1e-09"),
    ({"classifier.hidden": 1000000000}, "classifier.hidden: must be in 1..1000, got 1000000000"),
    ({"error.flow_weight": -0.5}, "error.flow_weight: must be in [0, 1000000], got -0.5"),
    ({"error.flow_weight": 1e308}, "error.flow_weight: must be in [0, 1000000], got 1e+308"),
    ({"error.flow_window": 2}, "error.flow_window: must be in 3..255, got 2"),
    ({"error.flow_window": 3000000000}, "error.flow_window: must be in 3..255, got 3000000000"),
    ({"error.flow_window": 4.5}, "error.flow_window: expected an integer, got 4.5"),
    ({"classifier.samples": 0}, "classifier.samples: must be in 1..50, got 0"),
    ({"classifier.samples": 51}, "classifier.samples: must be in 1..50, got 51"),
    ({"classifier.hidden": 0}, "classifier.hidden: must be in 1..1000, got 0"),
    ({"classifier.threshold": 0}, "classifier.threshold: must be > 0, got 0"),
    ({"optimizer.max_iter": 0}, "optimizer.max_iter: must be >= 1, got 0"),
    ({"optimizer.tol": 0}, "optimizer.tol: must be > 0, got 0"),
    ({"optimizer.regularization": -1}, "optimizer.regularization: must be >= 0, got -1"),
    ({"optimizer.modes": 0}, "optimizer.modes: must be >= 1, got 0"),
    ({"track.quality_radius": 0}, "track.quality_radius: must be > 0, got 0"),
    ({"track.min_quality": 1.5}, "track.min_quality: must be in [0, 1], got 1.5"),
    ({"overlay.traction_scale": 0}, "overlay.traction_scale: must be > 0, got 0"),
    ({"template.spacing": 0}, "template.spacing: must be in [0.05, 100], got 0"),
    ({"template.corner_angle_deg": 200},
     "template.corner_angle_deg: must be in [0, 180], got 200"),
    # choices
    ({"material.plane": "strass"},
     "material.plane: must be one of 'stress', 'strain', got 'strass' (did you mean 'stress'?)"),
    ({"material.equilibrium": "moment"},
     "material.equilibrium: must be one of 'full', 'force', got 'moment'"),
    ({"error.measure": "LSE"}, "error.measure: must be one of 'lse', 'cauchy', got 'LSE'"),
    ({"error.measure": 3}, "error.measure: must be one of 'lse', 'cauchy', got 3"),
    ({"classifier.kind": "nnc"},
     "classifier.kind: must be one of 'none', 'intensity', 'nn', 'polarity', 'profile', 'interior', "
     "got 'nnc' (did you mean 'nn'?)"),
    ({"optimizer.method": "lbfgs"},
     "optimizer.method: must be one of 'gn', 'bfgs', got 'lbfgs' (did you mean 'bfgs'?)"),
    ({"track.on_bad_frame": "skipp"},
     "track.on_bad_frame: must be one of 'error', 'skip', got 'skipp' (did you mean 'skip'?)"),
    # contour
    ({"template.contour": [[0, 0], [1, 0]]}, "template.contour: needs at least 3 points, got 2"),
    ({"template.contour": DECAGON[:4] + ["abc"]},
     "template.contour[4]: expected [x, y] numbers, got 'abc'"),
    ({"template.contour": DECAGON[:2] + [[1, 2, 3]]},
     "template.contour[2]: expected [x, y] numbers, got [1, 2, 3]"),
    ({"template.contour": "square"},
     "template.contour: expected a list of [x, y] points, got 'square'"),
    # match
    ({"template.match": [[0, 3], 5]},
     "template.match[1]: expected [first, last] vertex indices, got 5"),
    ({"template.match": [[0, 3], [1.5, 2]]},
     "template.match[1]: expected [first, last] vertex indices, got [1.5, 2]"),
    ({"template.match": [[12, 3]]}, "template.match[0]: index 12 out of range 0..9"),
    ({"template.match": [[-1, 3]]}, "template.match[0]: index -1 out of range 0..9"),
    ({"template.match": []},
     "template.match: needs at least one [first, last] range "
     "(leave it out to use the whole contour)"),
    ({"template.match": 4},
     "template.match: expected a list of [first, last] vertex-index ranges, got 4"),
    # intensity classifier
    ({"classifier.kind": "intensity", "classifier.threshold": 40},
     "classifier.intensity: required when classifier.kind is 'intensity'"),
    ({"classifier.kind": "intensity", "classifier.intensity": 60},
     "classifier.threshold: required when classifier.kind is 'intensity'"),
    # fiducials
    ({"fiducials": [[0, 0], [1, 1], [2]]}, "fiducials[2]: expected [x, y] numbers, got [2]"),
    ({"fiducials": [[0, 0], [1, 1], [True, 2]]},
     "fiducials[2]: expected [x, y] numbers, got [True, 2]"),
    ({"fiducials": 7}, "fiducials: expected a list of [x, y] points, got 7"),
]


@pytest.mark.parametrize("changes, message", BAD_KEYS, ids=[m.split(":")[0] for _, m in BAD_KEYS])
def test_bad_key_gives_its_exact_message(changes, message):
    assert problems_of(with_changes(changes)) == [message]


def test_all_problems_are_reported_at_once():
    data = with_changes({"material.nu": 0.7, "mesh.nodes": 7, "edges.hgih": 200,
                         "error.measure": "l2"})
    problems = problems_of(data, source="cfg.yaml")
    assert problems == [
        "mesh.nodes: must be an even integer in 6..1024 (2 nodes per quadratic element), got 7",
        "material.nu: must be in (-1, 0.5), got 0.7",
        "edges.hgih: unknown key (did you mean 'high'?)",
        "error.measure: must be one of 'lse', 'cauchy', got 'l2'",
    ]
    with pytest.raises(ConfigError) as caught:
        parse_config(data, source="cfg.yaml")
    assert str(caught.value).startswith("cfg.yaml: 4 problems:\n  mesh.nodes:")


def test_long_bad_point_lists_are_summarised():
    problems = problems_of(with_changes({"template.contour": ["bad"] * 25}))
    assert len(problems) == 11
    assert problems[-1] == "template.contour: 15 more bad points not listed"


def test_non_mapping_top_level_is_refused():
    assert problems_of([1, 2]) == [
        "top level must be a mapping of sections (template, mesh, material, ...), got a list"]


# ---------------------------------------------------------------------------- files and YAML

def test_load_config_reads_file_and_records_source(tmp_path):
    path = write(tmp_path / "c.yaml", yaml.safe_dump(MINIMAL))
    config = load_config(path)
    assert config.source == str(path) and config.base_dir == tmp_path
    assert config.mesh.nodes == 40


def test_yaml_syntax_error_gives_file_line_col(tmp_path):
    path = write(tmp_path / "bad.yaml", "mesh:\n  nodes: 40\nmaterial: [E, nu\n")
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    [problem] = caught.value.problems
    assert problem.startswith(f"{path}:4:1: YAML syntax error: ")


def test_yaml_syntax_error_location_is_one_based(tmp_path):
    path = write(tmp_path / "bad.yaml", "mesh:\n  nodes: 40\n bad: 1\n")
    [problem] = pytest.raises(ConfigError, load_config, path).value.problems
    assert problem == (f"{path}:3:2: YAML syntax error: "
                       "expected <block end>, but found '<block mapping start>'")


def test_duplicate_yaml_keys_are_refused(tmp_path):
    path = write(tmp_path / "dup.yaml", "material:\n  E: 1\n  E: 2\n")
    [problem] = pytest.raises(ConfigError, load_config, path).value.problems
    assert problem == f"{path}:3:3: YAML syntax error: found duplicate key 'E'"


def test_exponent_without_dot_is_a_number(tmp_path):
    # YAML 1.1 (PyYAML) would read 1e6 as a string.
    text = yaml.safe_dump(with_changes({"material.E": "PLACEHOLDER"})).replace(
        "PLACEHOLDER", "1e6")
    config = load_config(write(tmp_path / "c.yaml", text))
    assert config.material.E == 1e6


@pytest.mark.parametrize("text, message", [
    ("", "file is empty (expected a mapping with the sections template, mesh, material, ...)"),
    ("# only a comment\n",
     "file is empty (expected a mapping with the sections template, mesh, material, ...)"),
    ("- a\n- b\n",
     "top level must be a mapping of sections (template, mesh, material, ...), got a list"),
    ("just text\n",
     "top level must be a mapping of sections (template, mesh, material, ...), got a string"),
])
def test_empty_or_non_mapping_file(tmp_path, text, message):
    path = write(tmp_path / "c.yaml", text)
    assert pytest.raises(ConfigError, load_config, path).value.problems == [message]


def test_missing_file_is_named(tmp_path):
    path = tmp_path / "nope.yaml"
    error = pytest.raises(ConfigError, load_config, path).value
    assert error.source == str(path) and error.problems == ["config file not found"]
    assert str(error) == f"{path}: config file not found"


def test_directory_instead_of_file(tmp_path):
    error = pytest.raises(ConfigError, load_config, tmp_path).value
    assert error.problems == ["is a directory, not a config file"]


# ---------------------------------------------------------------------------- overrides

def test_overrides_replace_create_and_null(tmp_path):
    data = with_changes({"optimizer.modes": 8})
    path = write(tmp_path / "c.yaml", yaml.safe_dump(data))
    config = load_config(path, ["material.E=1e6", "error.measure=lse", "optimizer.modes=null",
                                "init.x = 12.5", "track.on_bad_frame=skip"])
    assert config.material.E == 1e6
    assert config.error.measure == "lse"
    assert config.optimizer.modes is None
    assert config.init.x == 12.5               # section created by the override
    assert config.track.on_bad_frame == "skip"


def test_template_override_replaces_the_other_template_form(tmp_path):
    """--set template.contour_file on a config with an inline contour (and the reverse) swaps
    the template; both forms given with --set are still a conflict."""
    contour_file = tmp_path / "square.txt"
    contour_file.write_text("0 0\n10 0\n10 10\n0 10\n")
    inline = write(tmp_path / "inline.yaml", yaml.safe_dump(MINIMAL))
    config = load_config(inline, [f"template.contour_file={contour_file}"])
    assert config.template.contour.tolist() == [[0, 0], [10, 0], [10, 10], [0, 10]]
    assert config.template.contour_file == str(contour_file)
    from_file = write(tmp_path / "file.yaml", yaml.safe_dump(
        with_changes({"template.contour": DELETE, "template.contour_file": str(contour_file)})))
    config = load_config(from_file, ["template.contour=[[0, 0], [5, 0], [0, 5]]"])
    assert len(config.template.contour) == 3 and config.template.contour_file is None
    error = pytest.raises(ConfigError, load_config, inline, [
        f"template.contour_file={contour_file}", "template.contour=[[0, 0], [5, 0], [0, 5]]"]).value
    assert error.problems == ["template: give only one of contour, contour_file, mask and roi "
                              "(got contour, contour_file)"]


def test_override_values_are_validated_like_the_file(tmp_path):
    path = write(tmp_path / "c.yaml", yaml.safe_dump(MINIMAL))
    error = pytest.raises(ConfigError, load_config, path, ["material.nu=0.5", "mesh.nodes=3"]).value
    assert error.source == str(path)
    assert error.problems == [
        "mesh.nodes: must be an even integer in 6..1024 (2 nodes per quadratic element), got 3 (from --set)",
        "material.nu: must be in (-1, 0.5), got 0.5 (from --set)"]
    # a problem of the file itself is not credited to --set
    error = pytest.raises(ConfigError, load_config, path, ["material.nu=0.5", "mesh.nodes=40"]).value
    assert error.problems == ["material.nu: must be in (-1, 0.5), got 0.5 (from --set)"]
    bad_file = write(tmp_path / "bad.yaml", yaml.safe_dump({**MINIMAL, "mesh": {"nodes": 7}}))
    error = pytest.raises(ConfigError, load_config, bad_file, ["material.nu=0.3"]).value
    assert error.problems == [
        "mesh.nodes: must be an even integer in 6..1024 (2 nodes per quadratic element), got 7"]


@pytest.mark.parametrize("override, message", [
    ("material.E", "'material.E': expected dotted.key=value, e.g. material.E=1e6"),
    ("=5", "'=5': expected dotted.key=value, e.g. material.E=1e6"),
    ("material..E=5", "'material..E=5': expected dotted.key=value, e.g. material.E=1e6"),
    ("material.E=[1,", "'material.E=[1,': value is not valid YAML "
                       "(expected the node content, but found '<stream end>')"),
    ("material.E.x=1", "'material.E.x=1': cannot set material.E.x because material.E "
                       "is not a mapping"),
])
def test_malformed_override_is_named(tmp_path, override, message):
    path = write(tmp_path / "c.yaml", yaml.safe_dump(MINIMAL))
    error = pytest.raises(ConfigError, load_config, path, [override]).value
    assert error.source == "--set" and error.problems == [message]


# ---------------------------------------------------------------------------- contour_file

@pytest.mark.parametrize("text", [
    "x,y\n0,0\n10,0\n10,5\n0,5\n",
    "# outline\n0 0\n10 0\n10 5\n0 5\n",
])
def test_contour_file_resolves_relative_to_config_folder(tmp_path, text, monkeypatch):
    folder = tmp_path / "project"
    (folder / "shapes").mkdir(parents=True)
    write(folder / "shapes" / "outline.txt", text)
    data = with_changes({"template.contour": DELETE, "template.contour_file": "shapes/outline.txt"})
    path = write(folder / "c.yaml", yaml.safe_dump(data))
    monkeypatch.chdir(tmp_path)                 # cwd must not matter
    config = load_config(path)
    np.testing.assert_array_equal(config.template.contour, [[0, 0], [10, 0], [10, 5], [0, 5]])
    assert config.template.contour_file == str(folder / "shapes" / "outline.txt")


def test_unreadable_contour_file_reports_input_error(tmp_path):
    data = with_changes({"template.contour": DELETE, "template.contour_file": "missing.csv"})
    [problem] = problems_of(data, base_dir=tmp_path)
    assert problem.startswith(f"template.contour_file: {tmp_path / 'missing.csv'}: "
                              "cannot read point file")


def test_contour_file_with_too_few_points(tmp_path):
    write(tmp_path / "two.csv", "0,0\n1,1\n")
    data = with_changes({"template.contour": DELETE, "template.contour_file": "two.csv"})
    assert problems_of(data, base_dir=tmp_path) == [
        "template.contour_file: needs at least 3 points, got 2"]


def test_classifier_model_path_resolved_but_not_checked(tmp_path):
    config = parse_config(with_changes({"classifier.model": "clf.npz"}), base_dir=tmp_path)
    assert config.classifier.model == str(tmp_path / "clf.npz")


# ---------------------------------------------------------------------------- shipped configs

def _tracker_configs():
    """Every shipped YAML except evaluation suites (those have top-level ``variants``)."""
    import yaml
    return [p for p in sorted(CONFIGS_DIR.glob("*.yaml"))
            if "variants" not in (yaml.safe_load(p.read_text()) or {})]


@pytest.mark.parametrize("path", _tracker_configs(), ids=lambda p: p.name)
def test_shipped_configs_parse(path):
    config = load_config(path)
    assert isinstance(config, Config)


def test_shipped_configs_exist():
    names = {path.name for path in CONFIGS_DIR.glob("*.yaml")}
    assert {"example.yaml", "gripper.yaml"} <= names


def test_example_documents_every_key():
    text = (CONFIGS_DIR / "example.yaml").read_text()
    assert "# contour_file:" in text            # shown commented out: contour and file exclude
    alternatives = ("contour_file", "mask", "label", "roi", "roi_index")   # exclude each other
    for key in alternatives:
        assert f"# {key}:" in text
        text = text.replace(f"# {key}:", f"{key}:")
    raw = yaml.safe_load(text)
    effective = load_config(CONFIGS_DIR / "example.yaml").to_dict()
    assert set(raw) == set(SECTIONS)
    for section, values in effective.items():
        if isinstance(values, dict):
            assert set(raw[section]) == set(values), section


def test_gripper_geometry():
    config = load_config(CONFIGS_DIR / "gripper.yaml")
    x, y = config.template.contour.T
    signed_area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    assert signed_area > 0
    assert config.mesh.nodes == 90 and config.material.E == 2.0e11
    assert config.fiducials.shape == (6, 2)


# ---------------------------------------------------------------------------- to_dict, digest

MODEL_SECTIONS = ("template", "mesh", "material", "fiducials")


def test_to_dict_round_trips_through_json(tmp_path):
    config = load_config(CONFIGS_DIR / "gripper.yaml")
    effective = config.to_dict()
    assert list(effective) == list(SECTIONS)
    assert json.loads(json.dumps(effective)) == effective


def test_to_dict_without_paths_reparses_to_the_same_config():
    config = parse_config(with_changes({"template.match": [[0, 4]], "fiducials": [[1, 2]]}))
    again = parse_config(config.to_dict())
    assert again.to_dict() == config.to_dict()


def test_digest_changes_only_with_digested_sections():
    base = config_digest(parse_config(MINIMAL), MODEL_SECTIONS)
    assert len(base) == 64 and int(base, 16) >= 0
    assert config_digest(parse_config(MINIMAL), MODEL_SECTIONS) == base
    for changes in ({"material.E": 2e6}, {"mesh.nodes": 42}, {"fiducials": [[0, 0]]},
                    {"template.contour": DECAGON[:-1]}, {"template.match": [[0, 3]]}):
        assert config_digest(parse_config(with_changes(changes)), MODEL_SECTIONS) != base
    for changes in ({"error.measure": "lse"}, {"edges.low": 10}, {"init.x": 5},
                    {"optimizer.max_iter": 3}):
        assert config_digest(parse_config(with_changes(changes)), MODEL_SECTIONS) == base


def test_digest_ignores_section_order_and_number_spelling():
    one = parse_config(with_changes({"material.E": 1000000}))
    other = parse_config(with_changes({"material.E": 1.0e6}))
    assert config_digest(one, ["mesh", "material"]) == config_digest(other, ["material", "mesh"])


def test_digest_follows_contour_file_contents_not_its_path(tmp_path):
    data = with_changes({"template.contour": DELETE, "template.contour_file": "c.csv"})
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        write(tmp_path / folder / "c.csv", "x,y\n0,0\n10,0\n0,10\n")
    digest_a = config_digest(parse_config(data, base_dir=tmp_path / "a"), MODEL_SECTIONS)
    digest_b = config_digest(parse_config(data, base_dir=tmp_path / "b"), MODEL_SECTIONS)
    assert digest_a == digest_b                 # moved project: artifacts stay valid
    write(tmp_path / "b" / "c.csv", "x,y\n0,0\n10,0\n0,11\n")
    digest_edited = config_digest(parse_config(data, base_dir=tmp_path / "b"), MODEL_SECTIONS)
    assert digest_edited != digest_a            # edited contour: artifacts are stale


def test_digest_refuses_unknown_sections():
    with pytest.raises(ValueError, match="unknown config section"):
        config_digest(parse_config(MINIMAL), ["materials"])
