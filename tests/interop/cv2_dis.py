#!/usr/bin/env python3
"""Independent check of defnet's built-in flow: Python's cv2 DIS on the very image pairs that
`defnet bench flow --dump DIR` scored (test tooling only; the product is Rust).

  cv2_dis.py PAIRS.bin [--presets ultrafast,fast,medium] [--working-widths 0,128] [--json]

Prints one markdown row per preset and working width, in `defnet bench flow`'s columns
(EPE over visible pixels, EPE over visible pixels of moving vehicles, ms per frame on one
thread), or the rows as JSON with --json. The file format is documented in
node/crates/node/src/bench/flow.rs (`dump`).
"""

import argparse
import json
import struct
import time

import cv2
import numpy as np

PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def read_pairs(path):
    buf = open(path, "rb").read()
    (count,) = struct.unpack_from("<I", buf, 0)
    off, pairs = 4, []
    for _ in range(count):
        w, h = struct.unpack_from("<II", buf, off)
        off += 8
        n = w * h

        def take(nbytes, dtype, shape):
            nonlocal off
            a = np.frombuffer(buf, dtype=dtype, count=nbytes // np.dtype(dtype).itemsize, offset=off)
            off += nbytes
            return a.reshape(shape)

        prev = take(n, np.uint8, (h, w))
        nxt = take(n, np.uint8, (h, w))
        flow = take(n * 8, "<f4", (h, w, 2))
        visible = take(n, np.uint8, (h, w)).astype(bool)
        moving = take(n, np.uint8, (h, w)).astype(bool)
        pairs.append((prev, nxt, flow, visible, moving))
    return pairs


def estimate(dis, prev, nxt, working_width):
    h, w = prev.shape
    if working_width == 0 or working_width >= w:
        return dis.calc(prev, nxt, None)
    ww, wh = working_width, max(1, round(h * working_width / w))
    a = cv2.resize(prev, (ww, wh), interpolation=cv2.INTER_AREA)
    b = cv2.resize(nxt, (ww, wh), interpolation=cv2.INTER_AREA)
    f = cv2.resize(dis.calc(a, b, None), (w, h), interpolation=cv2.INTER_LINEAR)
    f[..., 0] *= w / ww
    f[..., 1] *= h / wh
    return f


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("pairs")
    ap.add_argument("--presets", default="ultrafast,fast,medium")
    ap.add_argument("--working-widths", default="0,128")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    pairs = read_pairs(args.pairs)
    h, w = pairs[0][0].shape
    rows = []
    for preset in args.presets.split(","):
        for ww in (int(x) for x in args.working_widths.split(",")):
            if ww != 0 and ww >= w:
                continue
            dis = cv2.DISOpticalFlow_create(PRESETS[preset])
            estimate(dis, pairs[0][0], pairs[0][1], ww)  # warm-up, as the Rust bench
            started = time.perf_counter()
            flows = [estimate(dis, p[0], p[1], ww) for p in pairs]
            ms = (time.perf_counter() - started) * 1e3 / len(pairs)
            per_pair, msum, mn = [], 0.0, 0
            for (_, _, truth, visible, moving), f in zip(pairs, flows):
                e = np.linalg.norm(f.astype(np.float64) - truth, axis=2)
                if visible.any():
                    per_pair.append(e[visible].mean())
                msum += e[moving].sum()
                mn += int(moving.sum())
            rows.append({
                "size": f"{w}x{h}",
                "method": f"cv2 {cv2.__version__} dis {preset} @{ww or w}",
                "epe_visible": float(np.mean(per_pair)),
                "epe_moving": msum / mn if mn else None,
                "ms_per_frame": ms,
                "pairs": len(pairs),
            })
    if args.json:
        print(json.dumps(rows))
        return
    for r in rows:
        mv = "-" if r["epe_moving"] is None else f"{r['epe_moving']:.3f}"
        print(f"| {r['size']} | {r['method']} | {r['epe_visible']:.3f} | {mv} | {r['ms_per_frame']:.2f} | {r['pairs']} |")


if __name__ == "__main__":
    main()
