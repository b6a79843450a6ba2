"""A client written from ``hardware/README.md`` alone ("Packet format"): the packets are built from the
README's own tables with nothing but ``struct``, ``hmac``, ``hashlib`` and ``zlib`` (no project code
builds them) and sent to a real car process, which must accept a correct session and drive, and refuse
each packet with one field wrong, for the reason the README gives. The project is used only to run
the car (``hardware.testing.Proc``) and to read its log."""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import os
import re
import socket
import struct
import time
import zlib
from pathlib import Path

import pytest

from hardware.testing import Proc

README = Path(__file__).resolve().parents[1] / "hardware" / "README.md"
TYPES = {"u8": "B", "u16": "H", "u64": "Q", "f64": "d"}
KEY = "spec-client-key-0123456789abcdef"  # what the car reads from its environment variable
CAR_ID = 7


def _section() -> str:
    text = README.read_text()
    start = text.index("## Packet format")
    return text[start : text.index("\n## ", start + 1)]


def _table(after: str) -> list[list[str]]:
    """The rows of the first markdown table after the line that starts with ``after``."""
    lines = _section().splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith(after))
    while not lines[i].startswith("|"):
        i += 1
    rows = []
    for line in lines[i + 2 :]:  # past the header and its rule
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split("|")])
    return rows


class Layout:
    """A packet layout read from a README table: the struct format of the fields before the trailer,
    their names, and the constants the table gives (the magic in backticks, the version)."""

    def __init__(self, after: str):
        rows = _table(after)
        self.fields, fmt, offset = [], "<", 0
        for off, size, kind, name, value in rows:
            if name == "trailer":
                assert int(off) == offset, "the trailer follows the last field"
                break
            assert int(off) == offset, f"{name}: offset {off}, expected {offset}"
            fmt += f"{size}s" if kind == "bytes" else TYPES[kind]
            assert struct.calcsize(fmt) - offset == int(size) or kind == "bytes", name
            self.fields.append(name)
            offset += int(size)
            if name == "magic":
                self.magic = re.search(r"`(\w{4})`", value).group(1).encode("ascii")
            if name == "version":
                self.version = int(value)
        self.fmt, self.size = fmt, offset
        assert struct.calcsize(fmt) == offset

    def pack(self, key: bytes | None, **values) -> bytes:
        body = struct.pack(self.fmt, *(values[name] for name in self.fields))
        if key is not None:
            return body + hmac.new(key, body, hashlib.sha256).digest()
        return body + struct.pack("<I", zlib.crc32(body))


COMMAND = Layout("Command packet")
FLAGS = {name: int(value, 16) for _bit, value, name, _meaning in _table("Flags")}


def test_the_readme_tables_read_as_the_layout_they_describe():
    assert COMMAND.size == 48 and COMMAND.magic == b"PJXC" and COMMAND.version == 2
    assert COMMAND.fields == ["magic", "version", "flags", "car_id", "session", "seq", "send_time", "speed", "steer"]
    assert FLAGS == {"AUTH": 1, "ARM": 2, "STOP": 4, "OPEN": 8}
    pose = Layout("Pose packets")
    assert pose.size == 72 and pose.magic == b"PJXP" and pose.fields[-1] == "block_theta"
    assert zlib.crc32(b"123456789") == 0xCBF43926  # the check value the README quotes


