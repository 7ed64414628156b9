"""Key handling the losses share."""
from __future__ import annotations

from collections.abc import Sequence

from tensordict.utils import NestedKey, unravel_key


def map_observation_keys(keys, actor_keys: Sequence[NestedKey], loss_name: str) -> list[NestedKey]:
    """The data keys a loss hands the actor's observation ``actor_keys`` from: ``keys`` (one key, or a
    list mapped onto ``actor_keys`` in order), or ``actor_keys`` themselves when ``keys`` is ``None``."""
    if keys is None:
        return list(actor_keys)
    if isinstance(keys, (str, tuple)):  # one (nested) key
        keys = [keys]
    keys = [unravel_key(k) for k in keys]
    if len(keys) != len(actor_keys):
        raise ValueError(
            f"{loss_name}: observation keys {keys} do not match the actor's in_keys {list(actor_keys)} "
            "one to one."
        )
    return keys
