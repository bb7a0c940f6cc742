"""The dashboard in a real headless Chromium (issue 13), driven by Playwright.

Run by tests/dashboard_browser.rs against a live server that holds a simulated drive and a
dataset of it; the arguments name them. Checks, in order:

- the page asks for a token (auth is on), refuses a wrong one in words, takes the right one;
- the fleet page lists the recording; a file chosen in the upload box is uploaded with a
  progress bar and then listed;
- the jobs page's form starts a pipeline on the dataset; its page shows the progress moving
  (over the job's event stream), then its stages and `succeeded`;
- the model page draws the segmentation model's training curves and names its lineage;
- the clustering page plays a clip and saves a cluster's name and cost, which the map's legend
  then shows and starts its route costs from; a dot of its embedding scatter, hovered, names
  its clip and, clicked, shows that clip's terrain patch and spectrogram and plays it; each
  cluster's gallery of terrain patches loads;
- the fleet page shows the clustered recording's class shares in the clusters' colors and names;
- the map draws its drive's trajectory;
- two clicks on the map draw a route whose cost is the one `POST /v1/routes` gives for the
  same ends and costs;
- the recording page shows the camera frame, the bird's-eye view with the mask, the
  spectrogram and the clip clusters at the scrubber's time, follows the scrubber, and plays the
  clip's sound;
- a token without the `read` scope sees the 403 in words, and the pages hide what it may not do;
- no page logs a console error or throws (the 403 page's own failed request aside);
- with 100 more recordings uploaded, the fleet page draws its first page of rows and pages on;
  how long that takes (median of 5 reloads, and the service's part of it) is printed, a
  measurement for docs/benchmarks.md, not asserted: a timed test fails on a busy machine.

Screenshots of every page go to --screenshots (docs/img/ when refreshed by hand). Uses the
system's Chromium (Debian's `chromium`); never downloads a browser.
"""

import argparse
import io
import json
import math
import os
import tarfile
import sys
import time
import urllib.request
from pathlib import Path

from playwright.sync_api import sync_playwright

VIEWPORT = {"width": 1360, "height": 900}
# Expressions go to the page as functions: a string the page evaluates would break its
# Content-Security-Policy (no 'unsafe-eval'), as it should.


def parse_args():
    p = argparse.ArgumentParser()
    p.add_argument("--url", required=True)
    p.add_argument("--token", required=True)
    p.add_argument("--recording", required=True)
    p.add_argument("--dataset", required=True)
    p.add_argument("--params", required=True, help="the pipeline's parameters, JSON")
    p.add_argument("--upload", required=True, help="a bundle archive to upload through the page")
    p.add_argument("--chromium", required=True)
    p.add_argument("--screenshots", required=True)
    p.add_argument("--job-timeout", type=float, default=600.0)
    return p.parse_args()


def post_json(url, token, path, body):
    request = urllib.request.Request(
        url + path,
        data=json.dumps(body).encode(),
        headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"},
        method="POST",
    )
    with urllib.request.urlopen(request, timeout=60) as response:
        return json.load(response)


class Console:
    """Every console error and uncaught exception of every page."""

    def __init__(self):
        self.errors = []

    def watch(self, page, name):
        page.on("console", lambda m: m.type == "error" and self.errors.append(f"{name}: console: {m.text} ({m.location})"))
        page.on("pageerror", lambda e: self.errors.append(f"{name}: uncaught: {e}"))


def step(message):
    print(f"[{time.strftime('%H:%M:%S')}] {message}", flush=True)


def sign_in(page, token):
    # A wrong token first: the dialog must say so in words, then take the right one.
    page.wait_for_selector("#token-dialog[open]")
    page.fill("#token-input", "not-a-token")
    page.click("#token-form button[type=submit]")
    page.wait_for_selector("#token-error:not([hidden])")
    refused = page.inner_text("#token-error")
    assert "did not accept" in refused, refused
    page.fill("#token-input", token)
    page.click("#token-form button[type=submit]")
    page.wait_for_selector("#token-dialog:not([open])", state="attached")


