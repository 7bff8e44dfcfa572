"""``carillon bench sound``: what the bells' sound costs, in the browser and in Python.

(a) The AudioWorklet (``web/js/bell_worklet.js``) in headless Chromium (Debian's
``/usr/bin/chromium``, through Playwright, launched as the browser tests launch it): for each N
of ``strikes``, N strikes ringing at once, each on its own bell (a bell's later strikes share
its resonators, so N strikes on N bells is the costly case): an instrument of N bells made of
copies of Canberra's twelve lowest (their modes all ring through the render; 30 modes a
strike), struck at 1 m/s within the first 0.25 s, then an OfflineAudioContext render of
``render_s`` seconds at 48 kHz, timed from ``startRendering()`` to its promise (the fastest of
``TRIES`` renders: the machine is shared). The real-time ratio is audio seconds per wall second;
the figure is the largest N whose ratio, and every smaller N's, is at least ``HEADROOM`` (1.5:
the audio thread then has a third of its time to spare). Also per N: the CPU the page's
renderer process used over the call (its audio thread, and the page's own work, from
/proc), which a busy machine inflates less than the wall time. Peer, in the same run: the
same modes as one OscillatorNode and one GainNode each (an exponential
``setTargetAtTime`` decay), SOUND.md's heavy alternative; its node-building time is not counted,
and it stops growing once its ratio falls under ``PEER_FLOOR``. One more row: the worklet with
``merged`` strikes on Canberra's own 55 bells in turn, where repeated bells share resonators.
The pages and scripts are served from ``web/`` by a loopback HTTP server of this process: no
``carillon serve`` (its engine) competes for the CPU during (a).

(b) The Python renderer (``server.sound.model.render``) on a recorded performance: ``carillon serve
--no-viser --no-realtime`` as a child process, a recording started and stopped by a performer
over the WebSocket, ``seconds`` of note-ons at ``NOTES_PER_S`` a second walking the whole clavier
(``server.bench.children.performance``: a stride through the keys, velocities 40–119), the
recording's strikes and profile fetched over REST, and the render of the recording's span at 48
kHz timed (median of ``repeats``, after an untimed short render that imports scipy.signal). The
factor is audio seconds per wall second; the CPU factor, per CPU second of this process (the
render runs on one core: ``server.sound.model`` limits BLAS to one thread).

Targets (issue 15, after the strike, clang and doublets of docs/sound.md: 30 modes a low bell's
strike): at least 200 strikes ringing at 1.5× real time; Python at least 50× real time.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import http.server
import json
import os
import statistics
import tempfile
import threading
import time
import urllib.request
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import profiles
from server.bench.children import performance, performing, serving
from server.bench.fanout import cpu_s, machine
from server.sound import model as sound

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--autoplay-policy=no-user-gesture-required",
    "--disable-background-timer-throttling",
    "--disable-renderer-backgrounding",
]
STRIKES = (15, 30, 60, 90, 120, 180, 200, 240, 360, 480, 720)
TARGET_STRIKES = 200
HEADROOM = 1.5
PEER_FLOOR = 0.5
MERGED = 240
TRIES = 3  # worklet renders per N, the fastest kept (the machine is shared)
LOW_BELLS = 12
NOTES_PER_S = 3.0
RATE = 48000
MAX_STRIKES = 2000
MAX_SECONDS = 600.0

_RENDER_JS = """
async ({voices, schedule, seconds, rate, kind}) => {
  const { BellSound } = await import("/static/js/bell_sound.js");
  const M = await import("/static/js/bell_model.js");
  const context = new OfflineAudioContext(1, Math.ceil(seconds * rate), rate);
  let modes = 0;
  let bell = null;
  if (kind === "worklet") {
    bell = await BellSound.create({ context, voices, schedule, reportEveryS: 0, room: "bench",
                                    token: "" });
    for (const { strike } of schedule) {
      modes += M.modesFor(voices, strike.bell, strike.velocity_m_s, strike.contact_s, rate,
                          strike.resting).freq.length;
    }
  } else {
    for (const { strike, when } of schedule) {
      const m = M.modesFor(voices, strike.bell, strike.velocity_m_s, strike.contact_s, rate,
                           strike.resting);
      for (let i = 0; i < m.freq.length; i++) {
        const osc = new OscillatorNode(context, { frequency: m.freq[i] });
        const gain = new GainNode(context, { gain: 0 });
        gain.gain.setValueAtTime(m.amp[i], when);
        gain.gain.setTargetAtTime(0, when, 1 / m.decay[i]);
        osc.connect(gain).connect(context.destination);
        osc.start(when);
        modes += 1;
      }
    }
  }
  const started = performance.now();
  const buffer = await context.startRendering();
  const wallS = (performance.now() - started) / 1000;
  let counts = null;
  if (bell) { counts = await bell.counts(); bell.close(); }
  const y = buffer.getChannelData(0);
  let peak = 0;
  for (let i = 0; i < y.length; i++) peak = Math.max(peak, Math.abs(y[i]));
  return { wallS, modes, counts, peak };
}
"""


def synthetic_voices(base: dict[str, Any], n: int) -> dict[str, Any]:
    """An instrument of ``n`` bells: copies of the ``LOW_BELLS`` lowest of ``base``, in turn."""
    low = base["bells"][:LOW_BELLS]
    bells = [{**low[k % len(low)], "bell": k + 1} for k in range(n)]
    return {**base, "instrument": f"{base['instrument']}-x{n}", "bells": bells}


def schedule_for(
    voices: dict[str, Any], n: int, bells: Sequence[int] | None = None
) -> list[dict[str, Any]]:
    """``n`` strikes at 1 m/s with the Hertzian contact, spread over the first 0.25 s; on
    ``bells`` in turn (default: bell k + 1 for strike k)."""
    by_number = {b["bell"]: b for b in voices["bells"]}
    out = []
    for k in range(n):
        bell = bells[k % len(bells)] if bells else k + 1
        out.append(
            {
                "strike": {
                    "bell": bell,
                    "seq": k + 1,
                    "velocity_m_s": 1.0,
                    "contact_s": by_number[bell]["reference_contact_s"],
                    "resting": False,
                },
                "when": 0.25 * k / n,
            }
        )
    return out


@contextlib.contextmanager
def _static_server() -> Iterator[str]:
    """``web/`` at ``/static/`` and an empty page at ``/``, on a loopback port of this process
    (127.0.0.1 is a secure context: AudioWorklet is allowed)."""
    import web

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "index.html").write_text(
            "<!DOCTYPE html><meta charset='utf-8'><link "
            "rel='icon' href='data:,'><title>bench sound</title>"
        )
        (root / "static").symlink_to(web.asset_dir(), target_is_directory=True)

        class Handler(http.server.SimpleHTTPRequestHandler):
            def __init__(self, *args: Any, **kwargs: Any) -> None:
                super().__init__(*args, directory=str(root), **kwargs)

            def log_message(self, format: str, *args: Any) -> None:
                pass

        server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        try:
            yield f"http://127.0.0.1:{server.server_address[1]}"
        finally:
            server.shutdown()
            server.server_close()


def _children() -> dict[int, list[int]]:
    """Every process's children, from /proc."""
    kids: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            with contextlib.suppress(OSError):
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rpartition(")")[2].split()[1])
                kids.setdefault(ppid, []).append(int(entry))
    return kids


