"""Drives althold's mission-control page (`up --web --web-control`) in Debian's chromium, headless,
through Playwright (never `playwright install`: the system browser is used), as a user would:
watch the plots, click P, tune to a refused Ny = 2, lambda = 0, change the link; and checks that a
request without the token is refused. Writes what it saw as JSON for the Rust test to judge.

usage: web_page.py URL GRAPH ALTHOLD DRONE_ID SCREENSHOT OUT_JSON [WATCH_S]
"""

import json
import subprocess
import sys
import time

from playwright.sync_api import sync_playwright

url, graph, althold, drone, screenshot, out = sys.argv[1:7]
watch_s = float(sys.argv[7]) if len(sys.argv) > 7 else 20.0
drone = int(drone)
found = {"console_errors": [], "page_errors": []}


def status():
    r = subprocess.run(
        [althold, "status", "--name", graph, "--drone-id", str(drone), "--json"],
        capture_output=True, text=True, timeout=10)
    return json.loads(r.stdout) if r.returncode == 0 else {"error": r.stderr}


def status_of(other):
    r = subprocess.run(
        [althold, "status", "--name", graph, "--drone-id", str(other), "--json"],
        capture_output=True, text=True, timeout=10)
    return json.loads(r.stdout).get("controller") if r.returncode == 0 else None


def wait_js(page, expr, timeout_s):
    """Polls `expr` in the page until it is truthy (page.evaluate, not wait_for_function: that
    evaluates its predicate with eval, which the page's Content-Security-Policy forbids)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if page.evaluate(expr):
            return True
        time.sleep(0.05)
    return bool(page.evaluate(expr))


def answer_after(page, action, timeout_s=10.0):
    """Does `action` and waits for the page's answer to it (the message line changes)."""
    page.evaluate("window.althold.lastMessage = ''")
    action()
    wait_js(page, "window.althold.lastMessage.length > 0", timeout_s)
    return page.evaluate("window.althold.lastMessage")


with sync_playwright() as p:
    browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=["--no-sandbox"])
    page = browser.new_page(viewport={"width": 1500, "height": 1000})
    page.on("console", lambda m: m.type == "error" and found["console_errors"].append(m.text))
    page.on("pageerror", lambda e: found["page_errors"].append(str(e)))
    page.goto(url)
    wait_js(page, "window.althold && window.althold.drone !== null", 10)
    if drone != page.evaluate("window.althold.drone"):
        page.select_option("#drone", str(drone))
        wait_js(page, f"window.althold.drone === {drone}", 5)
    # The plot's share of the samples: points received against the k they span.
    wait_js(page, "window.althold.received > 0", 15)
    time.sleep(watch_s)
    a = page.evaluate("window.althold")
    found["received"] = a["received"]
    found["first_k"] = a["firstK"]
    found["last_k"] = a["lastK"]

    # Click P; `althold status` must say p within 1 s.
    page.evaluate("window.althold.lastMessage = ''")
    page.click("#switch-p")
    clicked = time.monotonic()
    seen = None
    while time.monotonic() - clicked < 3.0:
        asked = time.monotonic() - clicked
        s = status()
        if s.get("controller") == "p":
            # The first `althold status` that said p was started `asked` s after the click (a
            # debug build's status takes 0.6 s or more itself, start-up and heartbeats).
            seen = asked
            found["switch_status_answered_s"] = time.monotonic() - clicked
            break
        time.sleep(0.02)
    found["switch_seen_s"] = seen
    wait_js(page, "window.althold.lastMessage.length > 0", 5)
    found["switch_message"] = page.evaluate("window.althold.lastMessage")
    page.screenshot(path=screenshot, full_page=True)
    if drone != 0:
        found["other_drones"] = {str(d): status_of(d) for d in range(3) if d != drone}

    # A tuning that fails the closed-loop check: refused, and the page says why.
    page.fill("#ny", "2")
    page.fill("#lambda", "0")
    found["tune_message"] = answer_after(page, lambda: page.click("#tune button[type=submit]"))
    found["tune_shown"] = page.text_content("#message")
    found["tune_after"] = status().get("ny")

    # A link change: in the link panel within 3 s.
    spec = "delay 195ms loss random 20%"
    page.fill("#uplink", spec)
    found["link_message"] = answer_after(page, lambda: page.click("#link-form button[type=submit]"))
    found["link_panel"] = wait_js(
        page,
        "[...document.querySelectorAll('#link tbody tr')].some("
        f"r => r.dataset.direction === 'uplink' && r.textContent.includes({json.dumps(spec)}))",
        3)
    # What the browser reported until now; the refusals below log their 403s on purpose.
    found["console_errors_before_refusals"] = list(found["console_errors"])

    # Without the token every command is refused (403) and nothing changes.
    refused = page.evaluate(
        """async (drone) => {
            const codes = [];
            for (const [path, body] of [["/api/switch", {controller: "gmvss"}],
                                        ["/api/ref", {y_r_m: 1.3}],
                                        ["/api/link", {op: "clear"}]]) {
                const r = await fetch(`${path}?drone=${drone}`, {method: "POST",
                    headers: {"Content-Type": "application/json"}, body: JSON.stringify(body)});
                codes.push(r.status);
            }
            return codes;
        }""", drone)
    found["without_token"] = refused
    s = status()
    found["after_refused"] = {"controller": s.get("controller"), "reference_m": s.get("reference_m")}
    browser.close()

with open(out, "w") as f:
    json.dump(found, f)
