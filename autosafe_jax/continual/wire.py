"""The messages between plant, actor and learner (numpy and pyzmq only: the actor imports it).

Every message is a zmq multipart message whose first frame is its kind:

- ``state``: ``[b"state", header]``, the plant's JSON header: ``tick``, ``time`` (the plant's
  ``time.time()`` when it was sent), ``obs``, ``safety_state``, the ``reward`` and
  ``violated`` / ``truncated`` flags and the action ``applied`` in the step that led here
  (with actuation delay, an earlier one than the actor sent for the last tick), ``final_obs`` and
  ``final_safety_state`` (the state that step reached; equal to ``obs`` unless the episode
  ended and the plant reset), ``episode`` and ``missed`` (the plant's count of late actions).
- ``action``: ``[b"action", header]`` with ``tick`` (the state it answers) and ``action``.
- ``transition``: ``[b"transition", header]`` with the fields of ``sac.Transition``.
- ``weights``: ``[b"weights", header, payload]``: the payload is an exported ``policy.npz``;
  the header carries ``version`` (increasing), ``sha256`` and ``bytes`` of the payload and
  ``time``. ``check_weights`` rejects a message whose payload does not match.
"""

from __future__ import annotations

import hashlib
import io
import json
import time
from typing import Any

import numpy as np


class WeightsRejected(ValueError):
    """A weight message that failed its checks (the reason is the message)."""


def encode(kind: str, header: dict[str, Any]) -> list[bytes]:
    """``[kind, json(header)]`` with numpy arrays as lists."""
    plain = {
        k: np.asarray(v).tolist() if isinstance(v, np.ndarray) else v for k, v in header.items()
    }
    return [kind.encode(), json.dumps(plain).encode()]


def decode(frames: list[bytes]) -> tuple[str, dict[str, Any]]:
    """``(kind, header)`` of a two-frame message; ``ValueError`` names what is wrong."""
    if len(frames) < 2:
        raise ValueError(f"a message needs a kind and a header, got {len(frames)} frame(s)")
    try:
        return frames[0].decode(), json.loads(frames[1])
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"unreadable message header ({error})") from None


def digest(payload: bytes) -> str:
    """The payload's SHA-256, hex."""
    return hashlib.sha256(payload).hexdigest()


def weights_message(version: int, payload: bytes, **extra: Any) -> list[bytes]:
    """``[b"weights", header, payload]`` for weights number ``version``."""
    header = {"version": int(version), "sha256": digest(payload), "bytes": len(payload)}
    header.update(time=time.time(), **extra)
    return [b"weights", json.dumps(header).encode(), payload]


def check_weights(frames: list[bytes]) -> tuple[dict[str, Any], bytes]:
    """``(header, payload)`` of a weight message that is whole and matches its digest;
    ``WeightsRejected`` says why not (truncated, wrong size, digest mismatch, not an npz)."""
    if len(frames) != 3 or frames[0] != b"weights":
        raise WeightsRejected(f"truncated weight message: {len(frames)} frame(s), expected 3")
    try:
        header = json.loads(frames[1])
        version, expected = int(header["version"]), str(header["sha256"])
    except (ValueError, KeyError, TypeError) as error:
        raise WeightsRejected(f"unreadable weight header ({error!r})") from None
    payload = frames[2]
    if len(payload) != int(header.get("bytes", -1)):
        raise WeightsRejected(
            f"weights v{version}: {len(payload)} bytes, the header says {header.get('bytes')}"
        )
    if digest(payload) != expected:
        raise WeightsRejected(f"weights v{version}: digest mismatch (payload damaged)")
    try:
        np.load(io.BytesIO(payload), allow_pickle=False).close()
    except (ValueError, OSError) as error:
        raise WeightsRejected(f"weights v{version}: not a policy file ({error})") from None
    return header, payload