def renderer_cpu_s() -> float:
    """CPU (user + system, s) used so far by the Chromium renderer processes this process
    started (its descendants with ``--type=renderer``: the page's, where the audio renders;
    other tests' browsers on the machine are not counted). Exited threads' time is included."""
    kids = _children()
    todo, total = list(kids.get(os.getpid(), [])), 0.0
    while todo:
        pid = todo.pop()
        todo += kids.get(pid, [])
        with contextlib.suppress(OSError):
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                if b"--type=renderer" not in f.read():
                    continue
            total += cpu_s(pid)
    return total


def _reach(rows: Sequence[dict[str, Any]], key: str) -> int:
    """The largest N such that the runs of N and of every smaller N reached ``HEADROOM``
    (0 if the smallest did not): a slow moment of the shared machine cannot hide a failure."""
    reach = 0
    for r in sorted(rows, key=lambda r: int(r["strikes"])):
        if (r[key] or 0.0) < HEADROOM:
            break
        reach = int(r["strikes"])
    return reach


def browser_figures(strikes: Sequence[int], render_s: float) -> dict[str, Any]:
    """Part (a): the worklet and its peer for each N of ``strikes``, and the merged row."""
    from playwright.sync_api import sync_playwright

    if not CHROMIUM.exists():
        raise RuntimeError(f"{CHROMIUM} is missing: apt-get install chromium")
    base = sound.voices(profiles.load("canberra"))
    rows: list[dict[str, Any]] = []
    load = [os.getloadavg()[0]]
    with _static_server() as url, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on(
                "console",
                lambda m: errors.append(f"{m.text} {m.location}") if m.type == "error" else None,
            )
            page.goto(f"{url}/")
            version = browser.version

            def render(
                voices: dict[str, Any], schedule: list[dict[str, Any]], kind: str
            ) -> dict[str, Any]:
                cpu0 = renderer_cpu_s()
                r: dict[str, Any] = page.evaluate(
                    _RENDER_JS,
                    {
                        "voices": voices,
                        "schedule": schedule,
                        "seconds": render_s,
                        "rate": RATE,
                        "kind": kind,
                    },
                )
                r["cpuS"] = renderer_cpu_s() - cpu0  # (the whole call: building included)
                if errors:
                    raise RuntimeError(f"the bench page failed: {errors[0]}")
                if not r["peak"] > 0:
                    raise RuntimeError(f"{kind} render of {len(schedule)} strikes is silent")
                r["ratio"] = render_s / r["wallS"]
                return r

            render(synthetic_voices(base, 4), schedule_for(base, 4), "worklet")  # warm up
            peer_on = True
            for n in strikes:
                voices = synthetic_voices(base, n)
                schedule = schedule_for(voices, n)
                w = min(
                    (render(voices, schedule, "worklet") for _ in range(TRIES)),
                    key=lambda x: float(x["wallS"]),
                )
                row = {
                    "strikes": n,
                    "modes": w["modes"],
                    "worklet_wall_s": w["wallS"],
                    "worklet_ratio": w["ratio"],
                    "worklet_cpu_s": w["cpuS"],
                    "modes_at_end": (w["counts"] or {}).get("modes"),
                    "peer_wall_s": None,
                    "peer_ratio": None,
                    "peer_cpu_s": None,
                }
                if peer_on:
                    o = render(voices, schedule, "oscillators")
                    row.update(peer_wall_s=o["wallS"], peer_ratio=o["ratio"], peer_cpu_s=o["cpuS"])
                    peer_on = o["ratio"] >= PEER_FLOOR
                rows.append(row)
                load.append(os.getloadavg()[0])
            bells = [b["bell"] for b in base["bells"]]
            m = min(
                (render(base, schedule_for(base, MERGED, bells), "worklet") for _ in range(TRIES)),
                key=lambda x: float(x["wallS"]),
            )
            merged = {
                "strikes": MERGED,
                "bells": len(bells),
                "modes": m["modes"],
                "modes_at_end": (m["counts"] or {}).get("modes"),
                "worklet_wall_s": m["wallS"],
                "worklet_ratio": m["ratio"],
                "worklet_cpu_s": m["cpuS"],
            }
        finally:
            browser.close()
    return {
        "render_s": render_s,
        "sample_rate": RATE,
        "headroom": HEADROOM,
        "tries": TRIES,
        "rows": rows,
        "max_strikes_realtime": _reach(rows, "worklet_ratio"),
        "peer_max_strikes_realtime": _reach(rows, "peer_ratio"),
        "merged": merged,
        "chromium": version,
        "load_avg_1min": load,
    }


