"""One exception type for user mistakes.

Anything a user can cause (a wrong path, a corrupt file, a bad field) raises `EdgetrajError`
with a one-line message that names the file, row or field. The CLI turns it into that line on
stderr and exit code 2; everything else is a bug and keeps its traceback.
"""


class EdgetrajError(Exception):
    """A user-facing error: the message is one line and says what to fix."""

    exit_code = 2

    def __init__(self, message: str, exit_code: int = 2):
        super().__init__(" ".join(str(message).split()))
        self.exit_code = exit_code
