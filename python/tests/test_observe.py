"""The daemon's faces, read by the tools users read them with: the
Prometheus endpoint by prometheus_client's OpenMetrics parser, the
TensorBoard event files by TensorBoard's own EventAccumulator, the live page
by headless Chromium, and the lineage of `raed archives graph` as dot and
SVG."""

import json
import shutil
import subprocess
import threading
import time
import urllib.error
import urllib.request
import xml.etree.ElementTree as ET

import numpy as np
import pytest

import raed
from prometheus_client.openmetrics.parser import text_string_to_metric_families
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from conftest import Daemon, binary
from test_roundtrip import SCHEMA, write_episodes


def get(url, host=None):
    req = urllib.request.Request(url, headers={"Host": host} if host else {})
    with urllib.request.urlopen(req, timeout=20) as r:
        return r.headers["Content-Type"], r.read().decode()


def samples(text):
    """{(sample name, sorted labels): value} and the counters' sample names."""
    out, counters = {}, set()
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
            if fam.type == "counter":
                counters.add(s.name)
    return out, counters


def status_json(root):
    out = subprocess.run([binary("raed"), "status", "--root", str(root), "--json"], check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


def prior_and_replay(c):
    """A closed experiment `prior` and an open one, `rae`, replaying it at 1/4."""
    c.create_experiment("prior", SCHEMA)
    with c.writer("prior") as w:
        write_episodes(w, episodes=4, length=30)
    c.close_experiment("prior")
    c.create_experiment("rae", SCHEMA, offline="names:prior", ratio="1/4")
    with c.writer("rae") as w:
        write_episodes(w, episodes=2, length=30, start=10_000)
    s = c.stream("rae", batch_size=40, n=2)
    for _ in range(10):
        s.next()
    return s


def until(what, check, seconds=20):
    """Waits for check() to hold, up to a deadline."""
    deadline = time.monotonic() + seconds
    while not check():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {seconds} s")
        time.sleep(0.05)


def scalars_of(run):
    acc = EventAccumulator(str(run), size_guidance={"scalars": 0, "histograms": 0})
    acc.Reload()
    return acc


def settle(c, name):
    """Waits until the experiment's archive holds every step ingested."""
    for _ in range(500):
        e = next(e for e in c.status()["experiments"] if e["name"] == name)
        if e["archived_steps"] == e["steps_ingested"]:
            return e
        time.sleep(0.01)
    raise AssertionError(f"{name}: the archive did not catch up: {e}")


def test_the_metrics_endpoint_parses_rises_and_agrees_with_status(root):
    d = Daemon(root, "--metrics", "127.0.0.1:0")
    try:
        c = d.client()
        url = c.status()["daemon"]["metrics"]
        assert url.startswith("http://127.0.0.1:") and url.endswith("/metrics")
        c.create_experiment("m", SCHEMA)
        with c.writer("m") as w:
            write_episodes(w, episodes=3, length=20)
        settle(c, "m")
        ctype, first = get(url)
        assert ctype.startswith("application/openmetrics-text"), ctype
        before, counters = samples(first)
        with c.writer("m") as w:
            write_episodes(w, episodes=3, length=20, start=1000)
        s = c.stream("m", batch_size=16, n=1)
        for _ in range(5):
            s.next()
        settle(c, "m")
        after, _ = samples(get(url)[1])
        st = status_json(root)
        # Every counter rose or stayed; none went down or vanished.
        for key, v in before.items():
            if key[0] in counters:
                assert key in after and after[key] >= v, (key, v, after.get(key))
        x = (("experiment", "m"),)
        assert after[("raed_steps_ingested_total", x)] > before[("raed_steps_ingested_total", x)]
        # The same figures as `raed status --json`.
        e = next(e for e in st["experiments"] if e["name"] == "m")
        for metric, key in [("raed_steps_ingested_total", "steps_ingested"), ("raed_archived_steps_total", "archived_steps"),
                            ("raed_archived_episodes_total", "archived_episodes"), ("raed_episodes_total", "episodes"),
                            ("raed_batches_served_total", "batches_served"), ("raed_ring_capacity_steps", "ring_capacity")]:
            assert after[(metric, x)] == e[key], (metric, after[(metric, x)], e[key])
        assert after[("raed_items_served_total", (("experiment", "m"), ("side", "online")))] == e["online_items"]
        assert after[("raed_ring_fill_ratio", x)] == pytest.approx(e["ring_fill"])
        assert after[("raed_mappings_budget", ())] == st["daemon"]["max_mappings"]
        assert after[("raed_open_fds_budget", ())] == st["daemon"]["max_fds"]
        # The ages of the items the stream gathered (the 80 read and those of
        # the batches prefetched), from a ring of 120 steps: every age is
        # below 120 (the bucket up to 127 holds them all).
        sid = str(s.info["id"])
        age = lambda suffix, **more: after[(f"raed_stream_item_age_steps{suffix}", tuple(sorted({"experiment": "m", "stream": sid, "side": "online", **more}.items())))]
        n = age("_count")
        assert n >= 80 and n % 16 == 0 and n == age("_bucket", le="+Inf")
        assert age("_bucket", le="127") == n
        assert 0 < age("_sum") < n * 120
        roles = {dict(k[1])["role"] for k in after if k[0] == "raed_thread_cpu_seconds_total"}
        assert {"control", "ingest", "streams", "sampler"} <= roles, roles
        # Read-only, and a page of another site that rebinds a name to
        # loopback gets nothing.
        with pytest.raises(urllib.error.HTTPError) as e403:
            get(url, host="evil.example")
        assert e403.value.code == 403
        with pytest.raises(urllib.error.HTTPError) as e405:
            urllib.request.urlopen(urllib.request.Request(url, data=b"x", method="POST"), timeout=20)
        assert e405.value.code == 405
        s.close()
    finally:
        d.stop()


def test_tensorboard_reads_the_daemons_replay_scalars(root):
    d = Daemon(root, "--tb-every-ms", "200")
    try:
        c = d.client()
        assert c.status()["daemon"]["tensorboard"] == str(root / "tensorboard")
        s = prior_and_replay(c)
        settle(c, "rae")
        run = root / "tensorboard" / "rae"
        seen = {}

        def written():
            # An interval written after the stream's prefetch was gathered:
            # its item count is the one status gives now.
            e = next(e for e in c.status()["experiments"] if e["name"] == "rae")
            acc = scalars_of(run) if run.exists() else None
            tags = acc.Tags()["scalars"] if acc else []
            items = e["offline_items"] + e["online_items"]
            if seen.get("items") != items:
                seen.update(items=items, since=time.monotonic())
            seen["e"] = e
            # The prefetch is done when the count held for a second (five
            # intervals).
            return ("ingest/steps_per_s" in tags and items >= 400 and time.monotonic() - seen["since"] > 1
                    and acc.Scalars("replay/items")[-1].value == items)
        until("the interval scalars of rae", written)
        e = seen["e"]
        s.close()
    finally:
        d.stop()
    # One run per experiment: `prior` lived shorter than an interval, and
    # has its run from the final interval its close writes.
    runs = sorted(p.name for p in (root / "tensorboard").iterdir())
    assert runs == ["prior", "rae"], runs
    prior = scalars_of(root / "tensorboard" / "prior")
    assert prior.Scalars("ingest/steps")[-1].value == 120 and prior.Scalars("ingest/episodes")[-1].value == 4
    acc = EventAccumulator(str(root / "tensorboard" / "rae"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for t in ["ingest/steps", "archive/steps", "archive/episodes", "ring/fill", "replay/offline_share",
              "replay/samples_per_insert", "replay/items", "ingest/steps_per_s", "ingest/bytes_per_s"]:
        assert t in tags, (t, sorted(tags))
    steps = acc.Scalars("ingest/steps")
    # The x-axis is the experiment's env steps.
    assert all(ev.step == int(ev.value) for ev in steps)
    assert steps[-1].value == e["steps_ingested"] == 60
    assert acc.Scalars("archive/steps")[-1].value == e["archived_steps"]
    assert acc.Scalars("replay/offline_share")[-1].value == 0.25 == e["realised_offline_share"]
    items = e["offline_items"] + e["online_items"]
    assert acc.Scalars("replay/samples_per_insert")[-1].value == pytest.approx(items / e["steps_ingested"])
    assert acc.Scalars("ring/fill")[-1].value == pytest.approx(e["ring_fill"])
    # The ages of the items sampled: the offline ones within the prior's 120
    # steps, the online ones within the 60 steps of the ring.
    for side, most in [("offline", 120), ("online", 60)]:
        mean = acc.Scalars(f"age/{side}_mean")
        assert mean and all(0 <= ev.value < most for ev in mean), (side, mean)
        hist = acc.Histograms(f"age/{side}")
        assert hist and all(h.histogram_value.max < 2 * most for h in hist)
    # Every item gathered is in one interval's histogram: the 10 batches
    # read and those prefetched, each 10 offline and 30 online items.
    offline = sum(h.histogram_value.num for h in acc.Histograms("age/offline"))
    online = sum(h.histogram_value.num for h in acc.Histograms("age/online"))
    assert offline == e["offline_items"] and online == e["online_items"], (offline, online, e)
    assert offline >= 100 and offline % 10 == 0 and online == 3 * offline


def test_policy_lag_is_how_many_versions_the_actors_are_behind(root):
    """Actors name the params version they act with in every chunk; the
    daemon reads the newest published: status, the metrics and TensorBoard
    give how far behind the actors are (issue 35: policy lag)."""
    d = Daemon(root, "--tb-every-ms", "200", "--metrics", "127.0.0.1:0")
    try:
        c = d.client()
        c.create_experiment("lag", SCHEMA)
        assert next(e for e in c.status()["experiments"] if e["name"] == "lag")["policy"]["newest"] is None
        pub = raed.ParamsPublisher(root, "lag")
        for v in range(1, 8):
            pub.publish(v, b"weights")
        behind, current, fixed = c.writer("lag"), c.writer("lag"), c.writer("lag")
        behind.set_policy_version(3)
        current.set_policy_version(7)
        # A random or file policy names none: not counted.
        fixed.set_policy_version(None)
        for i, w in enumerate([behind, current, fixed]):
            write_episodes(w, episodes=1, length=20, start=100 * i)
            w.sync()

        def policy():
            return next(e for e in c.status()["experiments"] if e["name"] == "lag")["policy"]
        until("the policy lag", lambda: policy()["actors"] == 2)
        assert policy() == {"newest": 7, "actors": 2, "lag_max": 4, "lag_mean": 2.0}
        # A new version: both fall one further behind.
        pub.publish(8, b"weights")
        until("version 8", lambda: policy()["newest"] == 8)
        assert policy() == {"newest": 8, "actors": 2, "lag_max": 5, "lag_mean": 3.0}
        url = c.status()["daemon"]["metrics"]
        got, _ = samples(get(url)[1])
        x = (("experiment", "lag"),)
        assert got[("raed_policy_newest_version", x)] == 8
        assert got[("raed_policy_lag_max_versions", x)] == 5 and got[("raed_policy_lag_mean_versions", x)] == 3.0
        run = root / "tensorboard" / "lag"
        until("policy/lag_max 5 in TensorBoard", lambda: run.exists() and "policy/lag_max" in scalars_of(run).Tags()["scalars"]
              and scalars_of(run).Scalars("policy/lag_max")[-1].value == 5)
        acc = scalars_of(run)
        assert acc.Scalars("policy/newest_version")[-1].value == 8 and acc.Scalars("policy/lag_mean")[-1].value == 3.0
        for w in (behind, current, fixed):
            w.close()
    finally:
        d.stop()


def chromium():
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.fail("chromium is missing: ./scripts/setup.sh --test installs it")
    return exe


def dom(url, budget_ms=4000):
    """The page's DOM after its scripts ran, in headless Chromium."""
    out = subprocess.run([chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                          f"--virtual-time-budget={budget_ms}", "--dump-dom", url],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout


def cell(html, name, cls):
    """The text of a cell of an experiment's row in the dumped DOM."""
    row = html.split(f'data-name="{name}"', 1)[1].split("</tr>", 1)[0]
    return row.split(f'class="{cls}"', 1)[1].split(">", 1)[1].split("<", 1)[0]


def test_the_live_page_shows_experiments_counts_and_lineage_in_chromium(root):
    d = Daemon(root, "--http", "127.0.0.1:0")
    try:
        c = d.client()
        page = c.status()["daemon"]["http"]
        s = prior_and_replay(c)
        settle(c, "rae")
        ids = {a["name"]: a["id"] for a in c.archives()["archives"]}
        html = dom(page)
        st = status_json(root)
        e = next(e for e in st["experiments"] if e["name"] == "rae")
        assert 'data-name="rae"' in html, html[:2000]
        assert int(cell(html, "rae", "steps").replace(",", "")) == e["steps_ingested"]
        assert int(cell(html, "rae", "archived").replace(",", "")) == e["archived_steps"]
        # The lineage edge prior -> rae, drawn, and both archives catalogued.
        assert f'data-from="{ids["prior"]}" data-to="{ids["rae"]}"' in html
        assert f'id="archive-row-{ids["prior"]}"' in html and f'id="archive-row-{ids["rae"]}"' in html
        # A count rises while an actor writes.
        stop = threading.Event()

        def actor():
            # A client of its own: a client is used on the thread that made it.
            with raed.connect(root).writer("rae") as w:
                g = 20_000
                while not stop.is_set():
                    g = write_episodes(w, episodes=1, length=30, start=g)
                    time.sleep(0.02)

        t = threading.Thread(target=actor)
        t.start()
        try:
            steps = lambda: int(cell(dom(page, 2500), "rae", "steps").replace(",", ""))
            until("the page's step count to rise", lambda: steps() > e["steps_ingested"], seconds=60)
        finally:
            stop.set()
            t.join()
        s.close()
    finally:
        d.stop()


def test_archives_graph_draws_the_lineage_as_dot_and_svg(daemon):
    c = daemon.client()
    prior_and_replay(c).close()
    ids = {a["name"]: a["id"] for a in c.archives()["archives"]}
    graph = lambda f: subprocess.run([binary("raed"), "archives", "graph", "--root", str(daemon.root), "--format", f],
                                     check=True, capture_output=True, text=True).stdout
    dot = graph("dot")
    assert dot.startswith("digraph lineage {")
    assert f'"{ids["prior"]}" -> "{ids["rae"]}" [label="all, weight 1"];' in dot, dot
    svg = ET.fromstring(graph("svg"))
    ns = "{http://www.w3.org/2000/svg}"
    edges = [(g.get("data-from"), g.get("data-to")) for g in svg.iter(f"{ns}g") if g.get("class") == "edge"]
    assert edges == [(ids["prior"], ids["rae"])]
    nodes = {g.get("data-id"): g.get("data-state") for g in svg.iter(f"{ns}g") if g.get("class") == "node"}
    assert nodes == {ids["prior"]: "sealed", ids["rae"]: "open"}
    lineage = json.loads(graph("json"))
    assert [n["depth"] for n in lineage["nodes"]] == [0, 1]


def test_priorities_set_and_is_weights_reach_tensorboard_and_prometheus(root):
    d = Daemon(root, "--tb-every-ms", "200", "--metrics", "127.0.0.1:0")
    try:
        c = d.client()
        url = c.status()["daemon"]["metrics"]
        c.create_experiment("per", SCHEMA, ring_capacity=10_000)
        with c.writer("per") as w:
            write_episodes(w, episodes=4, length=30)
        s = c.stream("per", batch_size=32, n=1, selector="prioritized:alpha=1,beta=0.5", prefetch=1)
        for _ in range(6):
            b = s.next()
            # Every item's priority set to 5: the bucket [4, 8).
            s.update_priorities(b["source"], b["key"], np.full(32, 5.0, np.float32))
        s.next()  # carries the last update
        sid = str(s.info["id"])
        key = ("raed_stream_priorities_set_count", (("experiment", "per"), ("stream", sid)))
        until("the priorities applied", lambda: samples(get(url)[1])[0].get(key) == 6 * 32)
        got, _ = samples(get(url)[1])
        x = lambda name, **more: got[(name, tuple(sorted({"experiment": "per", "stream": sid, **more}.items())))]
        assert x("raed_stream_priorities_set_count") == 6 * 32
        assert x("raed_stream_priorities_set_bucket", le="0") == 0
        assert x("raed_stream_priorities_set_bucket", le="8") == 6 * 32
        assert x("raed_stream_priorities_set_sum") == 6 * 32 * 5.0
        # The normalised IS weights of every planned item: at most 1.
        n = x("raed_stream_is_weights_count")
        assert n >= 7 * 32 and x("raed_stream_is_weights_bucket", le="2") == n
        run = root / "tensorboard" / "per"

        def all_set():
            if not run.exists():
                return False
            acc = scalars_of(run)
            hs = acc.Histograms("priorities/set") if "priorities/set" in acc.Tags()["histograms"] else []
            return sum(h.histogram_value.num for h in hs) == 6 * 32
        until("the priorities set in TensorBoard", all_set)
        s.close()
    finally:
        d.stop()
    acc = scalars_of(run)
    set_ = acc.Histograms("priorities/set")
    assert sum(h.histogram_value.num for h in set_) == 6 * 32
    assert all(h.histogram_value.min == h.histogram_value.max == 6.0 for h in set_ if h.histogram_value.num)
    weights = acc.Histograms("priorities/is_weights")
    assert sum(h.histogram_value.num for h in weights) >= 7 * 32
    assert all(0 < h.histogram_value.min and h.histogram_value.max <= 1.5 for h in weights if h.histogram_value.num)
