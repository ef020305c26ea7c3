#!/usr/bin/env python3
"""Screenshots a running dashboard once its run has gone on for a while, and prints the
averaged-reward curve it shows (from /api/v1/history) in tenths of the run, so the
picture and the numbers go together. Made for docs/dashboard-n100.png:

    target/release/netmarl up --n 100 --sessions shared --fresh --data-dir /tmp/n100 &
    scripts/dashboard-screenshot.py --url http://127.0.0.1:18000 --rounds 20000 --out docs/dashboard-n100.png
"""
import argparse
import json
import os
import sys
import time
import urllib.request

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "py"))
from dashboard_browser import headless_chromium  # noqa: E402


def get(url):
    with urllib.request.urlopen(url, timeout=5) as r:
        return json.load(r)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", default="http://127.0.0.1:18000")
    p.add_argument("--rounds", type=int, default=20000, help="wait until the run reaches this round")
    p.add_argument("--timeout", type=float, default=1800, help="give up after this many seconds")
    p.add_argument("--out", required=True)
    args = p.parse_args()
    start, last = time.time(), -1
    while True:
        try:
            rnd = get(args.url + "/api/v1/run").get("round") or 0
        except OSError as e:
            rnd = None
            print(f"waiting for the dashboard: {e}", file=sys.stderr)
        if rnd is not None and rnd >= args.rounds:
            break
        if time.time() - start > args.timeout:
            sys.exit(f"FAIL: the run reached round {rnd} of {args.rounds} in {args.timeout:.0f} s")
        if rnd is not None and rnd // 2000 != last // 2000:
            print(f"round {rnd} ({time.time() - start:.0f} s)", file=sys.stderr)
            last = rnd
        time.sleep(2)
    hist = get(args.url + "/api/v1/history?series=reward_running,reward_window&points=10")
    for s in hist["series"]:
        pts = ", ".join(f"{v:.3f}" for _, v in s["points"])
        print(f"{s['name']} in tenths of rounds 0..{rnd}: {pts}")
    driver = headless_chromium("1400,1500")
    try:
        driver.get(args.url + "/")
        deadline = time.time() + 60
        while int(driver.find_element("id", "plot-reward").get_attribute("data-points") or 0) == 0:
            if time.time() > deadline:
                sys.exit("FAIL: the reward plot drew no data in 60 s")
            time.sleep(1)
        time.sleep(2)
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        driver.save_screenshot(args.out)
        print(f"screenshot {args.out} at round {rnd}")
    finally:
        driver.quit()


if __name__ == "__main__":
    main()
