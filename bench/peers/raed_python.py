"""The "raed (Python client)" row of the peer benchmark: a Python learner
process receiving the same mixed 1/2 5-step batches of 256 as the Rust
learner (`raed bench --peers` runs it right after the Rust one, on the same
experiment), each batch as numpy arrays viewing the shared memory.

    python raed_python.py ROOT EXPERIMENT BATCHES [hold|release]

`hold` (the default) keeps each batch while it receives the next, as
`for b in stream:` does; `release` drops it first (`del b`), as the Rust
learner's loop does.

Prints one JSON line: batches/s, the offline share, the Python layer's own
cost per batch (wrapping a received batch's arrays as numpy views, timed on
a held batch) and the process's peak RSS.
"""

import json
import sys
import time

import raed


def main():
    root, exp, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    release = len(sys.argv) > 4 and sys.argv[4] == "release"
    c = raed.connect(root)
    s = c.stream(exp, batch_size=256, n=5, gamma=0.99, seed=1, prefetch=4, timeout=60)
    for _ in range(10):
        s.next()
    offline, acc = 0, 0.0
    t = time.perf_counter()
    for _ in range(n):
        b = s.next()
        offline += b.offline
        # Touch what a learner reads, as the Rust learner does.
        acc += float(b["reward"][0]) + float(b["discount"][255])
        if release:
            del b
    secs = time.perf_counter() - t
    # The layer alone: one received batch wrapped again and again.
    raw = s._s.next()
    k = 2000
    t = time.perf_counter()
    for _ in range(k):
        raed.Batch(raw)["reward"]
    layer_s = (time.perf_counter() - t) / k
    hwm = 0
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            hwm = int(line.split()[1]) * 1024
    print(json.dumps({"batches": n, "seconds": secs, "offline_share": offline / (n * 256), "layer_us": layer_s * 1e6, "arrays": len(raed.Batch(raw)), "hwm": hwm, "check": acc}))


if __name__ == "__main__":
    main()
