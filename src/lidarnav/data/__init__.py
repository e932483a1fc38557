"""From drive logs to training samples: drive layout, readers, labels, points, route maps, and the
sample cache (`prepare` writes it, `cache` reads it).

`SampleCache` and `collate` are re-exported lazily, so importing a reader does not pull in torch's
data machinery.
"""

_LAZY = {"SampleCache": "lidarnav.data.cache", "collate": "lidarnav.data.cache", "Drive": "lidarnav.data.drive"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'lidarnav.data' has no attribute {name!r}")