def _get(base_url: str, path: str, token: str) -> Any:
    req = urllib.request.Request(f"{base_url}{path}", headers={"Authorization": f"Bearer {token}"})
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.loads(r.read())


async def _perform(server: Any, seconds: float) -> tuple[int, int, int]:
    """Record ``seconds`` of playing; (recording id, notes sent, strikes heard)."""
    async with performing(server) as performer:
        ws = performer.ws
        await ws.send(json.dumps({"type": "recording", "action": "start", "title": "bench sound"}))
        rec_id = None
        while rec_id is None:
            raw = await asyncio.wait_for(ws.recv(), 30.0)
            if not isinstance(raw, str):
                continue  # a state frame sent before the subscription took effect
            msg = json.loads(raw)
            if msg["type"] == "recording" and msg.get("state") == "recording":
                rec_id = int(msg["id"])
            elif msg["type"] == "error":
                raise RuntimeError(f"recording refused: {msg}")
        performer.hear()
        notes = performance(performer.keys, seconds, NOTES_PER_S)
        await performer.play(notes)
        await ws.send(json.dumps({"type": "recording", "action": "stop"}))
        await performer.stop_hearing()
    return rec_id, len(notes), performer.heard


def python_figures(seconds: float, repeats: int) -> dict[str, Any]:
    """Part (b): a recorded performance rendered by ``server.sound.model.render``."""
    with serving() as server:
        rec_id, notes, heard = asyncio.run(_perform(server, seconds))
        token = server.token("performer")
        summary = _stopped(server.base_url, rec_id, token)
        strikes = _get(server.base_url, f"/api/recordings/{rec_id}/strikes", token)
    if not strikes:
        raise RuntimeError(f"recording {rec_id} holds no strikes")
    inst = profiles.resolve(summary["profile"], f"recording {rec_id}")
    t0 = float(summary.get("t0", strikes[0]["t"]))
    duration = float(summary["duration_s"])
    # a warm-up: the first render imports scipy.signal (a second here) and warms numpy
    sound.render(strikes[:4], inst, RATE, duration_s=min(duration, 1.0), t0=t0)
    walls = []
    samples = 0
    cpus = []
    for _ in range(repeats):
        start, cpu = time.perf_counter(), time.process_time()
        y = sound.render(strikes, inst, RATE, duration_s=duration, t0=t0)
        walls.append(time.perf_counter() - start)
        cpus.append(time.process_time() - cpu)
        samples = int(y.size)
    wall = statistics.median(walls)
    return {
        "recording": rec_id,
        "notes": notes,
        "strikes": len(strikes),
        "strikes_heard": heard,
        "duration_s": duration,
        "samples": samples,
        "render_wall_s": wall,
        "render_walls_s": walls,
        "factor": duration / wall,
        "render_cpu_s": statistics.median(cpus),
        "cpu_factor": duration / statistics.median(cpus),
        "load_avg_1min": os.getloadavg()[0],
        "profile": inst.id,
        "repeats": repeats,
    }


