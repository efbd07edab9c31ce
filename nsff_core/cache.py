"""A small least-recently-used cache: the renders' per-frame data (maps, images, meshes), read once a shot."""
from __future__ import annotations

from collections import OrderedDict


class LRUCache(OrderedDict):
    """The most recently used `size` entries."""

    def __init__(self, size: int):
        super().__init__()
        self.size = size

    def get_or(self, key, make):
        if key in self:
            self.move_to_end(key)
            return self[key]
        value = self[key] = make()
        while len(self) > self.size:
            self.popitem(last=False)
        return value
