"""bemtrack: boundary-element deformable object tracking (after Greminger & Nelson, IJCV 2008).

The public API, by stage (see ``docs/architecture.md``)::

    import bemtrack_cli as bt
    config = bt.load_config("configs/gripper.yaml")          # 1. config (a YAML file or a dict)
    frames = bt.open_sequence("sample_data/gripper/control")  # 2. frames, read lazily
    model = bt.build_model(config)                            # 3. the BEM model (or bt.load_model)
    results = bt.track(frames, config, model)                 # 4. track (bt.track_iter: one by one)
    tables = bt.load_run("runs/demo")                         # 5. a run folder's tables
    scores = bt.evaluate_run("runs/demo", "sample_data/gripper/control")  # and its errors

Points are ``(n, 2)`` arrays of ``(x, y)`` pixels (x = column, y = row, pixel centres at
integers); images are ``frame[row, col]``; rotations are radians inside (``Pose.theta``) and
degrees at the edges (``Pose.rotation_deg``, configs, CSV files).
"""

__version__ = "0.1.0"

# The imports below come after __version__: the modules that record it in outputs read it here.

from .api import (  # noqa: E402
                  Config,
                  FrameResult,
                  Model,
                  build_model,
                  evaluate_run,
                  load_config,
                  load_model,
                  open_sequence,
                  track,
                  track_iter,
)
from .core.geometry import Pose  # noqa: E402
from .errors import BemtrackError, ConfigError, InputError  # noqa: E402
from .runs import load_run  # noqa: E402

__all__ = [
    "__version__",
    # 1. configuration
    "load_config", "Config",
    # 2. frames
    "open_sequence",
    # 3. model
    "build_model", "load_model", "Model",
    # 4. tracking
    "track", "track_iter", "FrameResult", "Pose",
    # 5. results and evaluation
    "load_run", "evaluate_run",
    # errors
    "BemtrackError", "ConfigError", "InputError",
]
