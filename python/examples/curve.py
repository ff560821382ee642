"""Learning curves of examples/sac.py runs: a table of the mean evaluation
return (5 episodes of the deterministic policy) per checkpoint, and an SVG
plot.

    python examples/curve.py runs/sac-0 runs/rae-sac-0 --svg curve.svg
    (a run directory holding metrics.jsonl, or the .jsonl file itself)
"""

import argparse
import json
from collections import defaultdict
from pathlib import Path

COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd"]


def curve(run):
    by = defaultdict(list)
    path = Path(run)
    for line in open(path / "metrics.jsonl" if path.is_dir() else path):
        e = json.loads(line)
        if "eval_return" in e:
            by[e["env_steps_of_actor"]].append(e["eval_return"])
    return sorted((s, sum(v) / len(v)) for s, v in by.items())


def svg(curves, path, width=640, height=360, pad=48):
    xmax = -(-max(s for c in curves.values() for s, _ in c) // 10_000) * 10_000
    ymax = 1000.0
    sx = lambda x: pad + (width - 2 * pad) * x / xmax
    sy = lambda y: height - pad - (height - 2 * pad) * y / ymax
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" font-family="sans-serif" font-size="12">',
           f'<rect width="{width}" height="{height}" fill="white"/>',
           f'<line x1="{pad}" y1="{sy(0)}" x2="{width - pad}" y2="{sy(0)}" stroke="black"/>',
           f'<line x1="{pad}" y1="{sy(0)}" x2="{pad}" y2="{sy(ymax)}" stroke="black"/>']
    for y in range(0, 1001, 200):
        out.append(f'<text x="{pad - 6}" y="{sy(y) + 4}" text-anchor="end">{y}</text>')
        out.append(f'<line x1="{pad}" y1="{sy(y)}" x2="{width - pad}" y2="{sy(y)}" stroke="#ddd"/>')
    for k in range(0, 11):
        x = xmax * k / 10
        out.append(f'<text x="{sx(x)}" y="{height - pad + 16}" text-anchor="middle">{x / 1000:.0f}k</text>')
    out.append(f'<text x="{width / 2}" y="{height - 8}" text-anchor="middle">environment steps</text>')
    out.append(f'<text x="14" y="{height / 2}" transform="rotate(-90 14 {height / 2})" text-anchor="middle">evaluation return</text>')
    for i, (name, c) in enumerate(curves.items()):
        col = COLOURS[i % len(COLOURS)]
        pts = " ".join(f"{sx(s):.1f},{sy(r):.1f}" for s, r in c)
        out.append(f'<polyline fill="none" stroke="{col}" stroke-width="2" points="{pts}"/>')
        out.append(f'<text x="{pad + 10}" y="{pad + 16 * i}" fill="{col}">{name}</text>')
    out.append("</svg>")
    Path(path).write_text("\n".join(out) + "\n")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("runs", nargs="+")
    p.add_argument("--svg")
    a = p.parse_args()
    curves = {Path(r).name.removesuffix(".jsonl"): curve(r) for r in a.runs}
    steps = sorted({s for c in curves.values() for s, _ in c})
    print("| env steps | " + " | ".join(curves) + " |")
    print("|---|" + "---|" * len(curves))
    for s in steps:
        row = [next((f"{r:.0f}" for t, r in c if t == s), "") for c in curves.values()]
        print(f"| {s // 1000}k | " + " | ".join(row) + " |")
    if a.svg:
        svg(curves, a.svg)


if __name__ == "__main__":
    main()