class Client:
    """A sender session as the README describes it (steps 1 to 4)."""

    def __init__(self, port: int, key: bytes | None, car_id: int = CAR_ID):
        self.addr, self.key, self.car_id = ("127.0.0.1", port), key, car_id
        self.session = int.from_bytes(os.urandom(8), "little") or 1
        self.seq = 0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def build(self, speed=0.0, steer=0.0, flags=0, seq=None, **override) -> bytes:
        if seq is None:
            self.seq += 1
            seq = self.seq
        auth = FLAGS["AUTH"] if self.key is not None else 0
        values = {
            "magic": COMMAND.magic,
            "version": COMMAND.version,
            "flags": flags | auth,
            "car_id": self.car_id,
            "session": self.session,
            "seq": seq,
            "send_time": time.time(),
            "speed": speed,
            "steer": steer,
        }
        key = override.pop("_key", self.key)
        values.update(override)
        return COMMAND.pack(key, **values)

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def open(self) -> None:
        for _ in range(3):
            self.send(self.build(flags=FLAGS["OPEN"] | FLAGS["STOP"]))

    def drive(self, n: int, speed: float, steer: float, arm: int = 5) -> None:
        for i in range(n):
            self.send(self.build(speed, steer, FLAGS["ARM"] if i < arm else 0))
            time.sleep(0.02)

    def stop(self) -> None:
        for _ in range(3):
            self.send(self.build(flags=FLAGS["STOP"]))


def _car(tmp_path, authenticated: bool) -> tuple[Proc, Path, int]:
    log = tmp_path / "car.jsonl"
    spec = {"port": 0, "car_id": CAR_ID, "adapter": {"kind": "log", "path": str(log)}}
    if authenticated:
        spec["key_env"] = "PUSHJAX_SPEC_KEY"
    (tmp_path / "car.json").write_text(json.dumps(spec))
    car = Proc(["-m", "hardware.car", "--config", str(tmp_path / "car.json")], env={"PUSHJAX_SPEC_KEY": KEY})
    port = car.wait_event("listening", 30)["port"]
    return car, log, port


def _rows(log: Path) -> list[dict]:
    rows = []
    for line in log.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:  # a line being written
            pass
    return rows


