"""The two split rules, test and validation, in one place (the leakage trade-off: docs/store.md, "Splits").

The store writes train or test per record (`split_for_episode`: whole episodes, episode % 10 == 9 is test).
Validation is carved from the training records when they are read (`model.data` calls `split_of`), so every
store, old or new, has one: whole episodes (episode % 10 == 8) once a store has VAL_MIN_EPISODES of them
holding VAL_MIN_POKES usable pokes, before that a fixed VAL_POKE_FRACTION of its training pokes by a hash of
their uid.
"""

from __future__ import annotations

import hashlib

VAL_EPISODE_RESIDUE = 8
VAL_MIN_EPISODES = 3
VAL_MIN_POKES = 50
VAL_POKE_FRACTION = 0.15


def split_for_episode(episode: int) -> str:
    """Whole episodes, one in ten to test, stable as the store grows."""
    return "test" if episode % 10 == 9 else "train"


def _uid_fraction(uid: str) -> float:
    """A stable number in [0, 1) for a poke uid (not Python's salted `hash`)."""
    return int.from_bytes(hashlib.blake2b(str(uid).encode(), digest_size=8).digest(), "big") / 2.0**64


def val_by_episode(records) -> bool:
    """Whether one store's usable records (stored split) are enough for the episode-level validation split."""
    val = [r for r in records if r.get("stored_split", r["split"]) == "train" and r["episode"] % 10 == VAL_EPISODE_RESIDUE]
    return len({r["episode"] for r in val}) >= VAL_MIN_EPISODES and len(val) >= VAL_MIN_POKES


def split_of(record: dict, by_episode: bool) -> str:
    """"train", "val" or "test" for one record: test as stored; of the stored train split, whole episodes
    with episode % 10 == 8 (`by_episode`, see `val_by_episode`) or ~15 % of the pokes by uid."""
    stored = record.get("stored_split", record["split"])
    if stored != "train":
        return stored
    if by_episode:
        return "val" if record["episode"] % 10 == VAL_EPISODE_RESIDUE else "train"
    return "val" if _uid_fraction(record["uid"]) < VAL_POKE_FRACTION else "train"
