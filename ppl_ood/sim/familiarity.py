"""Which objects of an environment are *unfamiliar*: unseen in an experiment's training envs.

An object's appearance is its kind and everything that sets how it looks (its colours, its
texture's specification, a cone's bands), but not where it stands or how large it is: a table
moved and resized is the familiar table; a traffic cone in a hall trained without cones is
unfamiliar (paper V-B). Crash attribution (``hit_index`` in the data) then says which crashes
an unfamiliar object caused.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

#: Keys of an object that set its appearance (besides ``kind``).
APPEARANCE_KEYS = ("color", "leg_color", "colors", "bands", "boards")


def appearance(obj: dict, textures: dict) -> str:
    """A canonical string of what an object looks like (kind, colours, texture spec)."""
    look = {"kind": obj["kind"], **{k: obj[k] for k in APPEARANCE_KEYS if k in obj}}
    tex = obj.get("texture", "")
    if tex:
        look["texture"] = textures.get(tex, tex)
    return json.dumps(look, sort_keys=True)


def unfamiliar_objects(env: dict, train_envs: Sequence[dict]) -> list[int]:
    """Indices of ``env``'s objects whose appearance no training environment has.

    Args:
        env: A resolved environment config (``EnvSpec.config``).
        train_envs: The resolved configs of the training environments.

    Returns:
        Sorted indices into ``env["objects"]``.
    """
    seen = {appearance(o, t["textures"]) for t in train_envs for o in t["objects"]}
    return [
        k for k, o in enumerate(env["objects"]) if appearance(o, env["textures"]) not in seen
    ]
