"""forces.csv and forces.png of a run: the resultant load on each named boundary region per frame.

Regions come from ``forces.regions`` (vertex ranges of the template contour) or, by default, one
per contour edge between corners (core/forces.py ``default_regions``). Per frame the tractions of
the fit (reference axes, units of E) are integrated over each region with the element shape
functions and Jacobians, then put in image axes and lengths (rotation θ, scale S):

    F_image = S R(θ + ω) ∫ t dΓ_ref,    M = S² ∫ (x t_y − y t_x) dΓ_ref   (about the pose point X)

with ω the rotation of a clamped support in the fit's displacement (``FrameResult.axes_turn``,
core/forces.py ``support_rotation``; 0 without a clamped ``loads.support``): the loads act in
the body's own axes, which are the support's, not those of the pose (the whole boundary's).

Units: N and N·m when ``material.thickness`` (mm) and ``material.pixel_size`` (mm/px) are both
set, otherwise units of E·px (force per unit thickness) and E·px².
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from . import files, plots
from .config import Config
from .core import forces
from .core.geometry import rotation
from .core.model import Model

log = logging.getLogger(__name__)

FORCES_CSV = "forces.csv"
FORCES_PNG = "forces.png"
COLUMNS = ["frame", "region", "fx", "fy", "moment"]


def regions_from_config(config: Config, model: Model) -> list[forces.Region]:
    """Named regions: forces.regions, or one per edge between corners."""
    if config.forces.regions:
        return [(name, (pair,)) for name, pair in config.forces.regions]
    return forces.default_regions(model.mesh, config.template.corner_angle_deg)


def unit_factors(config: Config) -> tuple[float, float, str, str]:
    """(force factor, moment factor, force unit, moment unit) from E·px to the reported units."""
    thickness, pixel = config.material.thickness, config.material.pixel_size
    if thickness and pixel:
        metre_per_px, thickness_m = pixel * 1e-3, thickness * 1e-3
        return metre_per_px * thickness_m, metre_per_px ** 2 * thickness_m, "N", "N*m"
    return 1.0, 1.0, "E*px", "E*px^2"


class ForceWriter:
    """Writes forces.csv frame by frame and draws forces.png at the end."""

    def __init__(self, run_dir: Path, model: Model, config: Config, append: bool):
        self.run_dir = run_dir
        self.model = model
        self.regions = regions_from_config(config, model)
        # with declared loads the tractions live on whole elements (core/forces.py
        # traction_dof_mask): integrate each region over the same elements
        self.operators = forces.region_operators(model.mesh, self.regions,
                                                 whole_elements=config.loads.declared)
        self.force_factor, self.moment_factor, self.force_unit, self.moment_unit = unit_factors(config)
        # which axes fx, fy are turned with (FrameResult.axes_turn is 0 without a clamped support)
        self.axes = ("the clamped loads.support's: image axes turned by rotation_deg + omega "
                     "(poses.csv body_rotation_deg)" if config.loads.clamped
                     else "the pose's: image axes turned by poses.csv rotation_deg")
        self.writer = files.CsvWriter(run_dir / FORCES_CSV, COLUMNS, append=append)

    def describe(self) -> dict:
        """For run.json: the regions (vertex ranges) and the units of forces.csv."""
        return {"regions": {name: [list(r) for r in ranges] for name, ranges in self.regions},
                "force_unit": self.force_unit, "moment_unit": self.moment_unit,
                "force_per_E_px": self.force_factor, "moment_per_E_px2": self.moment_factor,
                "moment_about": "the image point of the reference origin (pose x, y); M = x fy - y fx",
                "body_axes": self.axes}

    def frame_rows(self, label: int, pose, coeffs: np.ndarray, turn: float = 0.0) -> list[list]:
        """Rows of one frame; ``turn`` is ω, the body's axes turned from the pose's (rad)."""
        traction_ref = self.model.mode_tractions @ coeffs
        resultant = forces.resultants(self.operators, traction_ref)            # (R, 3)
        force = pose.scale * resultant[:, :2] @ rotation(pose.theta + turn).T * self.force_factor
        moment = pose.scale ** 2 * resultant[:, 2] * self.moment_factor
        return [[label, name, fx, fy, m] for (name, _), (fx, fy), m in zip(self.regions, force, moment)]

    def write(self, result, sync: bool = True) -> None:
        """forces.csv rows of one frame; ``sync=False`` leaves the fsync to the caller
        (:meth:`bemtrack_cli.pipeline.RunWriter.sync`, once per frame for all files)."""
        rows = self.frame_rows(result.label, result.pose, result.coeffs, result.axes_turn)
        self.writer.write_rows(rows, sync=sync)

    def close(self, plot: bool = True) -> None:
        self.writer.close()
        if plot:
            plots.write_force_plot(self.run_dir / FORCES_CSV, self.run_dir / FORCES_PNG, self.force_unit)
