"""Peak memory of a server sent one oversized Zenoh act payload, side by side.

A real ``rnrdp-serve`` (tiny model, Zenoh only, the default ``--max-body-bytes`` of 4 MiB)
gets one act whose obs map carries an ``--mb`` MB image; the server's peak RSS (VmHWM)
before and after, and its reply.  ``--before PYTHONPATH`` runs a second server with that
``PYTHONPATH`` (``""``: the installed checkout) for comparison::

    .venv/bin/python bench/bench_zenoh_payload.py --before ""
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from rnrdp_client import wire
from rnrdp_server.testing import ServerProcess, free_port, make_checkpoint


def peak_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM"):
            return int(line.split()[1]) / 1024
    return float("nan")


def one(side: str, ckpt: str, env: dict | None, payload: bytes) -> None:
    import zenoh

    from rnrdp_server.zenoh_transport import make_config

    ep = f"tcp/127.0.0.1:{free_port()}"
    srv = ServerProcess(["--ckpt", ckpt, "--no-http", "--zenoh", "--zenoh-no-multicast", "--zenoh-listen", ep,
                         "--torch-threads", "1"], env=env).start()
    try:
        zs = zenoh.open(make_config(connect=[ep], multicast_scouting=False))
        time.sleep(1.5)  # routes settle
        p0 = peak_mb(srv.proc.pid)
        code = "no reply"
        for r in zs.get("rnrdp/tiny-rnrdp/session/big/act", payload=payload, timeout=120):
            body = wire.decode((r.ok or r.err).payload.to_bytes())
            code = body.get("error", {}).get("code", "accepted") if isinstance(body, dict) else "?"
        time.sleep(0.5)
        print(f"{side:10s} reply {code:15s} peak RSS {p0:6.0f} MB before, {peak_mb(srv.proc.pid):6.0f} MB after "
              f"(+{peak_mb(srv.proc.pid) - p0:.0f} MB)")
        zs.close()
    finally:
        srv.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mb", type=int, default=100, help="image size in MB (default 100)")
    ap.add_argument("--before", default=None, metavar="PYTHONPATH")
    args = ap.parse_args()
    payload = wire.encode({"obs": {"state": np.zeros(5, np.float32), "img": np.zeros(args.mb * 1_000_000, np.uint8)}})
    with tempfile.TemporaryDirectory(prefix="bench-payload-") as tmp:
        ckpt = make_checkpoint(Path(tmp) / "tiny.pt")
        print(f"one act payload of {len(payload) / 1e6:.0f} MB:")
        one("this tree", ckpt, None, payload)
        if args.before is not None:
            env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
            if args.before:
                env["PYTHONPATH"] = args.before
            one("before", ckpt, env, payload)


if __name__ == "__main__":
    main()
