#!/usr/bin/env python3
"""Shard figures on this machine (docs/measurements/*-shards.md).

  python3 scripts/shards_bench.py [--skyfix target/release/skyfix] [--out DIR]

1. Workers: a 4-shard plan of the NAIP 2014 scene (default model) built shard by shard
   with 1 worker on 1 core, then 2 workers on 1 core each (taskset), then 1 worker on all
   cores: wall seconds of each, tiles per second, speed-up.
2. Fan-out: the same scene planned as 1, 4, 9 and 16 shards (a coarser grid), each
   catalogued; the median wall time of `near` through the catalog (a radius on a shard
   corner, and --k), of `info` (opens every shard) and of `search --image` (fans out over
   every shard), against the single gallery.
Prints a Markdown table per part.
"""
import argparse
import json
import os
import statistics
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
NAIP = ROOT.parent / "shared/data/naip_nd/m_4709963_se_14_1_20140720.tif"
ALL = f"0-{max(os.sched_getaffinity(0))}"
GRID = ["--zoom", "15", "--tile-px", "64", "--out-px", "32", "--scales", "1"]


def run(cmd, cpus=None):
    if cpus is not None:
        cmd = ["taskset", "-c", cpus] + cmd
    return subprocess.run(cmd, check=True, capture_output=True, text=True).stdout


def plan(sky, out, spacing, shard_km):
    p = out / f"plan-{spacing}-{shard_km}.json"
    if not p.exists():
        run([sky, "plan", "--mosaic", f"{NAIP}@2014", "--model", "default", "--spacing-m",
             str(spacing), "--shard-km", str(shard_km), "-o", str(p)] + GRID)
    return p, len(json.loads(p.read_text())["shards"])


def build(sky, p, k, db, cpus):
    db.unlink(missing_ok=True)
    args = [sky, "build", "--plan", str(p), "--db", str(db), "-q"]
    if k is not None:
        args += ["--shard", str(k)]
    return subprocess.Popen(["taskset", "-c", cpus] + args)


def workers(sky, out):
    p, n = plan(sky, out, 100, 2.4)
    ncpu = len(os.sched_getaffinity(0))
    rows = []
    for name, lanes in [("1 worker, 1 core", ["0"]),
                        ("2 workers, 1 core each", ["0", "1"]),
                        (f"1 worker, {ncpu} cores", [f"0-{ncpu - 1}"])]:
        d = out / name.replace(" ", "_").replace(",", "")
        d.mkdir(exist_ok=True)
        t0 = time.monotonic()
        queue = list(range(n))
        while queue:
            batch = []
            for cpus in lanes[:len(queue)]:
                k = queue.pop(0)
                batch.append(build(sky, p, k, d / f"{k}.sqlite", cpus))
            for b in batch:
                assert b.wait() == 0
        wall = time.monotonic() - t0
        tiles = sum(json.loads(run([sky, "info", "--db", str(f), "--json"]))["tiles"]
                    for f in d.glob("*.sqlite"))
        rows.append((name, wall, tiles))
    print("| workers | wall s | tiles built | tiles/s | speed-up |\n|---|---|---|---|---|")
    for name, wall, tiles in rows:
        print(f"| {name} | {wall:.1f} | {tiles} | {tiles / wall:.1f} | {rows[0][1] / wall:.2f} |")


def median_s(cmd, reps=31):
    ts = []
    for _ in range(reps):
        t0 = time.monotonic()
        run(cmd)
        ts.append(time.monotonic() - t0)
    return statistics.median(ts) * 1000


def fanout(sky, out):
    full = None
    print(f"\nprocess start (skyfix --version): {median_s([sky, '--version']):.1f} ms")
    print("\n| shards | tiles | near --radius-m 450, ms | near --k 7, ms | info, ms "
          "| search --image --k 10, ms |")
    print("|---|---|---|---|---|---|")
    for km in [9.6, 2.4, 1.6, 1.2]:
        p, n = plan(sky, out, 400, km)
        d = out / f"fan-{km}"
        d.mkdir(exist_ok=True)
        dbs = [d / f"{k}.sqlite" for k in range(n)]
        for k, db in enumerate(dbs):
            if not db.exists():
                assert build(sky, p, k, db, ALL).wait() == 0
        cat = d / "region.catalog"
        c = json.loads(run([sky, "catalog", "--force", "--json", "-o", str(cat)]
                           + [str(x) for x in dbs]))
        if full is None:
            full = out / "fan-full.sqlite"
            if not full.exists():
                assert build(sky, p, None, full, ALL).wait() == 0
            q = out / "query.png"  # a tile of the gallery as the query photo
            run([sky, "tile", "--db", str(full), "--id", "40", "-o", str(q)])
            row(sky, full, "1 (the gallery)", c, q)
        row(sky, cat, str(n), c, q)


def row(sky, db, label, c, q):
    # A point on a corner of the 2 x 2 plan's shards: the scene's centre.
    b = c["shards"][0]["bbox"]
    lat, lon = (b["min_lat"] + b["max_lat"]) / 2, (b["min_lon"] + b["max_lon"]) / 2
    if len(c["shards"]) > 1:
        allb = [s["bbox"] for s in c["shards"]]
        lat = (min(x["min_lat"] for x in allb) + max(x["max_lat"] for x in allb)) / 2
        lon = (min(x["min_lon"] for x in allb) + max(x["max_lon"] for x in allb)) / 2
    near = [sky, "near", "--db", str(db), "--lat", str(lat), "--lon", str(lon)]
    r = median_s(near + ["--radius-m", "450"])
    k = median_s(near + ["--k", "7"])
    i = median_s([sky, "info", "--db", str(db)])
    se = median_s([sky, "search", "--db", str(db), "--image", str(q), "--k", "10"])
    print(f"| {label} | {c['tiles']} | {r:.1f} | {k:.1f} | {i:.1f} | {se:.1f} |")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--skyfix", default=str(ROOT / "target/release/skyfix"))
    ap.add_argument("--out", default=str(ROOT / "target/shards-bench"))
    ap.add_argument("--part", choices=["all", "workers", "fanout"], default="all")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    if a.part in ("all", "workers"):
        workers(a.skyfix, out)
    if a.part in ("all", "fanout"):
        fanout(a.skyfix, out)


if __name__ == "__main__":
    main()
