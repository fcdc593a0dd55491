"""A client of `sparkvla serve` written against the protocol alone, with the framing of
openpi_client (msgpack maps, numpy arrays as msgpack_numpy writes them, keys as bytes):
starts the server on a free port, then checks the metadata frame, a plan, a decide, one
text-frame error for each kind of bad request followed by a good request on the same
connection, and two clients at once; prints round-trip latencies.

    .venv/bin/python scripts/serve_client.py target/release/sparkvla runs/quickstart/policy
"""

import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
from websockets.sync.client import connect


def pack_array(obj):
    # msgpack_numpy's layout, as openpi_client.msgpack_numpy writes it.
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def unpack_array(obj):
    if b"__ndarray__" in obj or "__ndarray__" in obj:
        get = lambda k: obj.get(k.encode(), obj.get(k))
        return np.ndarray(buffer=get("data"), dtype=np.dtype(get("dtype")), shape=get("shape"))
    return obj


def pack(obj):
    return msgpack.packb(obj, default=pack_array)


def unpack(data):
    return msgpack.unpackb(data, object_hook=unpack_array, raw=False)


def observation(meta, rng):
    size = meta["image_size"]
    obs = {camera: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for camera in meta["cameras"]}
    obs["observation.state"] = rng.standard_normal(meta["state_dim"]).astype(np.float32)
    return obs


def plan(meta, rng, instruction="put the red cube in the left drawer"):
    return {"request": "plan", "instruction": instruction, **observation(meta, rng)}


def decide(meta, rng):
    chunk = (0.1 * rng.standard_normal((meta["horizon"], meta["action_dim"]))).astype(np.float32)
    return {"request": "decide", "chunk": chunk, **observation(meta, rng)}


def ask(ws, request):
    ws.send(pack(request))
    reply = ws.recv()
    return reply if isinstance(reply, str) else unpack(reply)


def check(condition, message):
    if not condition:
        raise SystemExit(f"serve client: FAILED: {message}")


def session(url, checks):
    with connect(url, max_size=None) as ws:
        meta = unpack(ws.recv())
        for key in ("format_version", "cameras", "image_size", "horizon", "state_dim", "action_dim", "server"):
            check(key in meta, f"metadata has no {key}: {sorted(meta)}")
        rng = np.random.default_rng(0)
        planned = ask(ws, plan(meta, rng))
        check(isinstance(planned, dict) and isinstance(planned["command"], str), f"plan: {planned}")
        decided = ask(ws, decide(meta, rng))
        check(isinstance(decided, dict), f"decide: {decided}")
        check(decided["scores"].shape == (meta["horizon"] + 1,), f"scores {decided['scores'].shape}")
        check(decided["stop"] or decided["prefix"] > 0 or decided["hold"] > 0, f"decide does nothing: {decided}")
        if not checks:
            return meta
        bad = []
        request = decide(meta, rng)
        del request["observation.state"]
        bad.append(("missing key", request, "observation.state"))
        request = decide(meta, rng)
        request["observation.state"] = request["observation.state"].astype(np.int32)
        bad.append(("wrong dtype", request, "observation.state"))
        request = decide(meta, rng)
        request["chunk"] = request["chunk"][:, :-1]
        bad.append(("wrong shape", request, "chunk"))
        request = decide(meta, rng)
        camera = meta["cameras"][0]
        request[camera] = request[camera][:-1]
        bad.append(("bad image size", request, camera))
        request = decide(meta, rng)
        request["observation.images.thermal"] = request[camera]
        bad.append(("unknown camera", request, "observation.images.thermal"))
        request = decide(meta, rng)
        request["observation.state"][0] = np.nan
        bad.append(("NaN", request, "observation.state"))
        bad.append(("not msgpack", None, "<frame>"))
        for name, request, key in bad:
            if request is None:
                ws.send(b"\xc1\xc1\xc1")
                reply = ws.recv()
            else:
                reply = ask(ws, request)
            check(isinstance(reply, str) and f"`{key}`" in reply, f"{name}: expected a text frame naming {key}, got {reply!r}")
            good = ask(ws, decide(meta, rng))
            check(isinstance(good, dict) and "scores" in good, f"after {name}: {good!r}")
            # A STOP ends the subtask, and the server then wants the next one planned
            # before it decides again; which way the model decides here is its own.
            if good["stop"]:
                check(isinstance(ask(ws, plan(meta, rng)), dict), f"plan after a stop (after {name})")
            print(f"serve client: {name}: text frame {reply!r}, then a good decide")
        check(ask(ws, {"__ctrl__": "episode_start"}) == {"ok": True}, "episode_start")
        reply = ask(ws, decide(meta, rng))
        check(isinstance(reply, str) and "before any plan" in reply, f"decide after a reset: {reply!r}")
        latencies = []
        check(isinstance(ask(ws, plan(meta, rng)), dict), "plan after a reset")
        requests = [decide(meta, rng) for _ in range(20)]
        for request in requests:
            started = time.perf_counter()
            reply = ask(ws, request)
            latencies.append(time.perf_counter() - started)
            check(isinstance(reply, dict), f"decide: {reply!r}")
            if reply["stop"]:
                check(isinstance(ask(ws, plan(meta, rng)), dict), "plan after a stop")
        latencies.sort()
        print(
            f"serve client: decide round trip p50 {1000 * latencies[len(latencies) // 2]:.1f} ms, "
            f"p90 {1000 * latencies[int(0.9 * len(latencies))]:.1f} ms ({len(latencies)} requests, one client)"
        )
        return meta


def main():
    binary, policy = sys.argv[1], sys.argv[2]
    server = subprocess.Popen(
        [binary, "serve", "--policy", policy, "--port", "0", "--workers", "2"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = server.stdout.readline()
        check("ws://" in line, f"the server printed {line!r}; stderr: {server.stderr.read() if server.poll() is not None else ''}")
        url = "ws://" + line.split("ws://")[1].split()[0]
        session(url, checks=True)
        errors = []

        def client():
            try:
                session(url, checks=False)
            except BaseException as e:  # noqa: BLE001 - reported below
                errors.append(e)

        threads = [threading.Thread(target=client) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        check(not errors, f"concurrent clients: {errors}")
        check(server.poll() is None, "the server exited")
        print("serve client: all checks passed (metadata, plan, decide, 7 bad requests, reset, 2 clients at once)")
    finally:
        server.terminate()
        server.wait(timeout=10)


if __name__ == "__main__":
    main()
