"""The one error type users see.

Anything a user can cause (a bad file, an unknown channel, a wrong option) raises
``PipelineError`` with a single line that names the thing and what is wrong with it.
The CLI prints that line and exits with code 2; nothing else reaches the terminal.
"""


class PipelineError(Exception):
    """A user-facing failure: one line, names the file/channel/option, exit code 2."""

    exit_code = 2

    def __init__(self, message: str):
        # Keep it to one line whatever the caller passed in.
        super().__init__(" ".join(str(message).split()))


def unreadable(path: object, exc: OSError, missing: str, directory: str | None = None) -> PipelineError:
    """The one-line error for a file that cannot be opened: ``missing`` when it does not exist,
    ``directory`` when it is a folder (if the reader says so), else the system's reason."""
    if isinstance(exc, FileNotFoundError):
        return PipelineError(f"{path}: {missing}")
    if isinstance(exc, IsADirectoryError) and directory:
        return PipelineError(f"{path}: {directory}")
    return PipelineError(f"{path}: cannot read ({exc.strerror})")