def check_fleet(page, args, shots):
    page.wait_for_selector(f"tr[data-recording='{args.recording}']")
    row = page.inner_text(f"tr[data-recording='{args.recording}']")
    assert "sim" in row or row.strip(), row
    step("fleet lists the recording")
    # Upload through the page: the same code path a drop takes, with its progress bar.
    page.set_input_files("input[type=file]", args.upload)
    page.wait_for_selector(".progress.ok", timeout=60_000)
    status = page.inner_text(".dropzone ~ p.hint")
    assert "Stored" in status, status
    page.wait_for_function("() => document.querySelectorAll('tr[data-recording]').length >= 2")
    step(f"upload stored: {status}")


def start_pipeline(page, args, shots):
    page.goto(f"{args.url}/#/jobs?dataset={args.dataset}")
    page.wait_for_selector("#start-job")
    assert page.input_value("#start-job select[name=dataset_id]") == args.dataset
    page.select_option("#start-job select[name=kind]", "pipeline")
    page.fill("#start-job textarea[name=params]", json.dumps(json.loads(args.params), indent=2))
    page.screenshot(path=str(shots / "dashboard-jobs.png"), full_page=True)
    page.click("#start-job button[type=submit]")
    page.wait_for_url("**/#/jobs/*")
    job = page.url.rsplit("/", 1)[-1]
    step(f"started pipeline {job} from the form")
    return job


def check_job(page, args, shots, job):
    page.wait_for_selector("#job-progress")
    seen = set()
    shot_taken = False
    deadline = time.time() + args.job_timeout
    while time.time() < deadline:
        status = page.inner_text("#job-detail .badge")
        seen.add(page.get_attribute("#job-progress", "aria-valuenow"))
        if status == "running" and len(seen) >= 2 and not shot_taken and page.query_selector("#stages"):
            page.screenshot(path=str(shots / "dashboard-job-running.png"), full_page=True)
            shot_taken = True
        if status in ("succeeded", "failed", "cancelled"):
            break
        time.sleep(0.25)
    assert status == "succeeded", f"pipeline ended {status}: {page.inner_text('#job-detail')}"
    assert len(seen - {"0", "100"}) >= 1, f"no progress between 0 and 100 was shown: {sorted(seen)}"
    step(f"job page showed progress {sorted(seen, key=int)} and succeeded")
    page.wait_for_selector("#stages tbody tr")
    page.wait_for_selector("#open-map")
    assert page.query_selector_all("#stages .badge.succeeded"), "no succeeded stage listed"
    page.screenshot(path=str(shots / "dashboard-job.png"), full_page=True)
    if not shot_taken:
        step("warning: the pipeline ran too fast for a screenshot while running")


def get_json(url, token, path):
    request = urllib.request.Request(url + path, headers={"Authorization": f"Bearer {token}"})
    with urllib.request.urlopen(request, timeout=60) as response:
        return json.load(response)


def check_k_choice(page, args, shots):
    """A `cluster` job that leaves K to the data, on the page's dataset: its clustering page
    plots the criterion's curve and marks the K it chose, which is the clustering's."""
    job = post_json(args.url, args.token, "/v1/jobs", {"kind": "cluster", "dataset_id": args.dataset, "params": {"num_classes": "auto"}})["id"]
    deadline = time.time() + args.job_timeout
    while (done := get_json(args.url, args.token, f"/v1/jobs/{job}"))["status"] in ("queued", "running"):
        assert time.time() < deadline, done
        time.sleep(0.2)
    assert done["status"] == "succeeded", done
    clustering = done["result"]["clustering_id"]
    stored = get_json(args.url, args.token, f"/v1/clusterings/{clustering}")
    choice = stored["metrics"]["k_choice"]
    assert choice["chosen"] == stored["num_classes"], stored
    page.goto(f"{args.url}/#/clusterings/{clustering}")
    page.wait_for_selector("#k-choice svg")
    heading = page.inner_text("#k-choice h2")
    assert heading.startswith(f"K = {stored['num_classes']},"), heading
    dots = page.query_selector_all("#k-choice circle.dot")
    assert len(dots) == len(choice["curve"]), (len(dots), choice)
    marked = page.text_content("#k-choice circle.mark title")
    assert marked.startswith(f"K {choice['chosen']}:"), marked
    page.locator("#k-choice").screenshot(path=str(shots / "dashboard-k-choice.png"))
    step(f"clustering with K left to the data: the page plots the {choice['criterion']} curve over K = 2..{choice['curve'][-1]['k']} and marks K = {choice['chosen']}")


