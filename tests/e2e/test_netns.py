"""Two machines in one: the robot side (router, sim_hand, hand_io) in one network namespace, the
compute side (trainer, optimizer) in another, joined by a veth pair - real network stacks, the
shipped router and client configs (passwords, access control, TLS across the link). The loop runs
end to end; then `tc netem` adds 10 ms and 50 ms each way at 5 Hz, 10 ms and 80 ms at 20 Hz, and
hand_io's latency and deadline misses are reported (written to runs/netns.json and printed).

Needs root (CI on these machines runs as root); skips with the reason elsewhere. Where the kernel
has no netem (or ``GS_TEST_NO_NETEM=1``), a delay proxy on the compute side's link stands in; it
measures its own delay, and the test checks it was never less than stated (docs/testing.md).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from grasp_stabilizer.apps.system import launch
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.model.predictive_model import ModelHeader
from grasp_stabilizer.shared.model.torch_model import save_model
from tests.conftest import random_model

ROOT = Path(__file__).resolve().parents[2]
ROBOT_IP, COMPUTE_IP = "10.231.0.1", "10.231.0.2"


def _sh(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(list(args), capture_output=True, text=True, check=check)


@pytest.fixture(scope="module")
def link():
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (CI on these machines runs as root)")
    tag = f"{os.getpid() % 100000}"
    ns = {"robot": f"gsr{tag}", "compute": f"gsc{tag}"}
    dev = {"robot": f"gsr{tag}v", "compute": f"gsc{tag}v"}
    r = _sh("ip", "netns", "add", ns["robot"], check=False)
    if r.returncode != 0:
        pytest.skip(f"cannot create a network namespace here: {r.stderr.strip()}")
    try:
        _sh("ip", "netns", "add", ns["compute"])
        _sh("ip", "link", "add", dev["robot"], "type", "veth", "peer", "name", dev["compute"])
        for side, ip in (("robot", ROBOT_IP), ("compute", COMPUTE_IP)):
            _sh("ip", "link", "set", dev[side], "netns", ns[side])
            _sh("ip", "netns", "exec", ns[side], "ip", "addr", "add", f"{ip}/24", "dev", dev[side])
            _sh("ip", "netns", "exec", ns[side], "ip", "link", "set", dev[side], "up")
            _sh("ip", "netns", "exec", ns[side], "ip", "link", "set", "lo", "up")
        r = _sh(
            "ip",
            "netns",
            "exec",
            ns["robot"],
            "tc",
            "qdisc",
            "replace",
            "dev",
            dev["robot"],
            "root",
            "netem",
            "delay",
            "0ms",
            check=False,
        )
        netem = r.returncode == 0 and not os.environ.get("GS_TEST_NO_NETEM")
        why = r.stderr.strip() if r.returncode != 0 else "GS_TEST_NO_NETEM is set"
        yield ns, dev, (None if netem else why)
    finally:
        for n in ns.values():
            _sh("ip", "netns", "del", n, check=False)  # takes its end of the veth pair with it


def _delay(ns, dev, ms: int) -> None:
    for side in ("robot", "compute"):
        _sh("ip", "netns", "exec", ns[side], "tc", "qdisc", "replace", "dev", dev[side], "root", "netem", "delay", f"{ms}ms")


def test_loop_across_a_real_link_with_delay(link, tmp_path):
    ns, dev, netem_error = link
    secrets_dir = tmp_path / "secrets"
    env_file = tmp_path / "env"
    r = subprocess.run(
        [str(ROOT / "deploy/make-secrets.sh"), ROBOT_IP],
        env={**os.environ, "GS_SECRETS_DIR": str(secrets_dir), "GS_ENV_FILE": str(env_file)},
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    pw = dict(line.split("=", 1) for line in env_file.read_text().split() if line.startswith("GS_PW_"))
    data = tmp_path / "data"
    cfg = build_config()
    save_model(data / "models" / "netns.safetensors", random_model(cfg), ModelHeader.from_config(cfg, version="netns"))
    tcp, tls = f"tcp/{ROBOT_IP}:7447", f"tls/{ROBOT_IP}:7448"
    client_cfg = str(ROOT / "deploy/zenoh/client.json5")
    side = {"sim_hand": "robot", "hand_io": "robot", "trainer": "compute", "optimizer": "compute"}
    rows = []

    def case(rate: float, ms: int) -> dict:
        """One launch: the robot side reaches its router over TCP inside its namespace; the
        compute side over TLS across the link, delayed ``ms`` each way (netem, else a proxy)."""
        proxy = None
        compute_ep = tls
        if ms and netem_error is None:
            _delay(ns, dev, ms)
        elif ms:
            port = 17000 + ms
            proxy = subprocess.Popen(
                [
                    "ip",
                    "netns",
                    "exec",
                    ns["compute"],
                    sys.executable,
                    str(Path(__file__).with_name("delay_proxy.py")),
                    str(port),
                    ROBOT_IP,
                    "7448",
                    str(ms),
                ],
                stdout=subprocess.PIPE,
                text=True,
            )
            assert "delay proxy" in proxy.stdout.readline()  # listening
            compute_ep = f"tls/127.0.0.1:{port}"  # the router's certificate names 127.0.0.1 too
        base = {
            "control.rate_hz": rate,
            "sim_hand.clock": "realtime",
            "data_dir": str(data),
            "bus.hand_id": "netns",
            "bus.zenoh_config": client_cfg,
            "bus.open_retry_s": 30,
        }
        per = {
            n: {
                "bus.user": n,
                "bus.connect": [tcp if s == "robot" else compute_ep],
                **({"bus.tls_root_ca": str(secrets_dir / "ca.crt")} if s == "compute" else {}),
            }
            for n, s in side.items()
        }
        logs = tmp_path / f"logs{int(rate)}-{ms}"
        sysp = launch(
            base,
            services=tuple(side),
            topology="router",
            router_endpoint=tcp,
            log_dir=logs,
            router_args=[
                "--config",
                str(ROOT / "deploy/zenoh/router.json5"),
                "--listen",
                tls,
                "--set",
                f'transport/auth/usrpwd/dictionary_file="{secrets_dir / "users.txt"}"',
                "--set",
                f'transport/link/tls/listen_private_key="{secrets_dir / "router.key"}"',
                "--set",
                f'transport/link/tls/listen_certificate="{secrets_dir / "router.crt"}"',
            ],
            per_service=per,
            env_of={n: {"GRASP_ZENOH_PASSWORD": pw[f"GS_PW_{n.upper()}"]} for n in side},
            prefix_of={n: ["ip", "netns", "exec", ns[s]] for n, s in {**side, "router": "robot"}.items()},
        )
        try:
            seconds = 10.0 if rate == 5.0 else 6.0
            r = subprocess.run(
                [
                    "ip",
                    "netns",
                    "exec",
                    ns["robot"],
                    sys.executable,
                    "-m",
                    "grasp_stabilizer.apps.cli",
                    "bench",
                    "joined",
                    "--seconds",
                    str(seconds),
                    "--set",
                    f"control.rate_hz={rate}",
                    "--set",
                    'bus.mode="client"',
                    "--set",
                    f'bus.connect=["{tcp}"]',
                    "--set",
                    'bus.hand_id="netns"',
                    "--set",
                    f'bus.zenoh_config="{client_cfg}"',
                    "--set",
                    'bus.user="operator"',
                ],
                capture_output=True,
                text=True,
                timeout=180,
                env={**os.environ, "GRASP_ZENOH_PASSWORD": pw["GS_PW_OPERATOR"]},
            )
            assert r.returncode == 0, r.stderr[-3000:] + "".join(p.read_text()[-1500:] for p in logs.glob("*.log"))
            row = {
                "delay_each_way_ms": ms,
                "delay_by": "netem" if netem_error is None else "proxy",
                **json.loads(r.stdout.strip().splitlines()[-1]),
            }
            assert row["steps"] >= seconds * rate
        finally:
            sysp.stop()
            assert not sysp.killed, sysp.killed
            if proxy is not None:
                proxy.terminate()
                out, _ = proxy.communicate(timeout=30)
                measured = json.loads(out.strip().splitlines()[-1])
            if ms and netem_error is None:
                _delay(ns, dev, 0)
        if proxy is not None:
            # the proxy delays as stated: never less (a chunk it reads late goes out late, never early)
            row["proxy"] = measured
            assert measured["chunks"] > row["steps"] and measured["delay_ms"]["min"] >= ms - 0.5, measured
        return row

    def checked(rate: float, ms: int) -> dict:
        row = case(rate, ms)
        period_ms = 1000.0 / rate
        # In real time a command for step k is accepted until the reading of step k+2 (hand_io
        # takes one a step late: the method's one-step delay), so its window is two periods.
        if 2 * ms + 5 < period_ms:  # the round trip fits in a period: the loop runs across the link
            assert row["commands_accepted"] >= 0.9 * row["steps"], row
        elif 2 * ms > 2 * period_ms + 40:  # far past the window, beyond any jitter: refused as old, hand_io holds
            assert row["commands_accepted"] <= 0.05 * row["steps"] and row["late_commands_refused"] > 0.5 * row["steps"], row
            assert row["deadline_misses"] >= 0.9 * row["steps"], row
        else:
            raise AssertionError(f"{ms} ms each way at {rate:g} Hz sits on the gate's window: the outcome is the jitter's")
        return row

    # 20 Hz: 10 ms fits a 50 ms period; 80 ms each way (160 ms) is far past the 100 ms window. 50 ms
    # each way would be a 100 ms round trip on a 100 ms window, decided by the machine's jitter.
    for rate, delays in ((5.0, (0, 10, 50)), (20.0, (0, 10, 80))):
        for ms in delays:
            rows.append(checked(rate, ms))
            print(json.dumps(rows[-1]))
    out = ROOT / "runs" / "netns.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"rows": rows, "netem": netem_error or "ok"}, indent=1) + "\n")
    by = {(r["rate_hz"], r["delay_each_way_ms"]): r for r in rows}
    # the delay is really on the path: latency grows by about the round trip
    assert by[(5.0, 0)]["latency_median_ms"] + 15 < by[(5.0, 10)]["latency_median_ms"] < by[(5.0, 50)]["latency_median_ms"]
    assert by[(5.0, 50)]["latency_median_ms"] > 90
    # 5 Hz: a 200 ms period absorbs a 100 ms round trip (the method's one-step delay)
    assert by[(5.0, 50)]["deadline_misses"] <= 0.1 * by[(5.0, 50)]["steps"]
