"""Track the bundled synthetic gripper with the public API and score it against its FEM truth.

Run from the repository root::

    python examples/track_gripper.py

It prints one line per frame (pose, fit quality, fiducial error) and the mean fiducial error;
``tests/test_examples.py`` runs it and pins that number.
"""

from pathlib import Path

import numpy as np

import bemtrack_cli as bt

ROOT = Path(__file__).resolve().parents[1]
SEQUENCE = ROOT / "sample_data" / "gripper" / "control"


def truth_fiducials(folder: Path) -> dict[int, np.ndarray]:
    """The FEM truth fiducials of each frame, from the sequence's fiducials.csv."""
    table = np.loadtxt(folder / "fiducials.csv", delimiter=",", skiprows=1)
    return {int(frame): table[table[:, 0] == frame, 2:4] for frame in np.unique(table[:, 0])}


def main() -> float:
    config = bt.load_config(ROOT / "configs" / "gripper.yaml")
    truth = truth_fiducials(SEQUENCE)
    errors = []
    for result in bt.track_iter(bt.open_sequence(SEQUENCE), config):
        error = np.linalg.norm(result.fiducials - truth[result.frame], axis=1)
        errors.append(error)
        print(f"frame {result.frame}: x {result.pose.x:.2f} px, y {result.pose.y:.2f} px, "
              f"rotation {result.pose.rotation_deg:.3f} deg, scale {result.pose.scale:.4f}, "
              f"fit {result.quality:.0%}, fiducial error {error.mean():.3f} px")
    mean_error = float(np.mean(errors))
    print(f"mean fiducial error over {len(errors)} frames: {mean_error:.3f} px")
    return mean_error


if __name__ == "__main__":
    main()
