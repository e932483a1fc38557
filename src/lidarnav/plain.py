"""Plain-dict round trips for the configuration dataclasses (JSON files, weights_only checkpoints)."""

from __future__ import annotations

from dataclasses import asdict, fields


class PlainConfig:
    """Mixin for dataclasses: `to_dict()` gives plain types (tuples as lists); `from_dict()` reads
    it back and rejects keys the class does not have, so a stale or mistyped config fails loudly."""

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict):
        unknown = set(data) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown {cls.__name__} keys: {sorted(unknown)}")
        return cls(**data)
