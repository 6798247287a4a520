"""Load time and size of a run's, diagnosis's or grid's page in headless Chromium.

    python benchmarks/page_load.py DIR [--repeats 5]

Writes the page (python -m pirem.report DIR), opens it --repeats times in Debian's headless
Chromium, and prints the median of the page's own load time (performance.now() at the load
event, the page's data-load-ms), the wall time of each Chromium process, the page's check
(every image decoded, every video's metadata loaded) and the sizes: the page and the videos
beside it. Issue 37's target: <= 1 s and <= 5 MB for a 10-rollout cart-pole run with a video.
"""
import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from pirem import report  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dir")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        sys.exit("no chromium on PATH (apt-get install chromium)")
    report.main([args.dir])
    page = os.path.join(args.dir, "report.html" if os.path.isfile(os.path.join(args.dir, "report.json"))
                        else "index.html")
    loads, walls, checks = [], [], set()
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        dom = subprocess.run([chromium, "--headless=new", "--no-sandbox", "--disable-gpu", "--dump-dom",
                              "file://" + os.path.abspath(page)], capture_output=True, text=True, timeout=120).stdout
        walls.append(time.perf_counter() - t0)
        head = re.search(r"<html[^>]*>", dom).group(0)
        loads.append(int(re.search(r'data-load-ms="(\d+)"', head).group(1)))
        checks.add(re.search(r'data-check="([^"]*)"', head).group(1))
    videos = re.findall(r'<video[^>]*src="([^"]+)"', open(page).read())
    sizes = [os.path.getsize(os.path.join(args.dir, v)) for v in videos]
    print(f"{page}: load {statistics.median(loads)} ms median of {args.repeats} ({min(loads)}-{max(loads)}); "
          f"chromium process {statistics.median(walls):.2f} s median; check {', '.join(sorted(checks))}; "
          f"page {os.path.getsize(page) / 1e6:.2f} MB + {len(videos)} video(s) {sum(sizes) / 1e6:.2f} MB = "
          f"{(os.path.getsize(page) + sum(sizes)) / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
