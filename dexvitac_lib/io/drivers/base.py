"""The one interface every sensor source implements: real device, recording, simulation.

A Source is an iterator of :class:`~dexvitac_lib.io.streams.Sample` for one stream. A live
device blocks in ``__next__`` until its next sample arrives and stops when ``close()`` is
called (from another thread); a recording or a simulated source is finite and simply ends.
The recorder's sensor nodes run ``for sample in source: buffer.put(sample)``.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Iterator

from dexvitac_lib.io.streams import STREAMS, Sample, StreamSpec


class Source(ABC):
    """A stream of samples from one sensor.

    Subclasses set ``stream`` (a name in ``STREAMS``) and implement ``__iter__``.
    ``live`` says whether samples arrive in real time (a device) or as fast as they can
    be read (a recording, a simulation).
    """

    stream: str
    live: bool = False

    @property
    def spec(self) -> StreamSpec:
        return STREAMS[self.stream]

    @abstractmethod
    def __iter__(self) -> Iterator[Sample]:
        """Yield samples in the device's order until the source ends or is closed."""

    def close(self) -> None:
        """Release the device; makes a blocked ``__iter__`` finish. Idempotent."""

    def __enter__(self) -> "Source":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