def _wait(cond, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


@pytest.mark.parametrize("authenticated", [False, True], ids=["crc32", "hmac"])
def test_a_session_built_from_the_readme_drives_the_car(tmp_path, authenticated):
    car, log, port = _car(tmp_path, authenticated)
    client = Client(port, KEY.encode() if authenticated else None)
    try:
        client.open()
        client.drive(30, 0.4, 0.1)
        assert _wait(lambda: any(not r["stopped"] and r["speed"] == pytest.approx(0.4) for r in _rows(log)), 5.0)
        client.stop()
        assert _wait(lambda: _rows(log)[-1]["stopped"], 5.0)
        car.terminate()
        final = car.wait_event("final", 10)
    finally:
        client.sock.close()
        car.kill()
    assert final["counts"] == {"ok": 3 + 30 + 3} and final["state"] == "disarmed" and final["trips"] == 0
    moving = [r for r in _rows(log) if not r["stopped"]]
    assert moving and moving[-1]["steer"] == pytest.approx(0.1) and moving[-1]["speed"] == pytest.approx(0.4)
    assert not any(e.get("event") == "rejected" for e in car.events)


def test_packets_with_one_field_wrong_are_refused_for_the_readmes_reason(tmp_path):
    car, log, port = _car(tmp_path, authenticated=False)
    client = Client(port, None)
    stray = Client(port, None)  # another session, never opened
    try:
        client.send(client.build(0.4, 0.0, FLAGS["ARM"]))  # before the opening: no session yet
        client.open()
        client.send(client.build(0.4, 0.1, FLAGS["ARM"]))  # seq 5: armed
        good = client.seq
        v1 = struct.pack("<4sBBHQddd", b"PJXC", 1, FLAGS["ARM"], 0, good + 1, time.time(), 0.9, 0.0)
        damaged = bytearray(client.build(0.3, 0.1, seq=good + 1))
        damaged[32 + 7] ^= 0x80  # the sign bit of speed: -0.3 m/s if it got through
        wrong = {
            "wrong_car": client.build(0.9, 0.0, seq=good + 1, car_id=CAR_ID + 1),
            "bad_crc": bytes(damaged),
            "old_version": v1,
            "bad_version": client.build(0.9, 0.0, seq=good + 1, version=3),
            "bad_magic": client.build(0.9, 0.0, seq=good + 1, magic=b"PJXP"),
            "bad_session": client.build(0.9, 0.0, seq=good + 1, session=0),
            "bad_flags": client.build(0.9, 0.0, FLAGS["OPEN"], seq=good + 1),
            "auth_unexpected": client.build(0.9, 0.0, FLAGS["AUTH"], seq=good + 1, _key=KEY.encode()),
            "bad_length": client.build(0.9, 0.0, seq=good + 1)[:-1],
            "stale": client.build(0.9, 0.0, seq=good + 1, send_time=time.time() - 1.0),
            "future": client.build(0.9, 0.0, seq=good + 1, send_time=time.time() + 1.0),
            "seq_jump": client.build(0.9, 0.0, seq=good + 1 + 65536),
            "old_seq": client.build(0.9, 0.0, seq=good),
            "non_finite": client.build(math.nan, 0.0, seq=good + 1),
            "other_session": None,  # filled below: stray is the car's session's rival
            "bad_open": client.build(0.0, 0.0, FLAGS["OPEN"] | FLAGS["STOP"], seq=17, session=stray.session),
        }
        stray.seq = 4
        wrong["other_session"] = stray.build(0.9, 0.0)
        # big endian by mistake: the car id reads as 0x0700, another car
        big = struct.pack(">4sBBHQQddd", b"PJXC", 2, 0, CAR_ID, client.session, good + 1, time.time(), 0.9, 0.0)
        for data in wrong.values():
            client.send(data)
        client.send(big + struct.pack("<I", zlib.crc32(big)))
        client.drive(10, 0.4, 0.1, arm=0)  # the session goes on: none of the above took its place
        assert _wait(lambda: any(not r["stopped"] and r["speed"] == pytest.approx(0.4) for r in _rows(log)), 5.0)
        client.stop()
        time.sleep(0.2)
        car.terminate()
        final = car.wait_event("final", 10)
    finally:
        client.sock.close()
        stray.sock.close()
        car.kill()
    counts = final["counts"]
    assert counts.pop("ok") == 3 + 1 + 10 + 3
    assert counts.pop("no_session") == 1 and counts.pop("wrong_car") == 2  # the big-endian one too
    assert counts == {reason: 1 for reason in wrong if reason != "wrong_car"}
    assert all(r["speed"] >= 0.0 for r in _rows(log))  # the flipped sign bit never drove backwards
    reported = {e["reason"]: e["detail"] for e in car.events if e.get("event") == "rejected"}
    assert set(reported) == set(wrong) | {"no_session"} and all(reported.values())
    assert "version 1" in reported["old_version"]


def test_a_wrong_key_or_tag_is_refused(tmp_path):
    car, log, port = _car(tmp_path, authenticated=True)
    client = Client(port, KEY.encode())
    unsigned = Client(port, None)
    try:
        client.open()
        client.send(client.build(0.4, 0.0, FLAGS["ARM"]))
        good = client.seq
        body = client.build(0.9, 0.0, seq=good + 1)[:48]
        tag_of_body_only = hmac.new(KEY.encode(), body[8:], hashlib.sha256).digest()  # header left out
        for data in (
            client.build(0.9, 0.0, seq=good + 1, _key=b"another-key-0123456789"),
            body + tag_of_body_only,
            client.build(0.9, 0.0, seq=good + 1)[:48] + struct.pack("<I", zlib.crc32(body)),  # AUTH set, CRC
        ):
            client.send(data)
        unsigned.session = client.session
        client.send(unsigned.build(0.9, 0.0, seq=good + 1))
        time.sleep(0.2)
        car.terminate()
        final = car.wait_event("final", 10)
    finally:
        client.sock.close()
        unsigned.sock.close()
        car.kill()
    assert final["counts"] == {"ok": 4, "auth_bad": 2, "bad_length": 1, "auth_missing": 1}
