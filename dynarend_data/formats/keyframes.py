"""``DATASET/episodes/<id>/keyframes.json``: keyframe indices and each frame's next keyframe."""

from __future__ import annotations

from typing import Any

from pydantic import Field, model_validator

from dynarend_data.formats.base import Manifest


class KeyframesManifest(Manifest):
    """Method and parameters, keyframe indices, and for every frame the index of its next keyframe."""

    FORMAT = "dynarend.keyframes"
    VERSION = 1
    FILENAME = "keyframes.json"

    method: str
    parameters: dict[str, Any] = Field(default_factory=dict)
    frame_count: int = Field(ge=1)
    keyframes: list[int]
    next_keyframe: list[int] = Field(
        description="for frame t, the first keyframe index > t (PerAct/RVT replay); the last keyframe targets itself"
    )

    @model_validator(mode="after")
    def _consistent(self) -> KeyframesManifest:
        if any(not 0 <= k < self.frame_count for k in self.keyframes):
            raise ValueError(f"keyframes must lie in [0, {self.frame_count}), found {self.keyframes}")
        if any(b <= a for a, b in zip(self.keyframes, self.keyframes[1:])):
            raise ValueError("keyframes must be strictly increasing")
        if len(self.next_keyframe) != self.frame_count:
            raise ValueError(f"next_keyframe must have frame_count={self.frame_count} entries, found "
                             f"{len(self.next_keyframe)}")
        keys = set(self.keyframes)
        if any(n not in keys for n in self.next_keyframe):
            raise ValueError("next_keyframe entries must be keyframe indices")
        return self

    def target_of(self, t: int) -> int:
        """The keyframe frame ``t``'s action targets (PerAct/RVT replay).

        ``next_keyframe[t]``, or the following keyframe when ``t`` is itself one (its own pose is no target); the
        last keyframe targets itself.
        """
        k = self.next_keyframe[t]
        if k != t:
            return k
        later = [x for x in self.keyframes if x > t]
        return later[0] if later else t
