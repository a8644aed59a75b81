#!/usr/bin/env python3
"""Reads the wrk outputs and peer numbers of bench/serve.sh and prints the comparison.

Usage: serve_report.py DIR   (DIR holds <name>.wrk files, peer.txt, rss.txt)
"""
import glob
import json
import os
import re
import sys

UNITS = {"us": 1e-3, "ms": 1.0, "s": 1e3, "m": 60e3}


def parse(path):
    text = open(path).read()
    out = {"rps": float(re.search(r"Requests/sec:\s+([\d.]+)", text).group(1))}
    for pct in ("50", "99"):
        m = re.search(rf"^\s+{pct}(?:\.000)?%\s+([\d.]+)(us|ms|s|m)\s*$", text, re.M)
        out[f"p{pct}_ms"] = float(m.group(1)) * UNITS[m.group(2)] if m else float("nan")
    m = re.search(r"Non-2xx or 3xx responses:\s+(\d+)", text)
    out["non2xx"] = int(m.group(1)) if m else 0
    m = re.search(r"Socket errors: connect (\d+), read (\d+), write (\d+), timeout (\d+)", text)
    out["socket_errors"] = sum(int(x) for x in m.groups()) if m else 0
    m = re.search(r"(\d+) requests in", text)
    out["requests"] = int(m.group(1)) if m else 0
    return out


def main(d):
    res = {}
    rounds = sorted(glob.glob(f"{d}/constant-*.wrk"))
    if rounds:  # PARTS without "region" leaves none
        consts = [parse(p) for p in rounds]
        regions = [parse(p.replace("constant-", "region-")) for p in rounds]
        ratios = [r["rps"] / c["rps"] for c, r in zip(consts, regions)]
        print(f"== GET /v1/region vs a bare axum route returning a constant (64 connections, {len(rounds)} alternating rounds)")
        for i, (c, r) in enumerate(zip(consts, regions)):
            print(f"  round {i + 1}: constant {c['rps']:9.0f} req/s, /v1/region {r['rps']:9.0f} req/s, ratio {ratios[i]:.3f}")
        median = lambda xs: sorted(xs)[len(xs) // 2]
        m = sorted(range(len(ratios)), key=lambda i: ratios[i])[len(ratios) // 2]
        const, region = consts[m], regions[m]
        res["constant"], res["region"], res["region_ratios"] = const, region, ratios
        for name, r in (("bare constant route", const), ("GET /v1/region", region)):
            print(f"  median round, {name:20s} {r['rps']:9.0f} req/s  p50 {r['p50_ms']:7.3f} ms  p99 {r['p99_ms']:7.3f} ms")
        errors = sum(x["non2xx"] + x["socket_errors"] for x in consts + regions)
        res["region_ratio"] = median(ratios)
        print(f"  ratio /v1/region / constant (median): {median(ratios):.3f}  (target >= 0.8); errors in all rounds: {errors}")
        if os.path.exists(f"{d}/clk_tck"):
            tck = float(open(f"{d}/clk_tck").read())
            for name, runs in (("bare constant route", consts), ("GET /v1/region", regions)):
                kind = "constant" if runs is consts else "region"
                us = [float(open(f"{d}/{kind}-{i + 1}.cpu").read()) / tck / max(x["requests"], 1) * 1e6
                      for i, x in enumerate(runs) if os.path.exists(f"{d}/{kind}-{i + 1}.cpu")]
                if us:
                    res[f"{kind}_server_cpu_us"] = us
                    print(f"  server CPU per request, {name:20s} median {median(us):6.2f} us  (rounds: {', '.join(f'{u:.2f}' for u in us)})")

    peer = None
    if os.path.exists(f"{d}/peer.txt"):
        peer = float(open(f"{d}/peer.txt").read().strip())
        res["peer_frames_per_s"] = peer
    print("== POST /v1/waypoints (one JPEG frame per request) vs the pseudo-labeller's batch throughput")
    if peer:
        print(f"  anyd pseudolabel run (batch, same models): {peer:8.1f} frames/s")
    for c in (1, 8, 32):
        p = f"{d}/waypoints-{c}.wrk"
        if not os.path.exists(p):
            continue
        r = parse(p)
        res[f"waypoints_{c}"] = r
        ratio = f"  ratio {r['rps'] / peer:.3f}" if peer else ""
        print(f"  {c:2d} clients: {r['rps']:8.1f} frames/s  p50 {r['p50_ms']:8.2f} ms  p99 {r['p99_ms']:8.2f} ms  errors {r['non2xx'] + r['socket_errors']}{ratio}")
    if peer and "waypoints_32" in res:
        print(f"  ratio at 32 clients: {res['waypoints_32']['rps'] / peer:.3f}  (target >= 0.7)")
    if os.path.exists(f"{d}/rss.txt"):
        start, end, secs = open(f"{d}/rss.txt").read().split()
        res["rss_kib"] = [int(start), int(end)]
        print(f"== RSS over {secs} s of load: start {int(start) / 1024:.1f} MiB, end {int(end) / 1024:.1f} MiB")
        for name in ("soak-region", "soak-waypoints"):
            p = f"{d}/{name}.wrk"
            if os.path.exists(p):
                r = parse(p)
                res[name] = r
                print(f"  {name:15s} {r['requests']:9d} requests, {r['rps']:9.1f} req/s, p99 {r['p99_ms']:8.2f} ms, errors {r['non2xx'] + r['socket_errors']}")
    json.dump(res, open(f"{d}/summary.json", "w"), indent=2)


if __name__ == "__main__":
    main(sys.argv[1])
