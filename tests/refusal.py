"""One check for loaders that refuse a file with ``<file>: <field>: <problem>``."""

import pytest


def assert_refused(error: type, load, path, field: str, *words: str) -> str:
    """``load(path)`` raises ``error`` whose message starts with ``path: field: ``, whose
    ``field`` attribute is ``field`` and which contains every one of ``words``; returns it."""
    with pytest.raises(error) as info:
        load(path)
    message = str(info.value)
    assert message.startswith(f"{path}: {field}: "), message
    assert info.value.field == field
    for word in words:
        assert word in message, message
    return message
