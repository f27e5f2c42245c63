"""One exception type for user mistakes.

Anything a user can cause (a wrong path, a corrupt file, a bad field) raises `EdgetrajError`
with a one-line message that names the file, row or field. The CLI turns it into that line on
stderr and exit code 2, and a file-system fault (OSError: read-only, disk full, not a folder)
into one line naming the path and the OS's reason; everything else is a bug and keeps its
traceback.
"""


class EdgetrajError(Exception):
    """A user-facing error: the message is one line and says what to fix."""

    exit_code = 2

    def __init__(self, message: str, exit_code: int = 2):
        super().__init__(" ".join(str(message).split()))
        self.exit_code = exit_code


def describe_os_error(e: OSError) -> str:
    """One line for a file-system fault: the path(s) and the OS's reason, no traceback
    (`[Errno 30] Read-only file system` -> `out/run: read-only file system`)."""
    reason = (e.strerror or str(e) or type(e).__name__).rstrip(".")
    paths = [str(p) for p in (e.filename, e.filename2) if p is not None]
    where = " -> ".join(paths)
    return f"{where}: {reason[0].lower() + reason[1:]}" if where else reason


def first_line(e: BaseException) -> str:
    """The first line of an exception's message (a library's may run to pages), or its type's
    name when the message is empty: what a one-line error quotes of a cause."""
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__
