"""The Flock's 7-bit word packing, over whole arrays of records.

Each 16-bit two's-complement word travels as two bytes, LS byte first
(docs/devices/flock.md#flock-word-encoding):

    byte 0: phasing bit (1 on the record's first byte only, else 0), W8..W2
    byte 1: 0, W15..W9

The two lowest bits of W are not transmitted (they read as 0), so a word is
``((MS & 0x7F) << 9) | ((LS & 0x7F) << 2)`` read as int16, a multiple of 4.
"""

from __future__ import annotations

import numpy as np

PHASING_BIT = 0x80
#: the step between two transmitted word values (the 2 LSBs are never sent)
WORD_STEP = 4


def unpack_words(raw: np.ndarray) -> np.ndarray:
    """(..., 2k) uint8 record bytes to (..., k) int16 words (phasing bits ignored)."""
    raw = np.asarray(raw, dtype=np.uint8)
    if raw.shape[-1] % 2:
        raise ValueError("a word record has an even number of bytes")
    ls = (raw[..., 0::2] & 0x7F).astype(np.uint16)
    ms = (raw[..., 1::2] & 0x7F).astype(np.uint16)
    return ((ms << 9) | (ls << 2)).view(np.int16)


def word_table() -> np.ndarray:
    """(65536,) float64: the word each byte pair stands for, indexed by the pair read as a
    little-endian uint16 (LS byte first), the 0x7F masks folded in (phasing bits ignored).

    ``word_table()[pairs]`` equals ``unpack_words(raw).astype(np.float64)`` for the pairs
    of ``raw`` viewed as ``"<u2"``: one lookup in place of the shifts and masks.
    """
    pair = np.arange(1 << 16, dtype="<u2")
    return unpack_words(pair.view(np.uint8).reshape(-1, 2)).reshape(-1).astype(np.float64)


def pack_words(words: np.ndarray, *, phasing: bool = True) -> np.ndarray:
    """(..., k) int16 words to (..., 2k) uint8 bytes; the 2 LSBs of each word are dropped.

    With ``phasing`` the first byte of each record (the last axis) gets the phasing bit.
    """
    w = np.asarray(words).astype(np.int16).view(np.uint16) >> 2
    out = np.empty((*w.shape[:-1], 2 * w.shape[-1]), dtype=np.uint8)
    out[..., 0::2] = w & 0x7F
    out[..., 1::2] = (w >> 7) & 0x7F
    if phasing and out.shape[-1]:
        out[..., 0] |= PHASING_BIT
    return out


def phasing_ok(records: np.ndarray) -> np.ndarray:
    """(R, n) record bytes -> (R,) bool: MSB set on byte 0 and clear on every other byte."""
    records = np.asarray(records, dtype=np.uint8)
    msb = (records & PHASING_BIT) != 0
    return msb[:, 0] & ~msb[:, 1:].any(axis=1)
