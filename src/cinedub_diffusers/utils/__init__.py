"""Helpers with no model in them."""

from .import_utils import MissingExtraError, import_optional, require_extra

__all__ = ["MissingExtraError", "import_optional", "require_extra"]
