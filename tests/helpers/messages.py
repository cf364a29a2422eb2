"""Checks of error messages: one readable line naming what is wrong (and the file)."""
import pytest


def assert_readable(error: pytest.ExceptionInfo, *words, path=None) -> None:
    """One line of text naming what is wrong (and the file, if ``path``; words are looked for
    outside the file's path, which contains the test's name)."""
    message = str(error.value)
    assert message and "\n" not in message and "Traceback" not in message
    if path is not None:
        assert str(path) in message, message
        message = message.replace(str(path), "")
    for word in words:
        assert word in message, message
