"""What each servo said of its own cycles, from the status flags of its JointState frames:
how many it ran on a stale AccRef (lost, late or never computed), held, or saturated."""

from __future__ import annotations

import numpy as np

FLAGS = {"acc_ref_stale": "AccRefStale", "holding": "Holding", "saturated": "Saturated"}


def servo_figures(view) -> dict:
    """Per joint with JointState frames: {flag: cycles flagged} (`FLAGS`)."""
    out = {}
    for j, name in enumerate(view.joints):
        js = view.decoded("control", f"JointState_J{j}")
        if js is not None:
            out[name] = {key: int(np.count_nonzero(js[1][signal])) for key, signal in FLAGS.items()}
    return out
