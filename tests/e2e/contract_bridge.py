"""A hardware bridge written from docs/bridge.md alone: plain zenoh + msgpack, no project imports.

    python contract_bridge.py <router endpoint> <hand_id> <rate_hz>

A pretend hand: four muscles that follow their targets with a lag, tensions that rise as a
muscle shortens, nine load cells that feel the tendons. Real time, at ``rate_hz``.
"""

import math
import random
import signal
import sys
import threading
import time

import msgpack
import zenoh

ENDPOINT, HAND, RATE = sys.argv[1], sys.argv[2], float(sys.argv[3])
PREFIX = f"grasp/{HAND}/"
N, CELLS = 4, 9
LO, HI, GRASP = 0.10, 0.14, 0.12


def pack(schema, data):
    return msgpack.packb({"schema": schema, "data": data})


conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", f'["{ENDPOINT}"]')
conf.insert_json5("scouting/multicast/enabled", "false")
# the router may come up after us (boot order is nobody's promise): retry the open for a while
deadline = time.monotonic() + 60.0
while True:
    try:
        session = zenoh.open(conf)
        break
    except Exception as err:  # zenoh raises a plain error when no router answers
        if time.monotonic() > deadline:
            raise SystemExit(f"no router at {ENDPOINT} within 60 s: {err}") from None
        time.sleep(0.5)

lock = threading.Lock()
hand = {"length": [GRASP] * N, "target": [GRASP] * N, "step": 0}
rng = random.Random(1)
mix = [[rng.uniform(0.2, 1.0) for _ in range(N)] for _ in range(CELLS)]


def on_targets(sample):
    msg = msgpack.unpackb(sample.payload.to_bytes())
    if msg.get("schema") != "grasp.Targets/1":
        return
    t = msg["data"]["target_length_m"]
    if len(t) == N and all(LO <= x <= HI for x in t):  # check anyway: it is our hardware
        with lock:
            hand["target"] = list(t)


def on_info(query):
    with query:
        with lock:
            step = hand["step"]
        query.reply(
            query.key_expr,
            pack(
                "grasp.DriverInfo/1",
                {
                    "driver": "contract",
                    "min_length_m": [LO] * N,
                    "max_length_m": [HI] * N,
                    "max_tension_n": [80.0] * N,
                    "n_loadcells": CELLS,
                    "rate_hz": RATE,
                    "clock": "realtime",
                    "grasp_posture_m": [GRASP] * N,
                    "step": step,
                },
            ),
        )


sub = session.declare_subscriber(PREFIX + "hand/raw/targets", on_targets)
qbl = session.declare_queryable(PREFIX + "hand/raw/info", on_info)
pub = session.declare_publisher(PREFIX + "hand/raw/sensors")
token = session.liveliness().declare_token(PREFIX + "alive/driver")  # after the queryable

# SIGINT/SIGTERM end the loop; the session is then closed in order (never an exception thrown
# into the middle of a zenoh call)
stopping = threading.Event()
for sig in (signal.SIGINT, signal.SIGTERM):
    signal.signal(sig, lambda *_: stopping.set())

period = 1.0 / RATE
t0 = next_t = time.monotonic()
try:
    while not stopping.is_set():
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
        with lock:
            old = hand["length"]
            new = [x + (t - x) * (1 - math.exp(-period / 0.15)) for x, t in zip(old, hand["target"])]
            hand["length"] = new
            hand["step"] += 1
            step = hand["step"]
        tension = [min(80.0, max(0.0, 20.0 + 1500.0 * (GRASP + 0.005 - x))) for x in new]
        cells = [max(0.0, sum(m * f for m, f in zip(row, tension)) / N + rng.gauss(0, 0.05)) for row in mix]
        pub.put(
            pack(
                "grasp.RawSensors/1",
                {
                    "step": step,
                    "episode": 0,
                    "hand_time_s": time.monotonic() - t0,
                    "muscle_length_m": new,
                    "muscle_velocity_m_s": [(a - b) / period for a, b in zip(new, old)],
                    "muscle_tension_n": tension,
                    "loadcell_n": cells,
                },
            )
        )
finally:
    # undeclare first: no callback may run while the session closes
    for d in (token, sub, qbl, pub):
        d.undeclare()
    session.close()
