"""Exceptions that the CLI turns into one ``Error:`` line and exit code 1 (no click import here)."""


class BemtrackError(Exception):
    """A user-facing error: the message says what is wrong and what to do."""


class ConfigError(BemtrackError):
    """One or more problems in a configuration; ``problems`` holds ``dotted.key: message`` lines."""

    def __init__(self, source: str, problems: list[str]):
        self.source = source
        self.problems = list(problems)
        if len(self.problems) == 1:
            text = f"{source}: {self.problems[0]}"
        else:
            text = f"{source}: {len(self.problems)} problems:\n" + "\n".join(
                f"  {p}" for p in self.problems)
        super().__init__(text)


class GeometryError(BemtrackError):
    """A template contour or mesh that cannot be meshed (names the offending vertices)."""


class InputError(BemtrackError):
    """An unreadable, missing or unsuitable input file or frame."""


class OutputError(BemtrackError):
    """A result file could not be written (disk full, read-only or missing folder, I/O error);
    the message names the file and what the system error means."""


class BadFrameError(InputError):
    """One frame of a sequence cannot be used. ``reason`` says why, ``fix`` what to do about the
    file; the message adds that `track` can skip it (commands without that option use
    ``reason``/``fix`` alone, a skipped frame is recorded with ``reason``)."""

    def __init__(self, reason: str, fix: str = "fix or remove it"):
        self.reason = reason
        self.fix = fix
        super().__init__(f"{reason}; {fix}, or pass --on-bad-frame skip")


class ArtifactError(BemtrackError):
    """A stale, foreign or corrupt artifact (model.npz, clf.npz, mesh.json)."""
