"""Whether a published checkpoint fits a network definition, said in one line that names the keys.

torch's own `load_state_dict` error spans many lines and its first line names no key; a user who gave the wrong file
needs to see which parameters are missing, unexpected or of another shape.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

SHOWN = 3  # keys named per kind of mismatch


def _some(keys: list[str]) -> str:
    more = f", ... ({len(keys)} in all)" if len(keys) > SHOWN else ""
    return ", ".join(keys[:SHOWN]) + more


def state_dict_mismatch(model: Any, state: Mapping[str, Any]) -> str:
    """How `state` fails to fit `model`'s state dict (missing, unexpected, mis-shaped keys); "" when it fits."""
    own = model.state_dict()
    missing = sorted(k for k in own if k not in state)
    unexpected = sorted(k for k in state if k not in own)
    shaped = sorted(k for k in own if k in state and tuple(getattr(state[k], "shape", ())) != tuple(own[k].shape))
    parts = []
    if missing:
        parts.append(f"missing {_some(missing)}")
    if unexpected:
        parts.append(f"unexpected {_some(unexpected)}")
    for k in shaped[:SHOWN]:
        parts.append(f"{k} is {tuple(getattr(state[k], 'shape', ()))}, expected {tuple(own[k].shape)}")
    return "; ".join(parts)
