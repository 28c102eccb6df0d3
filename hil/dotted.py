"""Nested dicts as one level of dotted keys: `hil sweep`'s table columns (`hil.sweep.flatten`)
and `hil plot`'s run labels. Standard library only, so importing it costs nothing."""

from __future__ import annotations


def flatten(node, *, lists: bool = False) -> dict[str, object]:
    """Every leaf of `node` under its dotted key: {"a": {"b": 1}} -> {"a.b": 1}. Lists (and
    tuples) are skipped, or with `lists=True` walked by index: {"a": [{"b": 1}]} -> {"a[0].b": 1}.
    A leaf is any value that is neither a dict nor a list, kept as it is; an empty dict or list
    leaves nothing; a `node` that is itself a leaf is {"": node}."""
    out: dict[str, object] = {}

    def walk(v, key: str) -> None:
        if isinstance(v, dict):
            for k, x in v.items():
                walk(x, f"{key}.{k}" if key else str(k))
        elif isinstance(v, (list, tuple)):
            if lists:
                for i, x in enumerate(v):
                    walk(x, f"{key}[{i}]")
        else:
            out[key] = v

    walk(node, "")
    return out
