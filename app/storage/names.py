"""Names that become one path component: traversals, error-model versions.

A name from a manifest, a setting or a request is joined to a directory, so it must
stay inside it: letters, digits, ``.``, ``_`` and ``-``, starting with a letter or
digit, no ``..`` (no ``/``, no ``\\``, no leading dot, nothing a shell or URL decoder
turns into another path).
"""

from __future__ import annotations

import re

NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$"
_NAME = re.compile(NAME_PATTERN)


class UnsafeName(ValueError):
    """A name that would leave its directory (or is not a plain name at all)."""


def checked_name(name: str, what: str) -> str:
    if not isinstance(name, str) or not _NAME.fullmatch(name) or ".." in name:
        raise UnsafeName(
            f"{what} {name!r} is not a plain name (letters, digits, '.', '_', '-'; "
            "no '/', '..' or leading dot)"
        )
    return name