def _stopped(base_url: str, rec_id: int, token: str) -> dict[str, Any]:
    """The recording's summary once the server has it stopped (the stop is asynchronous)."""
    deadline = time.monotonic() + 10.0
    while True:
        summary: dict[str, Any] = _get(base_url, f"/api/recordings/{rec_id}", token)
        if summary["status"] != "recording" or time.monotonic() > deadline:
            return summary
        time.sleep(0.05)  # a bench's poll, bounded by the deadline


def bench_sound(
    strikes: Sequence[int] = STRIKES, render_s: float = 3.0, seconds: float = 60.0, repeats: int = 3
) -> dict[str, Any]:
    """Both parts; figures in s, ratios and factors as audio s per wall s."""
    if not strikes or min(strikes) < 1 or max(strikes) > MAX_STRIKES:
        raise ValueError(f"strikes: each within 1..{MAX_STRIKES}")
    if not (0 < render_s <= 60 and 0 < seconds <= MAX_SECONDS and 1 <= repeats <= 20):
        raise ValueError(f"render_s up to 60, seconds up to {MAX_SECONDS:g}, repeats 1..20")
    browser = browser_figures(sorted(set(strikes)), render_s)
    python = python_figures(seconds, repeats)
    return {
        "browser": browser,
        "python": python,
        "machine": machine(),
        "targets": {"strikes_realtime": TARGET_STRIKES, "python_factor": 50},
    }


