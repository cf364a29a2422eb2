"""Errors meant for the user, not for the developer.

An :class:`InputError` says in one sentence what is wrong with the user's input and where (file,
field). The command line prints ``blochmap: error: <message>`` and exits with status 2; it never
shows a traceback for it. Anything else that escapes is a bug.
"""


class InputError(Exception):
    """Bad user input; ``str(error)`` is one line naming the file or field and the problem."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))
