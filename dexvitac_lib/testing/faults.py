"""Inject recording faults into an in-memory episode, to show (and test) that the quality
gate and the aligner catch them. Every function returns a modified copy; the input is
left untouched.
"""
from __future__ import annotations

import copy

import numpy as np

from dexvitac_lib.io.streams import Episode, StreamArrays


def take(arr: StreamArrays, keep: np.ndarray) -> StreamArrays:
    """The messages at positions ``keep`` (int array) of a stream."""
    dev = None if arr.device_ns is None else arr.device_ns[keep]
    return StreamArrays(arr.name, arr.host_ns[keep], dev, {k: v[keep] for k, v in arr.fields.items()})


def drop_window(episode: Episode, stream: str, start_s: float, length_s: float) -> Episode:
    """Remove every message of ``stream`` received in [start_s, start_s + length_s) after
    the stream's first stamp (a USB stall, a radio drop-out)."""
    ep = copy.deepcopy(episode)
    arr = ep[stream]
    t = (arr.host_ns - arr.host_ns[0]) / 1e9
    ep.streams[stream] = take(arr, np.flatnonzero((t < start_s) | (t >= start_s + length_s)))
    return ep


def clock_jump(episode: Episode, stream: str, at_s: float, jump_ms: float) -> Episode:
    """Shift ``stream``'s host stamps from ``at_s`` on by ``jump_ms`` (negative = the host
    clock stepped back, e.g. an NTP correction)."""
    ep = copy.deepcopy(episode)
    arr = ep[stream]
    t = (arr.host_ns - arr.host_ns[0]) / 1e9
    arr.host_ns = arr.host_ns.copy()
    arr.host_ns[t >= at_s] += int(round(jump_ms * 1e6))
    return ep
