"""What real PX4 SITL (SIH, one instance) accepts once a MAVLink 2 signing key is installed with
SETUP_SIGNING; the findings are written down in docs/mavlink.md, "Signing". The probe runs as
``python tests/test_px4_signing.py OUT.json`` in a private network namespace (this file's
``__main__``) and records, for PARAM_SET (a command with a read-back) and COMMAND_LONG, whether
PX4 took it unsigned, signed with the key, signed with a wrong key and replayed, whether it has
the MAV_SIGN_CFG parameter and whether its telemetry is signed. Skipped, with the reason, where
no PX4 build or no network namespace is available (as tests/test_px4_sitl_flight.py)."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from offboard import px4_sitl  # noqa: E402
from px4_env import px4_skip_reason  # noqa: E402

KEY = bytes(range(32))
WRONG = bytes(range(1, 33))
PARAM = "COM_OF_LOSS_T"  # harmless to change on the ground


def _skip_reason():
    return px4_skip_reason(1)


# ---------------------------------------------------------------- the probe (in the namespace)


async def _probe(port: int, sysid: int) -> dict:
    from pymavlink.dialects.v20 import common as mavlink2

    from offboard.mavlink.link import MavlinkLink
    from offboard.mavlink.px4 import MavlinkVehicle, ParamError
    from offboard.mavlink.signing import setup_signing
    from offboard.signing import signing_timestamp

    out: dict = {}
    link = await MavlinkLink.open(f"udpin://127.0.0.1:{port}", source_system=255, source_component=190)
    v = MavlinkVehicle(link, sysid)
    signed_rx = {"signed": 0, "unsigned": 0}

    def count(m):
        if m.get_srcSystem() == sysid:
            signed_rx["signed" if m.get_signed() else "unsigned"] += 1
    link.add_listener(count)
    hb = asyncio.create_task(v.run())
    try:
        await v.wait_heartbeat(10.0)
        try:
            out["MAV_SIGN_CFG"] = await v.get_param("MAV_SIGN_CFG", timeout=1.0, retries=1)
        except ParamError as exc:
            out["MAV_SIGN_CFG"] = f"absent ({exc})"
        out["unsigned_param_set_before_key"] = await v.set_param(PARAM, 1.1) == pytest.approx(1.1)

        # install the key, unsigned, as a GCS would over its first link
        link.send(link.mav.setup_signing_encode(sysid, 1, list(KEY), signing_timestamp()))
        await asyncio.sleep(1.0)
        signed_rx.update(signed=0, unsigned=0)
        await asyncio.sleep(2.0)
        out["telemetry_after_key"] = dict(signed_rx)

        async def param_set_raw(mav, value) -> bytes:
            msg = mav.param_set_encode(sysid, 1, PARAM.encode(), value, mavlink2.MAV_PARAM_TYPE_REAL32)
            frame = msg.pack(mav)
            link._transport.sendto(frame, link.remote)  # through our socket: PX4 answers this link
            await asyncio.sleep(0.5)
            return frame

        async def value() -> float:
            return await v.get_param(PARAM)

        unsigned = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        good = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        setup_signing(good, KEY, timestamp=signing_timestamp() + 100)
        wrong = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        setup_signing(wrong, WRONG, timestamp=signing_timestamp() + 200)

        await param_set_raw(unsigned, 1.2)
        out["unsigned_param_set_after_key"] = await value() == pytest.approx(1.2)
        captured = await param_set_raw(good, 1.3)
        out["signed_param_set"] = await value() == pytest.approx(1.3)
        await param_set_raw(wrong, 1.4)
        out["wrong_key_param_set"] = await value() == pytest.approx(1.4)
        await param_set_raw(good, 1.5)
        link._transport.sendto(captured, link.remote)
        await asyncio.sleep(0.5)
        out["replayed_param_set"] = await value() == pytest.approx(1.3)

        acks = link.subscribe({"COMMAND_ACK"})

        async def command(mav) -> str:
            while not acks.empty():
                acks.get_nowait()
            msg = mav.command_long_encode(sysid, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0,
                                          mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
            link._transport.sendto(msg.pack(mav), link.remote)
            try:
                ack = await asyncio.wait_for(acks.get(), 1.5)
                return mavlink2.enums["MAV_RESULT"][ack.result].name
            except asyncio.TimeoutError:
                return "no ACK"
        out["command_long"] = {name: await command(m) for name, m in
                               (("unsigned", unsigned), ("signed", good), ("wrong_key", wrong))}
        out["telemetry_end"] = dict(signed_rx)
    finally:
        hb.cancel()
        await link.close()
    return out


def probe_main(out_path: str) -> int:
    px4_sitl.enter_private_network()
    first = px4_sitl.free_first_index(1)
    rundir = Path(tempfile.mkdtemp(prefix="px4-signing-"))
    swarm = px4_sitl.SihSwarm(px4_sitl.find_build(), [(0.0, 0.0)], rundir, first=first)
    with swarm:  # starts the instance, waits for 'Ready for takeoff', stops it at the end
        res = asyncio.run(_probe(14540 + first, first + 1))
        try:
            res["px4_shell_mavlink_status"] = swarm.shell(0, "mavlink status")[-1500:]
        except Exception as exc:  # the shell is a diagnostic only
            res["px4_shell_mavlink_status"] = f"unavailable: {exc}"
    res["px4_version"] = (rundir / "px4" / "VERSION").read_text().strip() if (rundir / "px4" / "VERSION").exists() else "?"
    Path(out_path).write_text(json.dumps(res, indent=2))
    return 0


# ---------------------------------------------------------------- the test


@pytest.mark.timeout(240)
@pytest.mark.skipif(_skip_reason() is not None, reason=str(_skip_reason()))
def test_what_px4_accepts_with_a_signing_key(tmp_path):
    out = tmp_path / "px4_signing.json"
    r = subprocess.run([sys.executable, __file__, str(out)], capture_output=True, text=True, timeout=220, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    print(json.dumps(res, indent=2))
    # the findings of docs/mavlink.md, "Signing" (PX4 main 02e73e3b6f, the shared package): this
    # build has no MAVLink signing at all, so a key installed with SETUP_SIGNING changes nothing
    assert res["unsigned_param_set_before_key"]
    if str(res["MAV_SIGN_CFG"]).startswith("absent"):
        assert res["unsigned_param_set_after_key"] and res["signed_param_set"]
        assert res["wrong_key_param_set"] and res["replayed_param_set"]
        assert res["telemetry_after_key"]["signed"] == 0
    else:  # a PX4 with signing (MAV_SIGN_CFG): the key must be enforced
        assert res["signed_param_set"] and not res["wrong_key_param_set"] and not res["replayed_param_set"]


if __name__ == "__main__":
    sys.exit(probe_main(sys.argv[1]))
