"""Domain errors. The API maps each to an HTTP status in one place (app/api/errors.py)."""

from __future__ import annotations


class CredlocError(Exception):
    """Base class: ``code`` is the stable machine-readable error code."""

    code = "credloc_error"

    def __init__(self, message: str, detail: object | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.detail = detail


class ImageDecodeError(CredlocError):
    """Bytes that are not a decodable image (empty, truncated, unknown format)."""

    code = "image_decode_error"


class ImageTooLarge(CredlocError):
    """An image whose pixel count or dimensions exceed the configured limits."""

    code = "image_too_large"


class DecompressionBomb(ImageTooLarge):
    """A small file that declares an enormous image."""

    code = "decompression_bomb"


class ModelNotReady(CredlocError):
    """The map or the error models are not loaded (or not built yet)."""

    code = "model_not_ready"


class UnknownTraversal(CredlocError):
    code = "unknown_traversal"


class UnknownSession(CredlocError):
    code = "unknown_session"


class SessionConflict(CredlocError):
    """A frame older than the session's last one, or a lost update race."""

    code = "session_conflict"


class InvalidInput(CredlocError):
    code = "invalid_input"
