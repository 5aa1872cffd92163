"""The live stream's frames (docs/stream.md), shared by the service that sends them and the
clients that read them (hil.client, a browser's page): binary sample frames and JSON text
messages. Nothing here imports the project above the vocabulary, so a lab script's client
decodes them without loading the service.

A sample frame is a 32-byte header followed by the samples, all little-endian:

    offset  type     field
    0       4 bytes  magic b"HILS"
    4       uint16   version (1)
    6       uint16   kind (1: samples)
    8       int64    first tick (the tick of the first sample)
    16      uint32   n samples
    20      uint32   n channels (the ones chosen, the tick not counted)
    24      uint64   samples lost by this client so far (its total, this frame's excluded)
    32      float64  [n samples, 1 + n channels], row-major: each row the tick, then the
                     channels in the order of the start message

The header's length is a multiple of 8, so a browser views the samples in place
(`new Float64Array(buffer, 32)`). Text messages are JSON objects with a `type`: `start`, `end`
or `error` (`encode_message`).
"""

import json
import struct
from dataclasses import dataclass

import numpy as np

MAGIC = b"HILS"
VERSION = 1
KIND_SAMPLES = 1
HEADER = struct.Struct("<4sHHqIIQ")
HEADER_BYTES = HEADER.size  # 32
SAMPLE_DTYPE = np.dtype("<f8")


@dataclass
class SampleFrame:
    """One decoded frame: `samples` [n, 1 + n_channels] (column 0 the tick), `lost` the
    client's samples lost before it."""

    first_tick: int
    lost: int
    samples: np.ndarray

    @property
    def ticks(self) -> np.ndarray:
        return self.samples[:, 0].astype(np.int64)


def encode_frame(samples: np.ndarray, lost: int) -> bytes:
    """The frame of `samples` ([n, 1 + n_channels], tick first; n >= 1) with the client's
    lost count so far."""
    n, width = samples.shape
    head = HEADER.pack(MAGIC, VERSION, KIND_SAMPLES, int(samples[0, 0]), n, width - 1, lost)
    return head + samples.astype(SAMPLE_DTYPE, copy=False).tobytes()


def decode_frame(data: bytes) -> SampleFrame:
    """A binary frame's content; ValueError for bytes that are not a version-1 sample frame."""
    if len(data) < HEADER_BYTES:
        raise ValueError(f"a sample frame has at least {HEADER_BYTES} bytes, got {len(data)}")
    magic, version, kind, first, n, nch, lost = HEADER.unpack_from(data)
    if magic != MAGIC or version != VERSION or kind != KIND_SAMPLES:
        raise ValueError(f"not a version {VERSION} sample frame (magic {magic!r}, version "
                         f"{version}, kind {kind})")
    expect = HEADER_BYTES + n * (1 + nch) * SAMPLE_DTYPE.itemsize
    if len(data) != expect:
        raise ValueError(f"a frame of {n} samples x {nch} channels has {expect} bytes, "
                         f"got {len(data)}")
    samples = np.frombuffer(data, SAMPLE_DTYPE, offset=HEADER_BYTES).reshape(n, 1 + nch)
    return SampleFrame(first, lost, samples)


def encode_message(kind: str, **fields) -> str:
    """A text message: {"type": kind, ...fields}."""
    return json.dumps({"type": kind, **fields})


def decode(message: bytes | str) -> SampleFrame | dict:
    """One message as received: a SampleFrame for a binary frame, the dict of a text one."""
    if isinstance(message, str):
        return json.loads(message)
    return decode_frame(bytes(message))