def strike_counts(text: str) -> list[int]:
    """``--strikes``: a comma-separated list of whole numbers within 1..MAX_STRIKES."""
    try:
        items = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ValueError(
            f"--strikes: expected whole numbers such as 15,30,60, got {text!r}"
        ) from None
    if not items or min(items) < 1 or max(items) > MAX_STRIKES:
        raise ValueError(f"--strikes: each within 1..{MAX_STRIKES}, got {text!r}")
    return items


def run(args: argparse.Namespace) -> int:
    """``carillon bench sound`` (wired in ``server.cli.command``): the table, then one JSON line."""
    from server.link.protocol import jsonable
    from server.tools.report import CommandError, table

    try:
        counts = strike_counts(args.strikes)
    except ValueError as e:
        raise CommandError(str(e)) from None
    if args.seconds > MAX_SECONDS or args.render_seconds > 60:
        raise CommandError(f"--seconds at most {MAX_SECONDS:g}, --render-seconds at most 60")
    if not 1 <= args.repeats <= 20:
        raise CommandError(f"--repeats must be within 1..20, got {args.repeats}")
    r = bench_sound(counts, args.render_seconds, args.seconds, args.repeats)
    line = json.dumps(jsonable(r), allow_nan=False)
    if args.json:
        print(line)
        return 0
    b, py = r["browser"], r["python"]

    def num(x: float | None, fmt: str = ".2f") -> str:
        return "-" if x is None else format(x, fmt)

    def per_cpu(cpu_s: float | None) -> str:
        return "-" if not cpu_s else f"{b['render_s'] / cpu_s:.2f}"

    print(
        f"bench sound (a): {b['render_s']:g} s rendered offline at {b['sample_rate']} Hz in "
        f"headless Chromium {b['chromium']}; N strikes on N bells ringing at once; ratio = "
        f"audio s per wall s (worklet: fastest of {b['tries']}), per CPU s of the renderer"
    )
    rows = [
        (
            x["strikes"],
            x["modes"],
            num(x["worklet_wall_s"], ".3f"),
            num(x["worklet_ratio"]),
            per_cpu(x["worklet_cpu_s"]),
            num(x["peer_wall_s"], ".3f"),
            num(x["peer_ratio"]),
            per_cpu(x["peer_cpu_s"]),
        )
        for x in b["rows"]
    ]
    print(
        table(
            [
                "strikes",
                "modes",
                "worklet wall s",
                "ratio",
                "per CPU",
                "oscillators wall s",
                "ratio",
                "per CPU",
            ],
            rows,
        )
    )
    m = b["merged"]
    print(
        f"merged: {m['strikes']} strikes on {m['bells']} bells ({m['modes']} modes struck, "
        f"{m['modes_at_end']} resonators at the end): ratio {m['worklet_ratio']:.2f}, per "
        f"CPU {per_cpu(m['worklet_cpu_s'])}"
    )
    print(
        f"largest N at ratio >= {b['headroom']:g}: worklet {b['max_strikes_realtime']}, "
        f"oscillators {b['peer_max_strikes_realtime']} (target: {TARGET_STRIKES}); "
        "load average "
        f"{min(b['load_avg_1min']):.1f}-{max(b['load_avg_1min']):.1f}"
    )
    print(
        f"bench sound (b): recording {py['recording']}: {py['notes']} notes, "
        f"{py['strikes']} strikes, {py['duration_s']:.1f} s on {py['profile']}; "
        f"server.sound.model.render median of {py['repeats']}: {py['render_wall_s']:.3f} s, "
        f"{py['factor']:.0f}x real time (target: 50x); per CPU s {py['cpu_factor']:.0f}x; "
        f"load average {py['load_avg_1min']:.1f}"
    )
    print(f"machine: {r['machine']}")
    print(line)
    return 0
