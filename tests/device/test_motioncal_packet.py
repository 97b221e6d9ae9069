"""MotionCal's 68-byte calibration packet: layout and CRC as the published sketches read them."""

from __future__ import annotations

import json
import signal
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bayescal.cli.main import main
from bayescal.device import motioncal_packet as mc
from bayescal.sim.sensor import directions, distort, random_truth

ROOT = Path(__file__).resolve().parents[2]


def sketch_crc16_update(crc, a):
    """``crc16_update`` transcribed from Adafruit_Sensor_Calibration.cpp / calibration.ino."""
    crc ^= a
    for _ in range(8):
        if crc & 1:
            crc = (crc >> 1) ^ 0xA001
        else:
            crc = crc >> 1
    return crc


def sketch_receive(caldata: bytes):
    """The accepting branch of ``receiveCalibration()`` in Adafruit AHRS calibration.ino, transcribed."""
    assert len(caldata) == 68 and caldata[0] == 117 and caldata[1] == 84
    crc = 0xFFFF
    for i in range(68):
        crc = sketch_crc16_update(crc, caldata[i])
    if crc != 0:
        return None
    offsets = struct.unpack("<16f", caldata[2:66])  # memcpy(offsets, caldata+2, 16*4) on a little-endian MCU
    soft = [offsets[10], offsets[13], offsets[14], offsets[13], offsets[11], offsets[15], offsets[14], offsets[15],
            offsets[12]]
    return {"accel_zerog": offsets[0:3], "gyro_zerorate": offsets[3:6], "mag_hardiron": offsets[6:9],
            "mag_field": offsets[9], "mag_softiron": soft}


def test_crc_is_crc16_modbus():
    assert mc.crc16(b"123456789") == 0x4B37  # the published check value of CRC-16/MODBUS (poly 0xA001 reflected)
    data = bytes(range(200))
    crc = 0xFFFF
    for b in data:
        crc = sketch_crc16_update(crc, b)
    assert mc.crc16(data) == crc


def test_packet_bytes_by_hand():
    p = mc.build_packet([1.0, -2.0, 0.5], 50.0, np.eye(3))
    body = (bytes([117, 84]) + bytes(24)  # signature; accel and gyro offsets 0.0
            + bytes.fromhex("0000803f" "000000c0" "0000003f")  # 1.0, -2.0, 0.5 little-endian float32
            + bytes.fromhex("00004842")  # 50.0
            + bytes.fromhex("0000803f") * 3 + bytes(12))  # W_xx, W_yy, W_zz = 1; W_xy, W_xz, W_yz = 0
    crc = 0xFFFF
    for b in body:
        crc = sketch_crc16_update(crc, b)
    assert p == body + bytes([crc & 0xFF, crc >> 8])  # MotionCal: *p++ = crc; *p++ = crc >> 8
    assert len(p) == 68 and mc.crc16(p) == 0  # what the sketch checks


def test_the_sketch_reads_back_every_value():
    w = np.array([[1.02, 0.03, -0.04], [0.03, 0.97, 0.05], [-0.04, 0.05, 1.01]])
    p = mc.build_packet([12.5, -30.25, 7.0], 48.5, w, accel_offset=[0.1, -0.2, 0.3], gyro_offset=[0.01, 0.02, 0.03])
    got = sketch_receive(p)
    f32 = lambda v: np.float32(v).item()  # noqa: E731
    assert got["accel_zerog"] == tuple(map(f32, [0.1, -0.2, 0.3]))
    assert got["gyro_zerorate"] == tuple(map(f32, [0.01, 0.02, 0.03]))
    assert got["mag_hardiron"] == tuple(map(f32, [12.5, -30.25, 7.0]))
    assert got["mag_field"] == 48.5
    assert np.array_equal(np.array(got["mag_softiron"]).reshape(3, 3), w.astype(np.float32))
    dec = mc.parse_packet(p)
    assert np.array_equal(dec["softiron"], w.astype(np.float32).astype(float))
    bad = bytearray(p)
    bad[40] ^= 1
    assert sketch_receive(bytes(bad)) is None
    with pytest.raises(ValueError, match="CRC"):
        mc.parse_packet(bytes(bad))
    with pytest.raises(ValueError, match="symmetric"):
        mc.build_packet([0, 0, 0], 50, [[1, 0.1, 0], [0, 1, 0], [0, 0, 1]])


