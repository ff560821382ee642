"""Writes docs/BENCHMARKS.md (to stdout) from the JSON lines of one run of
bench/peers/run.sh. Standard library only."""

import argparse
import json
import os
import platform
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
NAMES = {"raed": "raed", "raed-python": "raed (Python client)", "raed-lib": "raed library, in process", "torchrl": "TorchRL", "cpprb": "cpprb", "sb3": "Stable-Baselines3", "reverb": "Reverb (dm-reverb)"}
ORDER = ["raed", "raed-python", "raed-lib", "torchrl", "cpprb", "sb3", "reverb"]
SHAPES = {"state": "state: obs f32[24], action f32[6]", "vision": "vision: obs u8[84,84,3], action f32[6]"}


def med(v):
    v = sorted(v)
    return v[len(v) // 2] if v else float("nan")


def fmt(x, digits=3):
    if x != x:
        return "n/a"
    if x >= 100:
        return f"{x:,.0f}".replace(",", " ")
    return f"{x:.{digits}g}"


def spread(v, digits=3):
    return f"{fmt(med(v), digits)} ({fmt(min(v), digits)}–{fmt(max(v), digits)})"


def gb(x):
    return f"{x / 1e9:.2f} GB"


def sh(cmd):
    try:
        return subprocess.run(cmd, shell=True, capture_output=True, text=True, timeout=60).stdout.strip()
    except Exception:
        return ""


def versions(venv, names):
    py = os.path.join(HERE, venv, "bin", "python")
    if not os.path.exists(py):
        return {}
    out = sh(f"{py} -m pip list --format=json 2>/dev/null")
    try:
        have = {p["name"].lower(): p["version"] for p in json.loads(out)}
    except ValueError:
        return {}
    return {n: have.get(n, "?") for n in names}


def machine():
    cpu = sh("grep -m1 'model name' /proc/cpuinfo | cut -d: -f2").strip()
    mem = sh("grep MemTotal /proc/meminfo").split()[1:2]
    mem = f"{int(mem[0]) / 1024 / 1024:.1f} GiB" if mem else "?"
    v = versions(".venv", ["torch", "torchrl", "tensordict", "cpprb", "stable-baselines3", "numpy", "psutil"])
    rv = versions(".venv-reverb", ["dm-reverb", "tensorflow", "numpy"])
    pyv = sh(f"{os.path.join(HERE, '.venv', 'bin', 'python')} --version") or platform.python_version()
    lines = [
        f"- CPU: {cpu}; `nproc` = {os.cpu_count()} (a shared VM: other work ran beside this benchmark)",
        f"- RAM: {mem}; kernel {platform.release()}; {sh('rustc --version')}",
        f"- {pyv}; peers (bench/peers/.venv): " + ", ".join(f"{k} {x}" for k, x in v.items()),
    ]
    if rv:
        lines.append("- Reverb (bench/peers/.venv-reverb, its own venv: it needs TensorFlow 2.15 and numpy < 2): " + ", ".join(f"{k} {x}" for k, x in rv.items()))
    lines.append(f"- raed: commit {sh(f'git -C {REPO} rev-parse --short HEAD')}, `raed bench --peers` (release build)")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("results")
    ap.add_argument("--command", default="bench/peers/run.sh")
    ap.add_argument("--quick", default="0")
    ap.add_argument("--ipc", help="JSON lines of `raed bench --ipc --json` from the same run")
    ap.add_argument("--per", action="store_true", help="RESULTS are `raed bench --ipc --ipc-workloads per --json` lines: write the prioritized-replay page")
    a = ap.parse_args()
    if a.per:
        return per_page(a)
    rows = [json.loads(l) for l in open(a.results) if l.strip().startswith("{")]
    by = {}
    for r in rows:
        by.setdefault((r["system"], r["shape"]), []).append(r)
    systems = [s for s in ORDER if any(k[0] == s for k in by)]
    out = []
    w = out.append
    w("# Benchmarks against the replay systems in use today\n")
    w("Written by `bench/peers/run.sh` (do not edit by hand: rerun it). raed and every peer ran the same workloads, "
      "with the same shapes, on the same machine, in one run; every figure is the median over repetitions with the "
      "min–max spread in brackets, and beside it its ratio to this machine's memcpy of the same bytes, measured in the same run.\n")
    if a.quick == "1":
        w("**This is a `--quick` run (small sizes, one repetition): for development, not for conclusions.**\n")
    w("## Machine and command\n")
    w(machine() + "\n")
    w(f"Command: `{a.command}` (from the repository root; it builds raed in release, installs the peers with "
      "`bench/peers/setup.sh`, runs every workload, writes this file; the raw JSON lines stay in `bench/peers/results/`).\n")
    workers = sorted({r.get("sampler_workers") for r in rows if r.get("system") == "raed" and r.get("sampler_workers")})
    w("Order: each repetition runs raed and then every peer on one workload before the next workload, so raed and "
      "the peers are measured alternately and a drift in the machine's load reaches all of them. "
      + (f"raed's daemon ran with {', '.join(map(str, workers))} sampler worker(s). " if workers else "")
      + "Run it on an otherwise idle machine: no build, test or learning run beside it.\n")

    # references (measured by raed's side, same bytes)
    ref = {}
    for shape in ("state", "vision"):
        rr = by.get(("raed", shape), [])
        if rr:
            ref[shape] = {"insert": med([r["insert_memcpy_gbps"] for r in rr]), "sample": med([r["sample_memcpy_gbps"] for r in rr]),
                          "step_bytes": rr[0]["step_bytes"], "item_bytes": rr[0]["item_bytes"]}

    w("## Workloads\n")
    w("- **insert**: 4 producer processes insert the steps (1000-step episodes) into the buffer that the learner samples "
      "as its online half; timed from the moment the producers are up until every step is in the buffer. "
      "Throughput in steps/s and in GB/s of the logical step bytes (observation once, action, reward, discount: "
      f"{ref.get('state', {}).get('step_bytes', 128)} B state, {ref.get('vision', {}).get('step_bytes', 21200)} B vision), "
      "against a sequential memcpy of the same number of bytes.")
    w("- **sample**: mixed 50/50 5-step batches of 256 (128 from a pre-filled offline buffer of as many steps, "
      "128 from the online buffer the producers just filled), γ = 0.99, for a fixed number of batches; every system "
      "delivers per item the observation, the bootstrap observation (t+5, or the episode's last), the action, the "
      "5-step return and the discount. Throughput in batches/s, and in GB/s of those bytes "
      f"({ref.get('state', {}).get('item_bytes', 224)} B per state item, {ref.get('vision', {}).get('item_bytes', 42368)} B per vision item), "
      "against a random-gather memcpy of the same bytes (per item: observation at t and t+5, action, reward, discount, "
      "from the mapped offline archive).")
    w("- **memory**: the RSS of every process involved (buffer owner or daemon, after sampling; producers and the learner at their "
      "peak, `VmHWM`), summed — shared pages are counted in each process that maps them — and bytes on disk and in /dev/shm.")
    w("- **open**: a 1e7-step state dataset saved the library's way; a fresh process opens it and samples the first "
      "5-step batch of 256 (page cache warm: the dataset was just written).\n")

    w("### How each system was used\n")
    w("- **raed**: `raed start` (a thread per role and " + (f"{', '.join(map(str, workers))} sampler worker(s)" if workers else "its sampler workers") + "; `--sync false`); 4 actor processes write through `raed_client::ipc::actor::ActorWriter` "
      "(iceoryx2 zero-copy chunks of 32 steps) into an experiment with ratio 1/2 over the offline archive; every step lands in the online "
      "ring (shared memory, capacity = the inserted steps) and in the experiment's archive on disk. One learner process receives the batches "
      "through `BatchStream` (prefetch 4), gathered by the daemon with N-step returns into shared memory and read in place. "
      "The offline archive is written in process beforehand (not timed). Open: a fresh process opens every archive of the root "
      "by mmap, resolves the selection, builds the sampler and samples one batch (the library path the daemon runs; the daemon is not started).")
    seen = set()
    for s in systems[1:]:
        for (sy, shape), rr in by.items():
            if s == "raed-lib" and sy == s and s not in seen:
                seen.add(s)
                w(f"- **raed library, in process** (sample table only): {rr[0]['how']}; shown for reference — the raed row is the daemon path.")
                continue
            if sy == s and "how" in rr[0] and s not in seen:
                seen.add(s)
                w(f"- **{NAMES[s]}**: {rr[0]['how']}.")
    w("- For the in-process libraries, the producers are separate processes that send whole episodes (observations once, "
      "n+1 of them) over `multiprocessing` pipes to the process that owns the buffers, which adds them with the library's API — "
      "the usual way to feed an in-process buffer from several actor processes (cpprb's `MPReplayBuffer` would share memory, "
      "but it does not support `Nstep`). Sampling runs in the owner process, as these libraries are used; raed's learner is a "
      "separate process. N-step is included everywhere: cpprb and TorchRL compute it at insert (inside the insert figure), "
      "SB3, Reverb's consumer and raed at sample time (inside the sample figure).\n")

    w("## Results\n")
    best = {}
    for shape in ("state", "vision"):
        rf = ref.get(shape)
        w(f"### Insert, {SHAPES[shape]}\n")
        w("| system | steps inserted | steps/s | GB/s | raed / system | share of sequential memcpy |")
        w("|---|---|---|---|---|---|")
        raed_ins = med([r["insert_steps_per_s"] for r in by.get(("raed", shape), [])]) if ("raed", shape) in by else float("nan")
        for s in systems:
            rr = by.get((s, shape))
            if not rr or "insert_steps" not in rr[0]:
                continue
            v = [r["insert_steps_per_s"] for r in rr]
            g = [r["insert_gbps"] for r in rr]
            share = [x / rf["insert"] for x in g] if rf else []
            w(f"| {NAMES[s]} | {rr[0]['insert_steps']:,} | {spread(v)} | {spread(g)} | {fmt(raed_ins / med(v))}× | {spread([100 * x for x in share], 2)}% |")
        if rf:
            w(f"\nSequential memcpy of the same bytes, this run: {rf['insert']:.2f} GB/s.\n")
        w(f"### Sample, {SHAPES[shape]}\n")
        w("| system | batches | batches/s | GB/s | raed / system | share of random-gather memcpy |")
        w("|---|---|---|---|---|---|")
        raed_b = med([r["batches_per_s"] for r in by.get(("raed", shape), [])]) if ("raed", shape) in by else float("nan")
        ib = rf["item_bytes"] if rf else 0
        peers_b = {}
        for s in systems:
            rr = by.get((s, shape))
            if not rr:
                continue
            v = [r["batches_per_s"] for r in rr]
            g = [x * 256 * ib / 1e9 for x in v]
            share = [x / rf["sample"] for x in g] if rf else []
            if not s.startswith("raed"):
                peers_b[s] = med(v)
            w(f"| {NAMES[s]} | {rr[0]['batches']:,} | {spread(v)} | {spread(g)} | {fmt(raed_b / med(v))}× | {spread([100 * x for x in share], 2)}% |")
        if rf:
            w(f"\nRandom-gather memcpy of the same bytes, this run: {rf['sample']:.2f} GB/s.\n")
        pr = by.get(("raed-python", shape))
        if pr:
            over = [r["overhead_us"] for r in pr]
            layer = [r["layer_us"] for r in pr]
            rel = [r["release_overhead_us"] for r in pr if "release_overhead_us" in r]
            rounds = f" ({len(pr)} rounds)" if len(pr) > 1 else ""
            w(f"Python client: {spread([r['batches_per_s'] for r in pr])} batches/s against the Rust client's "
              f"{spread([r['rust_batches_per_s'] for r in pr])} in the run right after it{rounds} (same experiment, same warm page cache); the Python "
              f"layer adds {spread(over, 2)} µs per batch (1/rate difference; target < 20 µs: "
              f"**{'met' if med(over) < 20 else 'not met'}**), of which wrapping the batch's {pr[0]['arrays']} arrays as "
              f"numpy views costs {spread(layer, 2)} µs (timed alone on a held batch)."
              + (f" Releasing each batch before the next (`del b`, as the Rust learner does): {spread([r['release_batches_per_s'] for r in pr if 'release_batches_per_s' in r])} batches/s, "
                 f"{spread(rel, 2)} µs per batch beyond the Rust client." if rel else "") + "\n")
        if peers_b:
            bp = max(peers_b, key=peers_b.get)
            best[shape] = (bp, raed_b / peers_b[bp], raed_b * 256 * ib / 1e9 / rf["sample"] if rf else float("nan"))
        w(f"### Memory, {SHAPES[shape]}\n")
        w("| system | RSS, all processes | of which | on disk | /dev/shm |")
        w("|---|---|---|---|---|")
        for s in systems:
            rr = by.get((s, shape))
            if not rr or "rss_bytes" not in rr[0]:
                continue
            det = rr[len(rr) // 2].get("rss_detail", {})
            detail = ", ".join(f"{k} {gb(v)}" for k, v in det.items() if isinstance(v, (int, float)))
            w(f"| {NAMES[s]} | {gb(med([r['rss_bytes'] for r in rr]))} | {detail} | {gb(med([r.get('disk_bytes', 0) for r in rr]))} | {gb(med([r.get('shm_bytes', 0) for r in rr]))} |")
        w("")

    if any(k[1] == "open" for k in by):
        w("### Open a 1e7-step offline dataset and sample the first batch (state shape)\n")
        w("| system | saved as | steps | open + first batch, s | peer / raed | bytes on disk | RSS of the process |")
        w("|---|---|---|---|---|---|---|")
        saved = {"raed": "sealed archive (columns, mmap)", "torchrl": "`ReplayBuffer.dumps` (memmap directory) → `loads`",
                 "cpprb": "`save_transitions(safe=True)` (.npz) → `load_transitions`", "sb3": "pickle (`save_to_pkl`, what `save_replay_buffer` does) → `load_from_pkl`"}
        raed_open = med([r["open_first_batch_s"] for r in by.get(("raed", "open"), [])]) if ("raed", "open") in by else float("nan")
        for s in systems:
            rr = by.get((s, "open"))
            if not rr:
                continue
            ok = [r["open_first_batch_s"] for r in rr if "open_first_batch_s" in r]
            capped = [r for r in rr if "capped_s" in r]
            errs = [r for r in rr if "error" in r]
            if ok:
                t = spread(ok) + (f"; {len(capped)} of {len(rr)} runs > {capped[0]['capped_s']:.0f} s" if capped else "")
                ratio = f"{fmt(med(ok) / raed_open)}×" if s != "raed" else "1×"
            elif capped:
                t, ratio = f"> {capped[0]['capped_s']:.0f} s (capped)", f"> {fmt(capped[0]['capped_s'] / raed_open)}×"
            else:
                t, ratio = "failed: " + (errs[0]["error"].strip().splitlines() or ["?"])[-1][:200] if errs else "?", "n/a"
            steps = int(next((r["steps"] for r in rr if "steps" in r), 0))
            rss = med([r["rss_bytes"] for r in rr if "rss_bytes" in r]) if ok else float("nan")
            w(f"| {NAMES[s]} | {saved.get(s, '')} | {steps:,} | {t} | {ratio} | {gb(rr[0].get('disk_bytes', 0))} | {gb(rss) if rss == rss else 'n/a'} |")
        if "reverb" in systems:
            w("| Reverb (dm-reverb) | not measured | | | | | |")
        w("")

    # Reverb install status
    w("### Reverb\n")
    log = os.path.join(HERE, "results", "reverb-install.log")
    if "reverb" in systems:
        rv = by.get(("reverb", "state"), [{}])[0]
        w(f"dm-reverb installed here (from PyPI, in its own venv beside TensorFlow, which it needs). Its insert path is "
          f"slow enough that the full sizes would not fit the run: it inserts {rv.get('insert_steps', '?'):,} state steps and "
          f"{by.get(('reverb', 'vision'), [{}])[0].get('insert_steps', '?'):,} vision steps (into each of its two tables; the offline table is "
          "filled the same way, untimed) and samples fewer batches; its throughputs are rates, comparable with the others, but "
          "its memory is for those smaller tables. Its open time is not measured: filling a 1e7-step table at the insert rate "
          "measured above would take far longer than this run (Reverb's persistence is a server checkpoint, restored by a new server).\n")
    elif os.path.exists(os.path.join(HERE, "results", "reverb-failed")):
        tail = open(log).read().strip().splitlines()[-15:] if os.path.exists(log) else ["(no log)"]
        w("dm-reverb did not install here; the pip output ends:\n\n```\n" + "\n".join(tail) + "\n```\n")
    else:
        w("Reverb was not run in this run.\n")

    if a.ipc and os.path.exists(a.ipc):
        ipc_section(w, [json.loads(l) for l in open(a.ipc) if l.strip().startswith("{")])

    # Targets
    w("## Targets (DESIGN.md, Performance targets)\n")
    for shape in ("state", "vision"):
        if shape in best:
            bp, r, share = best[shape]
            w(f"- Sampling, {shape}: raed / best peer ({NAMES[bp]}) = **{r:.1f}×** — target ≥ 5×: **{'met' if r >= 5 else 'not met'}**.")
    if "vision" in best:
        share = best["vision"][2]
        w(f"- Vision batches at **{100 * share:.0f}%** of random-gather memcpy of the same bytes — target ≥ 60%: **{'met' if share >= 0.6 else 'not met'}**.")
    w("")
    analysis = os.path.join(HERE, "ANALYSIS.md")
    if os.path.exists(analysis):
        w(open(analysis).read().strip() + "\n")
    print("\n".join(out))


def per_section(w, rows):
    """Prioritized replay (`per_state`, `per_vision`): raed through the
    daemon beside cpprb's and TorchRL's prioritized buffers."""
    per = [r for r in rows if str(r.get("workload", "")).startswith("per_")]
    if not per:
        return
    w("## Prioritized replay: `raed bench --ipc --ipc-workloads per`\n")
    w("Prioritized (proportional, α 0.6, β 0.4) mixed 50/50 5-step batches of 256 with 256 priority updates per batch, "
      "from an offline store and an online store of the same size each. raed: a learner process on the daemon, prefetch 4, "
      "prioritized on both sides, updating the priorities of every item it received (sent with its next request); "
      "`uniform` is the same stream without selectors on the same data, `PER cost` their ratio. cpprb and TorchRL: two "
      "prioritized buffers (offline, online) of the same size in the learner's own process, 128 items from each, then "
      "128 priority updates on each. `updates/s` is the update calls alone: for raed the daemon's sum trees in process "
      "(256 random keys per call over the offline set), for the peers their update calls in the loop.\n")
    w("| shape | system | sampler workers | steps per side | batches/s (sample + 256 updates) | uniform, batches/s | PER cost | updates/s | vs the faster peer | GB/s | random gather, GB/s | share |")
    w("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for shape in ("state", "vision"):
        rs = [r for r in per if r["workload"] == f"per_{shape}"]
        peers = [r for r in rs if r.get("system") != "raed" and "batches_per_s" in r]
        best = max((r["batches_per_s"] for r in peers), default=None)
        ups_raed = next((r["updates_per_s_inprocess"] for r in rs if r.get("system") == "raed" and r.get("updates_per_s_inprocess")), None)
        for r in rs:
            if r.get("system") == "raed":
                vs = f"**{r['batches_per_s'] / best:.2f}×**" if best else ""
                w(f"| {shape} | raed | {r['threads']} | {fmt(r['steps_per_side'])} | {fmt(r['batches_per_s'])} | {fmt(r['uniform_batches_per_s'])} | "
                  f"{r['per_cost']:.2f}× | {fmt(ups_raed) if ups_raed else ''} | {vs} | {r['gbps']:.2f} | {r['memcpy_gbps']:.2f} | {100 * r['ratio_to_memcpy']:.0f}% |")
            elif "error" in r:
                w(f"| {shape} | {r['system']} | | | failed: {r['error'][:80]} | | | | | | | |")
            else:
                w(f"| {shape} | {r['system']} | | {fmt(r['steps_per_side'])} | {fmt(r['batches_per_s'])} | | | {fmt(r['updates_per_s'])} | | | | |")
    w("")
    hows = {r["system"]: r["how"] for r in per if r.get("how")}
    if hows:
        w("How each ran:\n")
        for s, h in hows.items():
            w(f"- **{s}**: {h}")
        w("")


def per_page(a):
    rows = [json.loads(l) for l in open(a.results) if l.strip().startswith("{")]
    out = []
    w = out.append
    w("# Prioritized replay against cpprb and TorchRL\n")
    w("Written by `bench/peers/run.sh --per` (do not edit by hand: rerun it): raed, cpprb and TorchRL on the same shapes "
      "and sizes in one run of `raed bench --ipc --ipc-workloads per` (which runs the peers itself through "
      "`RAED_PEERS_PYTHON`). Run it on an otherwise idle machine.\n")
    w("## Machine\n")
    w(machine() + "\n")
    per_section(w, rows)
    print("\n".join(out))


def ipc_section(w, rows):
    """The daemon's own figures (`raed bench --ipc --json`): the scaling
    table and every figure beside its memcpy reference."""
    w("## Through the daemon: `raed bench --ipc`\n")
    w("The daemon with real actor and learner processes, each figure beside this machine's memcpy of the same bytes "
      "measured in the same run (a fresh daemon per sampler-worker count; repetitions' median).\n")
    mixed = [r for r in rows if r["workload"] in ("vision_mixed", "state_mixed")]
    if mixed:
        w("### Mixed 50/50 5-step batches of 256 to a learner process, by sampler workers\n")
        w("| workload | sampler workers | batches/s | GB/s | random gather on as many threads, GB/s | share |")
        w("|---|---|---|---|---|---|")
        for r in mixed:
            w(f"| {r['workload']} | {r['threads']} | {fmt(r['batches_per_s'])} | {r['gbps']:.2f} | {r['memcpy_gbps']:.2f} | {100 * r['ratio_to_memcpy']:.0f}% |")
        w("")
    lat = [r for r in rows if r["workload"] == "state_latency"]
    if lat:
        w("### A prefetched state batch's latency (`BatchStream::next`, 256 x f32[24])\n")
        w("| sampler workers | 4 actors ingesting | p50 µs | p99 µs | batches/s |")
        w("|---|---|---|---|---|")
        for r in lat:
            w(f"| {r['threads']} | {'yes' if r['concurrent_ingest'] else 'no'} | {r['p50_us']:.0f} | {r['p99_us']:.0f} | {fmt(r['batches_per_s'])} |")
        w("")
    ing = [r for r in rows if r["workload"] == "ingest_vision"]
    if ing:
        w("### Ingest, 4 actor processes of u8[84,84,3] steps into ring and archive\n")
        w("| a learner sampling | steps | steps/s | GB/s | memcpy GB/s | share | buffered write of the same bytes, GB/s | share |")
        w("|---|---|---|---|---|---|---|---|")
        for r in ing:
            dw = r.get("disk_write_gbps")
            disk = f"{dw:.2f} | {100 * r['ratio_to_disk_write']:.0f}%" if dw else " | "
            w(f"| {'yes' if r['concurrent_sampling'] else 'no'} | {fmt(r['bytes'] / 21200)} | {fmt(r['steps_per_s'])} | {r['gbps']:.2f} | {r['memcpy_gbps']:.2f} | "
              f"{100 * r['ratio_to_memcpy']:.0f}% | {disk} |")
        w("")
    size = [r for r in rows if r["workload"] == "sampling_by_size"]
    if size:
        w("### Offline sampling cost per item by stored steps (in process, one thread, f32[24])\n")
        w("| stored steps | batches/s | ns per item | relative to the smallest | random gather of the observations, GB/s | share |")
        w("|---|---|---|---|---|---|")
        base = size[0]["ns_per_item"]
        for r in size:
            w(f"| {fmt(r['stored_steps'])} | {fmt(r['batches_per_s'])} | {r['ns_per_item']:.0f} | {r['ns_per_item'] / base:.2f} | {r['memcpy_gbps']:.2f} | {100 * r['ratio_to_memcpy']:.0f}% |")
        w("")
    per_section(w, rows)


if __name__ == "__main__":
    main()
