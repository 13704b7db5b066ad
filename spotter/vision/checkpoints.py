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


def describe_mismatch(missing: list[str], unexpected: list[str], shaped: list[tuple[str, tuple, tuple]]) -> str:
    """One line naming the missing, unexpected and mis-shaped (key, checkpoint shape, expected shape) keys."""
    parts = []
    if missing:
        parts.append(f"missing {_some(sorted(missing))}")
    if unexpected:
        parts.append(f"unexpected {_some(sorted(unexpected))}")
    for k, got, want in sorted(shaped)[:SHOWN]:
        parts.append(f"{k} is {tuple(got)}, expected {tuple(want)}")
    return "; ".join(parts)


def state_dict_mismatch(model: Any, state: Mapping[str, Any]) -> str:
    """How `state` fails to fit `model`'s state dict (missing, unexpected, mis-shaped keys); "" when it fits."""
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shaped = [
        (k, tuple(getattr(state[k], "shape", ())), tuple(own[k].shape))
        for k in own
        if k in state and tuple(getattr(state[k], "shape", ())) != tuple(own[k].shape)
    ]
    return describe_mismatch(missing, unexpected, shaped)


def load_pretrained(model_cls: Any, folder: str) -> tuple[Any, str]:
    """`model_cls.from_pretrained(folder)` offline, with how its weights fail to fit the model its config names ("" when
    they fit): transformers re-initialises missing and mis-shaped keys and only logs it, so a caller that needs the
    published weights refuses a model that comes with a mismatch."""
    # mis-shaped weights are reported (not raised) so that they are named with the missing and unexpected ones
    model, info = model_cls.from_pretrained(
        folder, local_files_only=True, output_loading_info=True, ignore_mismatched_sizes=True
    )
    shaped = [(k, tuple(got), tuple(want)) for k, got, want in info.get("mismatched_keys") or ()]
    misfit = describe_mismatch(list(info.get("missing_keys") or ()), list(info.get("unexpected_keys") or ()), shaped)
    return model, misfit