def check_clustering(page, args, shots, job):
    page.goto(f"{args.url}/#/jobs/{job}")
    page.click("#open-clustering")
    page.wait_for_selector(".cluster .clip-play")
    clustering = page.url.rsplit("/", 1)[-1]
    page.click(".cluster .clip-play")
    page.wait_for_function("() => document.getElementById('cluster-audio').currentTime > 0", timeout=10_000)
    page.wait_for_selector(".clip.playing")
    page.fill(".cluster[data-cluster='0'] input[type=text]", "grass")
    page.fill(".cluster[data-cluster='0'] input.cost", "4")
    page.click("#save-names")
    page.wait_for_selector("#names-status .notice")
    stored = get_json(args.url, args.token, f"/v1/clusterings/{clustering}")
    assert stored["names"][0] == "grass", stored
    assert stored["costs"]["0"] == 4.0 and stored["costs"]["unknown"] == 10.0, stored
    step(f"clustering page played a clip and saved cluster 0's name and cost: {stored['names']}, {stored['costs']}")
    check_scatter(page, args, clustering)
    check_gallery(page)
    page.evaluate("() => document.querySelectorAll('audio').forEach((a) => a.pause())")
    page.screenshot(path=str(shots / "dashboard-clustering.png"), full_page=True)
    return clustering


def check_scatter(page, args, clustering):
    """Hover a dot that has a patch: the tooltip names its clip; click it: its patch and
    spectrogram load and its sound plays."""
    points = get_json(args.url, args.token, f"/v1/clusterings/{clustering}/points")
    assert points["items"], points
    canvas = page.locator("#scatter-canvas")
    canvas.scroll_into_view_if_needed()
    page.wait_for_function("() => document.getElementById('scatter-canvas').dataset.sx")
    box = canvas.bounding_box()
    d = page.evaluate("() => ({ ...document.getElementById('scatter-canvas').dataset })")
    on_screen = lambda p: (box["x"] + float(d["x0"]) + float(d["sx"]) * p["x"],
                           box["y"] + float(d["y0"]) + float(d["sy"]) * p["y"])
    # The dot with a patch farthest from any other: the tip names the dot nearest the mouse,
    # and a barely trained embedding can put two clips on one pixel.
    def clearance(p):
        px, py = on_screen(p)
        return min((math.dist((px, py), on_screen(q)) for q in points["items"] if q is not p),
                   default=math.inf)
    with_patch = [p for p in points["items"] if p["patch"]]
    assert with_patch, "no clip of the clustering has a terrain patch"
    target = max(with_patch, key=clearance)
    x, y = on_screen(target)
    page.mouse.move(x, y)
    page.wait_for_selector("#scatter-tip:not([hidden])")
    tip = page.evaluate("() => ({ ...document.getElementById('scatter-tip').dataset })")
    assert tip == {"recording": target["recording_id"], "clip": str(target["clip_index"])}, (tip, target)
    page.mouse.click(x, y)
    page.wait_for_selector(f"#point-detail[data-clip='{target['clip_index']}']")
    loaded(page, "#point-patch")
    loaded(page, "#point-spectrogram")
    page.wait_for_function("() => document.getElementById('point-audio').currentTime > 0", timeout=10_000)
    side = page.evaluate("() => document.getElementById('point-patch').naturalWidth")
    step(f"scatter: clip {target['clip_index']} hovered and clicked; its {side} px patch shown and its sound played ({len(points['items'])} points)")


def check_gallery(page):
    """Every cluster with patches has a gallery; its first patch loads once in view."""
    galleries = page.query_selector_all(".cluster .gallery")
    assert galleries, "no cluster shows a gallery of patches"
    first = page.locator(".cluster .gallery img.patch").first
    first.scroll_into_view_if_needed()
    page.wait_for_function("() => [...document.querySelectorAll('.gallery img.patch')].some((i) => i.complete && i.naturalWidth > 0)")
    shown = page.evaluate("() => [...document.querySelectorAll('.gallery img.patch')].filter((i) => i.naturalWidth > 0).length")
    total = len(page.query_selector_all(".gallery img.patch"))
    step(f"galleries: {len(galleries)} clusters, {shown} of {total} patches loaded so far (lazily)")