def test_receiver_resynchronises_like_the_sketch():
    good = mc.build_packet([1, 2, 3], 45.0, np.eye(3))
    corrupt = bytearray(mc.build_packet([9, 9, 9], 45.0, np.eye(3)))
    corrupt[20] ^= 0xFF
    r = mc.PacketReceiver()
    stream = b"Raw:1,2,3\r\n" + bytes([117, 1]) + bytes(corrupt) + good[:30]  # a false start, a bad packet
    assert r.feed(stream) == []
    got = r.feed(good[30:])
    assert len(got) == 1 and np.allclose(got[0]["mag_offset"], [1, 2, 3]) and r.bad == 1


def _cal(tmp_path, name, sensor, offset, matrix, field=1.0, model="symmetric"):
    d = {"format": "bayescal.calibration", "version": 1, "sensor": sensor, "model": model,
         "field": {"magnitude": field, "unit": "normalised" if sensor == "mag" else "g"},
         "offset": list(map(float, offset)), "matrix": np.asarray(matrix, float).tolist()}
    path = tmp_path / name
    path.write_text(json.dumps(d))
    return path


def _sketch_apply(values, m_ut):
    """What the sketch does to each event: W (m - hard iron), in float32."""
    p = sketch_receive(mc.build_packet(values["mag_offset"], values["field"], values["softiron"]))
    w = np.array(p["mag_softiron"], dtype=np.float32).reshape(3, 3)
    return (np.asarray(m_ut, np.float32) - np.array(p["mag_hardiron"], np.float32)) @ w.T, p["mag_field"]


def test_a_magnetometer_calibration_becomes_motioncal_values():
    rng = np.random.default_rng(7)
    truth = random_truth("mag", rng)  # raw counts of 0.15 uT, field normalised to 1
    u = directions(500, "full", rng)
    counts = distort(u, truth)
    cal = {"offset": truth["offset"], "matrix": truth["matrix"], "field": 1.0}
    # readings in counts with --ut-per-unit 0.15, or the same readings in uT: the same packet
    v = mc.packet_values(cal, ut_per_unit=0.15)
    v_ut = mc.packet_values({"offset": truth["offset"] * 0.15, "matrix": truth["matrix"] / 0.15, "field": 1.0})
    for k in ("mag_offset", "field", "softiron"):
        assert np.allclose(v[k], v_ut[k], rtol=1e-12)
    assert np.isclose(np.linalg.det(v["softiron"]), 1.0) and np.allclose(v["softiron"], v["softiron"].T)
    out, field = _sketch_apply(v, counts * 0.15)
    assert np.allclose(np.linalg.norm(out, axis=1), field, rtol=1e-5)  # a sphere of radius B
    assert 30 < field < 70  # the field the sensor sees, in uT (50 uT in the simulator)
    # with the local field given, the output is in uT at that strength
    v48 = mc.packet_values(cal, ut_per_unit=0.15, field_ut=48.0)
    out, field = _sketch_apply(v48, counts * 0.15)
    assert field == 48.0 and np.allclose(np.linalg.norm(out, axis=1), 48.0, rtol=1e-5)
    # a triangular-gauge matrix A = Q S gives the same packet as its symmetric S
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    vq = mc.packet_values({**cal, "matrix": q @ truth["matrix"]}, ut_per_unit=0.15)
    assert np.allclose(vq["softiron"], v["softiron"], atol=1e-12) and np.isclose(vq["field"], v["field"])


