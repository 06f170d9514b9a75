"""Storage behind a small interface: the local data directory now, object storage later."""

from scarf_service.storage.base import Storage
from scarf_service.storage.local import LocalStorage

__all__ = ["LocalStorage", "Storage"]