def check_fleet_shares(page, args, shots, clustering):
    """The clustered drive shows its clips' shares of the clusters, by name."""
    page.goto(f"{args.url}/#/fleet")
    cell = f"tr[data-recording='{args.recording}'] .shares-cell"
    page.wait_for_selector(cell)
    assert page.get_attribute(cell, "data-clustering") == clustering
    title = page.get_attribute(cell, "title")
    assert "grass" in title, f"the shares do not name cluster 0: {title}"
    parts = page.query_selector_all(f"{cell} .shares > span")
    widths = sum(float(p.evaluate("(e) => parseFloat(e.style.width)")) for p in parts)
    assert parts and abs(widths - 100) < 0.5, f"the shares' bar is {widths} % wide"
    step(f"fleet shows the drive's class shares: {title.splitlines()}")
    page.screenshot(path=str(shots / "dashboard-fleet.png"), full_page=True)


def bundle_variant(bundle, k):
    """The tar bundle with its manifest's robot id changed: another recording (another hash)."""
    source = tarfile.open(fileobj=io.BytesIO(bundle))
    out = io.BytesIO()
    with tarfile.open(fileobj=out, mode="w") as tar:
        for member in source.getmembers():
            data = source.extractfile(member).read() if member.isfile() else None
            if member.name.endswith("recording.json"):
                manifest = json.loads(data)
                manifest["robot_id"] = f"fleet-load-{k:03d}"
                data = json.dumps(manifest).encode()
                member.size = len(data)
            tar.addfile(member, io.BytesIO(data) if data is not None else None)
    return out.getvalue()