def test_accelerometer_offsets_go_in_m_per_s2():
    accel = {"offset": [0.01, -0.02, 0.03], "matrix": np.eye(3), "field": 1.0}
    v = mc.packet_values(None, accel)
    assert np.allclose(v["accel_offset"], np.array([0.01, -0.02, 0.03]) * 9.8)


def test_send_writes_the_packet_file_and_checks_inputs(tmp_path, capsys):
    mag = _cal(tmp_path, "mag.json", "mag", [10.0, -5.0, 2.0], np.eye(3) / 50.0)
    acc = _cal(tmp_path, "acc.json", "accel", [0.01, 0.0, -0.02], np.eye(3), model="triangular")
    out = tmp_path / "p.bin"
    assert main(["send", str(mag), str(acc), "--packet-out", str(out)]) == 0
    got = sketch_receive(out.read_bytes())
    assert got["mag_hardiron"] == (10.0, -5.0, 2.0) and got["mag_field"] == 50.0
    assert np.allclose(got["accel_zerog"], [0.098, 0.0, -0.196])
    assert "field 50.000 uT" in capsys.readouterr().out
    # raw counts fitted and sent as uT: warned
    counts = _cal(tmp_path, "counts.json", "mag", [3000.0, 0, 0], np.eye(3) / 333.0)
    assert main(["send", str(counts), "--packet-out", str(out)]) == 0
    assert "--ut-per-unit" in capsys.readouterr().err
    assert main(["send", str(mag)]) == 2
    assert "no --port given" in capsys.readouterr().err
    (tmp_path / "x.json").write_text("{}")
    assert main(["send", str(tmp_path / "x.json"), "--packet-out", str(out)]) == 2
    assert "not a bayescal calibration file" in capsys.readouterr().err


def test_the_emulated_sketch_stores_and_echoes_what_send_writes(tmp_path, capsys):
    mag = _cal(tmp_path, "mag.json", "mag", [10.0, -5.0, 2.0], np.array([[1.1, 0.02, 0], [0.02, 0.9, 0], [0, 0, 1.0]]) / 50)
    emu = subprocess.Popen([sys.executable, "-m", "bayescal.cli.main", "emulate", "--rate", "200", "--duration", "30"],
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = emu.stdout.readline().strip()
        assert main(["send", str(mag), "--port", port, "--field-ut", "50"]) == 0
        assert "the sketch confirmed the new calibration" in capsys.readouterr().out
        # the sketch's Cal1:/Cal2: echo of the stored values matches what was sent
        from bayescal.device.capture import open_port

        v = mc.packet_values(mc.load_calibrations([mag])[0], field_ut=50.0)
        ser = open_port(port)
        try:
            buf, echoes = b"", {}
            while len(echoes) < 2:
                buf += ser.read(4096)
                *lines, buf = buf.split(b"\n")
                for ln in lines:
                    e = mc._echo_values(ln.decode())
                    if e and (e[0] == "Cal2:") == ("Cal1:" in echoes):
                        echoes[e[0]] = e[1]
        finally:
            ser.close()
        assert mc.echo_matches(v, echoes["Cal1:"], echoes["Cal2:"])
        other = {**v, "field": v["field"] + 1}
        assert not mc.echo_matches(other, echoes["Cal1:"], echoes["Cal2:"])
    finally:
        emu.send_signal(signal.SIGINT)
        _, err = emu.communicate(timeout=20)
    assert "received a calibration packet (CRC good)" in err


def test_a_pair_calibration_gives_both_sensors_to_the_packet(tmp_path):
    """A version 2 pair file (and the version 1 golden one) carries the magnetometer and the accelerometer."""
    from bayescal.calibration import load

    golden = ROOT / "tests" / "golden" / "v1_pair.json"
    pair = load(golden)
    for path in (golden, pair.save(tmp_path / "v2_pair.json")):
        mag, accel = mc.load_calibrations([path])
        np.testing.assert_array_equal(mag["offset"], pair.mag.offset)
        np.testing.assert_array_equal(accel["offset"], pair.accel.offset)
