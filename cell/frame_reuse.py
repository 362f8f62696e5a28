"""The frame a missed poke leaves for the next one (issue 26's "capture while moving on").

A poke that carried nothing out of the bin changed the pile only where the cup pressed: it nudged what it touched
(a loose item slides, a wedged one resists), and the rest of the pile stands as the frame shows it. So the next
poke may use the same frame, without the move to the camera-clear pose and the capture there, as long as it goes
down at least `arm.reuse_radius` (base x/y) from every poke made since the frame was exposed, and the frame has
served at most `arm.reuse_after_miss` pokes after its first. Anything else that may have changed the bins (a
carry, a bin swap or refill, parking, an error, a person's poke) forgets it (`forget`).

The records of such pokes say so (`extra.frame_reused`: how many pokes the frame served before this one), and
keep the frame's own exposure stamp; `extra.attempt_timestamp` is when the loop took the frame up for the poke.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.base import Frame


@dataclass
class _Left:
    bin: str
    frame: Frame
    poked: list[np.ndarray]  # base x/y (m) of every poke made on the frame


class FrameReuse:
    """The frame left by the last missed poke. The limits are read per call (`arm`: the config's ArmSection), so
    that a loop whose config changes between pokes (the closed-loop bench's alternating emulator run) follows it."""

    def __init__(self) -> None:
        self._left: _Left | None = None

    def forget(self) -> None:
        self._left = None

    def after_miss(self, arm, bin_name: str, frame: Frame, poked: list, xy) -> None:
        """A poke on `frame` in `bin_name`, after the pokes at base x/y `poked` (those the frame served before it),
        pressed at base `xy` and carried nothing: the frame may serve the next poke, if it has not served its share."""
        left = _Left(bin_name, frame, [*poked, np.asarray(xy, float)[:2].copy()])
        self._left = left if len(left.poked) <= arm.reuse_after_miss else None

    def frame(self, arm, bin_name: str) -> tuple[Frame, list] | None:
        """The frame left for a poke in `bin_name`, and the base x/y of the pokes it served; None: capture one."""
        left = self._left
        if left is None or left.bin != bin_name or len(left.poked) > arm.reuse_after_miss:
            return None
        return left.frame, list(left.poked)

    def allows(self, arm, xy) -> bool:
        """May a poke at base `xy` use the frame left? Only at least `arm.reuse_radius` from every poke made on it."""
        left = self._left
        if left is None:
            return False
        d = np.linalg.norm(np.asarray(left.poked) - np.asarray(xy, float)[:2], axis=1)
        return bool(np.all(d >= arm.reuse_radius))
