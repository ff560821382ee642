#!/usr/bin/env python3
"""Reads a raed archive with numpy, using only docs/FORMAT.md and meta.json.

Usage: read_archive.py ARCHIVE_DIR. Prints JSON: the step count, every
(episode, step) pair of the `id` column, the sum of the `img` column, the
first three values of `x`, and the flags column.
"""
import json
import os
import struct
import sys

import numpy as np


def crc32c(data, crc=0):
    """CRC-32C (Castagnoli), as in FORMAT.md; pure Python."""
    table = crc32c.table
    crc ^= 0xFFFFFFFF
    for b in data:
        crc = table[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


crc32c.table = []
for i in range(256):
    c = i
    for _ in range(8):
        c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
    crc32c.table.append(c)


def committed_steps(d, meta):
    """Steps in the committed prefix of index.bin (FORMAT.md, 'Committed prefix')."""
    idx = meta["index"]
    tag = int(meta["tag"], 16)
    raw = open(os.path.join(d, idx["file"]), "rb").read()
    sums = open(os.path.join(d, idx["sums_file"]), "rb").read()
    hl, rl, sl = idx["header_len"], idx["record_len"], idx["sums_record_len"]
    steps = 0
    for i in range((len(raw) - hl) // rl):
        rec = raw[hl + i * rl: hl + (i + 1) * rl]
        first, length, position = struct.unpack_from("<QQQ", rec, 0)
        data_crc, = struct.unpack_from("<I", rec, 48)
        crc, = struct.unpack_from("<I", rec, 60)
        if crc != crc32c(rec[:60], crc32c(struct.pack("<Q", tag))):
            break
        entry = sums[hl + i * sl: hl + (i + 1) * sl]
        if first != steps or position != i or length == 0 or len(entry) != sl or crc32c(entry) != data_crc:
            break
        steps += length
    return steps


def main():
    d = sys.argv[1]
    meta = json.load(open(os.path.join(d, "meta.json")))
    seal_path = os.path.join(d, "seal.json")
    sealed = os.path.exists(seal_path)
    steps = json.load(open(seal_path))["steps"] if sealed else committed_steps(d, meta)
    cols = {}
    for c in meta["columns"]:
        cols[c["field"]] = np.memmap(
            os.path.join(d, c["file"]),
            dtype=np.dtype(c["numpy_dtype"]),
            mode="r",
            offset=c["offset"],
            shape=(steps, *c["shape"]),
        )
    out = {
        "sealed": sealed,
        "steps": steps,
        "id": cols["id"].tolist(),
        "img_sum": int(cols["img"].astype(np.uint64).sum()),
        "x_first": [float(v) for v in cols["x"].reshape(-1)[:3]],
        "flags": cols["flags"].tolist(),
    }
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
