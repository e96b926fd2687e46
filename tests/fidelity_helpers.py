"""Shared by the fidelity tests: FEM-truth synthetic sets and a tracked + scored run."""
from __future__ import annotations

import json
from pathlib import Path

from click.testing import CliRunner

from bemtrack_cli.cli import main


def synthetic_set(factory, body: str, kind: str) -> Path:
    """``bemtrack synth BODY KIND`` into a fresh folder (FEM truth incl. loads)."""
    from bemtrack_cli.synth_cmd import write_synthetic_set
    folder = factory.mktemp("fidelity") / body / kind
    write_synthetic_set(body, kind, folder)
    return folder


def track_and_evaluate(folder: Path, config: Path, out: Path, *overrides: str) -> dict:
    """``bemtrack track`` (no overlays, each override a ``--set``), then ``bemtrack evaluate
    --json`` against the set's truth: the evaluation's JSON."""
    args = ["track", str(folder), "--config", str(config), "-o", str(out), "--no-overlays", "-q"]
    for override in overrides:
        args += ["--set", override]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(main, ["evaluate", str(out), "--truth", str(folder), "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)