def measure_fleet(page, args, extra=100, loads=5):
    """Uploads `extra` small recordings, then loads the fleet page `loads` times and prints
    the time from the navigation's start to its first page of rows drawn."""
    bundle = Path(args.upload).read_bytes()
    for k in range(extra):
        request = urllib.request.Request(
            args.url + "/v1/recordings",
            data=bundle_variant(bundle, k),
            headers={"Authorization": f"Bearer {args.token}", "Content-Type": "application/x-tar"},
            method="POST",
        )
        with urllib.request.urlopen(request, timeout=60) as response:
            assert response.status == 201, response.status
    total = 0
    cursor = ""
    while True:
        page_of = get_json(args.url, args.token, f"/v1/recordings?limit=500{cursor}")
        total += len(page_of["items"])
        if not page_of.get("next"):
            break
        cursor = f"&cursor={page_of['next']}"
    runs = []
    page.goto(f"{args.url}/#/fleet")
    for _ in range(loads):
        page.reload()
        page.wait_for_function("() => document.querySelectorAll('#recordings tr[data-recording]').length >= 20 && document.querySelector('#datasets tbody tr')", polling="raf")
        runs.append(page.evaluate(FLEET_TIMING))
    assert not page.is_disabled("#recordings .pager button:last-child"), "no next page with 100+ recordings"
    median = {key: sorted(r[key] for r in runs)[len(runs) // 2] for key in runs[0]}
    drawn = sorted(r["drawn"] for r in runs)
    with open("/proc/loadavg") as f:
        load = float(f.read().split()[0])
    cores = os.cpu_count() or 1
    step(
        f"fleet page with {total} recordings: first page drawn {median['drawn']:.0f} ms after navigation "
        f"(median of {loads}; {drawn[0]:.0f}-{drawn[-1]:.0f} ms; load average {load:.1f} on {cores} cores); medians: "
        f"DOMContentLoaded {median['dom']:.0f} ms, recordings asked at {median['asked']:.0f} ms and answered in {median['answer']:.0f} ms"
    )


# Where a fleet page load's time goes, from the page's own performance entries (ms since the
# navigation began): the rows drawn, DOMContentLoaded, and the recordings page asked for and
# how long its answer took.
FLEET_TIMING = """() => {
    const nav = performance.getEntriesByType('navigation')[0];
    const list = performance.getEntriesByType('resource').find((e) => e.name.includes('/v1/recordings?'));
    return { drawn: performance.now(), dom: nav.domContentLoadedEventEnd, asked: list.startTime, answer: list.responseEnd - list.startTime };
}"""


def check_model(page, args, shots, job):
    page.goto(f"{args.url}/#/jobs/{job}")
    page.click("#open-model")
    page.wait_for_selector("#curves .plot svg path.series")
    series = [f.get_attribute("data-series") for f in page.query_selector_all("#curves .plot")]
    assert "loss" in series, series
    page.wait_for_selector("a[href^='#/clusterings/']")
    step(f"model page plots {series}")
    page.screenshot(path=str(shots / "dashboard-model.png"), full_page=True)


def check_map(page, args, shots, job):
    page.goto(f"{args.url}/#/jobs/{job}")
    page.click("#open-map")
    page.wait_for_selector("#map-canvas")
    map_id = page.url.rsplit("/", 1)[-1]
    box = page.locator("#map-canvas").bounding_box()
    # Two clicks a fair way apart inside the map: the route between them always exists
    # (unknown cells cost 10, none is impassable by default).
    page.mouse.click(box["x"] + box["width"] * 0.2, box["y"] + box["height"] * 0.25)
    page.mouse.click(box["x"] + box["width"] * 0.8, box["y"] + box["height"] * 0.7)
    page.wait_for_selector("#route-cost")
    legend = page.inner_text("#legend")
    assert "grass" in legend, f"the map's legend lacks the cluster's name: {legend}"
    assert page.input_value("#legend input[data-cost-key='0']") == "4", "the map did not start from the clustering's costs"
    route = page.locator("#route")
    start = json.loads(route.get_attribute("data-start"))
    goal = json.loads(route.get_attribute("data-goal"))
    costs = {}
    for el in page.query_selector_all("#legend input[data-cost-key]"):
        value = el.input_value()
        costs[el.get_attribute("data-cost-key")] = None if value == "" else float(value)
    shown = float(page.get_attribute("#route-cost", "data-cost"))
    expected = post_json(args.url, args.token, "/v1/routes", {"map_id": map_id, "start": start, "goal": goal, "costs": costs})
    assert abs(shown - expected["cost"]) <= 1e-9 * max(1.0, expected["cost"]), (shown, expected["cost"])
    # The shortest route, priced by the page at the same costs, is never cheaper: the terrain
    # route is optimal (and the page's pricing follows the contract's rule).
    shortest = float(page.get_attribute("#shortest-cost", "data-cost"))
    assert shortest >= shown - 1e-9, (shortest, shown)
    assert float(page.get_attribute("#shortest-length", "data-length")) <= float(page.get_attribute("#route-length", "data-length")) + 1e-9
    step(f"map route cost {shown:.3f} matches POST /v1/routes; the shortest route costs {shortest:.3f}")
    assert page.is_checked("#trajectory-toggle"), "the drive's trajectory is not drawn"
    page.check("#confidence-toggle")
    page.screenshot(path=str(shots / "dashboard-map-confidence.png"), full_page=True)
    page.uncheck("#confidence-toggle")
    page.screenshot(path=str(shots / "dashboard-map.png"), full_page=True)
    page.goto(f"{args.url}/#/maps")
    page.wait_for_selector("tr.clickable")
    page.screenshot(path=str(shots / "dashboard-maps.png"), full_page=True)


def loaded(page, selector):
    """An <img> whose picture arrived and decoded."""
    page.wait_for_function(f"() => {{ const i = document.querySelector({json.dumps(selector)}); return i && i.complete && i.naturalWidth > 0; }}")


def bev_with_mask(page):
    """The bird's-eye view of the frame the camera panel names, with the model's mask over it
    (a debug build predicts slowly: up to a minute)."""
    page.wait_for_function(
        """() => {
            const bev = document.getElementById('bev');
            const hint = document.querySelector('.view-panel .hint').innerText;
            return ['drawn', 'failed'].includes(bev.dataset.mask) && hint.startsWith(`frame ${bev.dataset.frame} `);
        }""",
        timeout=60_000,
    )
    state = page.evaluate("document.getElementById('bev').dataset.mask")
    assert state == "drawn", page.inner_text("#bev + .hint")


def check_recording(page, args, shots):
    page.goto(f"{args.url}/#/fleet")
    page.click(f"tr[data-recording='{args.recording}'] a")
    page.wait_for_url(f"**/#/recordings/{args.recording}")
    loaded(page, "#camera")
    loaded(page, "#spectrogram")
    bev_with_mask(page)
    page.wait_for_function("() => document.getElementById('clip-audio').readyState >= 1")
    duration = page.evaluate("document.getElementById('clip-audio').duration")
    assert abs(duration - 0.5) < 0.01, f"the clip's sound lasts {duration} s"
    assert page.query_selector_all(".strip-legend .chip"), "no cluster legend on the strip"
    first = page.inner_text("#clock")
    # Scrub to three quarters of the drive: the frame and the clip follow.
    page.evaluate("""() => {
        const s = document.getElementById('scrubber');
        s.value = Number(s.min) + 0.75 * (Number(s.max) - Number(s.min));
        s.dispatchEvent(new Event('input'));
    }""")
    page.wait_for_function(f"() => document.getElementById('clock').innerText !== {json.dumps(first)}")
    page.wait_for_function("() => document.querySelector('.view-panel .hint').innerText.match(/frame [1-9]/)")
    loaded(page, "#camera")
    bev_with_mask(page)
    page.wait_for_function("() => document.getElementById('clip-audio').readyState >= 1")
    page.click("#play-drive")
    page.wait_for_function("() => document.getElementById('clip-audio').currentTime > 0", timeout=10_000)
    page.click("#play-drive")
    step(f"recording page followed the scrubber and played a clip ({page.inner_text('#clock')})")
    page.screenshot(path=str(shots / "dashboard-recording.png"), full_page=True)


def check_forbidden(browser, args):
    """A robot's upload-only token: the fleet says in words that it may not read, keeps the
    upload box, and offers no dataset form."""
    token = post_json(args.url, args.token, "/v1/tokens", {"scopes": ["upload"]})["token"]
    context = browser.new_context(viewport=VIEWPORT)
    page = context.new_page()
    page.set_default_timeout(30_000)
    errors = Console()
    errors.watch(page, "forbidden")
    page.goto(args.url + "/")
    page.wait_for_selector("#token-dialog[open]")
    page.fill("#token-input", token)
    page.click("#token-form button[type=submit]")
    page.wait_for_selector("p.error")
    said = page.inner_text("p.error")
    assert "HTTP 403" in said and "read" in said, said
    assert page.query_selector("#dropzone"), "the upload box is hidden from an upload token"
    assert not page.query_selector("#make-dataset"), "the dataset form is shown without admin"
    # The refused request itself is the only console error allowed here.
    unexpected = [e for e in errors.errors if "403" not in e]
    assert not unexpected, unexpected
    context.close()
    step(f"an upload-only token is told: {said}")


def main():
    args = parse_args()
    shots = Path(args.screenshots)
    shots.mkdir(parents=True, exist_ok=True)
    console = Console()
    started = time.time()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=args.chromium, args=["--no-sandbox", "--headless=new", "--autoplay-policy=no-user-gesture-required", "--disable-dev-shm-usage"])
        try:
            context = browser.new_context(viewport=VIEWPORT, device_scale_factor=1)
            page = context.new_page()
            page.set_default_timeout(30_000)
            console.watch(page, "dashboard")
            page.goto(args.url + "/")
            sign_in(page, args.token)
            step("signed in")
            check_fleet(page, args, shots)
            job = start_pipeline(page, args, shots)
            check_job(page, args, shots, job)
            check_model(page, args, shots, job)
            clustering = check_clustering(page, args, shots, job)
            check_fleet_shares(page, args, shots, clustering)
            check_k_choice(page, args, shots)
            check_map(page, args, shots, job)
            check_recording(page, args, shots)
            check_forbidden(browser, args)
            measure_fleet(page, args)
        finally:
            browser.close()
    assert not console.errors, "console errors:\n" + "\n".join(console.errors)
    step(f"browser checks passed in {time.time() - started:.1f} s")


if __name__ == "__main__":
    try:
        main()
    except AssertionError as e:
        print(f"FAILED: {e}", file=sys.stderr)
        sys.exit(1)
